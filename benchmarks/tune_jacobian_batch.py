"""Would refinements from several points at once make the Jacobian cheaper?

``jdvs tune`` counts a Jacobian of the training residuals in forward
rollouts of a candidate, and a candidate's rollout is timed in the searches'
batch of 64 members (``cost.candidates_per_call`` candidates of the training
set), while one point's Jacobian is only the training set wide (B members x
d tangents). If the Jacobian were bound by per-call overhead, k points'
Jacobians in one call (k B members) would cost much less than k single ones,
and refinements run side by side would buy more Jacobians from the budget.
This benchmark times the Jacobian (the tuner's truncated sensitivities) of
k = 1, 2, 3, 4 copies of training set 0 in one call, at the start gains, and
reports the cost per point in forward candidates, as ``jdvs tune`` counts it.
The Jacobian's value does not depend on k; only its time is measured.

Usage: python benchmarks/tune_jacobian_batch.py [--configs puma560 tune] [--points 1 2 3 4] [--out results/tune/jacobian_batch.json]
"""

from __future__ import annotations

import argparse
import json


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--configs", nargs="+", default=["puma560", "tune"])
    ap.add_argument("--points", nargs="+", type=int, default=[1, 2, 3, 4])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="results/tune/jacobian_batch.json")
    args = ap.parse_args()

    from jdvs import configure_cpu
    configure_cpu()

    import jax
    import jax.numpy as jnp
    import numpy as np

    from jdvs import config as cfgmod
    from jdvs.files import write_json
    from jdvs.tune import job, objective
    from jdvs.tune.params import flat, unit_from_theta

    def tiled(problem, k):
        """k copies of the problem's members, in one batch."""
        rep = lambda tree: jax.tree.map(lambda x: jnp.tile(x, (k,) + (1,) * (x.ndim - 1)), tree)
        b = problem.batch
        batch = b._replace(plant=rep(b.plant), params=rep(b.params), scenario=rep(b.scenario),
                           realism=rep(b.realism), members=list(b.members) * k)
        return problem._replace(batch=batch, ref_rms=np.tile(problem.ref_rms, (k, 1)))

    rows = []
    for name in args.configs:
        c = cfgmod.load(cfgmod.locate(name))
        s = job.setup(c, None)
        t, n_periods = c.tune, c.run.periods_for_residual
        problem = job.training_problem(s, 0)
        B = len(problem.batch.members)
        per_call = max(1, 64 // B)
        cands = [s.theta0] * per_call
        score = lambda: objective.scores_per_candidate(problem, cands, t, s.devices, n_periods, per_call)
        score()
        forward_s = job._time_call(score, args.repeats) / per_call
        x0 = flat(unit_from_theta(s.theta0))
        layout = objective.layout_of(s.theta0)
        for k in args.points:
            pk = tiled(problem, k)
            jac = lambda: objective.residuals_and_jacobian(pk, x0, layout, t, s.devices, n_periods,
                                                           exact=False)
            jac()
            seconds = job._time_call(jac, args.repeats)
            rows.append(dict(config=name, points=k, train_members=B, unknowns=int(x0.size),
                             candidates_per_call=per_call, forward_candidate_s=forward_s,
                             jacobian_s=seconds, per_point_over_forward=seconds / k / forward_s))
            print(json.dumps(rows[-1]), flush=True)
    for row in rows:  # against the same config's single point
        one = next(r for r in rows if r["config"] == row["config"] and r["points"] == 1)
        row["per_point_over_single"] = row["per_point_over_forward"] / one["per_point_over_forward"]
    write_json(args.out, dict(repeats=args.repeats, rows=rows))


if __name__ == "__main__":
    main()
