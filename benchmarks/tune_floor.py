"""How low can the held-out error go? An oracle that tunes on the held-out
members, and the training loss's own optimum.

``jdvs tune``'s acceptance asks the tuner's held-out mean error to be at most
0.7 times that of the better baseline. That is reachable only if some gains
in the box reach it. This benchmark estimates the floor from above: CMA-ES
(the baselines' own search) minimises the tuner's training loss (image error
plus the torque penalty, :mod:`jdvs.tune.objective`) *on the held-out members
themselves* (their paths, speeds and noise draws, started on the path as they
are judged), at ``--budget`` rollouts (a multiple of the tune budget), over
``--seeds`` seeds, then refines the best point by Levenberg-Marquardt (the
tuner's own, :mod:`jdvs.tune.lm`) for ``--refine`` Jacobians; every result is then judged as jdvs tune judges (hard
saturation, :func:`jdvs.tune.job.heldout`). No method that trains on other
members sees more than this oracle, so a held-out mean below its best is not
to be expected of one.

The held-out members start on the path, and training members start
``train_offset_px`` off it. Each oracle point is also scored on the training
sets 0 .. tuner_seeds - 1 (``on_training``: the training loss and the
members' statuses): gains that score well on the path but fail from a small
offset are out of reach of any method that trains on offsets.

``--on training`` asks the other question: what does the training loss
itself reward? Seed k then minimises the loss on training set k (the members
that jdvs tune's seed k trains on) with the same CMA-ES and refinement, at a
budget far beyond the tune budget, and its result is judged on the held-out
members. These are local minima of the training loss (another search seed
can find others), so they show where a tuner that minimises the training
loss with many times its budget lands, not a bound: held-out means far apart
at nearly equal training losses say the loss, not the optimiser, limits the
tuner; held-out means below the target say a better optimiser would reach it.

Reported: each oracle seed's held-out mean and its RMS-torque ratio over the
start gains, their best and median, the target 0.7 x (the better baseline's
median in ``--summary``, the committed jdvs tune result of the same config),
and whether the oracle reaches the target. Writes ``--out`` (JSON);
``--compare-only`` redoes the comparison alone against a new summary.

Usage: python benchmarks/tune_floor.py [--config tune] [--budget 1024] [--seeds 1] [--refine 8]
       python benchmarks/tune_floor.py --on training --seeds 3 --budget 2048 --out results/tune/train_optimum.json
"""

from __future__ import annotations

import argparse
import json
import math
import time


def compare(out: dict, summary_path: str) -> dict:
    """``out`` with the oracle's best and median, the target 0.7 x the better
    baseline's median in the jdvs tune summary, and whether the oracle reaches it."""
    import numpy as np

    errs = [row["heldout_mean_px_error"] for row in out["oracle"]]
    with open(summary_path, encoding="utf-8") as fh:
        committed = json.load(fh)
    best_name = committed["ratios"]["best_baseline"]
    best_median = committed["baselines"][best_name]["heldout_mean_px_error"]
    if "provenance" in out:  # the oracle rows' own: the comparison is written by this code
        out = dict({k: v for k, v in out.items() if k != "provenance"},
                   oracle_provenance=out["provenance"])
    return dict(out, oracle_best_px=float(min(errs)), oracle_median_px=float(np.median(errs)),
                best_baseline=best_name, best_baseline_median_px=best_median,
                baseline_from=summary_path, target_px=0.7 * best_median,
                oracle_best_over_baseline=float(min(errs)) / best_median,
                oracle_median_over_baseline=float(np.median(errs)) / best_median,
                target_reached_by_oracle=bool(min(errs) <= 0.7 * best_median),
                target_reached_by_median=bool(np.median(errs) <= 0.7 * best_median))


