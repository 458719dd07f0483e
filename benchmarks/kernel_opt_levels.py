"""The generated kernel's C optimisation level: its cold build against its run.

    python benchmarks/kernel_opt_levels.py [--configs paper panda] [--levels -O0 -O1 -O2]
                                           [--out results/bench/kernel_opt_levels.json]

Each config's whole sweep (``runner.run_config``, ``engine = "kernel"``) at
each level, in a fresh process per (config, level) with an empty kernel
folder: the cold sweep's wall time, its first chunk (trace, C emission, the
C compiler and one chunk's run) and the same sweep again in that process
(the kernel built: its run alone; the difference is what the build costs),
with ``kernel.CFLAGS``'s level replaced.
The flags that keep IEEE arithmetic as traced stay, so every level computes
the same numbers (the digest of the metrics is written to show it). It is the
measurement for choosing a level by a sweep's size: at what member-steps a
faster build stops paying for a slower run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from jdvs.files import write_json  # noqa: E402

_CHILD = r"""
import hashlib, json, os, sys, time
import jax, numpy as np, jdvs
jdvs.configure_cpu()
from jdvs import kernel, runner, config as cfgmod
name, level = sys.argv[1], sys.argv[2]
kernel.CFLAGS = (level,) + tuple(f for f in kernel.CFLAGS if not f.startswith("-O"))
c = cfgmod.replace(cfgmod.load(cfgmod.locate(name)), "run", engine="kernel")
t0 = time.perf_counter()
cold = runner.run_config(c, keep_trace=False)
t1 = time.perf_counter()
warm = runner.run_config(c, keep_trace=False)
t2 = time.perf_counter()
h = hashlib.sha256()
for x in jax.tree.leaves(warm.metrics):
    h.update(np.ascontiguousarray(np.asarray(x)).tobytes())
st = runner.rollout_settings(runner.build(c))
print(json.dumps(dict(config=name, level=level, members=len(cold.members), steps=st.steps,
                      cold_wall_s=t1 - t0, first_chunk_s=cold.compile_s, warm_wall_s=t2 - t1,
                      warm_compilations=warm.compilations, digest=h.hexdigest())))
"""


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--configs", nargs="+", default=["paper", "panda"])
    parser.add_argument("--levels", nargs="+", default=["-O0", "-O1", "-O2"])
    parser.add_argument("--out", default="results/bench/kernel_opt_levels.json")
    args = parser.parse_args(argv)
    rows = []
    for name in args.configs:
        for level in args.levels:
            with tempfile.TemporaryDirectory() as tmp:
                env = dict(os.environ, JDVS_KERNEL_CACHE_DIR=tmp, JDVS_COMPILATION_CACHE="0")
                out = subprocess.run([sys.executable, "-c", _CHILD, name, level], env=env,
                                     capture_output=True, text=True, timeout=1800)
            if out.returncode != 0:
                raise SystemExit(out.stderr[-3000:])
            row = json.loads(out.stdout.strip().splitlines()[-1])
            row["member_steps"] = row["members"] * row["steps"]
            # what being cold adds: trace, C emission, the C compiler, the wrapper's jit
            row["build_s"] = row["cold_wall_s"] - row["warm_wall_s"]
            row["run_us_per_member_step"] = row["warm_wall_s"] / row["member_steps"] * 1e6
            rows.append(row)
            print(f"{name} {level}: cold {row['cold_wall_s']:.1f} s (first chunk "
                  f"{row['first_chunk_s']:.1f} s), built {row['warm_wall_s']:.2f} s "
                  f"({row['run_us_per_member_step']:.2f} us per member-step)", flush=True)
    for name in args.configs:
        digests = {r["digest"] for r in rows if r["config"] == name}
        print(f"{name}: the levels' metrics {'agree bit for bit' if len(digests) == 1 else 'DIFFER'}")
    write_json(args.out, dict(rows=rows, same_numbers={
        name: len({r["digest"] for r in rows if r["config"] == name}) == 1 for name in args.configs}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
