"""The choice of the chaos-compensation numbers the paper does not give
(lambda of Eq. 23, alpha_r and k_Dr of Eq. 22), once, for all controllers.

The objective, fixed before the search ran:
  1. the most members ``ok`` (a ``singular`` flag counts as ok; any failure
     does not), over all seven controllers and every search case;
  2. among the settings that tie on 1, the lowest mean over members of the
     mean image error (px) after the first two periods.
The search cases are outside the paper's tables: omega 0.75 and 1.5 rad/s,
both paths, the path centre moved by (+15, -10) px, noise seed 100. The rest
is configs/paper.toml (its own values of the three numbers are overridden).
Every setting of the grid runs in one batch (one compilation).

Writes results/paper_search.json and prints the ranking. Usage:
    python benchmarks/paper_search.py [--periods 20] [--lambdas 0.5 1 2] ...
"""

from __future__ import annotations

import argparse
import itertools
import os
import time

import numpy as np

from jdvs import batch as bt
from jdvs import config as cfgmod
from jdvs import runner, tables
from jdvs.cpu import configure_cpu
from jdvs.files import write_json

configure_cpu()

ROOT = os.path.join(os.path.dirname(__file__), "..")
OBJECTIVE = ("1. most members ok over all seven controllers and cases; 2. then the lowest mean over "
             "members of the mean image error (px) after the first two periods")
CASES = dict(omegas=(0.75, 1.5), trajectories=("circle", "rounded_square"),
             path_centre=(335.0, 255.0), seed=100)


def search_config(base: cfgmod.Config, periods: float) -> cfgmod.Config:
    """configs/paper.toml on the search cases, ``periods`` periods of the slowest speed."""
    w_min = min(CASES["omegas"])
    duration = round(periods * 2 * np.pi / w_min / base.run.record_dt) * base.run.record_dt
    return cfgmod.replace(base, "run", omegas=CASES["omegas"], trajectories=CASES["trajectories"],
                          path_centre=CASES["path_centre"], seed=CASES["seed"], seeds=1,
                          duration=float(round(duration, 6)))


def grid_batch(c: cfgmod.Config, grid: list) -> bt.Batch:
    """One batch: the members of ``c`` for every (lambda, alpha_r, k_Dr) of the grid."""
    parts = [bt.build(cfgmod.replace(c, "controller", dfc_gain=lam, alpha_r=alpha, k_Dr=kdr))
             for lam, alpha, kdr in grid]
    # the static settings of a setting with every term on (DFC buffer, grad w)
    on = bt.build(cfgmod.replace(c, "controller", dfc_gain=max(g[0] for g in grid) or 1.0,
                                 alpha_r=max(g[1] for g in grid) or 1.0), trajectories=["circle"])
    return bt.concatenate(parts, on.settings)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=os.path.join(ROOT, "configs", "paper.toml"))
    ap.add_argument("--periods", type=float, default=20.0, help="run length, periods of the slowest case")
    ap.add_argument("--lambdas", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    ap.add_argument("--alphas", type=float, nargs="+", default=[0.0, 1.0, 5.0])
    ap.add_argument("--kdrs", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    ap.add_argument("--out", default=os.path.join(ROOT, "results", "paper_search.json"))
    args = ap.parse_args()
    t0 = time.perf_counter()
    c = search_config(cfgmod.load(args.config), args.periods)
    grid = list(itertools.product(args.lambdas, args.alphas, args.kdrs))
    batch = grid_batch(c, grid)
    res = runner.run(batch, chunk_size=len(batch.members), periods_for_residual=5,
                     keep_trace=False, progress=True)
    rows = tables.member_rows(res)
    per = len(rows) // len(grid)
    ranking = []
    for k, (lam, alpha, kdr) in enumerate(grid):
        rs = rows[k * per:(k + 1) * per]
        ok = [r for r in rs if r["status"] in ("ok", "singular")]
        failed = {}
        for r in rs:
            if r not in ok:
                failed.setdefault(r["controller"], []).append(
                    f"{r['trajectory']} {r['omega']}: {r['status']} at {r['failure_time']:.1f} s")
        ranking.append(dict(
            dfc_gain=lam, alpha_r=alpha, k_Dr=kdr, ok=len(ok), members=len(rs),
            mean_px_error=float(np.mean([r["mean_px_error"] for r in ok])) if ok else None,
            worst_px_error=float(max(r["mean_px_error"] for r in ok)) if ok else None,
            max_periodicity_residual=float(max(r["periodicity_residual"] for r in ok)) if ok else None,
            failed=failed))
    ranking.sort(key=lambda r: (-r["ok"], r["mean_px_error"] if r["mean_px_error"] is not None
                                else np.inf))
    out = dict(objective=OBJECTIVE, cases=dict(CASES, duration_s=c.run.duration,
                                               controllers=list(c.run.controllers)),
               grid=dict(dfc_gain=args.lambdas, alpha_r=args.alphas, k_Dr=args.kdrs),
               chosen={k: ranking[0][k] for k in ("dfc_gain", "alpha_r", "k_Dr")},
               ranking=ranking, members=len(rows), compile_and_first_chunk_s=res.compile_s,
               wall_s=time.perf_counter() - t0, command="python benchmarks/paper_search.py "
               + " ".join(f"--{k} " + " ".join(str(x) for x in v) if isinstance(v, list) else
                          f"--{k} {v}" for k, v in vars(args).items() if k not in ("config", "out")))
    write_json(args.out, out)
    for r in ranking:
        print(f"lambda {r['dfc_gain']:g} alpha_r {r['alpha_r']:g} k_Dr {r['k_Dr']:g}: "
              f"{r['ok']}/{r['members']} ok, mean {r['mean_px_error']} px")
    print(f"chosen: {out['chosen']} ({out['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