def _on_training(problem, theta, s) -> dict:
    """A point's training loss on ``problem`` and how many members end in each status."""
    from collections import Counter

    from jdvs import metrics as met
    from jdvs.tune.objective import evaluate

    c = s.config
    loss, m = evaluate(problem, theta, c.tune, s.devices, c.run.periods_for_residual)
    return dict(train_loss=float(loss), statuses=dict(sorted(Counter(map(met.status_name, m.status)).items())))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="tune")
    ap.add_argument("--budget", type=int, default=1024)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--refine", type=int, default=8, help="LM Jacobians after the search (0: none)")
    ap.add_argument("--on", choices=("heldout", "training"), default="heldout",
                    help="minimise the loss on the held-out members (the oracle) or on training set k")
    ap.add_argument("--summary", default="results/tune/summary.json")
    ap.add_argument("--out", default="results/tune/floor.json")
    ap.add_argument("--compare-only", action="store_true",
                    help="keep --out's oracle rows, compare them with --summary again (after a new jdvs tune)")
    args = ap.parse_args()
    if args.compare_only:
        from jdvs.files import write_json

        with open(args.out, encoding="utf-8") as fh:
            write_json(args.out, compare(json.load(fh), args.summary))
        return

    from jdvs import configure_cpu
    configure_cpu()

    from jdvs import config as cfgmod
    from jdvs.files import write_json
    from jdvs.tune import job, lm, members, search
    from jdvs.tune.objective import image_diagonal
    from jdvs.tune.params import flat, natural, unit_from_theta

    t0 = time.perf_counter()
    c = cfgmod.load(cfgmod.locate(args.config))
    s = job.setup(c, None)
    t = c.tune
    # the held-out cases, scored by the training loss (smooth saturation, as training is),
    # or seed k's training set
    held_problem = (members.problem(c, members.heldout_cases(c), t.heldout_duration, s.devices,
                                    s.checkpoint) if args.on == "heldout" else None)
    costs = dict(jacobian_over_forward=1.0, gradient_over_forward=1.0)
    x0 = flat(unit_from_theta(s.theta0))
    theta_of = job._theta_maker(s)
    runs = {}
    for k in range(args.seeds):
        oracle = held_problem or job.training_problem(s, k)
        per_call = max(1, 64 // len(oracle.batch.members))
        tracker = job.Tracker(args.budget)
        ev = job._evaluator(oracle, s, costs, tracker, per_call)
        t1 = time.perf_counter()
        search.cmaes(ev.score, x0, args.budget, 7000 + k)
        searched = dict(x=tracker.best_x, train_loss=tracker.best_f)
        if args.refine:
            # no equal-budget accounting for the oracle: LM gets --refine times a Jacobian's
            # charge of 1 + 6 d units (room for about 6 d trial points per Jacobian)
            tracker.budget = math.inf
            res = lm.levenberg_marquardt(ev.residual, ev.jacobian, tracker.best_x,
                                         budget=args.refine * (1 + 3 * 2 * len(x0)),
                                         jacobian_cost=1 + 3 * 2 * len(x0), lower=0.0, upper=1.0,
                                         delta0=job.FIRST_RADIUS)
            searched.update(refined_loss=res.f, refine_stopped=res.stopped)
        runs[k] = dict(x=tracker.best_x, train_loss=tracker.best_f, rollouts=tracker.cost,
                       search=dict(train_loss=searched["train_loss"],
                                   **{k2: v for k2, v in searched.items() if k2 != "x" and k2 != "train_loss"}),
                       wall_s=time.perf_counter() - t1)
    variants = {"start": None, **{f"oracle/{k}": theta_of(r["x"]) for k, r in runs.items()}}
    big, result = job.heldout(c, variants, None, progress=False)
    diag = image_diagonal(big.camera)
    held = {lab: job.summarise_heldout(result, lab, diag) for lab in variants}
    rows = []
    for k, r in runs.items():
        h = held[f"oracle/{k}"]
        rows.append(dict(seed=k, heldout_mean_px_error=h["heldout_mean_px_error"],
                         heldout_ok=h["heldout_ok"], oracle_loss=r["train_loss"],
                         search_only_loss=r["search"]["train_loss"],
                         rollouts=r["rollouts"], wall_s=r["wall_s"],
                         rms_torque_over_start=job.torque_ratio(h, held["start"]),
                         params=natural(theta_of(r["x"])),
                         on_training=[_on_training(job.training_problem(s, j), theta_of(r["x"]), s)
                                      for j in range(t.tuner_seeds)]))
    out = dict(config=args.config, on=args.on, budget=args.budget, tune_budget=t.budget,
               seeds=args.seeds, refine=args.refine,
               heldout_members=len(members.heldout_cases(c)), oracle=rows,
               wall_s=time.perf_counter() - t0)
    write_json(args.out, compare(out, args.summary))
    print(json.dumps({k: v for k, v in compare(out, args.summary).items() if k != "oracle"},
                     indent=1))


if __name__ == "__main__":
    main()
