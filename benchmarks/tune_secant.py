"""Which trial points should update Levenberg-Marquardt's model between Jacobians?

:mod:`jdvs.tune.lm` keeps its model J current by Broyden's secant updates
from the trial points, except from a trial whose secant misses the model by
more than ``SECANT_JUMP`` times the model's change (``lm.secant_fits``): the
residual jumped there. This benchmark runs the tuner's refinement (the same
first trust region ``job.FIRST_RADIUS``, truncated-sensitivity Jacobians)
from each config's start gains on its training set 0, at the given budget
and Jacobian cost, with three rules for the update: every finite trial
(MINPACK's), accepted trials only, and the jump test. Reported per config
and rule: the final training loss (px^2), accepted / tried steps, the
Jacobians used, why it stopped.

Usage: python benchmarks/tune_secant.py [--configs panda puma560 urdf_example] [--budget 62] [--out results/tune/secant.json]
"""

from __future__ import annotations

import argparse
import json
import math
import time

RULES = ("every_trial", "accepted_only", "no_jumps")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--configs", nargs="+", default=["panda", "puma560", "urdf_example"])
    ap.add_argument("--budget", type=float, default=62.0, help="rollouts of one refinement")
    ap.add_argument("--jacobian-cost", type=float, default=25.0, help="a Jacobian's cost in rollouts")
    ap.add_argument("--out", default="results/tune/secant.json")
    args = ap.parse_args()

    from jdvs import configure_cpu
    configure_cpu()

    from jdvs import config as cfgmod
    from jdvs.files import write_json
    from jdvs.tune import job, lm
    from jdvs.tune.params import flat, unit_from_theta

    rules = {"every_trial": lambda J, p, dr, accepted: True,
             "accepted_only": lambda J, p, dr, accepted: accepted,
             "no_jumps": lm.secant_fits}
    rows = []
    for name in args.configs:
        c = cfgmod.load(cfgmod.locate(name))
        s = job.setup(c, None)
        problem = job.training_problem(s, 0)
        x0 = flat(unit_from_theta(s.theta0))
        costs = dict(jacobian_over_forward=args.jacobian_cost, gradient_over_forward=args.jacobian_cost)
        for rule in RULES:
            t0 = time.perf_counter()
            ev = job._evaluator(problem, s, costs, job.Tracker(math.inf), per_call=1)
            res = lm.levenberg_marquardt(ev.residual, ev.jacobian, x0, budget=args.budget,
                                         jacobian_cost=ev.jacobian_cost, lower=0.0, upper=1.0,
                                         delta0=job.FIRST_RADIUS, secant_rule=rules[rule])
            trials = [h for h in res.history if h["kind"] == "trial"]
            rows.append(dict(config=name, rule=rule, train_loss=res.f, stopped=res.stopped,
                             accepted=sum(h["accepted"] for h in trials), trials=len(trials),
                             jacobians=sum(h["kind"] == "jacobian" for h in res.history),
                             start_loss=res.history[0]["f"], wall_s=time.perf_counter() - t0))
            print(json.dumps(rows[-1]), flush=True)
    write_json(args.out, dict(budget=args.budget, jacobian_cost=args.jacobian_cost, rows=rows))


if __name__ == "__main__":
    main()
