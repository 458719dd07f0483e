"""``jdvs budget``: where each table cell's error comes from.

Every non-ideality of a config's loop is a :class:`Factor`: a test of
whether the config has it and the config change that removes it. From the
config as given (the *faithful* loop) the job runs, for every cell of its
tables (controller x omega x trajectory, means over seeds):

* **one at a time**: the faithful loop with one factor removed, for each
  factor the config has, and with hold prediction added (the one remedy of
  the hold a real loop has, :mod:`jdvs.sim`);
* **cumulatively** in the two orders of :data:`ORDERS`: ``loop_first``
  removes the sensor and timing side first (its loop part ends at
  :func:`jdvs.config.ideal_variant`), then the law's extras;
  ``law_first`` removes those first. Both remove the manipulability term
  and the joint limits last (:data:`WORKSPACE`). Both end at the *bare* loop:
  the continuous law without chaos compensation, saturation or joint
  limits. Eq. 18 (zero error) holds earlier, at :func:`image_end`: without
  the manipulability term and the limits (:data:`WORKSPACE`) nothing keeps
  the redundant arm off its limits and singular poses.

Members of every variant whose static settings agree run in one compiled
program (:func:`programs`): the DFC ring buffer and grad w are static, and a
member whose gain is 0 runs in the program that has them with exactly the
result of its own program (the terms are 0 x finite). Each program's rows
are saved in ``OUT/parts/`` as it finishes, so an interrupted job resumes
where it stopped; the parts are removed once ``budget.json`` is written.

The joint limits are an assumption of ours (jdvs.robots.PAPER_3R): the job
also reproduces the tables and claims with the camera roll (the last joint)
as a continuous joint, a slip ring instead of a cable wrap
(:func:`limit_assumptions`), and says which claims change.

Writes ``budget.json`` (every variant's rows, the per-cell split),
``budget.md`` (the tables), ``budget_<table>.png`` (each cell's error split
along the ``loop_first`` chain), ``limits.md`` / ``limits.json`` and the
reproduction of each joint-limit assumption under ``OUT/<assumption>/``.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import shutil
import time
from typing import Callable, NamedTuple, Optional

import numpy as np

from jdvs import batch as bt
from jdvs import config as cfgmod
from jdvs import metrics as met
from jdvs import runner, tables
from jdvs.errors import InputError
from jdvs.files import atomic_write, write_json
from jdvs.provenance import code_version

Config = cfgmod.Config


class Factor(NamedTuple):
    """One non-ideality: ``present(c)`` whether config c has it, ``remove(c)``
    the config without it; ``side``: "loop" (sensing and timing) or "law"
    (the law's extras and the arm's limits)."""
    name: str
    label: str
    side: str
    present: Callable[[Config], bool]
    remove: Callable[[Config], Config]


def _rep(section: str, **changes):
    return lambda c: cfgmod.replace(c, section, **changes)


@functools.lru_cache(maxsize=256)
def _has_saturation(c: Config) -> bool:
    return bool(np.any(np.isfinite(bt.arm_from_config(c).tau_max)))


def _has_model_error(c: Config) -> bool:
    r = c.realism
    return any(v > 0 for v in (r.mass_rel, r.com_abs, r.inertia_rel, r.armature_rel))


FACTORS = {f.name: f for f in (
    Factor("camera_rate", "camera rate: an image every plant step", "loop",
           lambda c: round(1.0 / (c.camera.rate_hz * c.run.dt)) > 1,
           lambda c: cfgmod.replace(c, "camera", rate_hz=1.0 / c.run.dt)),
    Factor("latency", "latency: the newest image", "loop",
           lambda c: c.camera.latency_frames > 0, _rep("camera", latency_frames=0)),
    Factor("image_velocity", "finite-difference image velocity: the true s'", "loop",
           lambda c: c.camera.image_velocity != "true", _rep("camera", image_velocity="true")),
    Factor("pixel_noise", "pixel noise and rounding", "loop",
           lambda c: c.realism.pixel_noise_std > 0 or c.realism.quantize != "off",
           _rep("realism", pixel_noise_std=0.0, quantize="off")),
    Factor("depth_error", "depth error: the true depth", "loop",
           lambda c: c.realism.depth_scale != 1.0, _rep("realism", depth_scale=1.0)),
    Factor("model_error", "model error: the plant is the model", "loop", _has_model_error,
           _rep("realism", mass_rel=0.0, com_abs=0.0, inertia_rel=0.0, armature_rel=0.0)),
    Factor("friction", "friction", "loop",
           lambda c: any(c.realism.friction_viscous) or any(c.realism.friction_coulomb),
           _rep("realism", friction_viscous=[0.0], friction_coulomb=[0.0])),
    Factor("start_offset", "start offset: on the path, with its velocity", "loop",
           lambda c: any(c.start.offset_px) or c.start.at_rest,
           _rep("start", offset_px=[0.0, 0.0], at_rest=False)),
    Factor("hold", "zero-order hold: the continuous law (it reads the true image, so alone it "
           "also removes the camera's rate, latency, velocity estimate and noise)", "loop",
           lambda c: c.run.control == "sampled", _rep("run", control="continuous")),
    Factor("saturation", "saturation: no torque limit", "law", _has_saturation,
           _rep("realism", tau_max=[math.inf])),
    Factor("dfc_projector", "DFC outside the projector: projected", "law",
           lambda c: c.controller.dfc_gain > 0 and not c.controller.dfc_projected,
           _rep("controller", dfc_projected=True)),
    Factor("dfc", "DFC: off", "law",
           lambda c: c.controller.dfc_gain > 0 or c.controller.dfc_position_gain > 0,
           _rep("controller", dfc_gain=0.0, dfc_position_gain=0.0)),
    Factor("manipulability", "manipulability term: off", "law",
           lambda c: c.controller.alpha_r > 0, _rep("controller", alpha_r=0.0)),
    Factor("joint_limits", "joint limits: none", "law",
           lambda c: c.robot.joint_limits, _rep("robot", joint_limits=False)),
)}

LOOP = tuple(n for n, f in FACTORS.items() if f.side == "loop")
LAW = tuple(n for n, f in FACTORS.items() if f.side == "law")
# factors that keep the redundant arm in its workspace rather than err: without the
# manipulability term and the joint limits the self-motion is free to reach a limit or a
# singular pose, so removing them mostly changes which cells fail. The point where Eq. 18
# holds is the chain with every other factor removed (:func:`image_end`).
WORKSPACE = ("manipulability", "joint_limits")
# the two cumulative orders; in both the hold goes last of the loop side, since the
# continuous law no longer reads the camera, and the workspace factors go last, so that
# every other factor's share is measured on an arm that stays in its workspace
_LAW_EXTRAS = tuple(n for n in LAW if n not in WORKSPACE)
ORDERS = {"loop_first": LOOP + _LAW_EXTRAS + WORKSPACE, "law_first": _LAW_EXTRAS + LOOP + WORKSPACE}
HOLD_PREDICTION = "hold_prediction"  # the added row: the law at the hold's predicted midpoint
LIMIT_ASSUMPTIONS = ("cable_wrap", "slip_ring")


class Variant(NamedTuple):
    """One config the budget runs: ``name`` (``faithful``, ``-factor``,
    ``+hold_prediction``, ``order:k``), what was removed (in order) and the config."""
    name: str
    removed: tuple
    config: Config


def present_factors(c: Config) -> list:
    """The factors config c has, in the order of :data:`FACTORS`."""
    return [n for n, f in FACTORS.items() if f.present(c)]


def remove(c: Config, names) -> Config:
    """c without the factors ``names``, removed in that order (one that is no
    longer present is skipped)."""
    for n in names:
        if FACTORS[n].present(c):
            c = FACTORS[n].remove(c)
    return c


def bare(c: Config) -> Config:
    """The chains' end: every factor removed."""
    return remove(c, ORDERS["loop_first"])


