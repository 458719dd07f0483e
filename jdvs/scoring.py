"""Scoring an arm hypothesis against the paper: three stated rules and the
pick of the primary model.

The paper gives the mean image error of 7 controllers at omega 0.5, 1 and
2 rad/s in two experiments (Tables 1 and 2: 42 cells) and "about 7 pixels in
all the cases" for Experiment 1 at 3 rad/s (7 cells, each scored against
7 px). A hypothesis is scored on its reproduction's rows
(:func:`jdvs.tables.aggregate`, both tables) by

* ``log_error``: the mean over the 49 cells of |ln(ours / paper)|. A failed
  cell (a status other than ok / singular) scores as if its error were the
  image diagonal, :data:`FAILED_PX` = 800 px for the paper's 640 x 480
  camera: worse than any tracked cell. Ideal 0.
* ``rank``: per column of the tables (the 6 with a number per controller;
  omega 3 has one number for all and no ranking), Spearman's rank
  correlation between our errors and the paper's over the 7 controllers,
  averaged over the columns. Failed cells rank below every tracked one and
  tie among themselves (average ranks). Ideal 1.
* ``ok_share``: the share of the 49 cells that are tracked (ok / singular).
  The paper tracks every one. Ideal 1.

The primary model is the hypothesis with the lowest sum of its ranks under
the three rules (1 = best under a rule, ties share the better rank); a tie
of sums goes to the lower ``log_error`` (:func:`pick`).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from jdvs import metrics as met

FAILED_PX = 800.0            # px: the image diagonal of 640 x 480, a failed cell's error
MIN_PX = 1e-3               # px: a tracked cell's error below this counts as this (exact loops)
ABOUT_7_PX = 7.0             # px: the paper's one number for Experiment 1 at omega 3
OMEGA_3 = 3.0
RULES = ("log_error", "rank", "ok_share")
IDEAL = {"log_error": 0.0, "rank": 1.0, "ok_share": 1.0}
LOWER_IS_BETTER = {"log_error": True, "rank": False, "ok_share": False}


def paper_cells() -> dict:
    """(trajectory, controller, omega) -> the paper's mean error (px): Tables 1
    and 2, and Experiment 1 at omega 3 at 7 px for every controller."""
    from jdvs.reproduce import EXPERIMENTS, PAPER_OMEGAS, PAPER_TABLES

    out = {}
    for table, (traj, _) in EXPERIMENTS.items():
        for name, vals in PAPER_TABLES[table].items():
            for w, v in zip(PAPER_OMEGAS, vals):
                out[(traj, name, w)] = v
            if traj == "circle":
                out[(traj, name, OMEGA_3)] = ABOUT_7_PX
    return out


def paper_rows() -> list:
    """The paper's numbers as rows (status ok) that the rules read like ours."""
    return [dict(trajectory=t, controller=c, omega=w, mean_px_error=v, status="ok")
            for (t, c, w), v in paper_cells().items()]


_tracked = met.row_tracked


def _error(r: dict) -> float:
    """A cell's error for the rules: its mean error (at least MIN_PX, so that
    an exact loop's logarithm stays finite), or FAILED_PX if it failed."""
    return max(r["mean_px_error"], MIN_PX) if _tracked(r) else FAILED_PX


def _scored(rows: Sequence[dict]) -> list:
    """(our row, the paper's number) for every scored cell; a cell the rows lack is an error."""
    by = {(r["trajectory"], r["controller"], float(r["omega"])): r for r in rows}
    missing = [k for k in paper_cells() if k not in by]
    if missing:
        raise ValueError(f"scoring: the rows lack {len(missing)} of the paper's cells, e.g. "
                         f"{missing[0]}; score a reproduction of both tables at omega 0.5, 1, 2 and 3")
    return [(by[k], v) for k, v in paper_cells().items()]


def log_error(rows: Sequence[dict]) -> float:
    """Mean over the scored cells of |ln(ours / paper)| (failed: FAILED_PX)."""
    return float(np.mean([abs(math.log(_error(r) / p)) for r, p in _scored(rows)]))


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n, ties sharing their average rank."""
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(1, len(x) + 1)
    for v in np.unique(x):
        same = x == v
        ranks[same] = ranks[same].mean()
    return ranks


def spearman(a: Sequence[float], b: Sequence[float]) -> float:
    """Spearman's rank correlation: Pearson's correlation of the average ranks."""
    ra, rb = _ranks(np.asarray(a, float)), _ranks(np.asarray(b, float))
    ra, rb = ra - ra.mean(), rb - rb.mean()
    den = math.sqrt(float((ra ** 2).sum() * (rb ** 2).sum()))
    return float((ra * rb).sum() / den) if den > 0 else 0.0


def rank(rows: Sequence[dict]) -> float:
    """Mean over the columns with one number per controller of Spearman's
    correlation between our errors (failed: FAILED_PX) and the paper's."""
    columns: dict = {}
    for r, p in _scored(rows):
        if r["omega"] != OMEGA_3:
            columns.setdefault((r["trajectory"], r["omega"]), []).append((_error(r), p))
    return float(np.mean([spearman(*zip(*col)) for col in columns.values()]))


