"""``jdvs reproduce``: the paper's Experiments 1 and 2 as one batched sweep,
Tables 1 and 2 beside the paper's numbers, and Figs. 3-9.

Config -> :func:`jdvs.sweep.build` (controllers x omegas x {circle, rounded
square} x seeds, one batch) -> :func:`jdvs.sweep.run` (one compilation) ->
rows -> ``table1.{csv,md,json}`` (Experiment 1, Eq. 28 circle) and
``table2.*`` (Experiment 2) -> figures -> ``reproduce.json`` (timing,
compilations, the resolved config). Every file is written atomically.
"""

from __future__ import annotations

import os
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jdvs import config as cfgmod
from jdvs import dynamics as dyn
from jdvs import batch as bt
from jdvs import plots, runner, tables
from jdvs.files import atomic_write, write_csv, write_json

# Paper, Tables 1 and 2: mean image error (px) at omega = 0.5, 1, 2 rad/s.
PAPER_OMEGAS = (0.5, 1.0, 2.0)
PAPER_TABLES = {
    "table1": {"M^-2": (2.14, 2.12, 3.84), "DM^-2": (2.12, 2.43, 3.74), "M^-1": (2.12, 2.95, 2.39),
               "DM^-1": (2.42, 3.10, 3.34), "I": (3.81, 3.22, 4.40), "D": (3.45, 3.66, 4.81),
               "previous": (2.25, 3.20, 4.12)},
    "table2": {"M^-2": (1.54, 1.95, 3.00), "DM^-2": (2.41, 2.63, 3.55), "M^-1": (1.34, 1.92, 2.55),
               "DM^-1": (3.87, 4.00, 4.48), "I": (1.75, 2.22, 3.12), "D": (4.45, 4.88, 5.21),
               "previous": (1.5, 2.0, 3.1)},
}
EXPERIMENTS = {"table1": ("circle", "Experiment 1 (Eq. 28 circle)"),
               "table2": ("rounded_square", "Experiment 2 (rounded square)")}
TITLES = dict(EXPERIMENTS.values())  # trajectory -> title
WEIGHTS = ("M^-2", "DM^-2", "M^-1", "DM^-1", "I", "D")


def paper_value(table: str, controller: str, omega: float):
    """The paper's mean image error (px) for table ('table1' / 'table2'), controller and omega (rad/s); None where the paper has none."""
    vals = PAPER_TABLES[table].get(controller)
    if vals is None or omega not in PAPER_OMEGAS:
        return None
    return vals[PAPER_OMEGAS.index(omega)]


def _gravity_traces(batch: bt.Batch, result: runner.SweepResult) -> np.ndarray:
    """(members, T, n) gravity torque G(q) of each member's plant along its trace."""
    grav = jax.jit(jax.vmap(jax.vmap(dyn.gravity_forces, in_axes=(None, 0)), in_axes=(0, 0)))
    return np.asarray(grav(batch.plant, jnp.asarray(result.trace.q)))


def _gravity_free_torque(result: runner.SweepResult, G: np.ndarray) -> np.ndarray:
    """(members, n) RMS over the trace samples of tau - G(q): the part of the
    torque a weight can redistribute (paper-notes: W never moves G)."""
    live = ~np.asarray(result.trace.diverged)
    d = (np.asarray(result.trace.tau) - G) ** 2 * live[..., None]
    return np.sqrt(d.sum(axis=1) / np.maximum(live.sum(axis=1), 1)[:, None])


def _markdown(table: str, rows: list[dict], omegas, title: str) -> str:
    ctrls = list(dict.fromkeys(r["controller"] for r in rows))
    by = {(r["controller"], r["omega"]): r for r in rows}
    head = "| controller | " + " | ".join(f"omega {w}: ours | paper" for w in omegas) + " |"
    lines = [f"# {title}: mean image error (px), ours vs the paper", "", head,
             "|---|" + "---:|---:|" * len(omegas)]
    for c in ctrls:
        cells = []
        for w in omegas:
            r = by[(c, w)]
            ours = f"{r['mean_px_error']:.2f}"
            if r.get("seeds", 1) > 1:
                ours += f" +- {r['mean_px_error_std']:.2f}"
            if r["status"] != "ok":
                ours += f" ({r['status']})"
            p = paper_value(table, c, w)
            cells += [ours, "-" if p is None else f"{p:.2f}"]
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    lines += ["", "Joint-1 torque (N m RMS; in brackets: RMS of tau_1 - G_1(q), the part a weight "
              "can move) and periodicity residual (rad):", "",
              "| controller | " + " | ".join(f"omega {w}: tau_1 [tau_1 - G_1] | residual" for w in omegas)
              + " |", "|---|" + "---:|---:|" * len(omegas)]
    for c in ctrls:
        cells = []
        for w in omegas:
            r = by[(c, w)]
            cells += [f"{r['rms_torque_1']:.3f} [{r['rms_torque_minus_gravity_1']:.3f}]",
                      "-" if r["periodicity_residual"] is None else f"{r['periodicity_residual']:.3g}"]
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    if "M^-2" in ctrls and "DM^-2" in ctrls:
        lines += ["", "Fig. 7 claim (D = diag(2, 1, 1) lowers joint-1 torque): DM^-2 / M^-2 ratio of "
                  "joint-1 RMS torque, total and beyond gravity:", ""]
        for w in omegas:
            a, b = by[("DM^-2", w)], by[("M^-2", w)]
            lines.append(f"- omega {w}: total {a['rms_torque_1'] / b['rms_torque_1']:.3f}, "
                         f"beyond gravity {a['rms_torque_minus_gravity_1'] / b['rms_torque_minus_gravity_1']:.3f}")
    return "\n".join(lines) + "\n"


