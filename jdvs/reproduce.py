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
from jdvs import claims as cl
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
    live = np.asarray(result.trace.failure) == 0
    d = (np.asarray(result.trace.tau) - G) ** 2 * live[..., None]
    return np.sqrt(d.sum(axis=1) / np.maximum(live.sum(axis=1), 1)[:, None])


def _num(v, spec: str) -> str:
    """A table cell: the number, or "-" where there is none (a failed member's empty window)."""
    return "-" if v is None else format(v, spec)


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
            ours = _num(r["mean_px_error"], ".2f")
            if r.get("seeds", 1) > 1:
                ours += f" +- {r['mean_px_error_std']:.2f}"
            if r["status"] != "ok":
                at = r.get("failure_time")
                ours += f" ({r['status']}" + ("" if at is None else f" at {at:.1f} s") + ")"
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
            cells += [f"{_num(r['rms_torque_1'], '.3f')} [{_num(r['rms_torque_minus_gravity_1'], '.3f')}]",
                      _num(r["periodicity_residual"], ".3g")]
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def figure_omega(c: cfgmod.Config) -> float:
    """The speed of the figures: 1 rad/s (the paper's Figs. 3-9) if it is run, else the middle one."""
    omegas = list(c.run.omegas)
    return 1.0 if 1.0 in omegas else omegas[len(omegas) // 2]


def compensated(c: cfgmod.Config) -> bool:
    """Whether the config runs chaos compensation (DFC or the manipulability term)."""
    return c.controller.dfc_gain > 0 or c.controller.alpha_r > 0


def ablation_config(c: cfgmod.Config) -> cfgmod.Config:
    """The same experiment without chaos compensation (DFC and the
    manipulability term off) at the figures' speed: the paper's Figs. 5 and 9
    and the second half of claim (d)."""
    c = cfgmod.replace(c, "controller", dfc_gain=0.0, alpha_r=0.0)
    return cfgmod.replace(c, "run", omegas=(figure_omega(c),))


def _sweep(c: cfgmod.Config, progress: bool, devices):
    """(batch, result, aggregated rows with the torque beyond gravity, G along the traces)."""
    batch = bt.build(c)
    result = runner.run(batch, chunk_size=c.run.chunk_size,
                        periods_for_residual=c.run.periods_for_residual, progress=progress,
                        devices=devices, engine=c.run.engine)
    rows = tables.member_rows(result)
    G = _gravity_traces(batch, result)
    for r, e in zip(rows, _gravity_free_torque(result, G)):
        for j, v in enumerate(e):
            r[f"rms_torque_minus_gravity_{j + 1}"] = float(v)
    return batch, result, tables.aggregate(rows), G


def _figures(out_dir: str, c: cfgmod.Config, batch: bt.Batch, result: runner.SweepResult,
             G: np.ndarray, ablation) -> list:
    """Figs. 3-9 at the figures' speed: image paths of the six weights (3, 6),
    the arm in its plane with chaos compensation (4, 8) and without it (5, 9,
    from ``ablation`` = (batch, result) or None), the torques of M^-2 and
    DM^-2 (7), and the joint motion with and without."""
    def first_seed(res):
        return {(m.controller, m.omega, m.trajectory): i for i, m in enumerate(res.members)
                if m.seed == c.run.seed}

    def traces(res, traj, names):
        index = first_seed(res)
        return {n: res.member_trace(index[(n, w, traj)]) for n in names if (n, w, traj) in index}

    w = figure_omega(c)
    window = 3 * 2 * np.pi / w  # the last three laps
    with_ = "with" if compensated(c) else "without"
    names = {"circle": ("fig3_image_paths.png", "fig4_arm.png", "fig5_arm_no_chaos_control.png",
                        "joint_motion_exp1.png"),
             "rounded_square": ("fig6_image_paths.png", "fig8_arm.png",
                                "fig9_arm_no_chaos_control.png", "joint_motion_exp2.png")}
    made = [plots.save(plots.trajectories_figure(w, batch.camera),
                       os.path.join(out_dir, "trajectories.png"))]
    shown = [n for n in ("M^-2", "DM^-2", "M^-1", "previous") if n in c.run.controllers]
    for traj, (f_img, f_arm, f_arm_abl, f_joint) in names.items():
        if traj not in c.run.trajectories:
            continue
        label = f"{TITLES[traj]}, omega = {w} rad/s"
        weights = [n for n in WEIGHTS + ("tuned",) if n in c.run.controllers]
        made.append(plots.save(plots.weight_panels_figure(
            traces(result, traj, weights), f"{label}, {with_} chaos compensation: image paths",
            batch.camera), os.path.join(out_dir, f_img)))
        runs = traces(result, traj, shown)
        made.append(plots.save(plots.arm_plane_figure(
            batch.model, runs, f"{label}, {with_} chaos compensation: the last three laps",
            window), os.path.join(out_dir, f_arm)))
        joint = {f"{n} ({with_})": r for n, r in runs.items()}
        if ablation is not None:
            abl = traces(ablation[1], traj, shown)
            made.append(plots.save(plots.arm_plane_figure(
                batch.model, abl, f"{label}, without chaos compensation: the last three laps",
                window), os.path.join(out_dir, f_arm_abl)))
            for n in shown:
                joint[f"{n} (without)"] = abl[n]
                joint[f"{n} ({with_})"] = joint.pop(f"{n} ({with_})")  # pairs side by side
        made.append(plots.save(plots.joint_motion_figure(
            joint, f"{label}: joint motion"), os.path.join(out_dir, f_joint)))
        if traj == "rounded_square" and {"M^-2", "DM^-2"} <= set(c.run.controllers):
            index = first_seed(result)
            pair = {n: index[(n, w, traj)] for n in ("M^-2", "DM^-2")}
            made.append(plots.save(plots.torques_figure(
                {n: result.member_trace(i) for n, i in pair.items()},
                f"{label}: torques of M^-2 and DM^-2 (D = diag{c.controller.D})",
                gravity={n: G[i] for n, i in pair.items()}), os.path.join(out_dir, "fig7_torques.png")))
    return made


def reproduce(config, out_dir: str, *, progress: bool = True, devices=None,
              source: Optional[str] = None, figures: bool = True) -> dict:
    """Run the paper's experiments of ``config`` (a Config, TOML path or dict); write tables,
    claims and figures to ``out_dir``. With chaos compensation in the config, its
    ablation (:func:`ablation_config`) runs too. ``devices``: JAX devices sharing the
    batch (default: all). ``source``: where the config came from, for reproduce.json
    (default: the path, if one was given). ``figures`` False: tables and claims only."""
    t_start = time.perf_counter()
    c = cfgmod.as_config(config)
    batch, result, agg, G = _sweep(c, progress, devices)
    ablation, abl_rows, abl_compilations = None, None, 0
    if compensated(c):
        abl_batch, abl_result, abl_rows, _ = _sweep(ablation_config(c), progress, devices)
        ablation, abl_compilations = (abl_batch, abl_result), abl_result.compilations
    echo = cfgmod.echo(c, out_dir)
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
        write_json(base + ".json", dict(experiment=title, config=echo, rows=t_rows))
        atomic_write(base + ".md", _markdown(table, t_rows, list(c.run.omegas), title))
        written += [base + ".csv", base + ".json", base + ".md"]
    found = cl.claims(agg, abl_rows, PAPER_TABLES, PAPER_OMEGAS, c.run.omegas,
                      compensated=compensated(c))
    write_json(os.path.join(out_dir, "claims.json"), found)
    atomic_write(os.path.join(out_dir, "claims.md"), cl.markdown(found))
    written += [os.path.join(out_dir, "claims.json"), os.path.join(out_dir, "claims.md")]
    if figures:
        written += _figures(out_dir, c, batch, result, G, ablation)
    summary = dict(config_path=source or cfgmod.source_of(config), members=len(batch.members),
                   ablation_members=0 if ablation is None else len(ablation[0].members),
                   compilations=result.compilations + abl_compilations,
                   compile_and_first_chunk_s=result.compile_s,
                   devices=runner.device_count(devices),
                   sweep_s=result.run_s, wall_s=time.perf_counter() - t_start,
                   files=[os.path.basename(p) for p in written], config=echo)
    write_json(os.path.join(out_dir, "reproduce.json"), summary)
    return summary
