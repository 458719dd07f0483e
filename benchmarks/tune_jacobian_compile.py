"""How long jdvs tune's residual Jacobian takes to compile, per arm, on a cold cache.

``jdvs tune`` reports ``cost.jacobian_compile_s`` from inside the whole job,
where other work on the machine can share the cores. This measures the same
quantity alone: for each ``--configs`` entry, a fresh process with an empty
compilation cache builds training set 0 as ``jdvs tune`` does
(:func:`jdvs.tune.job.setup`, :func:`~jdvs.tune.job.training_problem`) and
runs :func:`jdvs.tune.job.measure_costs`, whose ``jacobian_compile_s`` is
the first Jacobian call (tracing, forward-mode AD, lowering, XLA and one
run) and ``jacobian_s`` a later call. Reported per arm: those two, their
difference (the compile alone), the arm's joints and the tuned scalars.
Writes ``--out`` (JSON).

Usage: python benchmarks/tune_jacobian_compile.py [--configs configs/urdf_example.toml ...]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def _child(config: str) -> dict:
    import jdvs

    jdvs.configure_cpu(0)  # one host device per core, as the jdvs command
    from jdvs import config as cfgmod
    from jdvs.tune import job
    from jdvs.tune.params import n_scalars

    c = cfgmod.as_config(config)
    s = job.setup(c, None)
    problem = job.training_problem(s, 0)
    per_call = job.candidates_per_call(len(problem.batch.members), s.devices)
    costs = job.measure_costs(problem, s, per_call, progress=False)
    return dict(config=config, joints=int(problem.batch.model.n), scalars=int(n_scalars(s.theta0)),
                devices=s.devices, train_members=costs["train_members"],
                jacobian_first_call_s=costs["jacobian_compile_s"], jacobian_s=costs["jacobian_s"],
                jacobian_compile_only_s=costs["jacobian_compile_s"] - costs["jacobian_s"],
                forward_compile_s=costs["forward_compile_s"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", nargs="+",
                    default=["configs/urdf_example.toml", "configs/panda.toml", "configs/puma560.toml"])
    ap.add_argument("--out", default="results/bench/tune_jacobian_compile.json")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(_child(args.child)))
        return
    from jdvs.files import write_json

    rows, t0 = [], time.perf_counter()
    for config in args.configs:
        with tempfile.TemporaryDirectory() as cache:
            env = dict(os.environ, JDVS_COMPILATION_CACHE_DIR=cache)
            env.pop("JDVS_COMPILATION_CACHE", None)
            done = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", config],
                                  capture_output=True, text=True, env=env, timeout=3600)
        if done.returncode != 0:
            raise RuntimeError(f"{config}: {done.stderr[-2000:]}")
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    write_json(args.out, dict(rows=rows, wall_s=time.perf_counter() - t0))


if __name__ == "__main__":
    main()