def _figures(out_dir: str, c: cfgmod.Config, batch: bt.Batch, result: runner.SweepResult,
             G: np.ndarray) -> list:
    index = {(m.controller, m.omega, m.trajectory): i for i, m in enumerate(result.members)
             if m.seed == c.run.seed}  # the first seed's runs
    omegas = list(c.run.omegas)
    w_mid = omegas[len(omegas) // 2]
    names = {"circle": ("fig3_image_paths.png", "fig4_arm.png", "fig5_joint_motion.png"),
             "rounded_square": ("fig6_image_paths.png", "fig8_arm.png", "fig9_joint_motion.png")}
    made = [plots.save(plots.trajectories_figure(w_mid, batch.camera),
                       os.path.join(out_dir, "trajectories.png"))]
    for traj, (f_img, f_arm, f_joint) in names.items():
        if traj not in c.run.trajectories:
            continue
        label = TITLES[traj]
        weights = [w for w in WEIGHTS + ("tuned",) if w in c.run.controllers]
        by_omega = {w: {n: result.member_trace(index[(n, w, traj)]) for n in weights} for w in omegas}
        what = "the six weights" + (" and the tuned controller" if "tuned" in weights else "")
        made.append(plots.save(plots.image_paths_figure(
            by_omega, f"{label}: image paths of {what}", batch.camera), os.path.join(out_dir, f_img)))
        shown = [n for n in ("M^-2", "DM^-2", "M^-1", "previous") if n in c.run.controllers]
        runs = {n: result.member_trace(index[(n, w_mid, traj)]) for n in shown}
        made.append(plots.save(plots.arm_figure(
            batch.model, {n: runs[n] for n in shown[:3]},
            f"{label}, omega = {w_mid} rad/s: the arm at sampled instants"), os.path.join(out_dir, f_arm)))
        made.append(plots.save(plots.joint_motion_figure(
            runs, f"{label}, omega = {w_mid} rad/s: joint motion without DFC"),
            os.path.join(out_dir, f_joint)))
        if traj == "rounded_square" and {"M^-2", "DM^-2"} <= set(c.run.controllers):
            pair = {n: index[(n, w_mid, traj)] for n in ("M^-2", "DM^-2")}
            tr2 = {n: result.member_trace(i) for n, i in pair.items()}
            g = {n: G[i] for n, i in pair.items()}
            made.append(plots.save(plots.torques_figure(
                tr2, f"{label}, omega = {w_mid} rad/s: torques of M^-2 and DM^-2 "
                f"(D = diag{c.controller.D})", gravity=g), os.path.join(out_dir, "fig7_torques.png")))
    return made


def reproduce(config, out_dir: str, *, progress: bool = True, devices=None,
              source: Optional[str] = None) -> dict:
    """Run the paper's experiments of ``config`` (a Config, TOML path or dict); write tables and figures to
    ``out_dir``. ``devices``: JAX devices sharing the batch (default: all). ``source``:
    where the config came from, for reproduce.json (default: the path, if one was given)."""
    t_start = time.perf_counter()
    c = cfgmod.as_config(config)
    batch = bt.build(c)
    result = runner.run(batch, chunk_size=c.run.chunk_size,
                       periods_for_residual=c.run.periods_for_residual, progress=progress,
                       devices=devices)
    rows = tables.member_rows(result)
    G = _gravity_traces(batch, result)
    extra = _gravity_free_torque(result, G)
    for r, e in zip(rows, extra):
        for j, v in enumerate(e):
            r[f"rms_torque_minus_gravity_{j + 1}"] = float(v)
    agg = tables.aggregate(rows)
    echo = cfgmod.to_dict(c)
    written = []
    for table, (traj, title) in EXPERIMENTS.items():
        t_rows = [r for r in agg if r["trajectory"] == traj]
        if not t_rows:
            continue
        for r in t_rows:
            p = paper_value(table, r["controller"], r["omega"])
            r["paper_mean_px_error"] = p  # None (empty in the CSV) where the paper has none
        base = os.path.join(out_dir, table)
        write_csv(base + ".csv", t_rows)
        write_json(base + ".json", dict(experiment=title, config=echo,
                                              rows=t_rows))
        atomic_write(base + ".md", _markdown(table, t_rows, list(c.run.omegas), title))
        written += [base + ".csv", base + ".json", base + ".md"]
    written += _figures(out_dir, c, batch, result, G)
    summary = dict(config_path=source or cfgmod.source_of(config), members=len(batch.members),
                   compilations=result.compilations, compile_and_first_chunk_s=result.compile_s,
                   devices=runner.device_count(devices),
                   sweep_s=result.run_s, wall_s=time.perf_counter() - t_start,
                   files=[os.path.basename(p) for p in written], config=echo)
    write_json(os.path.join(out_dir, "reproduce.json"), summary)
    return summary
