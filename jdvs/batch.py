"""Config -> batch: the members of a sweep (controllers x omegas x
trajectories x seeds) as stacked pytrees, with the static settings.

:func:`build` makes one :class:`Member` row per run and stacks, along a
leading member axis, each member's controller parameters, scenario, plant
(the model, or perturbed from it by [realism]) and non-idealities; the
camera, the controller's model and the ``SimSettings`` are shared.
:mod:`jdvs.runner` runs the result.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jdvs import camera as cam
from jdvs import config as cfgmod
from jdvs import dynamics as dyn
from jdvs import law as ctl
from jdvs import realism as rl
from jdvs import optimal, robots, sim
from jdvs import trajectories as tr
from jdvs.robot import Robot, same_parameters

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
    return robots.PRESETS[c.robot.preset]()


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
    which = "image" if cr.manipulability_jacobian == "image" else tuple(cr.manipulability_rows)
    return sim.SimSettings(
        duration=run.duration, dt=run.dt, integrator=run.integrator, control=run.control,
        control_every=int(round(1.0 / (run.control_rate_hz * run.dt))),
        hold_prediction=run.hold_prediction,
        camera_every=int(round(1.0 / (cc.rate_hz * run.dt))),
        camera_latency=cc.latency_frames, image_velocity=cc.image_velocity,
        record_every=int(round(run.record_dt / run.dt)),
        dfc_every=int(round(1.0 / (cc.rate_hz * run.dt))),
        dfc_max_delay=(2 * math.pi / min(run.omegas)) if dfc_on else 0.0,
        manipulability=which if manipulability_on else None,
        quantize=c.realism.quantize, saturation=c.realism.saturation,
        # float32 resolves sigma_min / sigma_max only to ~1e-3 (optimal.task_torque)
        sigma_ratio_min=FLOAT32_SIGMA_RATIO_MIN if run.dtype == "float32" else optimal.SIGMA_RATIO_MIN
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


def check_sweep(c: cfgmod.Config) -> None:
    """ConfigError for a config that validates but that a sweep cannot run,
    before anything is built or compiled."""
    if "ibvs" in c.run.controllers:
        raise cfgmod.ConfigError("[run] controllers: 'ibvs' is a kinematic law that runs in "
                                 "jdvs chaos only; remove it for sweeps, jdvs run and jdvs reproduce")
    run = c.run
    start = run.transient + run.transient_periods * 2 * math.pi / min(run.omegas)
    if start >= run.duration:
        raise cfgmod.ConfigError(
            f"[run] transient_periods = {run.transient_periods}: the metrics would start at "
            f"{start:.3g} s at omega = {min(run.omegas)} rad/s, after the run's {run.duration} s; "
            "lengthen duration or lower transient / transient_periods")
    if c.robot.joint_limits and c.robot.preset not in robots.JOINT_LIMITS:
        raise cfgmod.ConfigError(f"[robot] joint_limits = true: the preset {c.robot.preset!r} has "
                                 "no joint limits; set joint_limits = false")


def check_manipulability_rows(c: cfgmod.Config, model: Robot, samples: int = 16) -> None:
    """ConfigError when [controller] manipulability_rows (with
    manipulability_jacobian = "robot") give det(J J^T) = 0 at every pose: rows
    that repeat, more rows than joints, or directions the arm cannot move in
    (paper_3r moves in its x-z plane: v_y, w_x, w_z are identically zero).
    Checked at ``samples`` random poses, relative to the Jacobian's scale."""
    cr = c.controller
    if cr.manipulability_jacobian != "robot":
        return
    rows = tuple(cr.manipulability_rows)
    fix = "choose rows the arm can move in independently (paper_3r: [0, 2, 4])"
    if len(set(rows)) != len(rows) or len(rows) > model.n:
        raise cfgmod.ConfigError(f"[controller] manipulability_rows = {list(rows)}: rows repeat or "
                                 f"exceed the {model.n} joints, so det(J J^T) = 0; {fix}")
    qs = np.random.default_rng(0).uniform(-np.pi, np.pi, (samples, model.n))
    J = np.asarray(jax.vmap(lambda q: dyn.jacobian(model, q, frame="world"))(jnp.asarray(qs)))
    Jr = J[:, list(rows)]
    det = np.linalg.det(Jr @ np.swapaxes(Jr, 1, 2))
    scale = (np.sum(J ** 2, axis=(1, 2)) / 6) ** len(rows)
    if np.all(np.abs(det) <= 1e-12 * scale):
        raise cfgmod.ConfigError(f"[controller] manipulability_rows = {list(rows)}: det(J J^T) is "
                                 f"zero at every pose of {c.robot.preset}; {fix}")


def joint_limits_from_config(c: cfgmod.Config, n: int):
    """(n, 2) [min, max] rad of the preset when [robot] joint_limits is on, else None."""
    if not c.robot.joint_limits:
        return None
    return np.asarray(robots.JOINT_LIMITS[c.robot.preset], dtype=np.float64)


def build(c: cfgmod.Config, trajectories: Optional[Sequence[str]] = None, first_seed: int = 0) -> Batch:
    """The sweep's members (controllers x omegas x trajectories x seeds) as
    stacked pytrees; seeds ``s0`` .. ``s0 + [run] seeds - 1`` with
    ``s0 = [run] seed + first_seed``. ``[run] dtype = "float32"``: every
    floating leaf cast to float32."""
    check_sweep(c)
    model = robot_from_config(c)
    check_manipulability_rows(c, model)
    camera = camera_from_config(c)
    n = model.n
    limits = joint_limits_from_config(c, n)
    trajs = tuple(trajectories) if trajectories is not None else c.run.trajectories
    home = jnp.asarray(c.robot.home, dtype=jnp.float64)
    members, params, scen, real, plants = [], [], [], [], []
    first_seed += c.run.seed
    for traj in trajs:
        for omega in c.run.omegas:
            path = path_from_config(c, traj, omega)
            scenario = sim.initial_scenario(model, camera, path, home, depth=c.camera.depth,
                                            offset_px=jnp.asarray(c.start.offset_px),
                                            at_rest=c.start.at_rest, joint_limits=limits,
                                            transient=c.run.transient
                                            + c.run.transient_periods * 2 * math.pi / omega)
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


def concatenate(parts: Sequence[Batch], settings: Optional[sim.SimSettings] = None) -> Batch:
    """One batch of the members of ``parts`` (same model, camera and shapes),
    with the first part's settings or ``settings``."""
    cat = lambda *x: jnp.concatenate(x)
    return parts[0]._replace(
        members=[m for p in parts for m in p.members],
        settings=parts[0].settings if settings is None else settings,
        **{k: jax.tree.map(cat, *(getattr(p, k) for p in parts))
           for k in ("plant", "params", "scenario", "realism")})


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
    return same_parameters(batch.plant, batch.model)
