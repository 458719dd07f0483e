"""The paper's claims, each measured on the reproduction's tables by one rule
that is applied to the paper's own numbers and to ours.

A claim is a dict ``{"claim", "measure", "ours", "paper", "verdict",
"paper_verdict"}``; a verdict is ``holds``, ``partly`` or ``does not hold``:
the rule's test passes in every case it counts, in some, or in none. Rows are
those of :func:`jdvs.tables.aggregate` (one per controller x omega x
trajectory, means over seeds) with the reproduction's torque beyond gravity.

Ties: two mean errors whose difference is smaller than the larger of their
spreads over seeds (``mean_px_error_std``) are equal. With one seed there is
no spread and every difference counts. A failed member (status other than
``ok`` / ``singular``) has no error to compare: it loses every comparison.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

from jdvs import metrics as met

HOLDS, PARTLY, FAILS = "holds", "partly", "does not hold"
WEIGHTS = ("M^-2", "DM^-2", "M^-1", "DM^-1", "I", "D")
PERIODIC_RAD = 0.01          # claim (d): periodicity residual below this is periodic
ABOUT_7_PX = (5.0, 10.0)     # claim (e): "about 7 pixels"
EXPERIMENTS = {"circle": "Experiment 1", "rounded_square": "Experiment 2"}


def _px(v) -> str:
    return "no error (failed before the window)" if v is None else f"{v:.2f} px"


def verdict(passed: int, counted: int) -> str:
    """holds (all counted cases pass), partly (some), does not hold (none or no case)."""
    if counted == 0 or passed == 0:
        return FAILS
    return HOLDS if passed == counted else PARTLY


_ok = met.row_tracked


def _below(a: dict, b: dict) -> bool:
    """a's mean error is lower than b's by more than the spread over seeds (a failed member never is)."""
    if not _ok(a):
        return False
    if not _ok(b):
        return True
    tie = max(a.get("mean_px_error_std", 0.0), b.get("mean_px_error_std", 0.0))
    return a["mean_px_error"] < b["mean_px_error"] - tie


def _ties_best(r: dict, column: list) -> bool:
    """r is the best of the column, or ties with it."""
    return _ok(r) and not any(_below(o, r) for o in column if o is not r)


def _cells(rows: list, trajectory: str, omegas: Sequence[float]) -> dict:
    return {(r["controller"], r["omega"]): r for r in rows
            if r["trajectory"] == trajectory and r["omega"] in omegas}


def all_tracked(rows: list, omegas: Sequence[float]) -> tuple:
    """(a): every member ok (a ``singular`` flag is not a failure) at ``omegas``.
    Returns (passed, counted, worst cell)."""
    cells = [r for r in rows if r["omega"] in omegas]
    passed = sum(_ok(r) for r in cells)
    worst = max(cells, key=lambda r: (not _ok(r), r["mean_px_error"] or 0.0), default=None)
    return passed, len(cells), worst


def best_is_m1_or_m2(rows: list, omegas: Sequence[float]) -> tuple:
    """(b): per column (trajectory, omega), the best of the six weights is M^-1 or M^-2 (ties count)."""
    passed = counted = 0
    winners = []
    for traj in EXPERIMENTS:
        for w in omegas:
            col = [r for r in _cells(rows, traj, [w]).values() if r["controller"] in WEIGHTS]
            if len(col) < len(WEIGHTS):
                continue
            counted += 1
            best = [r["controller"] for r in col if _ties_best(r, col)]
            winners.append(f"{EXPERIMENTS[traj]} omega {w}: {'/'.join(best) or 'none ok'}")
            passed += bool({"M^-1", "M^-2"} & set(best))
    return passed, counted, winners


def m1_m2_beat_previous(rows: list, omegas: Sequence[float]) -> tuple:
    """(f): per column, M^-1's and M^-2's mean errors below ``previous``'s (beyond ties)."""
    passed = counted = 0
    losses = []
    for traj in EXPERIMENTS:
        cells = _cells(rows, traj, omegas)
        for w in omegas:
            prev = cells.get(("previous", w))
            for name in ("M^-1", "M^-2"):
                r = cells.get((name, w))
                if prev is None or r is None:
                    continue
                counted += 1
                if _below(r, prev):
                    passed += 1
                else:
                    losses.append(f"{EXPERIMENTS[traj]} omega {w}: {name}")
    return passed, counted, losses