def ok_share(rows: Sequence[dict]) -> float:
    """Share of the scored cells that are tracked."""
    cells = _scored(rows)
    return sum(_tracked(r) for r, _ in cells) / len(cells)


def score(rows: Sequence[dict]) -> dict:
    """Every rule's value on ``rows``."""
    return {"log_error": log_error(rows), "rank": rank(rows), "ok_share": ok_share(rows)}


def pick(scores: dict) -> tuple:
    """(the primary hypothesis, its rank sum, {hypothesis: {rule: rank}}) of
    ``scores`` = {hypothesis: score(...)}: the lowest sum of ranks under the
    rules, ties to the lower log_error."""
    ranks = {h: {} for h in scores}
    for rule in RULES:
        sign = 1.0 if LOWER_IS_BETTER[rule] else -1.0
        vals = {h: sign * s[rule] for h, s in scores.items()}
        for h, v in vals.items():
            ranks[h][rule] = 1 + sum(o < v for o in vals.values())
    best = min(scores, key=lambda h: (sum(ranks[h].values()), scores[h]["log_error"]))
    return best, sum(ranks[best].values()), ranks


def hypothesis_name(config: dict) -> str:
    """A reproduction's hypothesis from its echoed config: the robot, and
    ``+slip_ring`` when a joint is continuous among limited ones."""
    robot = config["robot"]
    name = robot.get("preset") or robot.get("urdf") or "paper_3r"
    if robot.get("joint_limits") and robot.get("continuous_joints"):
        name += "+slip_ring(" + ",".join(str(j) for j in robot["continuous_joints"]) + ")"
    return name


def read_rows(folder: str) -> tuple:
    """(hypothesis name, rows of both tables) of a ``jdvs reproduce`` folder,
    or of one variant of a ``jdvs budget`` run (``DIR/budget.json:VARIANT``,
    e.g. ``results/budget/budget.json:+hold_prediction``: a loop hypothesis
    on that arm)."""
    import json
    import os

    if ".json:" in folder:
        path, variant = folder.split(".json:", 1)
        with open(path + ".json", encoding="utf-8") as fh:
            data = json.load(fh)
        found = {v["name"]: v["rows"] for v in data["variants"]}
        if variant not in found:
            raise ValueError(f"scoring: {path}.json has no variant {variant!r}; it has "
                             f"{', '.join(found)}")
        return f"{hypothesis_name(data['config'])} {variant}", found[variant]
    rows, name = [], None
    for table in ("table1", "table2"):
        with open(os.path.join(folder, f"{table}.json"), encoding="utf-8") as fh:
            data = json.load(fh)
        rows += data["rows"]
        name = hypothesis_name(data["config"])
    return name, rows


def score_folders(folders: Sequence[str]) -> dict:
    """hypotheses.json's dict for ``jdvs reproduce`` folders: each folder's
    hypothesis and rule values, the ranks, and the pick."""
    entries = {}
    for folder in folders:
        name, rows = read_rows(folder)
        if name in entries:
            raise ValueError(f"scoring: {folder} and {entries[name]['folder']} are both {name}")
        entries[name] = dict(folder=folder, **score(rows))
    best, total, ranks = pick({h: {k: e[k] for k in RULES} for h, e in entries.items()})
    return dict(rules=list(RULES), ideal=IDEAL, failed_px=FAILED_PX,
                paper=score(paper_rows()), hypotheses=entries, ranks=ranks, primary=best,
                primary_rank_sum=total)


def markdown(summary: dict) -> str:
    """hypotheses.md: the rule values per hypothesis, the paper's own (the
    ideal), the ranks and the pick."""
    lines = ["# Arm hypotheses scored against the paper (jdvs.scoring)", "",
             "log_error: mean |ln(ours / paper)| over the 49 cells (Tables 1 and 2, and Experiment 1 "
             f"at omega 3 against 7 px; a failed cell counts {summary['failed_px']:g} px), lower is "
             "better; rank: mean Spearman correlation with the paper's ordering of the 7 "
             "controllers over the 6 columns; ok_share: cells tracked. Primary: the lowest sum of "
             "ranks, ties to the lower log_error.", "",
             "| hypothesis | log_error | rank | ok_share | ranks (sum) | tables |",
             "|---|---:|---:|---:|---|---|"]
    p = summary["paper"]
    lines.append(f"| the paper's own numbers | {p['log_error']:.3f} | {p['rank']:.3f} | "
                 f"{p['ok_share']:.3f} | ideal | |")
    for h, e in summary["hypotheses"].items():
        r = summary["ranks"][h]
        mark = " **(primary)**" if h == summary["primary"] else ""
        lines.append(f"| {h}{mark} | {e['log_error']:.3f} | {e['rank']:.3f} | {e['ok_share']:.3f} | "
                     + ", ".join(str(r[k]) for k in RULES) + f" ({sum(r.values())}) | `{e['folder']}` |")
    return "\n".join(lines) + "\n"
