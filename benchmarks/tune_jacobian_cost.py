"""What one Levenberg-Marquardt Jacobian costs, in forward rollouts, as jdvs tune counts it.

``jdvs tune`` counts a Jacobian of the training residuals as ``[tune]
jacobian_cost`` rollouts where the config fixes it, else as its time over one
forward candidate's, measured once per run (``cost.measured_over_forward``).
A fixed cost keeps a rerun where the last run ended; it is fair to the
baselines only if it is what the Jacobian really costs on the config's
problem (its tuned scalars, members and horizon). This measures that ratio
``--repeats`` times in one process, after both programs are compiled, with
the calls and batch sizes of :func:`jdvs.tune.job.measure_costs` on training
set 0 at the start gains, and reports each ratio, their median and range.

Usage: python benchmarks/tune_jacobian_cost.py [--config tune] [--repeats 5]
       [--out results/tune/jacobian_cost.json]
"""

from __future__ import annotations

import argparse
import statistics
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="tune")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default="results/tune/jacobian_cost.json")
    args = ap.parse_args()
    import jdvs

    jdvs.configure_cpu(0)  # one host device per core, as the jdvs command
    from jdvs import config as cfgmod
    from jdvs.files import write_json
    from jdvs.provenance import provenance
    from jdvs.tune import job
    from jdvs.tune.params import n_scalars

    t0 = time.perf_counter()
    c = cfgmod.as_config(args.config)
    s = job.setup(c, None)
    problem = job.training_problem(s, 0)
    per_call = job.candidates_per_call(len(problem.batch.members), s.devices)
    rows = [job.measure_costs(problem, s, per_call, progress=False) for _ in range(args.repeats + 1)]
    rows = rows[1:]  # a warm-up: the first call compiles both programs, then times them
    ratios = [r["measured_over_forward"] for r in rows]
    out = dict(config=args.config, scalars=int(n_scalars(s.theta0)), devices=s.devices,
               train_members=rows[0]["train_members"], candidates_per_call=per_call,
               configured_jacobian_cost=c.tune.jacobian_cost,
               forward_s=[r["forward_s"] for r in rows], jacobian_s=[r["jacobian_s"] for r in rows],
               jacobian_over_forward=ratios, median=statistics.median(ratios),
               range=[min(ratios), max(ratios)], wall_s=time.perf_counter() - t0,
               provenance=provenance())
    write_json(args.out, out)
    print({k: out[k] for k in ("config", "scalars", "median", "range", "configured_jacobian_cost")})


if __name__ == "__main__":
    main()