def image_end(c: Config) -> Config:
    """c with every factor removed but :data:`WORKSPACE`: the continuous law
    with true sensing, no saturation and no DFC torque, the manipulability
    term and the joint limits kept, where Eq. 18 says a tracked member's
    error is zero. Along ``loop_first`` it is the step before the first
    WORKSPACE factor."""
    return remove(c, [n for n in ORDERS["loop_first"] if n not in WORKSPACE])


def variants(c: Config) -> list:
    """Every config of the budget of c, each once: the faithful loop, one
    factor removed at a time, hold prediction added (sampled loops), and the
    steps of each order in :data:`ORDERS` (a step equal to an earlier
    variant keeps that variant's name)."""
    have = present_factors(c)
    out = [Variant("faithful", (), c)]
    out += [Variant(f"-{n}", (n,), remove(c, [n])) for n in have]
    if c.run.control == "sampled" and not c.run.hold_prediction:
        out.append(Variant("+" + HOLD_PREDICTION, (), cfgmod.replace(c, "run", hold_prediction=True)))
    for order, names in ORDERS.items():
        steps = [n for n in names if n in have]
        for k in range(1, len(steps) + 1):
            out.append(Variant(f"{order}:{k}", tuple(steps[:k]), remove(c, steps[:k])))
    seen, unique = {}, []
    for v in out:
        key = _config_key(v.config)
        if key not in seen:
            seen[key] = v.name
            unique.append(v)
    return unique