def about_7_px(rows: list, omega: float = 3.0) -> tuple:
    """(e): Experiment 1 at ``omega``: every controller ok with a mean error in 5-10 px."""
    cells = list(_cells(rows, "circle", [omega]).values())
    lo, hi = ABOUT_7_PX
    passed = sum(_ok(r) and lo <= r["mean_px_error"] <= hi for r in cells)
    return passed, len(cells), [r["mean_px_error"] if _ok(r) else r["status"] for r in cells]


def lower_joint1_torque(rows: list, omegas: Sequence[float]) -> tuple:
    """(c): Experiment 2, DM^-2's joint-1 RMS torque below M^-2's, total and
    beyond gravity, at each omega where both members are ok (only there are
    their joint paths comparable)."""
    cells = _cells(rows, "rounded_square", omegas)
    passed = counted = 0
    ratios = []
    for w in omegas:
        a, b = cells.get(("DM^-2", w)), cells.get(("M^-2", w))
        if a is None or b is None or not (_ok(a) and _ok(b)):
            continue
        for key in ("rms_torque_1", "rms_torque_minus_gravity_1"):
            counted += 1
            passed += a[key] < b[key]
        ratios.append(f"omega {w}: {a['rms_torque_1'] / b['rms_torque_1']:.3f} total, "
                      f"{a['rms_torque_minus_gravity_1'] / b['rms_torque_minus_gravity_1']:.3f} beyond gravity")
    return passed, counted, ratios


def periodic(rows: list, ablation: Optional[list]) -> tuple:
    """(d): every ok member with chaos compensation has a periodicity residual
    < 0.01 rad, and without it (``ablation``) the motion is not periodic
    (residual >= 0.01 rad, or the member failed)."""
    def is_periodic(r):
        res = r.get("periodicity_residual")
        return _ok(r) and res is not None and math.isfinite(res) and res < PERIODIC_RAD
    ok = [r for r in rows if _ok(r)]  # a failed member is claim (a)'s business
    with_ = sum(is_periodic(r) for r in ok)
    without = list(ablation or [])
    not_periodic = sum(not is_periodic(r) for r in without)
    return with_ + not_periodic, len(ok) + len(without), (with_, len(ok), not_periodic, len(without))


def paper_rows(tables: dict, omegas: Sequence[float]) -> list:
    """The paper's Tables 1 and 2 as rows (status ok, no spread), so that the
    same rules read them."""
    out = []
    for table, traj in (("table1", "circle"), ("table2", "rounded_square")):
        for name, vals in tables[table].items():
            for w, v in zip(omegas, vals):
                out.append(dict(controller=name, omega=w, trajectory=traj, status="ok",
                                mean_px_error=v, mean_px_error_std=0.0))
    return out


