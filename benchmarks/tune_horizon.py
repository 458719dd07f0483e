"""How the training gradient's spread over noise draws grows with the rollout horizon.

jdvs tune trains on rollouts of ``[tune] train_duration``; a longer horizon
sees slower modes (late self-motion bursts on configs/tune.toml) but, in a loop with noise and chaotic self-motion, its
gradient may vary more from one noise draw to the next (Metz et al.,
"Gradients are not all you need"). For each horizon T this builds one
training case (a path at one speed, started 3 px off the path as jdvs tune
does) under ``--seeds`` noise draws, and measures at a point of the box
(``--at start``: the start gains; ``--at tuned``: results/tune/summary.json's
tuned numbers) each draw's gradient of its training score S_i in box
coordinates, 2 J_i^T r_i from the forward-mode Jacobian. The horizon bound's
penalty is switched off here (it is deterministic and would only shift the
mean). Reported per horizon: the mean score, the norm of the mean gradient,
the spread (RMS over draws of g_i - mean g, relative to |mean g|), and the
largest |g_i|. Writes results/tune/horizon.json.

Usage: python benchmarks/tune_horizon.py [--horizons 1 2 5 10 20] [--seeds 16] [--at start|tuned]
"""

from __future__ import annotations

import argparse
import json
import os
import time


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/tune.toml")
    ap.add_argument("--horizons", type=float, nargs="+", default=[1.0, 2.0, 5.0, 10.0, 20.0])
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--trajectory", default="circle")
    ap.add_argument("--omega", type=float, default=2.0)
    ap.add_argument("--at", choices=("start", "tuned"), default="tuned")
    ap.add_argument("--summary", default="results/tune/summary.json")
    ap.add_argument("--out", default="results/tune/horizon.json")
    args = ap.parse_args()

    from jdvs import configure_cpu
    configure_cpu()  # jdvs's XLA CPU flags, as the jdvs command sets them

    import numpy as np

    from jdvs import config as cfgmod
    from jdvs import metrics as met
    from jdvs import runner, sim, tune
    from jdvs.files import write_json
    from jdvs.tune import objective

    t_start = time.perf_counter()
    base = cfgmod.load(args.config)
    start = None
    if args.at == "tuned":
        with open(args.summary, encoding="utf-8") as fh:
            start = json.load(fh)["tuned"]["params"]
    out = dict(config=args.config, at=args.at, trajectory=args.trajectory, omega=args.omega,
               seeds=args.seeds, horizons=[])
    for T in args.horizons:
        c = cfgmod.replace(base, "run", duration=T)
        c = cfgmod.replace(c, "tune", train_duration=T, horizon_weight=0.0)
        s = tune.setup(c, 1)
        theta = s.theta0 if start is None else tune.to_theta({k: start[k] for k in s.theta0})
        x = tune.params.flat(tune.unit_from_theta(theta))
        cases = [tune.members.Case(args.trajectory, args.omega, seed, (3.0, 0.0))
                 for seed in range(args.seeds)]
        problem = tune.problem(c, cases, T, 1, sim.Checkpoint.none())
        layout = tune.layout_of(theta)
        fn = objective.jacobian_fn(runner.rollout_settings(problem.batch), c.run.periods_for_residual,
                                   c.tune, 1, layout)
        t0 = time.perf_counter()
        r, J, m = objective.call(fn, np.asarray(x), objective.args_of(problem))
        seconds = time.perf_counter() - t0
        r, J = np.asarray(r), np.asarray(J)
        g = 2.0 * np.einsum("brd,br->bd", J, r)        # (draws, scalars)
        score = np.sum(r * r, axis=1)
        mean = g.mean(axis=0)
        spread = np.sqrt(np.mean(np.sum((g - mean) ** 2, axis=1)))
        row = dict(horizon_s=T, mean_score=float(score.mean()), score_std=float(score.std()),
                   mean_gradient_norm=float(np.linalg.norm(mean)), gradient_spread=float(spread),
                   spread_over_mean=float(spread / max(np.linalg.norm(mean), 1e-300)),
                   max_gradient_norm=float(np.max(np.linalg.norm(g, axis=1))),
                   status=[met.status_name(v) for v in np.asarray(m.status)],
                   seconds_with_compile=seconds)
        out["horizons"].append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "status"}), flush=True)
    out["wall_s"] = time.perf_counter() - t_start
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    write_json(args.out, out)


if __name__ == "__main__":
    main()