def chain(c: Config, order: str) -> list:
    """The names of the variants along ``order``: the faithful loop, then
    one per factor removed (:func:`variants` names, duplicates resolved)."""
    have = present_factors(c)
    steps = [n for n in ORDERS[order] if n in have]
    names = {_config_key(v.config): v.name for v in variants(c)}
    return [(None, "faithful")] + [(steps[k - 1], names[_config_key(remove(c, steps[:k]))])
                                   for k in range(1, len(steps) + 1)]


def one_at_a_time(c: Config) -> list:
    """(factor or "+hold_prediction", variant name) of the one-at-a-time rows."""
    names = {_config_key(v.config): v.name for v in variants(c)}
    rows = [(n, names[_config_key(remove(c, [n]))]) for n in present_factors(c)]
    if c.run.control == "sampled" and not c.run.hold_prediction:
        rows.append(("+" + HOLD_PREDICTION, "+" + HOLD_PREDICTION))
    return rows


def _config_key(c: Config) -> str:
    return hashlib.sha256(json.dumps(cfgmod.content_echo(c), sort_keys=True,
                                     default=str).encode()).hexdigest()[:16]


def program_settings(c: Config, faithful: Config):
    """The static settings a variant of ``faithful`` runs under: its own,
    with the DFC ring buffer and grad w of the faithful loop (exact for a
    member whose gain is 0: the term is 0 x a finite number)."""
    own, base = bt.settings_from_config(c), bt.settings_from_config(faithful)
    return dataclasses.replace(own, dfc_max_delay=max(own.dfc_max_delay, base.dfc_max_delay),
                               manipulability=own.manipulability or base.manipulability)


def programs(vs: list, faithful: Config) -> list:
    """Variants grouped by the program they run in: [(settings, plant is the
    model, [variants])], in the order of their first variant."""
    groups: dict = {}
    for v in vs:
        key = (program_settings(v.config, faithful), not _has_model_error(v.config))
        groups.setdefault(key, []).append(v)
    return [(s, exact, g) for (s, exact), g in groups.items()]


_ROW_KEYS = ("controller", "omega", "trajectory", "seed", "mean_px_error", "rms_px_error",
             "max_px_error", "periodicity_residual", "status", "failure_time")
_TORQUE_KEYS = ("rms_torque_", "peak_torque_")  # per joint, N m