def claims(rows: list, ablation: Optional[list], paper_tables: dict, paper_omegas: Sequence[float],
           omegas: Sequence[float], compensated: bool = True) -> list:
    """The six claims (a)-(f) of the paper, measured on ``rows`` (the
    reproduction, both experiments) and, for (d), ``ablation`` (the same
    without chaos compensation), beside the paper's numbers. ``compensated``
    False: ``rows`` themselves ran without it (an ablation config), and (d)
    measures only its second half on them."""
    paper = paper_rows(paper_tables, paper_omegas)
    tab = [w for w in omegas if w in paper_omegas]  # the tables' columns
    out = []

    p, n, worst = all_tracked(rows, tab)
    pp, pn, _ = all_tracked(paper, paper_omegas)
    out.append(dict(
        claim="(a) correct tracking for all the controllers (Tables 1 and 2)",
        measure=f"members ok at omega {list(tab)} (both experiments)",
        ours=f"{p} of {n} ok; worst: {worst['controller']} {EXPERIMENTS[worst['trajectory']]} omega "
             f"{worst['omega']} {worst['status']} {_px(worst['mean_px_error'])}" if worst else "no rows",
        paper=f"{pp} of {pn} cells between 1.34 and 5.21 px",
        verdict=verdict(p, n), paper_verdict=verdict(pp, pn)))

    p, n, winners = best_is_m1_or_m2(rows, tab)
    pp, pn, pwin = best_is_m1_or_m2(paper, paper_omegas)
    out.append(dict(
        claim="(b) W = M^-1 or M^-2 gives the highest precision",
        measure="columns whose best weight (ties within the seed spread) is M^-1 or M^-2",
        ours=f"{p} of {n}: " + "; ".join(winners), paper=f"{pp} of {pn}: " + "; ".join(pwin),
        verdict=verdict(p, n), paper_verdict=verdict(pp, pn)))

    p, n, ratios = lower_joint1_torque(rows, tab)
    out.append(dict(
        claim="(c) Experiment 2 (Fig. 7): DM^-2 gives lower joint-1 torques than M^-2",
        measure="DM^-2 / M^-2 joint-1 RMS torque, total and beyond gravity, where both are ok",
        ours=f"{p} of {n} lower: " + "; ".join(ratios),
        paper="stated from Fig. 7 (no numbers)", verdict=verdict(p, n), paper_verdict=HOLDS))

    p, n, (w_, wn, np_, npn) = periodic(rows, ablation) if compensated else periodic([], rows)
    out.append(dict(
        claim="(d) with chaos compensation the joint motion is periodic, without it it is not",
        measure=f"periodicity residual < {PERIODIC_RAD} rad over the last periods: with it (every "
                "member) and without it (the ablation, Figs. 5 and 9)",
        ours=f"with: {w_} of {wn} ok members periodic; without: {np_} of {npn} not periodic "
             "(or failed)",
        paper="stated from Figs. 4, 5, 8 and 9 (no numbers)", verdict=verdict(p, n),
        paper_verdict=HOLDS))

    p, n, vals = about_7_px(rows)
    out.append(dict(
        claim="(e) Experiment 1 at 3 rad/s: an image error of about 7 px in all the cases",
        measure=f"members ok with a mean error in {ABOUT_7_PX[0]:g}-{ABOUT_7_PX[1]:g} px at omega 3",
        ours=f"{p} of {n}: " + ", ".join(f"{v:.2f}" if isinstance(v, float) else v for v in vals)
        if n else "omega 3 not run",
        paper="about 7 px (text, Section 4.2.1)", verdict=verdict(p, n), paper_verdict=HOLDS))

    p, n, losses = m1_m2_beat_previous(rows, tab)
    pp, pn, plosses = m1_m2_beat_previous(paper, paper_omegas)
    out.append(dict(
        claim="(f) M^-1 and M^-2 improve on the previous direct visual controller",
        measure="comparisons (M^-1 or M^-2 vs previous, per column) with a lower mean error",
        ours=f"{p} of {n}" + (": not below in " + "; ".join(losses) if losses else ""),
        paper=f"{pp} of {pn}" + (": not below in " + "; ".join(plosses) if plosses else ""),
        verdict=verdict(p, n), paper_verdict=verdict(pp, pn)))
    return out


def markdown(items: list) -> str:
    """The claims as a markdown table."""
    lines = ["# The paper's claims, measured", "",
             "One rule per claim, applied to the paper's numbers and to ours (jdvs.claims).", "",
             "| claim | measure | ours | verdict | paper | paper's verdict |", "|---|---|---|---|---|---|"]
    for c in items:
        lines.append(f"| {c['claim']} | {c['measure']} | {c['ours']} | **{c['verdict']}** | "
                     f"{c['paper']} | {c['paper_verdict']} |")
    return "\n".join(lines) + "\n"
