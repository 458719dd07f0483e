"""What a jdvs tune result's training loss is made of: each term of the module
doc of jdvs/tune/objective.py (tracking, torque, horizon bound, margins,
failure; px^2, the mean over training members) at the start gains and at
every seed's result of every method in a committed summary.json, each on
the training set that its seed trained on.

Beside each result: its held-out mean error from the summary, and the check
that the terms add up to the training loss the run recorded (``sum_over_recorded``,
1 up to the rounding of the params written to summary.json). A result whose
loss is mostly penalty was not chosen for its tracking, which is what the
held-out table scores.

Writes ``--out`` (JSON, atomically) and prints it. Usage:
    python benchmarks/tune_loss_terms.py --config puma560
        [--summary results/examples/puma560/tune/summary.json] [--out .../loss_terms.json]
"""

from __future__ import annotations

import argparse
import json
import os
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="tune")
    ap.add_argument("--summary", default=None, help="default: the config's committed tune summary")
    ap.add_argument("--out", default=None, help="default: loss_terms.json beside --summary")
    args = ap.parse_args(argv)

    from jdvs import configure_cpu
    configure_cpu()

    from jdvs import config as cfgmod
    from jdvs.files import write_json
    from jdvs.provenance import provenance
    from jdvs.tune import job
    from jdvs.tune.objective import loss_terms_at
    from jdvs.tune.params import as_theta, to_theta

    t0 = time.perf_counter()
    summary_path = args.summary or ("results/tune/summary.json" if args.config == "tune" else
                                    f"results/examples/{args.config}/tune/summary.json")
    out_path = args.out or os.path.join(os.path.dirname(summary_path), "loss_terms.json")
    with open(summary_path, encoding="utf-8") as fh:
        summary = json.load(fh)
    c = cfgmod.load(cfgmod.locate(args.config))
    s = job.setup(c, None)
    t, n_periods = c.tune, c.run.periods_for_residual
    problems = {}

    def terms(theta, k):
        problem = problems.setdefault(k, job.training_problem(s, k))
        return loss_terms_at(problem, theta, t, s.devices, n_periods)

    start = terms(s.theta0, 0)
    rows = [dict(method="start", seed=None, heldout_mean_px_error=summary["baseline"]["heldout_mean_px_error"],
                 terms=start, loss=sum(start.values()))]
    for method, entry in [*summary["baselines"].items(), ("tuner", summary["tuned"])]:
        for r in entry["seeds"]:
            found = terms(as_theta(to_theta(r["params"])), r["seed"])
            loss = sum(found.values())
            rows.append(dict(method=method, seed=r["seed"], heldout_mean_px_error=r["heldout_mean_px_error"],
                             terms=found, loss=loss, recorded_train_loss=r["train_loss"],
                             sum_over_recorded=loss / r["train_loss"],
                             penalty_share=1.0 - found["tracking"] / loss))
    results = [r for r in rows if r["method"] != "start"]
    out = dict(config=args.config, summary=summary_path, rows=rows,
               penalty_share_median=float(sorted(r["penalty_share"] for r in results)[len(results) // 2]),
               start_penalty_share=1.0 - start["tracking"] / sum(start.values()),
               wall_s=time.perf_counter() - t0, provenance=provenance())
    write_json(out_path, out)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