def run_program(settings, group: list, c: Config, progress: bool = False, devices=None) -> dict:
    """Every member of the variants ``group`` in one program: variant name ->
    its seed-averaged rows (:func:`jdvs.tables.aggregate`: errors, status and
    failure time, RMS and peak torque per joint)."""
    batches = [bt.build(v.config) for v in group]
    batch = bt.concatenate(batches, settings=settings)
    result = runner.run(batch, chunk_size=c.run.chunk_size,
                        periods_for_residual=c.run.periods_for_residual, keep_trace=False,
                        progress=progress, devices=devices, engine=c.run.engine)
    rows = tables.member_rows(result)
    out, start = {}, 0
    for v, b in zip(group, batches):
        mine = [{k: v for k, v in r.items() if k in _ROW_KEYS or k.startswith(_TORQUE_KEYS)}
                for r in rows[start:start + len(b.members)]]
        out[v.name] = tables.aggregate(mine)
        start += len(b.members)
    return out, result.compilations, result.run_s


_ok = met.row_tracked


def _cell_key(r: dict) -> tuple:
    return (r["trajectory"], r["controller"], r["omega"])


def split(rows_by_variant: dict, c: Config) -> list:
    """Per cell: the faithful error, each one-at-a-time row (error, status,
    change = error without it - faithful error, None where either failed) and
    each chain's steps (error, status, the step's share = error before -
    error after, None where either failed)."""
    by = {name: {_cell_key(r): r for r in rows} for name, rows in rows_by_variant.items()}
    entry = lambda r: dict(mean_px_error=r["mean_px_error"], status=r["status"],
                           failure_time=r["failure_time"])
    rows_alone, chains, out = one_at_a_time(c), {o: chain(c, o)[1:] for o in ORDERS}, []
    for key, f in by["faithful"].items():
        cell = dict(trajectory=key[0], controller=key[1], omega=key[2], faithful=entry(f))
        cell["one_at_a_time"] = {}
        for factor, name in rows_alone:
            r = by[name][key]
            d = r["mean_px_error"] - f["mean_px_error"] if _ok(r) and _ok(f) else None
            cell["one_at_a_time"][factor] = dict(entry(r), change=d)
        cell["chains"] = {}
        for order in ORDERS:
            steps, prev = [], f
            for factor, name in chains[order]:
                r = by[name][key]
                share = prev["mean_px_error"] - r["mean_px_error"] if _ok(r) and _ok(prev) else None
                steps.append(dict(entry(r), removed=factor, variant=name, share=share))
                prev = r
            cell["chains"][order] = steps
        out.append(cell)
    return out


RAISE_REL = 0.01  # a removal "raises" a cell's error when it grows by more than this, relative


def raises(cells: list) -> list:
    """Where removing one factor alone raises a cell's error by more than
    RAISE_REL, or turns a tracked cell into a failed one."""
    out = []
    for cell in cells:
        for factor, r in cell["one_at_a_time"].items():
            if factor.startswith("+"):
                continue
            worse = (r["change"] is not None
                     and r["change"] > RAISE_REL * cell["faithful"]["mean_px_error"]) or (
                _ok(cell["faithful"]) and not _ok(r))
            if worse:
                out.append(dict(trajectory=cell["trajectory"], controller=cell["controller"],
                                omega=cell["omega"], factor=factor,
                                faithful=cell["faithful"]["mean_px_error"],
                                without=r["mean_px_error"], status=r["status"]))
    return out


def factor_summary(cells: list) -> list:
    """Per table (trajectory) and one-at-a-time row: the cells tracked with and
    without the factor, their mean error (px) with and without it, and how
    many cells change status."""
    out = []
    for traj in dict.fromkeys(cl["trajectory"] for cl in cells):
        mine = [cl for cl in cells if cl["trajectory"] == traj]
        for factor in mine[0]["one_at_a_time"]:
            pairs = [(cl["faithful"], cl["one_at_a_time"][factor]) for cl in mine]
            both = [(f, r) for f, r in pairs if _ok(f) and _ok(r)]
            out.append(dict(
                trajectory=traj, factor=factor, cells=len(pairs), both_ok=len(both),
                faithful_ok=sum(_ok(f) for f, _ in pairs), without_ok=sum(_ok(r) for _, r in pairs),
                status_changes=sum(f["status"] != r["status"] for f, r in pairs),
                mean_faithful=float(np.mean([f["mean_px_error"] for f, _ in both])) if both else None,
                mean_without=float(np.mean([r["mean_px_error"] for _, r in both])) if both else None))
    return out


