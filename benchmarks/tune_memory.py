"""Memory and time of one tuning gradient on a long, wide problem.

The objective of configs/tune.toml at batch 256 (circle, omega 0.5 and 2,
128 seeds each) over 20 s, with the DFC gain among the tuned numbers so that
the carry holds the ring buffer (one path period at omega 0.5: 12.6 s / 5 ms
+ 1 = 2514 rows of q and qd per member). Reverse mode with nested checkpointing
(``SimSettings.checkpoint``, 3 levels as jdvs tune uses with DFC); peak RSS of this process (compilation included), time per
gradient, and the gradient / forward ratio, both timed here after
compilation. Writes results/tune/memory.json.

Usage: python benchmarks/tune_memory.py [--batch 256] [--duration 20] [--devices 2] [--levels 3]
"""

from __future__ import annotations

import argparse
import json
import time


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--devices", type=int, default=2)
    ap.add_argument("--levels", type=int, default=3, help="SimSettings.checkpoint (jdvs tune: 3 with DFC)")
    ap.add_argument("--out", default="results/tune/memory.json")
    args = ap.parse_args()

    from jdvs import configure_cpu
    configure_cpu(devices=args.devices)  # jdvs's XLA CPU flags, as the jdvs command sets them

    from jdvs import config as cfgmod
    from jdvs import sim, sweep, tune

    c = cfgmod.load("configs/tune.toml")
    omegas = (0.5, 2.0)
    c = cfgmod.replace(c, "run", duration=args.duration)
    c = cfgmod.replace(c, "tune", params=tuple(c.tune.params) + ("dfc_gain",),
                       trajectories=("circle",), train_omegas=omegas,
                       train_seeds=args.batch // len(omegas),
                       train_duration=args.duration)
    t = c.tune
    cases = tune.train_cases(c, 0)
    rss = tune.peak_rss_mb  # peak so far, MB
    rss_start = rss()
    problem = tune.problem(c, cases, t.train_duration, args.devices,
                           checkpoint=sim.Checkpoint.nested(args.levels))
    theta = tune.from_params(sweep.member(problem.batch.params, 0), t.params)
    rss_forward = rss()
    t0 = time.perf_counter()
    tune.value_and_gradient(problem, theta, t, args.devices, 1, "reverse")
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    tune.value_and_gradient(problem, theta, t, args.devices, 1, "reverse")
    grad_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    tune.evaluate(problem, theta, t, args.devices, 1)
    fwd_s = time.perf_counter() - t0
    out = dict(batch=len(problem.batch.members), duration_s=args.duration,
               steps=problem.batch.settings.steps, devices=args.devices,
               dfc_buffer_rows=int(round(problem.batch.settings.dfc_max_delay
                                         / (problem.batch.settings.dfc_every * c.run.dt))) + 1,
               checkpoint_levels=args.levels, gradient_s=grad_s, forward_s=fwd_s,
               gradient_over_forward=grad_s / fwd_s, gradient_compile_and_first_s=first,
               peak_rss_mb=rss(), rss_before_mb=rss_start, rss_after_forward_mb=rss_forward,
               target_rss_mb=4096)
    sweep.write_json(args.out, out)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
