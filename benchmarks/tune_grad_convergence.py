"""A tuning gradient against central differences of the tuning objective at
ever smaller steps, over a short and the config's full training horizon: it
tells a wrong gradient (errors that do not shrink with the step) from an
objective too steep for jdvs tune's own check steps (errors that do).

For each duration: the objective J, each training member's status and mean
error, the forward-mode gradient over ``[tune] params`` and central
differences at steps 1e-3 ... 1e-7 (jdvs tune checks 1e-3 to 1e-5), each
step's relative error. Writes OUT (default
results/examples/panda/tune/grad_convergence.json).

Usage: python benchmarks/tune_grad_convergence.py [--config configs/panda.toml]
       [--params K_P] [--durations 0.2 2.0] [--out ...]
"""

from __future__ import annotations

import argparse
import json
import time

STEPS = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/panda.toml")
    ap.add_argument("--params", nargs="+", default=["K_P"])
    ap.add_argument("--durations", nargs="+", type=float, default=[0.2, 2.0])
    ap.add_argument("--out", default="results/examples/panda/tune/grad_convergence.json")
    args = ap.parse_args()

    from jdvs import configure_cpu
    configure_cpu()  # jdvs's XLA CPU flags, as the jdvs command sets them

    import numpy as np

    from jdvs import config as cfgmod
    from jdvs import metrics as met
    from jdvs import tune
    from jdvs.files import write_json

    t_start = time.perf_counter()
    out = dict(config=args.config, params=args.params, steps=list(STEPS), cases=[])
    for duration in args.durations:
        c = cfgmod.replace(cfgmod.load(args.config), "tune", gradient="forward",
                           train_duration=duration, params=tuple(args.params))
        s = tune.setup(c, 1)
        n_periods = c.run.periods_for_residual
        train = tune.training_problem(s, 0)
        J, m = tune.evaluate(train, tune.as_theta(s.theta0), c.tune, s.devices, n_periods)
        # jdvs tune's own check (the loss's gradient in box coordinates from the residuals'
        # Jacobian), at the start gains and more steps
        check = tune.grad_check(train, s, None, steps=STEPS)
        per = check["per_param"]
        by_step = np.array([p["rel_err_by_step"] for p in per.values()]).T  # (steps, scalars)
        case = dict(duration_s=duration, objective=float(J),
                    status=[met.status_name(x) for x in np.asarray(m.status)],
                    mean_px_error=np.asarray(m.mean_px_error).tolist(),
                    per_param=per, max_rel_err_by_step=by_step.max(axis=1).tolist())
        out["cases"].append(case)
        print(json.dumps({k: case[k] for k in ("duration_s", "objective", "status",
                                                "max_rel_err_by_step")}), flush=True)
    out["wall_s"] = time.perf_counter() - t_start
    write_json(args.out, out)


if __name__ == "__main__":
    main()