def slip_ring(c: Config) -> Config:
    """The config with its last joint (the camera roll on the paper's arm)
    continuous: a slip ring instead of a cable wrap."""
    n = bt.arm_from_config(c).model.n
    return cfgmod.replace(c, "robot", continuous_joints=sorted(set(c.robot.continuous_joints) | {n}))


def limit_assumptions(c: Config) -> dict:
    """The joint-limit assumptions compared (:data:`LIMIT_ASSUMPTIONS`): the
    config's limits (cable wrap) and its last joint continuous (slip ring)."""
    return dict(zip(LIMIT_ASSUMPTIONS, (c, slip_ring(c))))


def claim_changes(claims: dict) -> list:
    """Per claim, the verdict under each assumption and whether it changes."""
    first = next(iter(claims.values()))
    out = []
    for i, item in enumerate(first):
        verdicts = {a: cl[i]["verdict"] for a, cl in claims.items()}
        out.append(dict(claim=item["claim"], verdicts=verdicts,
                        ours={a: cl[i]["ours"] for a, cl in claims.items()},
                        changes=len(set(verdicts.values())) > 1))
    return out


def _fmt(r: dict) -> str:
    """A budget cell: the error (px), or the failure's short name."""
    if not _ok(r):
        return {"joint_limit": "JL", "out_of_view": "OOV", "diverged": "DIV"}.get(r["status"], r["status"])
    return f"{r['mean_px_error']:.2f}" if r["mean_px_error"] < 100 else f"{r['mean_px_error']:.0f}"


END_LABELS = {"ideal_end": "the loop side removed (jdvs.config.ideal_variant)",
              "image_end": "every factor removed but the manipulability term and the joint "
                           "limits (Eq. 18)",
              "bare_end": "every factor removed"}


