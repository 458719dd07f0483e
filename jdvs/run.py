"""One configured run (``jdvs run``): a config and a choice of controller,
speed, path and seed -> the named time-series trace, its metrics and figures.

It is a one-member sweep (:func:`jdvs.sweep.build` + :func:`jdvs.sweep.run`),
so a run here and the same member of ``jdvs reproduce`` are the same
computation. Data flow: config -> :func:`simulate` -> :class:`RunResult`
(``.trace``: :class:`jdvs.sim.Trace` of numpy arrays; ``.metrics``: the tidy
row; ``.to_csv``, ``.figures()``) -> :func:`run_job` (files in a folder).
"""

from __future__ import annotations

import os
import time
from typing import NamedTuple, Optional

import jax
import numpy as np

from jdvs import config as cfgmod
from jdvs import batch as bt
from jdvs import dynamics, runner, sim, tables
from jdvs.files import write_csv, write_json
from jdvs.camera import Camera
from jdvs.robot import Robot


class RunResult(NamedTuple):
    """One simulated member.

    member: (controller, omega rad/s, trajectory, seed). trace: the recorded
    samples, every ``[run] record_dt`` s (fields and units: :class:`jdvs.sim.Trace`;
    numpy, time on axis 0). metrics: mean / RMS / max image error (px), RMS
    and peak torque per joint (N m), periodicity residual (rad), status
    (``ok``, ``singular``, or the first failure: ``joint_limit``,
    ``out_of_view``, ``diverged``) and ``failure_time`` (s). config: the Config that ran (one member)."""

    member: bt.Member
    trace: sim.Trace
    metrics: dict
    config: cfgmod.Config
    camera: Camera    # the camera the run used (image size for the figures)
    model: Robot      # the controller's robot model (gravity torque in the figures)

    def columns(self) -> dict:
        """The trace as named 1-D columns: t, q1.., qd1.., tau1.., u1 v1 ..
        (true features), u_meas1 .., u_d1 .., e_u1 .., w, singular,
        out_of_view, failure (0: none; else the STATUSES index of the first failure)."""
        tr = self.trace
        cols = {"t": tr.t}
        for name in ("q", "qd", "tau"):
            for j in range(tr.q.shape[1]):
                cols[f"{name}{j + 1}"] = getattr(tr, name)[:, j]
        for name, prefix in (("s", ""), ("s_meas", "_meas"), ("s_d", "_d"), ("e", "e_")):
            for k in range(tr.s.shape[1] // 2):
                for c, axis in enumerate("uv"):
                    key = f"e_{axis}{k + 1}" if name == "e" else f"{axis}{prefix}{k + 1}"
                    cols[key] = getattr(tr, name)[:, 2 * k + c]
        cols.update(w=tr.w, singular=tr.singular, out_of_view=tr.out_of_view, failure=tr.failure)
        return cols

    def to_csv(self, path: str) -> str:
        """The trace as CSV (one row per sample, :meth:`columns` as header;
        exact floats, flags as 0 / 1), written atomically; returns path."""
        cols = self.columns()
        write_csv(path, [dict(zip(cols, vals)) for vals in
                               zip(*(np.asarray(v).tolist() for v in cols.values()))])
        return path

    def figures(self) -> dict:
        """Figures by file name: image path, image error, joint motion, torques
        (with the gravity torque G(q) of the model along the run, dotted)."""
        from jdvs import plots  # matplotlib is loaded on first use

        m = self.member
        label = f"{m.controller}, seed {m.seed}"
        title = f"{m.controller} on {m.trajectory} at omega = {m.omega:g} rad/s"
        tr = self.trace._asdict()
        return {
            "image_path.png": plots.image_paths_figure({m.omega: {label: tr}}, title, self.camera),
            "image_error.png": plots.image_error_figure({m.omega: {label: tr}}, title),
            "joint_motion.png": plots.joint_motion_figure({label: tr}, title),
            "torques.png": plots.torques_figure({label: tr}, title, gravity={label: np.asarray(
                jax.vmap(lambda q: dynamics.gravity_forces(self.model, q))(tr["q"]))}),
        }

    def animation(self, frames: int = 120, fps: int = 10):
        """The arm (left, the model's kinematics) and the camera's image (right)
        side by side, at most ``frames`` frames at ``fps`` per second: a
        matplotlib FuncAnimation (:func:`jdvs.plots.arm_and_image_animation`;
        write it with :func:`jdvs.plots.save_animation`)."""
        from jdvs import plots

        m = self.member
        title = (f"{m.controller} on {m.trajectory} at omega = {m.omega:g} rad/s: the arm moves "
                 "the camera (left)\nso that the feature it sees (right) follows the desired path")
        return plots.arm_and_image_animation(self.model, self.camera, self.trace._asdict(), title,
                                             frames=frames, fps=fps)


def one_member(config, *, controller: Optional[str] = None, omega: Optional[float] = None,
               trajectory: Optional[str] = None, seed: Optional[int] = None,
               duration: Optional[float] = None) -> cfgmod.Config:
    """The config narrowed to one member; each choice defaults to the first
    of its [run] list (seed: [run] seed); ``duration`` s overrides [run] duration."""
    c = cfgmod.as_config(config)
    r = c.run
    changes = dict(controllers=(controller or r.controllers[0],),
                   omegas=(float(omega if omega is not None else r.omegas[0]),),
                   trajectories=(trajectory or r.trajectories[0],), seeds=1,
                   seed=r.seed if seed is None else int(seed))
    if duration is not None:
        changes["duration"] = float(duration)
    return cfgmod.replace(c, "run", **changes)


def simulate(config, *, controller: Optional[str] = None, omega: Optional[float] = None,
             trajectory: Optional[str] = None, seed: Optional[int] = None,
             duration: Optional[float] = None) -> RunResult:
    """Simulate one member of ``config`` (a Config, TOML path or dict) and
    return its named trace and metrics. Choices default as in :func:`one_member`.

    Example::

        r = jdvs.simulate("configs/paper.toml", controller="DM^-2", omega=1.0, duration=20.0)
        r.metrics["mean_px_error"], r.trace.q.shape   # px, (T, n) rad
    """
    c = one_member(config, controller=controller, omega=omega, trajectory=trajectory, seed=seed,
                   duration=duration)
    batch = bt.build(c)
    result = runner.run(batch, chunk_size=1, periods_for_residual=c.run.periods_for_residual,
                       progress=False, engine=c.run.engine)
    row = tables.member_rows(result)[0]
    trace = sim.Trace(**result.member_trace(0))
    return RunResult(member=result.members[0], trace=trace, metrics=row, config=c,
                     camera=batch.camera, model=batch.model)


def run_job(config, out_dir: str, animate: bool = False) -> dict:
    """``jdvs run``: the first member of ``config`` (narrow it with
    :func:`one_member`) into ``out_dir``: trace.csv, summary.json (member,
    metrics, config echo, wall time) and the four figures; with ``animate``
    also animation.gif (:meth:`RunResult.animation`)."""
    from jdvs import plots

    t0 = time.perf_counter()
    r = simulate(config)
    files = [r.to_csv(os.path.join(out_dir, "trace.csv"))]
    files += [plots.save(fig, os.path.join(out_dir, name)) for name, fig in r.figures().items()]
    if animate:
        files.append(plots.save_animation(r.animation(), os.path.join(out_dir, "animation.gif")))
    summary = dict(member=r.member._asdict(), metrics=r.metrics, wall_s=time.perf_counter() - t0,
                   files=[os.path.basename(f) for f in files], config=cfgmod.echo(r.config, out_dir))
    write_json(os.path.join(out_dir, "summary.json"), summary)
    return summary
