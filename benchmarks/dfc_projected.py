"""Eq. 24 adds tau_DFC outside the null-space projector (``dfc_projected =
false``, configs/paper.toml); projecting it (``true``) is our variant, which
cannot disturb the image task. Both on the paper's experiment (every member
of a config's sweep, one batch), side by side.

Writes results/dfc_projected.json and prints a summary. Usage:
    python benchmarks/dfc_projected.py [--config configs/paper.toml]
"""

from __future__ import annotations

import argparse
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=os.path.join(ROOT, "configs", "paper.toml"))
    ap.add_argument("--out", default=os.path.join(ROOT, "results", "dfc_projected.json"))
    args = ap.parse_args()
    t0 = time.perf_counter()
    c = cfgmod.load(args.config)
    parts = [bt.build(cfgmod.replace(c, "controller", dfc_projected=p)) for p in (False, True)]
    batch = bt.concatenate(parts)
    res = runner.run(batch, chunk_size=len(batch.members), periods_for_residual=c.run.periods_for_residual,
                     keep_trace=False, progress=True)
    rows = tables.member_rows(res)
    half = len(rows) // 2
    out = dict(config=os.path.relpath(args.config, ROOT), wall_s=None, variants={})
    for name, rs in (("as_printed", rows[:half]), ("projected", rows[half:])):
        ok = [r for r in rs if r["status"] in ("ok", "singular")]
        out["variants"][name] = dict(
            dfc_projected=name == "projected", ok=len(ok), members=len(rs),
            mean_px_error_of_ok=float(np.mean([r["mean_px_error"] for r in ok])) if ok else None,
            rows=[{k: r[k] for k in ("controller", "omega", "trajectory", "status", "failure_time",
                                     "mean_px_error", "periodicity_residual")} for r in rs])
    both = [(a, b) for a, b in zip(rows[:half], rows[half:])
            if a["status"] in ("ok", "singular") and b["status"] in ("ok", "singular")]
    out["both_ok"] = len(both)
    out["mean_px_error_both_ok"] = {
        "as_printed": float(np.mean([a["mean_px_error"] for a, _ in both])) if both else None,
        "projected": float(np.mean([b["mean_px_error"] for _, b in both])) if both else None}
    out["wall_s"] = time.perf_counter() - t0
    write_json(args.out, out)
    for name, v in out["variants"].items():
        print(f"{name}: {v['ok']}/{v['members']} ok, mean error of the ok members "
              f"{v['mean_px_error_of_ok']} px")
    print(f"ok in both: {len(both)}; mean error there {out['mean_px_error_both_ok']} px "
          f"({out['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
