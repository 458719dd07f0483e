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
import warnings
from typing import NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jdvs import camera as cam
from jdvs import config as cfgmod
from jdvs import dynamics as dyn
from jdvs import law as ctl
from jdvs import realism as rl
from jdvs import optimal, robots, sim, urdf
from jdvs import trajectories as tr
from jdvs import transforms as tf
from jdvs import image_jacobian as ij
from jdvs.errors import InputError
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


class Arm(NamedTuple):
    """The [robot] of a config, resolved: the controller's model (the plant
    may be perturbed from it), the start pose (n,) rad, the joint limits
    ((n, 2) [min, max] rad, None: not applied) and the torque limits (n,) N m."""
    model: Robot
    home: np.ndarray
    joint_limits: Optional[np.ndarray]
    tau_max: np.ndarray


def robot_from_config(c: cfgmod.Config) -> Robot:
    """The [robot] preset or URDF chain with its camera mount and armature (the
    controller's model; the plant may be perturbed from it)."""
    return arm_from_config(c).model


def arm_from_config(c: cfgmod.Config) -> Arm:
    """The [robot] preset (jdvs.robots.PRESETS) or URDF arm; ``camera_xyz`` /
    ``camera_rpy`` place the camera in the tip link's frame, ``armature``
    replaces the robot's own; ``home``, the joint limits and [realism]
    tau_max default to the preset's or the URDF's. ConfigError naming the key
    for a bad file, link or length."""
    rb = c.robot
    if rb.urdf:
        try:
            path = cfgmod.urdf_file(rb.urdf)
            model = Robot.from_urdf(path, tip_link=rb.tip_link, base_link=rb.base_link or None)
            lim = urdf.chain_limits(path, tip_link=rb.tip_link, base_link=rb.base_link or None)
        except (InputError, OSError) as exc:
            raise cfgmod.ConfigError(f"[robot] urdf = {rb.urdf!r}: {exc}") from None
        home = rb.home or (0.0,) * model.n
        limits = np.stack([lim["lower"], lim["upper"]], axis=1)
        tau = tuple(lim["effort"])
    else:
        preset = robots.PRESETS[rb.preset or "paper_3r"]
        model = preset.build()
        home, tau = rb.home or preset.home, preset.tau_max or (math.inf,)
        limits = None if preset.joint_limits is None else np.asarray(preset.joint_limits)
    n = model.n
    if rb.camera_xyz or rb.camera_rpy:
        mount = tf.np_trans(*(rb.camera_xyz or (0.0, 0.0, 0.0)))
        mount[:3, :3] = tf.np_rpy(*(rb.camera_rpy or (0.0, 0.0, 0.0)))
        model = model.replace(tool=model.tool @ jnp.asarray(mount))
    if rb.armature:
        model = model.replace(armature=jnp.asarray(
            cfgmod.per_joint(rb.armature, n, "[robot] armature"), dtype=jnp.float64))
    if len(home) != n:
        raise cfgmod.ConfigError(f"[robot] home: {rb.name} has {n} joints, got {len(home)} values")
    if rb.joint_limits and (limits is None or not np.any(np.isfinite(limits))):
        # a continuous joint among limited ones keeps +-inf: only that joint is free
        raise cfgmod.ConfigError(f"[robot] joint_limits = true: {rb.name} has no joint limits; "
                                 "set joint_limits = false")
    for j in rb.continuous_joints:
        if j > n:
            raise cfgmod.ConfigError(f"[robot] continuous_joints: joint {j} of {rb.name}, which has "
                                     f"{n} joints; give numbers 1 .. {n}")
    if rb.continuous_joints and limits is not None:
        limits = np.array(limits, dtype=np.float64)
        limits[[j - 1 for j in rb.continuous_joints]] = (-math.inf, math.inf)
    tau_max = cfgmod.per_joint(c.realism.tau_max or tau, n, "[realism] tau_max")
    return Arm(model=model, home=np.asarray(home, dtype=np.float64),
               joint_limits=limits if rb.joint_limits else None,
               tau_max=np.asarray(tau_max, dtype=np.float64))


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
        sigma_ratio_min=FLOAT32_SIGMA_RATIO_MIN if run.dtype == "float32" else optimal.SIGMA_RATIO_MIN,
        weight_factor=run.weight_factor).validate()