def markdown(summary: dict) -> str:
    """budget.md: the ideal end, then per table the one-at-a-time and
    cumulative rows (px; JL / OOV / DIV: the cell fails: joint limit, out of
    view, diverged)."""
    from jdvs.reproduce import EXPERIMENTS

    cells = summary["cells"]
    titles = {traj: (table, title) for table, (traj, title) in EXPERIMENTS.items()}
    lines = [f"# Error budget: {summary['config_path']}", "",
             "Mean image error (px) of every table cell with the non-idealities removed one at a "
             "time and cumulatively (jdvs.budget). JL / OOV / DIV: the member fails (joint limit, "
             "out of view, diverged).", ""]
    lines += ["Factors (the config's, in the order of removal `loop_first`):", ""]
    for f in summary["factors"]:
        lines.append(f"- `{f['name']}` ({f['side']}): {f['label']}")
    lines += ["", "Orders: " + "; ".join(f"`{o}`: " + ", ".join(s) for o, s in summary["orders"].items()),
              ""]
    px = lambda x: "-" if x is None else f"{x:.3g}"
    lines += ["The ends: the largest mean error (px) over the cells each tracks.", "",
              f"| end | variant | omega <= {LOW_OMEGA:g} | every omega | cells tracked |",
              "|---|---|---:|---:|---:|"]
    for key, label in END_LABELS.items():
        if key in summary:
            e = summary[key]
            lines.append(f"| {label} | `{e['variant']}` | {px(e['max_mean_px_error_low'])} | "
                         f"{px(e['max_mean_px_error'])} | {e['ok']} of {e['cells']} |")
    lines.append("")
    for traj in dict.fromkeys(cl["trajectory"] for cl in cells):
        table, title = titles.get(traj, (traj, traj))
        mine = [cl for cl in cells if cl["trajectory"] == traj]
        factors = list(mine[0]["one_at_a_time"])
        lines += [f"## {title}: one at a time", "",
                  "| cell | faithful | " + " | ".join(("" if f.startswith("+") else "-") + f
                                                      for f in factors) + " |",
                  "|---|---:|" + "---:|" * len(factors)]
        for cl in mine:
            lines.append(f"| {cl['controller']} @ {cl['omega']:g} | {_fmt(cl['faithful'])} | "
                         + " | ".join(_fmt(cl["one_at_a_time"][f]) for f in factors) + " |")
        for order in summary["orders"]:
            steps = [s["removed"] for s in mine[0]["chains"][order]]
            lines += ["", f"## {title}: cumulative, `{order}` (each column: that factor removed too)",
                      "", "| cell | faithful | " + " | ".join(steps) + " |",
                      "|---|---:|" + "---:|" * len(steps)]
            for cl in mine:
                lines.append(f"| {cl['controller']} @ {cl['omega']:g} | {_fmt(cl['faithful'])} | "
                             + " | ".join(_fmt(s) for s in cl["chains"][order]) + " |")
        lines.append("")
    lines += ["## Each factor alone, per table", "",
              "Cells tracked by the faithful loop and without the factor, status changes, and the "
              "mean error (px) over the cells tracked by both.", "",
              "| table | row | tracked: faithful / without | status changes | mean px: faithful -> "
              "without |", "|---|---|---:|---:|---:|"]
    for r in summary["by_factor"]:
        title = titles.get(r["trajectory"], (r["trajectory"],) * 2)[1]
        means = ("-" if r["mean_faithful"] is None
                 else f"{r['mean_faithful']:.2f} -> {r['mean_without']:.2f} ({r['both_ok']} cells)")
        row = r["factor"] if r["factor"].startswith("+") else "-" + r["factor"]
        lines.append(f"| {title} | {row} | {r['faithful_ok']} / {r['without_ok']} of {r['cells']} | "
                     f"{r['status_changes']} | {means} |")
    lines.append("")
    up = summary["raises"]
    lines += [f"## Where removing one factor raises the error (by more than {RAISE_REL:.0%}, or "
              "to a failure)", ""]
    if not up:
        lines.append("Nowhere.")
    for r in up:
        now = (r["status"] if r["status"] not in ("ok", "singular") else
               f"{r['without']:.2f} px ({r['without'] / r['faithful'] - 1:+.0%})")
        lines.append(f"- {r['trajectory']} {r['controller']} @ {r['omega']:g}: without "
                     f"`{r['factor']}` {r['faithful']:.2f} px -> {now}")
    return "\n".join(lines) + "\n"


def limits_markdown(changes: list, summary: dict) -> str:
    """limits.md: the claims under each joint-limit assumption, and which change."""
    names = list(summary)
    lines = ["# Claims under each joint-limit assumption", "",
             "cable_wrap: the config's joint limits; slip_ring: its last joint (the camera roll) "
             "continuous. Tables and claims of each: `" + "/`, `".join(names) + "/`.", "",
             "| claim | " + " | ".join(names) + " | changes |", "|---|" + "---|" * (len(names) + 1)]
    for ch in changes:
        lines.append(f"| {ch['claim']} | " + " | ".join(f"{ch['verdicts'][a]}: {ch['ours'][a]}"
                                                       for a in names)
                     + f" | {'**yes**' if ch['changes'] else 'no'} |")
    return "\n".join(lines) + "\n"


LOW_OMEGA = 2.0  # rad/s: the tables' columns with a paper number


