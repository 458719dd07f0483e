"""Batched sweeps: controllers x omegas x trajectories x seeds as one vmapped,
once-compiled rollout, with tidy CSV and JSON written atomically.

Data flow: ``Config`` -> :func:`build` (one ``Member`` row per run, stacked
pytrees of controller parameters, scenarios, plants and non-idealities, and
the static ``SimSettings``) -> :func:`run` (chunks of ``chunk_size`` members
through one jitted ``vmap(rollout)``; the last chunk is padded so every chunk
has the same shape and the sweep compiles once) -> per-member metrics ->
:func:`aggregate` (mean over seeds with a spread column) -> :func:`write_csv`
/ :func:`write_json` (temp file + ``os.replace``: an interrupt leaves the old
file or the new one, never half of one).
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import json
import math
import os
import sys
import time
from typing import NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jdvs import camera as cam
from jdvs import config as cfgmod
from jdvs import controller as ctl
from jdvs import metrics as met
from jdvs import realism as rl
from jdvs import robots, sim
from jdvs import trajectories as tr
from jdvs.robot import Robot

PATHS = {"circle": tr.circle, "rounded_square": tr.rounded_square}
HARMONICS = 24  # every path is padded to this many harmonics so they batch
FLOAT32_SIGMA_RATIO_MIN = 1e-3  # singularity threshold in float32 mode


class Member(NamedTuple):
    """One run of a sweep: controller name, omega (rad/s), trajectory name, seed."""
    controller: str
    omega: float
    trajectory: str
    seed: int


class Batch(NamedTuple):
    """Everything a sweep runs, stacked along a leading member axis."""

    members: list
    plant: Robot
    model: Robot
    camera: cam.Camera
    params: ctl.ControllerParams
    scenario: sim.Scenario
    realism: rl.Realism
    settings: sim.SimSettings


def robot_from_config(c: cfgmod.Config) -> Robot:
    """The [robot] preset (the controller's model; the plant may be perturbed from it)."""
    return {"paper_3r": robots.paper_3r}[c.robot.preset]()


def camera_from_config(c: cfgmod.Config) -> cam.Camera:
    """The [camera] intrinsics (px) and image size, validated."""
    cc = c.camera
    return cam.Camera.create(fu=cc.fu, fv=cc.fv, u0=cc.u0, v0=cc.v0, width=cc.width, height=cc.height)


def settings_from_config(c: cfgmod.Config) -> sim.SimSettings:
    """The static SimSettings of a config: steps per control update, image, record and DFC sample from the rates (Hz) and dt (s)."""
    run, cc, cr = c.run, c.camera, c.controller
    # the static parts (DFC ring buffer, grad w) are on when any controller uses them
    tuned = "tuned" in run.controllers
    dfc_on = cr.dfc_gain > 0 or (tuned and c.tuned.dfc_gain > 0)
    manipulability_on = cr.alpha_r > 0 or (tuned and c.tuned.alpha_r > 0)
    return sim.SimSettings(
        duration=run.duration, dt=run.dt, integrator=run.integrator, control=run.control,
        control_every=int(round(1.0 / (run.control_rate_hz * run.dt))),
        camera_every=int(round(1.0 / (cc.rate_hz * run.dt))),
        camera_latency=cc.latency_frames, image_velocity=cc.image_velocity,
        record_every=int(round(run.record_dt / run.dt)),
        dfc_every=int(round(1.0 / (cc.rate_hz * run.dt))),
        dfc_max_delay=(2 * math.pi / min(run.omegas)) if dfc_on else 0.0,
        manipulability=cr.manipulability_jacobian if manipulability_on else None,
        quantize=c.realism.quantize, saturation=c.realism.saturation,
        # float32 resolves sigma_min / sigma_max only to ~1e-3 (control.task_torque)
        sigma_ratio_min=FLOAT32_SIGMA_RATIO_MIN if run.dtype == "float32" else sim.SIGMA_RATIO_MIN
    ).validate()


def controller_from_config(c: cfgmod.Config, name: str, omega: float, n: int) -> ctl.ControllerParams:
    """The named controller with the [controller] numbers; ``tuned``: the
    weight, gains and null-space numbers of [tuned] (written by jdvs tune),
    the rest of [controller]."""
    cr = c.controller
    home = cfgmod.per_joint(c.robot.home, n, "[robot] home")
    values = dict(D=cfgmod.per_joint(cr.D, n, "[controller] D"), K_P=cr.K_P, K_D=cr.K_D,
                  k_Dr=cr.k_Dr, alpha_r=cr.alpha_r, dfc_gain=cr.dfc_gain)
    if name == "tuned":
        tu = c.tuned
        m = 2  # one image point (u, v) on every path of the sweeps
        values = dict(D=cfgmod.per_joint(tu.D, n, "[tuned] D"),
                      K_P=np.asarray(cfgmod.per_joint(tu.K_P, m, "[tuned] K_P (per image row)")),
                      K_D=np.asarray(cfgmod.per_joint(tu.K_D, m, "[tuned] K_D (per image row)")),
                      k_Dr=tu.k_Dr, alpha_r=tu.alpha_r, dfc_gain=tu.dfc_gain)
    params = ctl.make_controller(
        "DM^-2" if name == "tuned" else name, n=n, k_Pr=cr.k_Pr, q_rest=home,
        manipulability_sign=cr.manipulability_sign, dfc_delay=2 * math.pi / omega,
        dfc_projected=cr.dfc_projected, dfc_position_gain=cr.dfc_position_gain, **values)
    if name == "tuned":
        params = params.replace(a=jnp.asarray(c.tuned.a, dtype=jnp.float64))
    return params


def realism_from_config(c: cfgmod.Config, n: int, seed: int) -> rl.Realism:
    """The [realism] non-idealities for n joints, with the noise key of ``seed``."""
    r = c.realism
    f = lambda v: jnp.asarray(v, dtype=jnp.float64)
    return rl.Realism(
        pixel_noise_std=f(r.pixel_noise_std),
        friction_viscous=f(cfgmod.per_joint(r.friction_viscous, n, "[realism] friction_viscous")),
        friction_coulomb=f(cfgmod.per_joint(r.friction_coulomb, n, "[realism] friction_coulomb")),
        coulomb_velocity=f(r.coulomb_velocity),
        tau_max=f(cfgmod.per_joint(r.tau_max, n, "[realism] tau_max")),
        depth_scale=f(r.depth_scale), key=jax.random.PRNGKey(seed))


def plant_from_config(c: cfgmod.Config, model: Robot, seed: int) -> Robot:
    """The plant: ``model`` itself, or perturbed by [realism] mass / com / inertia / armature errors drawn from ``seed``."""
    r = c.realism
    if r.mass_rel == r.com_abs == r.inertia_rel == r.armature_rel == 0.0:
        return model
    return rl.perturbed_robot(model, jax.random.PRNGKey(10_000 + seed), mass_rel=r.mass_rel,
                              com_abs=r.com_abs, inertia_rel=r.inertia_rel,
                              armature_rel=r.armature_rel)


def path_from_config(c: cfgmod.Config, trajectory: str, omega: float) -> tr.FourierPath:
    """The named path at omega, scaled by [run] path_scale about [run] path_centre."""
    path = PATHS[trajectory](omega, harmonics=HARMONICS)
    scale = c.run.path_scale
    return path.replace(centre=jnp.asarray(c.run.path_centre, dtype=jnp.float64),
                        cos_coef=path.cos_coef * scale, sin_coef=path.sin_coef * scale)


def stack(items):
    """One pytree with a leading axis from a list of equal-shaped pytrees."""
    return jax.tree.map(lambda *x: jnp.stack(x), *items)


def member(tree, i: int):
    """Member i of a stacked pytree (``batch.params``, ``batch.scenario``, ...):
    the inverse of :func:`stack` for one item."""
    return jax.tree.map(lambda x: x[i], tree)


def build(c: cfgmod.Config, trajectories: Optional[Sequence[str]] = None, first_seed: int = 0) -> Batch:
    """The sweep's members (controllers x omegas x trajectories x seeds) as
    stacked pytrees; seeds ``s0`` .. ``s0 + [run] seeds - 1`` with
    ``s0 = [run] seed + first_seed``. ``[run] dtype = "float32"``: every
    floating leaf cast to float32."""
    if "ibvs" in c.run.controllers:
        raise cfgmod.ConfigError("[run] controllers: 'ibvs' is a kinematic law that runs in "
                                 "jdvs chaos only; remove it for sweeps and jdvs reproduce")
    model = robot_from_config(c)
    camera = camera_from_config(c)
    n = model.n
    trajs = tuple(trajectories) if trajectories is not None else c.run.trajectories
    home = jnp.asarray(c.robot.home, dtype=jnp.float64)
    members, params, scen, real, plants = [], [], [], [], []
    first_seed += c.run.seed
    for traj in trajs:
        for omega in c.run.omegas:
            path = path_from_config(c, traj, omega)
            scenario = sim.initial_scenario(model, camera, path, home, depth=c.camera.depth,
                                            offset_px=jnp.asarray(c.start.offset_px),
                                            at_rest=c.start.at_rest, transient=c.run.transient)
            for name in c.run.controllers:
                for seed in range(first_seed, first_seed + c.run.seeds):
                    members.append(Member(name, float(omega), traj, seed))
                    params.append(controller_from_config(c, name, omega, n))
                    scen.append(scenario)
                    real.append(realism_from_config(c, n, seed))
                    plants.append(plant_from_config(c, model, seed))
    batch = Batch(members=members, plant=stack(plants), model=model, camera=camera,
                  params=stack(params), scenario=stack(scen), realism=stack(real),
                  settings=settings_from_config(c))
    return cast(batch, c.run.dtype)


def cast(batch: Batch, dtype: str) -> Batch:
    """The batch with every floating leaf in ``dtype`` (integer leaves and
    PRNG keys kept)."""
    if dtype == "float64":
        return batch
    to = lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x
    return batch._replace(**{k: jax.tree.map(to, getattr(batch, k))
                             for k in ("plant", "model", "camera", "params", "scenario", "realism")})


def plant_is_model(batch: Batch) -> bool:
    """True when every member's plant equals the controller's model (no model
    error drawn), value for value."""
    if jax.tree.structure(batch.plant) != jax.tree.structure(batch.model):
        return False  # other static data (joint types, names) or another pytree
    return all(np.shape(p)[1:] == np.shape(m)
               and np.array_equal(np.asarray(p), np.broadcast_to(np.asarray(m), np.shape(p)))
               for p, m in zip(jax.tree.leaves(batch.plant), jax.tree.leaves(batch.model)))


def rollout_settings(batch: Batch) -> sim.SimSettings:
    """The batch's settings with ``exact_model`` read from its data: set when
    the plants are the model (the loop then computes the dynamics once per
    step for both), cleared otherwise. Decided where the batch is run, so a
    batch whose plants were edited after :func:`build` is simulated as edited."""
    return dataclasses.replace(batch.settings, exact_model=plant_is_model(batch))


@functools.lru_cache(maxsize=32)
def batched_rollout(settings: sim.SimSettings, periods_for_residual: int, devices: int = 1):
    """jit(vmap(rollout + metrics)) over (plant, model, camera, params,
    scenario, realism), members on the leading axis of all but model and
    camera, and a list that grows by one per trace (each trace is one
    compilation: that is how ``run`` counts them). ``devices``: see
    :func:`over_members`. Cached: runs with the same static settings (a
    notebook calling ``jdvs.simulate`` again with other gains) reuse the
    compiled program."""
    def one(plant, model, camera, params, scenario, realism):
        out = sim.rollout(plant, model, camera, params, scenario, settings, realism)
        return out, met.compute_metrics(out, scenario.path.period, periods_for_residual)

    return over_members(one, (True, False, False, True, True, True), devices)


def over_members(fn, batched: Sequence[bool], devices: int = 1):
    """``fn`` mapped over the members (leading axis of the arguments flagged in
    ``batched``; the others are shared), jitted; and a list that grows by one
    per trace.

    ``devices`` > 1 splits the member axis over that many JAX devices with
    ``shard_map`` (every device runs the same vmapped program on its share; no
    communication): on CPU, host devices from ``jax_num_cpu_devices`` (one
    per core); on GPUs, the GPUs. One process only (the members are placed from
    host arrays). The batch must then be a multiple of ``devices``.
    """
    traces = []
    axes = tuple(0 if b else None for b in batched)

    def vmapped(*args):
        return jax.vmap(fn, in_axes=axes)(*args)

    def batched_fn(*args):
        traces.append(1)  # Python side effect: runs at trace time only
        return vmapped(*args)

    if devices == 1:
        return jax.jit(batched_fn), traces

    from jax.sharding import NamedSharding, PartitionSpec as P

    mesh = jax.make_mesh((devices,), ("members",), devices=jax.devices()[:devices])
    specs = tuple(P("members") if b else P() for b in batched)
    # check_vma=False: the rollout's scans start from constants that are not marked as
    # varying over devices; each device's program is independent, so the check adds nothing
    vmapped = jax.shard_map(vmapped, mesh=mesh, in_specs=specs, out_specs=P("members"),
                            check_vma=False)
    compiled = jax.jit(batched_fn)

    def sharded(*args):
        placed = [jax.device_put(a, NamedSharding(mesh, spec)) for a, spec in zip(args, specs)]
        return compiled(*placed)

    return sharded, traces


def device_count(requested: Optional[int] = None) -> int:
    """Devices a sweep uses: ``requested`` (checked), else all of them."""
    available = jax.device_count()
    if requested is None:
        return available
    if requested < 1 or requested > available:
        raise ValueError(f"devices = {requested}: this process has {available} JAX device(s); "
                         f"on CPU start it with --devices N (jdvs) or set jax_num_cpu_devices first")
    return requested


class SweepResult(NamedTuple):
    """What :func:`run` gives back: the members in order, their metrics and
    traces (numpy, leading axis = member), and timings.

    For analysis: ``result.table()`` (the tidy per-member or seed-averaged
    rows as a :class:`Table`: shown as a table in Jupyter, ``.to_csv(path)``,
    ``.pivot(...)``), ``result.member_trace(i)`` (one member's named traces)
    and ``result.index(controller=..., omega=...)`` (members by value)."""

    members: list
    metrics: met.Metrics        # numpy arrays, leading axis = member
    trace: Optional[sim.Trace]  # numpy, or None when not kept
    compile_s: float            # s, compilation (if any) and the first chunk
    run_s: float                # s, the whole run
    compilations: int           # programs compiled by this call (0: reused from an earlier run)

    def table(self, mean_over_seeds: bool = False, columns: Optional[Sequence[str]] = None) -> "Table":
        """Rows of :func:`member_rows` (``mean_over_seeds``: of :func:`aggregate`),
        optionally only ``columns``."""
        rows = member_rows(self)
        return Table(aggregate(rows) if mean_over_seeds else rows).select(columns)

    def member_trace(self, i: int) -> dict:
        """Member i's trace as a dict of numpy arrays (the fields of
        :class:`jdvs.sim.Trace`: t s, q rad, qd rad/s, tau N m, s / s_meas /
        s_d / e px, w, and the per-sample flags)."""
        if self.trace is None:
            raise ValueError("member_trace: this sweep ran with keep_trace=False; run it with "
                             "keep_trace=True")
        return {k: np.asarray(v[i]) for k, v in self.trace._asdict().items()}

    def index(self, **match) -> list[int]:
        """Members whose fields (controller, omega, trajectory, seed) equal ``match``."""
        bad = set(match) - set(Member._fields)
        if bad:
            raise ValueError(f"index: unknown field(s) {sorted(bad)}; use {list(Member._fields)}")
        return [i for i, m in enumerate(self.members)
                if all(getattr(m, k) == v for k, v in match.items())]


def run(batch: Batch, *, chunk_size: int = 64, periods_for_residual: int = 3,
        keep_trace: bool = True, progress: bool = True, devices: Optional[int] = None) -> SweepResult:
    """Run every member; chunks share one compiled program (padded to chunk_size,
    rounded up to a multiple of the device count). ``devices``: how many JAX
    devices share each chunk (default: all)."""
    total = len(batch.members)
    n_dev = min(device_count(devices), total)  # never pad a small batch up to many devices
    chunk = max(1, min(chunk_size, total))
    chunk = -(-chunk // n_dev) * n_dev
    fn, traces = batched_rollout(rollout_settings(batch), periods_for_residual, n_dev)
    traced_before = len(traces)
    stacked = (batch.plant, batch.params, batch.scenario, batch.realism)
    outs, mets = [], []
    t_start = time.perf_counter()
    compile_s = 0.0
    n_chunks = -(-total // chunk)
    for k in range(n_chunks):
        lo, hi = k * chunk, min(total, (k + 1) * chunk)
        idx = np.concatenate([np.arange(lo, hi), np.full(chunk - (hi - lo), hi - 1)])
        args = jax.tree.map(lambda x: x[idx], stacked)
        if progress:  # a chunk is one long call: say what it is doing before it starts
            what = "compiling and running" if k == 0 else "running"
            print(f"\r  sweep: {what} chunk {k + 1}/{n_chunks} ({hi - lo} members) ...",
                  end="", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        out, m = fn(args[0], batch.model, batch.camera, args[1], args[2], args[3])
        jax.block_until_ready(m)
        if k == 0:
            compile_s = time.perf_counter() - t0  # includes the first chunk's run
        keep = hi - lo
        mets.append(jax.tree.map(lambda x: np.asarray(x)[:keep], m))
        if keep_trace:
            outs.append(jax.tree.map(lambda x: np.asarray(x)[:keep], out.trace))
        if progress:
            done = hi
            el = time.perf_counter() - t_start
            print(f"\r  sweep: chunk {k + 1}/{n_chunks}, {done}/{total} members, {el:.0f} s" + " " * 12,
                  end="" if k + 1 < n_chunks else "\n", file=sys.stderr, flush=True)
    cat = lambda parts: jax.tree.map(lambda *x: np.concatenate(x), *parts)
    return SweepResult(members=batch.members, metrics=cat(mets),
                       trace=cat(outs) if keep_trace else None, compile_s=compile_s,
                       run_s=time.perf_counter() - t_start,
                       compilations=len(traces) - traced_before)


# ---------------------------------------------------------------------------
# Tables.

def member_rows(result: SweepResult) -> list[dict]:
    """One tidy row per member (seed not aggregated)."""
    m = result.metrics
    rows = []
    for i, mem in enumerate(result.members):
        row = dict(controller=mem.controller, omega=mem.omega, trajectory=mem.trajectory,
                   seed=mem.seed, mean_px_error=float(m.mean_px_error[i]),
                   rms_px_error=float(m.rms_px_error[i]), max_px_error=float(m.max_px_error[i]))
        for j, v in enumerate(m.rms_torque[i]):
            row[f"rms_torque_{j + 1}"] = float(v)
        for j, v in enumerate(m.peak_torque[i]):
            row[f"peak_torque_{j + 1}"] = float(v)
        res = float(m.periodicity_residual[i])
        row["periodicity_residual"] = None if np.isnan(res) else res  # run shorter than a period
        row["status"] = met.status_name(m.status[i])
        row["diverged_at"] = float(m.diverged_at[i])
        rows.append(row)
    return rows


def aggregate(rows: list[dict]) -> list[dict]:
    """Mean over seeds of every number, with ``mean_px_error_std`` (spread over
    seeds, 0 for one seed) and ``seeds``; the worst status wins."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["controller"], r["omega"], r["trajectory"]), []).append(r)
    out = []
    for (name, omega, traj), rs in groups.items():
        agg = dict(controller=name, omega=omega, trajectory=traj, seeds=len(rs))
        for key in rs[0]:
            if key in ("controller", "omega", "trajectory", "seed", "status"):
                continue
            if any(r[key] is None for r in rs):
                agg[key] = None
                continue
            vals = np.asarray([r[key] for r in rs], dtype=np.float64)
            agg[key] = float(np.mean(vals))
            if key == "mean_px_error":
                agg["mean_px_error_std"] = float(np.std(vals))
        agg["status"] = max((r["status"] for r in rs), key=met.STATUSES.index)
        out.append(agg)
    return out


class Table:
    """Rows of named values (one dict per row) with a table view: printed as
    aligned markdown, shown as a table in Jupyter, exported by :meth:`to_csv`."""

    def __init__(self, rows: list[dict]):
        if not rows:
            raise ValueError("Table: no rows (did the sweep have members?)")
        # every key of every row, in first-seen order; a row without a key shows it empty (None)
        self.columns = list(dict.fromkeys(k for r in rows for k in r))
        self.rows = [{c: r.get(c) for c in self.columns} for r in rows]

    def select(self, columns: Optional[Sequence[str]] = None) -> "Table":
        """Only ``columns`` (a name or a list, in that order); None: all."""
        if columns is None:
            return self
        columns = self._known([columns] if isinstance(columns, str) else list(columns))
        return Table([{c: r[c] for c in columns} for r in self.rows])

    def _known(self, columns: list) -> list:
        bad = [c for c in columns if c not in self.columns]
        if bad:
            raise ValueError(f"Table: unknown column(s) {bad}; columns are {self.columns}")
        return columns

    def pivot(self, value: str = "mean_px_error", index: str = "controller",
              columns: str = "omega") -> "Table":
        """One row per ``index`` value, one column per ``columns`` value,
        cells ``value`` (the paper's table layout; a repeated cell raises)."""
        self._known([value, index, columns])
        out: dict = {}
        heads: list = []
        for r in self.rows:
            row = out.setdefault(r[index], {index: r[index]})
            head = f"{value} @ {columns}={r[columns]}"
            if head in row:
                raise ValueError(f"pivot: two rows for {index} = {r[index]!r}, {columns} = "
                                 f"{r[columns]!r}; use table(mean_over_seeds=True) or select first")
            row[head] = r[value]
            if head not in heads:
                heads.append(head)
        return Table([{index: k, **{h: row.get(h) for h in heads}} for k, row in out.items()])

    def markdown(self, digits: int = 4) -> str:
        """Aligned markdown, floats to ``digits`` significant digits, None empty."""
        cell = lambda v: "" if v is None else f"{v:.{digits}g}" if isinstance(v, float) else str(v)
        body = [[cell(r[c]) for c in self.columns] for r in self.rows]
        width = [max(len(c), *(len(b[j]) for b in body)) for j, c in enumerate(self.columns)]
        line = lambda cells: "| " + " | ".join(x.ljust(w) for x, w in zip(cells, width)) + " |"
        return "\n".join([line(self.columns), line(["-" * w for w in width])] + [line(b) for b in body])

    def to_csv(self, path: str) -> str:
        """Write the rows with :func:`write_csv` (atomic, exact floats); returns path."""
        write_csv(path, self.rows)
        return path

    def __len__(self) -> int:
        """Number of rows."""
        return len(self.rows)

    def __str__(self) -> str:
        return self.markdown()

    __repr__ = __str__

    def _repr_markdown_(self) -> str:
        return self.markdown()


def run_config(config, *, trajectories: Optional[Sequence[str]] = None, keep_trace: bool = True,
               progress: bool = False, devices: Optional[int] = None) -> SweepResult:
    """Build and run the sweep of a config (a :class:`jdvs.config.Config`, a
    TOML path or a dict), with its [run] chunk_size and periods_for_residual."""
    c = cfgmod.as_config(config)
    return run(build(c, trajectories), chunk_size=c.run.chunk_size,
               periods_for_residual=c.run.periods_for_residual, keep_trace=keep_trace,
               progress=progress, devices=devices)


def atomic_write(path: str, data) -> None:
    """Write text (str, UTF-8) or bytes to ``path`` through a temporary file in
    the same folder and ``os.replace``: a reader or an interrupt sees the old
    file or the new one, never part of one. Folders are made."""
    os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    binary = isinstance(data, bytes)
    with open(tmp, "wb" if binary else "w", **({} if binary else dict(encoding="utf-8", newline=""))) as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def write_csv(path: str, rows: list[dict]) -> None:
    """Rows as CSV, atomically: floats by repr (exact round trip with read_csv), booleans 0 / 1, None empty."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0].keys()), lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: ("" if v is None else int(v) if isinstance(v, (bool, np.bool_))
                             else repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    atomic_write(path, buf.getvalue())


def read_csv(path: str) -> list[dict]:
    """Rows back with numbers as floats (the writer uses repr: exact round trip;
    an empty cell is None)."""
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    text = ("controller", "trajectory", "status")
    def value(k, v):
        if k in text:
            return v
        if v == "":
            return None
        return int(v) if k in ("seed", "seeds") else float(v)
    return [{k: value(k, v) for k, v in r.items()} for r in rows]


def write_json(path: str, obj) -> None:
    """Standard JSON: +-inf (a member that never diverged, a torque without
    limit) become the strings "inf" / "-inf"; NaN is refused."""
    atomic_write(path, json.dumps(_inf_as_text(obj), indent=2, allow_nan=False,
                                  default=_json_default) + "\n")


def _inf_as_text(obj):
    if isinstance(obj, dict):
        return {k: _inf_as_text(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_inf_as_text(v) for v in obj]
    if isinstance(obj, (float, np.floating)) and math.isinf(obj):
        return "inf" if obj > 0 else "-inf"
    return obj


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
