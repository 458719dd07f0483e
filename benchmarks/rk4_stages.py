"""RK4 with its stages in one scan (jdvs.integrators.rk4) against the same
method with four inlined stages (``rk4_inlined`` below, the form it replaced).

For configs/paper.toml's loop (sampled law, RK4 plant: the plant's dynamics is
the stage) at batch 1 and 1024, and its ideal loop (``control = "continuous"``:
the whole law is the stage) at batch 1 and 64, each compiled in this process
with the persistent cache off:

- trace + lower s and XLA compile s of the rollout program;
- run us per member-step (best of ``--reps`` calls, the two forms timed in
  alternation so that both see the same load);
- the largest |q_scan - q_inlined| over every recorded sample of every member
  (rad): the two forms do the same arithmetic, so 0 is expected.

Writes results/bench/rk4_stages.json (atomically) and prints it. Usage:
    python benchmarks/rk4_stages.py [--steps 1000] [--reps 3] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from jdvs.cpu import configure_cpu

configure_cpu()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from jdvs import bench, integrators, runner, sim  # noqa: E402
from jdvs import config as cfgmod  # noqa: E402
from jdvs.files import write_json  # noqa: E402
from jdvs.provenance import provenance  # noqa: E402

CASES = (("sampled", 1), ("sampled", 1024), ("continuous", 1), ("continuous", 64))


def rk4_inlined(acceleration, t, q, qd, dt, qdd0=None):
    """Classical RK4 with its four stages written out (each a traced copy of ``acceleration``)."""
    h = 0.5 * dt
    k1q, k1v = qd, (acceleration(t, q, qd) if qdd0 is None else qdd0)
    k2q, k2v = qd + h * k1v, acceleration(t + h, q + h * k1q, qd + h * k1v)
    k3q, k3v = qd + h * k2v, acceleration(t + h, q + h * k2q, qd + h * k2v)
    k4q, k4v = qd + dt * k3v, acceleration(t + dt, q + dt * k3q, qd + dt * k3v)
    q_next = q + dt / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q)
    qd_next = qd + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return q_next, qd_next


FORMS = {"scan": integrators.rk4, "inlined": rk4_inlined}


def compiled(form: str, control: str, batch: int, steps: int):
    """(compiled rollout, its arguments, trace + lower s, compile s) of one form."""
    sim.INTEGRATORS["rk4"] = FORMS[form]  # read when the step is traced
    jax.clear_caches()
    runner.batched_rollout.cache_clear()
    c = cfgmod.replace(cfgmod.as_config("configs/paper.toml"), "run", control=control)
    b, st = bench._paper_batch(c, "rk4", steps)
    fn, _ = runner.batched_rollout(st, 1, 1)
    p, par, sc, rl = bench._members(b, batch)
    args = (p, b.model, b.camera, par, sc, rl)
    t0 = time.perf_counter()
    lowered = jax.jit(fn).lower(*args)
    t1 = time.perf_counter()
    exe = lowered.compile()
    t2 = time.perf_counter()
    sim.INTEGRATORS["rk4"] = integrators.rk4
    return exe, args, t1 - t0, t2 - t1


def case(control: str, batch: int, steps: int, reps: int) -> dict:
    exes = {form: compiled(form, control, batch, steps) for form in FORMS}
    q = {form: np.asarray(jax.block_until_ready(exe(*args))[0].trace.q)
         for form, (exe, args, _, _) in exes.items()}
    best = {form: float("inf") for form in FORMS}
    for _ in range(reps):
        for form, (exe, args, _, _) in exes.items():
            t0 = time.perf_counter()
            jax.block_until_ready(exe(*args))
            best[form] = min(best[form], time.perf_counter() - t0)
    row = {"control": control, "batch": batch, "steps": steps}
    for form, (_, _, lower_s, compile_s) in exes.items():
        row[form] = {"trace_lower_s": lower_s, "compile_s": compile_s,
                     "us_per_member_step": best[form] / (batch * steps) * 1e6}
    row["compile_ratio_scan_over_inlined"] = row["scan"]["compile_s"] / row["inlined"]["compile_s"]
    row["run_ratio_scan_over_inlined"] = (row["scan"]["us_per_member_step"]
                                          / row["inlined"]["us_per_member_step"])
    row["max_abs_dq_rad"] = float(np.max(np.abs(q["scan"] - q["inlined"])))
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--out", default="results/bench/rk4_stages.json")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_compilation_cache", False)
    rows = []
    for control, batch in CASES:
        rows.append(case(control, batch, args.steps, args.reps))
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    out = {"config": "configs/paper.toml", "rows": rows,
           "max_abs_dq_rad": max(r["max_abs_dq_rad"] for r in rows), "provenance": provenance()}
    write_json(args.out, out)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