def budget(config, out_dir: str, *, progress: bool = True, devices=None,
           source: Optional[str] = None, limits: bool = True, figures: bool = True) -> dict:
    """Run the error budget of ``config`` into ``out_dir`` (see the module
    docstring); ``limits``: also reproduce the tables under each joint-limit
    assumption (:func:`limit_assumptions`). Returns budget.json's dict."""
    from jdvs import reproduce as rp

    t0 = time.perf_counter()
    c = cfgmod.as_config(config)
    cfgmod.require_float64(c, "jdvs budget")
    vs = variants(c)
    parts_dir = os.path.join(out_dir, "parts")
    os.makedirs(parts_dir, exist_ok=True)
    rows, program_log, resumed = {}, [], 0
    for settings, exact, group in programs(vs, c):
        key = hashlib.sha256(json.dumps([code_version(), repr(settings), exact]
                                        + [cfgmod.content_echo(v.config) for v in group],
                                        sort_keys=True, default=str).encode()).hexdigest()[:16]
        part = os.path.join(parts_dir, f"{key}.json")
        if os.path.exists(part):  # finished by an interrupted run of the same job
            with open(part, encoding="utf-8") as fh:
                saved = json.load(fh)
            got, n_comp, run_s = saved["rows"], saved.get("compilations"), saved["run_s"]
            resumed += 1
        else:
            got, n_comp, run_s = run_program(settings, group, c, progress, devices)
            write_json(part, dict(rows=got, run_s=run_s, compilations=n_comp))
        rows.update(got)
        program_log.append(dict(variants=[v.name for v in group], cells=sum(
            len(r) for r in got.values()), run_s=run_s, compilations=n_comp, control=settings.control,
            camera_every=settings.camera_every, camera_latency=settings.camera_latency,
            image_velocity=settings.image_velocity, hold_prediction=settings.hold_prediction))
    summary = summarize(c, rows, source or cfgmod.source_of(config), out_dir)
    summary.update(_program_totals(program_log), resumed_programs=resumed)
    if limits and c.robot.joint_limits:  # without limits there is no assumption to compare
        found = {}
        for name, lc in limit_assumptions(c).items():
            rp.reproduce(lc, os.path.join(out_dir, name), progress=progress, devices=devices,
                         source=summary["config_path"], figures=figures and name != "cable_wrap")
            with open(os.path.join(out_dir, name, "claims.json"), encoding="utf-8") as fh:
                found[name] = json.load(fh)
        changes = claim_changes(found)
        write_json(os.path.join(out_dir, "limits.json"), dict(claims=changes))
        atomic_write(os.path.join(out_dir, "limits.md"), limits_markdown(changes, found))
        summary["limit_claims_changed"] = [ch["claim"] for ch in changes if ch["changes"]]
    summary["wall_s"] = time.perf_counter() - t0
    write_summary(summary, out_dir, figures)
    shutil.rmtree(parts_dir, ignore_errors=True)
    return summary


def _program_totals(program_log: list) -> dict:
    """The programs' log and totals: their run seconds summed (over every
    invocation of a resumed job) and their compilations (None where a part
    does not record them)."""
    comps = [p.get("compilations") for p in program_log]
    return dict(programs=program_log, programs_run_s=sum(p["run_s"] for p in program_log),
                compilations=None if None in comps else sum(comps))


def _end(rows: list, name: str) -> dict:
    """One end of the budget: its variant, its largest mean error over the
    tracked cells at omega <= LOW_OMEGA and over all (None: none tracked), the
    mean per trajectory over the tracked cells, the cells it tracks, the count
    of each status and the range of the failure times (s)."""
    worst = lambda rs: max((r["mean_px_error"] for r in rs if _ok(r)), default=None)
    times = [r["failure_time"] for r in rows if not _ok(r) and r["failure_time"] is not None]
    return dict(variant=name, low_omega=LOW_OMEGA,
                max_mean_px_error_low=worst([r for r in rows if r["omega"] <= LOW_OMEGA]),
                max_mean_px_error=worst(rows), ok=sum(_ok(r) for r in rows), cells=len(rows),
                mean_px_error={t: float(np.mean(e)) if e else None for t, e in (
                    (t, [r["mean_px_error"] for r in rows if r["trajectory"] == t and _ok(r)])
                    for t in dict.fromkeys(r["trajectory"] for r in rows))},
                statuses={s: sum(r["status"] == s for r in rows) for s in met.STATUSES},
                failure_times=[min(times), max(times)] if times else None)