def image_gains(values: tuple, m: int, key: str) -> np.ndarray:
    """An image gain: one value for every image row or exactly m = 2k."""
    each = f"one per image row: 2 per point, {m // 2} points"
    return np.asarray(cfgmod.per_joint(values, m, key, each), dtype=np.float64)


def controller_from_config(c: cfgmod.Config, name: str, omega: float, n: int,
                           home=None) -> ctl.ControllerParams:
    """The named controller with the [controller] numbers; ``tuned``: the
    weight, gains and null-space numbers of [tuned] (written by jdvs tune),
    the rest of [controller]. The task has m = 2k image rows ([target]
    points); ``home`` (n,) rad, the posture term's rest pose, defaults to
    [robot] home."""
    cr = c.controller
    m = 2 * len(c.target.points)
    home = arm_from_config(c).home if home is None else home
    values = dict(D=cfgmod.per_joint(cr.D, n, "[controller] D"),
                  K_P=image_gains(cr.K_P, m, "[controller] K_P"),
                  K_D=image_gains(cr.K_D, m, "[controller] K_D"),
                  k_Dr=cr.k_Dr, k_Pr=cr.k_Pr, alpha_r=cr.alpha_r, dfc_gain=cr.dfc_gain)
    if name == "tuned":
        tu = c.tuned
        values = dict(D=cfgmod.per_joint(tu.D, n, "[tuned] D"),
                      K_P=image_gains(tu.K_P, m, "[tuned] K_P"),
                      K_D=image_gains(tu.K_D, m, "[tuned] K_D"),
                      k_Dr=tu.k_Dr, k_Pr=tu.k_Pr, alpha_r=tu.alpha_r, dfc_gain=tu.dfc_gain)
    params = ctl.make_controller(
        "DM^-2" if name == "tuned" else name, n=n, m=m, q_rest=home,
        manipulability_sign=cr.manipulability_sign, dfc_delay=2 * math.pi / omega,
        dfc_projected=cr.dfc_projected, dfc_position_gain=cr.dfc_position_gain, **values)
    if name == "tuned":
        params = params.replace(a=jnp.asarray(c.tuned.a, dtype=jnp.float64))
    return params


