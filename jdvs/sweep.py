"""Batched sweeps, in one import: controllers x omegas x trajectories x seeds
as one vmapped, once-compiled rollout, with tidy tables and files.

The stages live in their own modules, in the order of the data flow:

* :mod:`jdvs.batch`: ``Config`` -> :func:`build` -> ``Batch`` (stacked pytrees);
* :mod:`jdvs.runner`: :func:`run` (chunks through one jitted ``vmap(rollout)``,
  sharded over devices) -> ``SweepResult``; :func:`run_config` does both;
* :mod:`jdvs.tables`: :func:`member_rows`, :func:`aggregate` (mean over seeds),
  :class:`Table`;
* :mod:`jdvs.files`: :func:`write_csv`, :func:`write_json` (atomic).

This module re-exports their public names, so that notebooks and scripts can
write ``jdvs.sweep.run_config(...)``; the library itself imports the stages.
:func:`run_sweep` is the ``jdvs sweep`` job: any config's sweep into a
folder of tables and figures.
"""

import os
import time

from jdvs import config as cfgmod
from jdvs import distributed, runner, stream
from jdvs.batch import (HARMONICS, PATHS, Batch, Member, Plan,
                        build, build_members, camera_from_config, cast,
                        controller_from_config, member, path_from_config, plant_from_config,
                        plan as plan_sweep, plant_is_model, realism_from_config, robot_from_config,
                        settings_from_config, stack)
from jdvs.files import atomic_write, read_csv, write_csv, write_json
from jdvs.runner import (SweepResult, batched_rollout, device_count, over_members,
                         rollout_settings, run, run_config)
from jdvs.tables import Table, aggregate, member_rows

__all__ = ["HARMONICS", "PATHS", "Batch", "Member", "Plan", "build", "build_members", "plan_sweep",
           "camera_from_config", "cast",
           "controller_from_config", "member", "path_from_config", "plant_from_config",
           "plant_is_model", "realism_from_config", "robot_from_config", "settings_from_config",
           "stack", "atomic_write", "read_csv", "write_csv", "write_json", "SweepResult",
           "batched_rollout", "device_count", "over_members", "rollout_settings", "run",
           "run_config", "Table", "aggregate", "member_rows", "run_sweep", "sweep_markdown",
           "ideal_check_config"]


def run_sweep(config, out_dir: str, *, progress: bool = True, devices=None, source=None,
              resume: bool = False) -> dict:
    """``jdvs sweep``: every member of ``config`` (controllers x omegas x
    trajectories x seeds, any robot and target) into ``out_dir``, streamed
    in chunks of [run] chunk_size (:mod:`jdvs.stream`: ``manifest.json``
    and ``chunks/``; ``resume``: skip the chunks a killed run finished).
    Then ``sweep.csv`` (one row per member: its id, the tables' columns,
    trajectory and seed), ``sweep.md`` (the task, and per trajectory the
    mean error and status by controller and omega, means over seeds),
    ``sweep.json`` (the task, timings, config echo) and the figures of
    :func:`_figures`."""
    c = cfgmod.as_config(config)
    t0 = time.perf_counter()
    plan = plan_sweep(c)
    info = plan.info
    drawn = _figure_members(c, plan)
    s = stream.run_streamed(plan, out_dir, chunk_size=c.run.chunk_size,
                            periods_for_residual=c.run.periods_for_residual, resume=resume,
                            progress=progress, devices=devices, trace_members=drawn.values(),
                            engine=c.run.engine)
    files = []
    if distributed.is_writer():  # the other processes computed the same chunks; process 0 writes
        paths = stream.chunk_files(out_dir, s["manifest"])
        atomic_write(os.path.join(out_dir, "sweep.csv"), stream.merged_lines(paths))
        atomic_write(os.path.join(out_dir, "sweep.md"), sweep_markdown(stream.seed_means(paths), info))
        files = ["sweep.csv", "sweep.md"]
        files += [os.path.basename(f) for f in _figures(out_dir, c, plan, drawn, s["traces"])]
    summary = dict(task=dict(robot=info.robot, joints=info.n, points=info.k, image_rows=2 * info.k,
                             rank=info.rank, redundancy=info.redundancy),
                   members=len(plan.members), chunks=s["manifest"]["chunks"],
                   chunks_run=s["chunks_run"], chunks_resumed=s["chunks_skipped"],
                   compilations=s["compilations"], compile_s=s["compile_s"], run_s=s["run_s"],
                   wall_s=time.perf_counter() - t0, processes=distributed.process_count(),
                   devices=runner.device_count(devices), files=files + ["sweep.json"],
                   source=cfgmod.source_of(config if source is None else source),
                   config=cfgmod.echo(c, out_dir))
    write_json(os.path.join(out_dir, "sweep.json"), summary)
    return summary


IDEAL_DURATION = 5.0  # s, the Eq. 18 check of jdvs sweep --ideal


def ideal_check_config(c):
    """``jdvs sweep --ideal``: the config's ideal variant
    (:func:`jdvs.config.ideal_variant`) for every weight of the family over
    ``IDEAL_DURATION`` s at the config's speeds and paths, one seed; its
    image error should stay at rounding level (Eq. 18)."""
    from jdvs.optimal import WEIGHT_NAMES

    c = cfgmod.ideal_variant(c)
    return cfgmod.replace(c, "run", controllers=list(WEIGHT_NAMES), duration=IDEAL_DURATION,
                          seeds=1, transient=0.0, transient_periods=0.0)


def sweep_markdown(rows: list, info) -> str:
    """The sweep's tables from its seed-averaged rows (:func:`jdvs.tables.aggregate`):
    per trajectory, the mean image error (px, the mean over points of each
    point's Euclidean error) and the status, by controller and omega."""
    out = [f"# Sweep: {info}", ""]
    for traj in dict.fromkeys(r["trajectory"] for r in rows):
        t = Table([r for r in rows if r["trajectory"] == traj])
        out += [f"## {traj}: mean image error (px)", "", t.pivot("mean_px_error").markdown(), "",
                f"## {traj}: status", "", t.pivot("status").markdown(), ""]
    return "\n".join(out)


def _figure_members(c, plan) -> dict:
    """(trajectory, controller) -> the member drawn: the fastest omega, first seed."""
    omega, seed = max(c.run.omegas), plan.members[0].seed
    ids = {(m.trajectory, m.controller): i for i, m in enumerate(plan.members)
           if m.omega == float(omega) and m.seed == seed}
    return ids


def _figures(out_dir: str, c, plan, drawn: dict, traces: dict) -> list:
    """Per trajectory at the fastest omega (first seed): every point's image
    path for each controller with the error over time, and the arm in 3-D
    for the first controllers (PNG files)."""
    from jdvs import plots  # matplotlib is loaded on first use

    omega = max(c.run.omegas)
    made = []
    for traj in c.run.trajectories:
        runs = {name: traces[drawn[traj, name]] for name in c.run.controllers}
        title = f"{c.robot.name}, {len(c.target.points)} point(s): {traj} at omega = {omega:g} rad/s"
        made.append(plots.save(plots.weight_panels_figure(runs, title, plan.camera),
                               os.path.join(out_dir, f"image_paths_{traj}.png")))
        first = dict(list(runs.items())[:3])
        made.append(plots.save(plots.arm_figure(plan.arm.model, first, title),
                               os.path.join(out_dir, f"arm_{traj}.png")))
    return made