def summarize(c: Config, rows: dict, source: str, out_dir: str) -> dict:
    """budget.json's analysis of the variants' ``rows`` (variant name -> rows):
    the per-cell split, the raises, each factor alone, and three ends:
    ``ideal_end`` (:func:`jdvs.config.ideal_variant`, the loop side removed),
    ``image_end`` (:func:`image_end`) and ``bare_end`` (every factor removed)."""
    vs = variants(c)
    name_of = {_config_key(v.config): v.name for v in vs}
    ideal = name_of.get(_config_key(cfgmod.ideal_variant(c)))
    cells = split(rows, c)
    ends = {"ideal_end": ideal, "image_end": name_of[_config_key(image_end(c))],
            "bare_end": chain(c, "loop_first")[-1][1]}
    return dict(
        config_path=source,
        factors=[dict(name=n, label=FACTORS[n].label, side=FACTORS[n].side,
                      workspace=n in WORKSPACE) for n in present_factors(c)],
        orders={o: [s for s, _ in chain(c, o)[1:]] for o in ORDERS},
        variants=[dict(name=v.name, removed=list(v.removed), rows=rows[v.name]) for v in vs],
        cells=cells, raises=raises(cells), by_factor=factor_summary(cells), ideal_variant=ideal,
        members=sum(r.get("seeds", 1) for v in vs for r in rows[v.name]),
        **{k: _end(rows[n], n) for k, n in ends.items() if n is not None},
        config=cfgmod.echo(c, out_dir))


def write_summary(summary: dict, out_dir: str, figures: bool = True) -> None:
    """budget.md, the figures (``figures``) and budget.json of ``summary``, atomically."""
    from jdvs.reproduce import EXPERIMENTS

    atomic_write(os.path.join(out_dir, "budget.md"), markdown(summary))
    if figures:
        from jdvs import plots

        for table, (traj, title) in EXPERIMENTS.items():
            mine = [cl for cl in summary["cells"] if cl["trajectory"] == traj]
            if mine:
                plots.save(plots.budget_figure(mine, f"{title}: where the error comes from "
                                               f"(`loop_first` chain)", "loop_first"),
                           os.path.join(out_dir, f"budget_{table}.png"))
    write_json(os.path.join(out_dir, "budget.json"), summary)


def resummarize(out_dir: str, figures: bool = True) -> dict:
    """Rewrite the analysis, tables and figures of a finished budget in
    ``out_dir`` from the rows its budget.json holds, with no simulation (after
    a change to the analysis code); what the run measured (rows, programs,
    wall time, the joint-limit claims) is kept. Returns the new summary."""
    path = os.path.join(out_dir, "budget.json")
    try:
        with open(path, encoding="utf-8") as fh:
            old = json.load(fh)
    except OSError as exc:
        raise InputError(f"{path}: {exc.strerror}; run jdvs budget into {out_dir} first") from None
    c = cfgmod.from_echo(old["config"])
    rows = {v["name"]: v["rows"] for v in old["variants"]}
    removed = {v["name"]: tuple(v["removed"]) for v in old["variants"]}
    stale = [v.name for v in variants(c) if removed.get(v.name) != v.removed]
    if stale:
        raise InputError(f"{path}: no rows for the variants {stale} of its config as the code "
                         "defines them now (the factors or orders changed); rerun jdvs budget")
    summary = summarize(c, rows, old["config_path"], out_dir)
    summary.update(_program_totals(old["programs"]), measured_provenance=old.get("provenance"),
                   **{k: old[k] for k in ("resumed_programs", "limit_claims_changed", "wall_s")
                      if k in old})
    write_summary(summary, out_dir, figures)
    return summary