def realism_from_config(c: cfgmod.Config, n: int, seed: int, tau_max=None) -> rl.Realism:
    """The [realism] non-idealities for n joints, with the noise key of
    ``seed``; ``tau_max`` (n,) N m: the arm's limits (:func:`arm_from_config`),
    default [realism] tau_max or none."""
    r = c.realism
    f = lambda v: jnp.asarray(v, dtype=jnp.float64)
    if tau_max is None:
        tau_max = cfgmod.per_joint(r.tau_max or (math.inf,), n, "[realism] tau_max")
    return rl.Realism(
        pixel_noise_std=f(r.pixel_noise_std),
        friction_viscous=f(cfgmod.per_joint(r.friction_viscous, n, "[realism] friction_viscous")),
        friction_coulomb=f(cfgmod.per_joint(r.friction_coulomb, n, "[realism] friction_coulomb")),
        coulomb_velocity=f(r.coulomb_velocity),
        tau_max=f(tau_max),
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
    """The desired path of every [target] point (m = 2k): the named path at
    omega, scaled by [run] path_scale about [run] path_centre, moves the
    first point, and each point keeps its image offset from it (rolled by
    [target] roll_amplitude): :func:`pattern_path`."""
    path = PATHS[trajectory](omega, harmonics=HARMONICS)
    scale = c.run.path_scale
    path = path.replace(centre=jnp.asarray(c.run.path_centre, dtype=jnp.float64),
                        cos_coef=path.cos_coef * scale, sin_coef=path.sin_coef * scale)
    if len(c.target.points) == 1 and c.target.roll_amplitude == 0.0:
        return path  # the paper's task, as it always was
    offsets, _ = pattern_offsets(c, camera_from_config(c), np.asarray(tr.desired(path, 0.0)[0]))
    return pattern_path(path, offsets, c.target.roll_amplitude,
                        (c.camera.fu, c.camera.fv))


def pattern_offsets(c: cfgmod.Config, camera: cam.Camera, p0) -> tuple[np.ndarray, np.ndarray]:
    """(d (k, 2) px, Z (k,) m): each [target] point's image offset from the
    first point and its depth, when the first point is seen at p0 (2,) px at
    [camera] depth and the target's x, y, z are the camera's axes (the target
    plane faces the camera). ConfigError naming a point behind the camera."""
    pts = np.asarray(c.target.points, dtype=np.float64)
    fu, fv, u0, v0 = (float(camera.fu), float(camera.fv), float(camera.u0), float(camera.v0))
    depth = c.camera.depth
    P0 = depth * np.array([(p0[0] - u0) / fu, (p0[1] - v0) / fv, 1.0])
    P = P0 + pts - pts[0]
    for i, Z in enumerate(P[:, 2]):
        if Z <= 1e-6:
            raise cfgmod.ConfigError(f"[target] points[{i}] = {list(pts[i])}: {Z:.3g} m from the "
                                     f"camera at [camera] depth = {depth} m, behind it; the "
                                     "target's z points away from the camera")
    uv = np.stack([fu * P[:, 0] / P[:, 2] + u0, fv * P[:, 1] / P[:, 2] + v0], axis=1)
    return uv - uv[0], P[:, 2]


def pattern_path(path: tr.FourierPath, offsets, roll_amplitude: float, focal) -> tr.FourierPath:
    """The k-point path s_d,i(t) = p(t) + F R(theta(t)) F^-1 d_i (px), with
    p(t) the reference point's path (2,), d_i (k, 2) the offsets, F =
    diag(fu, fv) and theta(t) = roll_amplitude sin(phi), phi = omega t + phase
    the path's phase: the pattern turns about its first point in normalised
    image coordinates (with fu != fv a turn in pixels is no camera motion).

    R(theta) d = cos(theta) d + sin(theta) J d (J: a quarter turn), and by
    Jacobi-Anger cos(A sin phi) = J_0(A) + 2 sum_{h even} J_h(A) cos(h phi),
    sin(A sin phi) = 2 sum_{h odd} J_h(A) sin(h phi): the path stays a
    Fourier series in phi with the path's harmonics. The Bessel coefficients
    are computed by an FFT of 256 samples (aliasing ~ J_232(A): none).
    """
    d = np.asarray(offsets, dtype=np.float64)
    F = np.asarray(focal, dtype=np.float64)
    Jd = np.stack([-d[:, 1] / F[1], d[:, 0] / F[0]], axis=1) * F  # F J F^-1 d
    H = path.cos_coef.shape[0]
    phi = 2 * np.pi * np.arange(256) / 256
    cos_h = np.fft.rfft(np.cos(roll_amplitude * np.sin(phi))).real / 128  # 2 J_h(A), J_0 doubled
    sin_h = -np.fft.rfft(np.sin(roll_amplitude * np.sin(phi))).imag / 128
    if roll_amplitude == 0.0:  # exact: no rounding from the transform
        cos_h, sin_h = np.zeros_like(cos_h), np.zeros_like(sin_h)
        cos_h[0] = 2.0
    k = d.shape[0]
    centre = np.tile(np.asarray(path.centre), k) + (0.5 * cos_h[0] * d).reshape(-1)
    cos_coef = np.tile(np.asarray(path.cos_coef), (1, k)) + (cos_h[1:H + 1, None, None] * d).reshape(H, -1)
    sin_coef = np.tile(np.asarray(path.sin_coef), (1, k)) + (sin_h[1:H + 1, None, None] * Jd).reshape(H, -1)
    f = lambda x: jnp.asarray(x, dtype=jnp.float64)
    return path.replace(centre=f(centre), cos_coef=f(cos_coef), sin_coef=f(sin_coef))


def scenario_from_config(c: cfgmod.Config, arm: Arm, camera: cam.Camera, trajectory: str,
                         omega: float) -> sim.Scenario:
    """Where a member starts and what it tracks: at [robot] home, with every
    [target] point seen at its desired position plus [start] offset_px (2
    values: every point, or 2k), at its depth."""
    path = path_from_config(c, trajectory, omega)
    k = len(c.target.points)
    _, Z = pattern_offsets(c, camera, np.asarray(tr.desired(path, 0.0)[0][:2]))
    offset = np.asarray(c.start.offset_px, dtype=np.float64)
    if offset.size not in (2, 2 * k):
        raise cfgmod.ConfigError(f"[start] offset_px: expected 2 values (every point) or {2 * k} "
                                 f"(one pair per [target] point), got {offset.size}")
    try:
        return sim.initial_scenario(
            arm.model, camera, path, jnp.asarray(arm.home), depth=jnp.asarray(Z),
            offset_px=jnp.asarray(np.resize(offset, 2 * k)), at_rest=c.start.at_rest,
            joint_limits=arm.joint_limits,
            transient=c.run.transient + c.run.transient_periods * 2 * math.pi / omega)
    except ValueError as exc:  # home outside the joint limits
        raise cfgmod.ConfigError(f"[robot] home: {exc}") from None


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


# The checks' batched evaluations, one compiled program each: run op by op
# (vmap without jit), they were ~100 small programs and 4.4 s of a build.
_world_jacobians = jax.jit(jax.vmap(lambda robot, q: dyn.jacobian(robot, q, frame="world"),
                                    in_axes=(None, 0)))
_desired_values = jax.jit(jax.vmap(lambda path, t: tr.desired(path, t)[0], in_axes=(None, 0)))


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
    J = np.asarray(_world_jacobians(model, jnp.asarray(qs)))
    Jr = J[:, list(rows)]
    det = np.linalg.det(Jr @ np.swapaxes(Jr, 1, 2))
    scale = (np.sum(J ** 2, axis=(1, 2)) / 6) ** len(rows)
    if np.all(np.abs(det) <= 1e-12 * scale):
        raise cfgmod.ConfigError(f"[controller] manipulability_rows = {list(rows)}: det(J J^T) is "
                                 f"zero at every pose of {c.robot.name}; {fix}")


class TaskInfo(NamedTuple):
    """The image task at home: n joints, k points, rank of L_J (2k when the
    features are independent) and the redundancy n - rank."""
    robot: str
    n: int
    k: int
    rank: int

    @property
    def redundancy(self) -> int:
        """Joint-space directions the image task leaves free."""
        return self.n - self.rank

    def __str__(self) -> str:
        return (f"{self.robot}: {self.n} joints, {self.k} point(s) ({2 * self.k} image rows), "
                f"redundancy {self.redundancy}")


class NoRedundancyWarning(UserWarning):
    """The image task uses every joint: no null space for damping, manipulability or DFC."""


def check_task(c: cfgmod.Config, arm: Arm, camera: cam.Camera, trajectories=None) -> TaskInfo:
    """The per-robot checks, before anything is compiled (ConfigError naming
    the key): the image task has full rank 2k at home (independent
    features), every point's desired path stays in the image on every
    trajectory, and the per-joint and per-row lists fit n and k. A task with
    no redundancy is a :class:`NoRedundancyWarning`."""
    n, k = arm.model.n, len(c.target.points)
    scen = scenario_from_config(c, arm, camera, (trajectories or c.run.trajectories)[0],
                                min(c.run.omegas))
    L = np.asarray(ij.image_jacobian(arm.model, camera, scen.q0, scen.targets))
    sv = np.linalg.svd(L, compute_uv=False)
    rank = int(np.sum(sv > 1e-9 * sv[0])) if sv[0] > 0 else 0
    if rank < 2 * k:
        raise cfgmod.ConfigError(
            f"[target] points: the image Jacobian at [robot] home has rank {rank} < {2 * k} (2 per "
            f"point): the features are dependent for {arm.model.n} joints; use fewer or other "
            "points, or another home pose")
    for traj in (trajectories or c.run.trajectories):
        check_in_view(c, camera, traj)
    # the per-joint and per-row lists, as the members will read them
    controller_from_config(c, c.run.controllers[0] if c.run.controllers[0] != "ibvs" else "M^-2",
                           min(c.run.omegas), n, arm.home)
    realism_from_config(c, n, 0, arm.tau_max)
    info = TaskInfo(c.robot.name, n, k, rank)
    if info.redundancy == 0:
        warnings.warn(f"{info}: the image task uses every joint, so the null-space terms "
                      "(k_Dr, alpha_r, DFC projected) have nothing to act on",
                      NoRedundancyWarning, stacklevel=2)
    return info


def check_in_view(c: cfgmod.Config, camera: cam.Camera, trajectory: str, samples: int = 720) -> None:
    """ConfigError naming the [target] point whose desired path leaves the image."""
    path = path_from_config(c, trajectory, 1.0)  # the shape does not depend on omega
    t = np.linspace(0.0, 2 * np.pi, samples, endpoint=False)
    s = np.asarray(_desired_values(path, jnp.asarray(t))).reshape(samples, -1, 2)
    W, H = float(camera.width), float(camera.height)
    for i in range(s.shape[1]):
        u, v = s[:, i, 0], s[:, i, 1]
        bad = (u < 0) | (u > W) | (v < 0) | (v > H)
        if np.any(bad):
            j = int(np.argmax(bad))
            raise cfgmod.ConfigError(
                f"[target] points[{i}]: its desired path on {trajectory} leaves the {W:g} x {H:g} px "
                f"image (u, v = {u[j]:.0f}, {v[j]:.0f} px); move the point, or lower [run] "
                "path_scale / move path_centre")


class Plan(NamedTuple):
    """A checked sweep before its inputs are built: the members in order
    (trajectory, omega, controller, seed; the seed varies fastest) and what
    they share. :func:`build_members` builds any subset of them, so that a
    large sweep builds one chunk at a time and each process only its own rows."""

    config: cfgmod.Config
    arm: Arm
    camera: cam.Camera
    members: list
    settings: sim.SimSettings
    info: "TaskInfo"


def plan(c: cfgmod.Config, trajectories: Optional[Sequence[str]] = None, first_seed: int = 0) -> Plan:
    """The sweep's members (controllers x omegas x trajectories x seeds), every
    check made once; seeds ``s0`` .. ``s0 + [run] seeds - 1`` with
    ``s0 = [run] seed + first_seed``."""
    check_sweep(c)
    arm = arm_from_config(c)
    check_manipulability_rows(c, arm.model)
    camera = camera_from_config(c)
    trajs = tuple(trajectories) if trajectories is not None else c.run.trajectories
    info = check_task(c, arm, camera, trajs)
    first_seed += c.run.seed
    members = [Member(name, float(omega), traj, seed) for traj in trajs for omega in c.run.omegas
               for name in c.run.controllers for seed in range(first_seed, first_seed + c.run.seeds)]
    weights = stack([controller_from_config(c, name, c.run.omegas[0], arm.model.n, arm.home)
                     for name in c.run.controllers])
    try:
        optimal.check_factor_method(c.run.weight_factor, weights.a, weights.D)
    except ValueError as exc:  # "member i" there is the i-th of [run] controllers
        raise cfgmod.ConfigError(f"[run] {exc}") from None
    return Plan(c, arm, camera, members, settings_from_config(c), info)


def build_members(p: Plan, ids: Sequence[int]) -> Batch:
    """The members ``ids`` of a plan as a :class:`Batch`. Each distinct
    controller (name, omega), scenario (trajectory, omega), plant and
    realism (seed) is made once and gathered; ``[run] dtype = "float32"``:
    every floating leaf cast to float32."""
    c, arm, n = p.config, p.arm, p.arm.model.n
    chosen = [p.members[i] for i in ids]
    made = {"params": {}, "scenario": {}, "realism": {}, "plant": {}}
    makers = {
        "params": (lambda m: (m.controller, m.omega),
                   lambda key: controller_from_config(c, key[0], key[1], n, arm.home)),
        "scenario": (lambda m: (m.trajectory, m.omega),
                     lambda key: scenario_from_config(c, arm, p.camera, key[0], key[1])),
        "realism": (lambda m: m.seed, lambda seed: realism_from_config(c, n, seed, arm.tau_max)),
        "plant": (lambda m: m.seed, lambda seed: plant_from_config(c, arm.model, seed)),
    }
    rows = {}
    for field, (key_of, make) in makers.items():
        index = [made[field].setdefault(key_of(m), len(made[field])) for m in chosen]
        items = [make(key) for key in made[field]]  # dicts keep insertion order
        rows[field] = jax.tree.map(lambda x: x[np.asarray(index)], stack(items))
    batch = Batch(members=chosen, model=arm.model, camera=p.camera, settings=p.settings, **rows)
    return cast(batch, c.run.dtype)


def build(c: cfgmod.Config, trajectories: Optional[Sequence[str]] = None, first_seed: int = 0) -> Batch:
    """Every member of the sweep (:func:`plan`) as one :class:`Batch`:
    stacked pytrees along a leading member axis."""
    p = plan(c, trajectories, first_seed)
    return build_members(p, range(len(p.members)))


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
