"""Closed-loop rollout of direct visual servoing: one fixed-length ``lax.scan``.

One call maps (plant robot, controller's model robot, camera, controller
parameters, scenario, settings) to a decimated trace and running metrics. It
is pure, so ``vmap`` batches controllers, speeds and initial states and
``grad`` flows through it (fixed-length scans only: no while loop).

Time structure (``SimSettings``), all in plant steps of ``dt`` (default 1 ms):

* plant: ``integrator`` ("rk4" or "semi_implicit_euler") every step; the
  torque is held (zero-order hold) between control updates;
* camera: an image of the true features every ``camera_every`` steps (5 =
  200 Hz); the controller sees the image taken ``camera_latency`` frames ago;
* control ("sampled"): every ``control_every`` steps the whole law is
  recomputed - its joint-rate part (M, C, G, L_J, L_J' qd from the encoders)
  from the current joint state, its image-rate part (e = s_d(t) - s_image,
  e' from the last two images or the true s') from the last image seen,
  compared with s_d at the image's exposure time (``error_timing="image"``,
  what a controller that timestamps its images does) or at the current time
  (``"control"``, which turns the latency into a tracking bias). With
  ``control="continuous"`` the law is evaluated inside every integrator stage
  from the true current image (the ideal loop of the paper's Eq. 18);
* DFC: the joint state (q, qd) is stored every ``dfc_every`` steps (default
  the camera's 5 ms, as in the paper's 200 Hz loop) and read back eps later,
  the newest sample's age counted (so an eps-periodic motion gives zero).

Why the joint-rate part runs at 1 kHz: holding the torque for a whole camera
period multiplies the tracking error (docs/paper-experiments.md, "Rates", measured). A robot's
joint loop runs faster than its camera anyway.

The step is a pipeline of named stages (:func:`loop_step`), each under a
``jax.named_scope`` so that a profile reads by stage: ``sense`` (camera,
noise, latency) -> ``dfc_memory`` (the delayed state) -> ``estimate`` (image
error and its rate) -> ``law`` (the torque law) -> ``hold`` (zero-order hold,
saturation) -> ``plant`` (one integrator step) -> ``guard`` (divergence) ->
``record`` (metrics, next carry, trace sample). The loop's data types are in
:mod:`jdvs.loop_types` (re-exported here).

Status per member (``loop_types.STATUSES``): ``singular`` (the damped inverse
took over) is a flag; the first failure, ``joint_limit``, ``out_of_view`` or
``diverged`` (a non-finite state or |qd| > ``divergence_qd``), freezes the
member at its last good state with zero torque, and its metrics stop
accumulating at that time. So a failed member never poisons a batch or its
gradient, and what it reports does not depend on how chaos amplifies rounding
after it failed.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from jdvs import dfc
from jdvs import dynamics as dyn
from jdvs import image_jacobian as ij
from jdvs import law as ctl
from jdvs import trajectories as tr
from jdvs.camera import Camera, back_project
from jdvs.integrators import INTEGRATORS
from jdvs.loop_types import (FAILURE_CODES, Checkpoint, LoopState, Rollout,  # noqa: F401
                             Scenario, SimSettings, Totals, Trace)
from jdvs.realism import Realism, friction_torque, quantize_pixels, saturate
from jdvs.robot import Robot, same_parameters
from jdvs.errors import InputError

Array = jax.Array


def initial_scenario(robot: Robot, camera: Camera, path: tr.FourierPath, q_home, *,
                     depth: float = 1.0, offset_px=0.0, at_rest: bool = False,
                     qd0=None, transient: float = 0.0, joint_limits=None) -> Scenario:
    """Start at the joint pose ``q_home`` on the path.

    The target points are placed so that the image at q_home is
    s(0) = s_d(0) + offset_px, at ``depth`` m along each ray (paper: 1 m; one
    value, or one per point):
    the inverse kinematics is solved by construction, and the redundancy is
    resolved by the choice of ``q_home``. The initial velocity is the
    minimum-norm joint velocity with the path's image velocity,
    qd(0) = L_J^+ s_d'(0), unless ``at_rest`` (qd = 0) or ``qd0`` is given.
    ``joint_limits`` (n, 2) rad, [min, max] per joint: leaving them fails the
    run (``joint_limit``); None: no limits.
    """
    q_home = jnp.asarray(q_home, dtype=jnp.float64)
    s0, sd0, _ = tr.desired(path, jnp.asarray(0.0))
    uv = (s0 + jnp.asarray(offset_px, dtype=jnp.float64)).reshape(-1, 2)
    Z = jnp.broadcast_to(jnp.asarray(depth, dtype=jnp.float64), (uv.shape[0],))
    targets = back_project(camera, dyn.camera_pose(robot, q_home), uv, Z)
    if qd0 is not None:
        qd = jnp.asarray(qd0, dtype=jnp.float64)
    elif at_rest:
        qd = jnp.zeros_like(q_home)
    else:
        L = ij.image_jacobian(robot, camera, q_home, targets)
        qd = jnp.linalg.pinv(L) @ sd0
    n = q_home.shape[0]
    if joint_limits is None:
        limits = jnp.stack([jnp.full(n, -jnp.inf), jnp.full(n, jnp.inf)], axis=1)
    else:
        limits = jnp.asarray(joint_limits, dtype=jnp.float64)
        if limits.shape != (n, 2) or bool(jnp.any(limits[:, 0] >= limits[:, 1])):
            raise InputError(f"joint_limits: expected ({n}, 2) [min, max] rad with min < max, "
                             f"got {np.asarray(limits).tolist()}")
        if bool(jnp.any((q_home < limits[:, 0]) | (q_home > limits[:, 1]))):
            raise InputError(f"q_home = {np.asarray(q_home).tolist()}: outside the joint limits "
                             f"{np.asarray(limits).tolist()}")
    return Scenario(path=path, q0=q_home, qd0=qd, targets=targets,
                    transient=jnp.asarray(transient, dtype=jnp.float64),
                    q_min=limits[:, 0], q_max=limits[:, 1])


def _pixel_error(e: Array) -> Array:
    """Mean over points of the Euclidean image error (px).

    The norm's derivative is taken as 0 at e = 0 (the run starts exactly on
    the path), where the plain norm's would be NaN and poison gradients."""
    sq = jnp.sum(e.reshape(-1, 2) ** 2, axis=1)
    pos = sq > 0
    return jnp.mean(jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0))


# ---------------------------------------------------------------------------
# The loop's stages. Each is a function of the loop's constants and its state
# under a jax.named_scope, so that a profile or an HLO dump reads by stage:
#   sense -> dfc_memory -> estimate -> law -> hold -> plant -> guard -> record


@dataclasses.dataclass(frozen=True)
class Loop:
    """What every stage reads and no stage changes: the robots, camera,
    controller, scenario, settings and non-idealities of one member, and the
    numbers derived from them (a Python container, built while tracing)."""

    plant: Robot
    model: Robot
    camera: Camera
    params: ctl.ControllerParams
    scenario: Scenario
    settings: SimSettings
    realism: Realism
    desired: Callable        # t -> (s_d, s_d', s_d'') (px, px/s, px/s^2)
    desired_step: Callable   # t -> the orders ``step_orders`` of the path
    desired_value: Callable  # t -> (s_d,)
    desired_rate: Callable   # t -> (s_d',)
    step_orders: tuple       # path orders evaluated at each step
    rate_now: bool           # s_d' is read at the current time
    rate_at_frame: bool      # s_d' is read at each frame (finite-difference velocity)
    carry_kinematics: bool   # the forward kinematics at q is carried between steps

    @property
    def n(self) -> int:
        return self.plant.n

    @property
    def dt(self) -> float:
        return self.settings.dt

    @property
    def frame_dt(self) -> float:
        return self.settings.camera_every * self.settings.dt

    @property
    def n_frames(self) -> int:
        return self.settings.camera_latency + 2

    @property
    def dfc_dt(self) -> float:
        return self.settings.dfc_every * self.settings.dt

    @property
    def dtype(self):
        return self.scenario.q0.dtype


def make_loop(plant: Robot, model: Robot, camera: Camera, params: ctl.ControllerParams,
              scenario: Scenario, settings: SimSettings, realism: Optional[Realism]) -> Loop:
    """The loop's constants. With ``exact_model`` the plant *is* the model (one
    robot: the compiler merges the law's and the plant's dynamics)."""
    st = settings
    plant = model if st.exact_model else plant
    # The path is evaluated once per plant step (at the step's end, carried to the
    # next step) and once per frame (at the frame's exposure time, carried between
    # frames), not at every use: it is the loop's largest item of arithmetic.
    # Each evaluation sums only the series its readers use: at each step s_d and
    # s_d'' (s_d' too for continuous control, error_timing "control" or the true
    # image velocity); at each frame s_d (error_timing "image") and s_d' (with the
    # finite-difference velocity). An unread s_d' is carried as 0.
    desired = tr.desired_function(scenario.path)
    rate_now = (st.control == "continuous" or st.error_timing == "control"
                or st.image_velocity == "true")
    step_orders = (0, 1, 2) if rate_now else (0, 2)
    return Loop(
        plant=plant, model=model, camera=camera, params=params, scenario=scenario, settings=st,
        realism=Realism.ideal(plant.n) if realism is None else realism, desired=desired,
        desired_step=desired if rate_now else tr.desired_function(scenario.path, step_orders),
        desired_value=tr.desired_function(scenario.path, (0,)),
        desired_rate=tr.desired_function(scenario.path, (1,)), step_orders=step_orders,
        rate_now=rate_now,
        rate_at_frame=st.error_timing == "image" and st.image_velocity != "true",
        # Not under reverse-mode checkpointing, which stores the carry per step or
        # block: there the forward kinematics is recomputed instead.
        carry_kinematics=(st.exact_model and st.control == "sampled"
                          and st.checkpoint.kind == "none"))


def _stacked(*xs):
    return jnp.stack(xs)


def features(loop: Loop, q: Array):
    """True image features at q: (s (m,) px, out of view (), the kinematics at
    q to carry or None). With an exact model the next step's law and plant read
    the same forward kinematics at q: carried, it is formed once per step
    instead of twice (XLA does not merge the two copies across scan iterations)."""
    kin = dyn.forward_kinematics(loop.plant, q) if loop.carry_kinematics else None
    f = ij.image_features(loop.plant, loop.camera, q, loop.scenario.targets, kinematics=kin)
    return f.s, ~jnp.all(f.valid), kin


def desired_now(loop: Loop, t) -> Array:
    """(3, m): s_d, s_d', s_d'' at t (px, px/s, px/s^2; s_d' = 0 unless read now)."""
    d = dict(zip(loop.step_orders, loop.desired_step(t)))
    return _stacked(d[0], d[1] if loop.rate_now else jnp.zeros_like(d[0]), d[2])


class Sensed(NamedTuple):
    """The camera's output at a step."""
    frames: Array       # (F, m) ring of images, px
    frame_count: Array  # frames taken so far
    new_frame: Array    # () a frame was taken at this step
    s_seen: Array       # (m,) px, the image the controller uses (latency frames old)
    s_prev: Array       # (m,) px, the frame before it


def sense(loop: Loop, c: LoopState) -> Sensed:
    """Camera: expose a new frame of the true features (noise, quantisation)
    every ``camera_every`` steps; the controller sees the frame taken
    ``camera_latency`` frames ago. The noise is drawn under lax.cond, only for
    a new frame: the step counter is the same for every member, so under vmap
    this stays a branch, not a select."""
    st, rl, n_frames = loop.settings, loop.realism, loop.n_frames
    with jax.named_scope("sense"):
        s_now = c.s
        new_frame = (c.step % st.camera_every) == 0
        idx = c.frame_count % n_frames

        def expose(frames):
            noise = jax.random.normal(jax.random.fold_in(rl.key, c.frame_count), s_now.shape,
                                      loop.dtype)
            s_meas = quantize_pixels(s_now + rl.pixel_noise_std * noise, st.quantize)
            return jax.lax.dynamic_update_index_in_dim(frames, s_meas, idx, 0)

        frames = jax.lax.cond(new_frame, expose, lambda frames: frames, c.frames)
        frame_count = c.frame_count + new_frame.astype(c.frame_count.dtype)
        newest = frame_count - 1
        return Sensed(frames=frames, frame_count=frame_count, new_frame=new_frame,
                      s_seen=frames[(newest - st.camera_latency) % n_frames],
                      s_prev=frames[(newest - st.camera_latency - 1) % n_frames])


class Delayed(NamedTuple):
    """DFC's memory at a step."""
    buffer: dfc.DelayBuffer
    past: Array       # (2n,) (q, qd) one delay eps ago (rad, rad/s)
    available: Array  # () the buffer reaches back eps and DFC is on


def dfc_memory(loop: Loop, c: LoopState) -> Delayed:
    """DFC: store (q, qd) every ``dfc_every`` steps *before* reading, and count
    the newest sample's age, so that the sample read is eps old (to the
    buffer's resolution) and the term vanishes on an eps-periodic motion."""
    st, params = loop.settings, loop.params
    with jax.named_scope("dfc_memory"):
        buffer = dfc.push(c.dfc_buffer, jnp.concatenate([c.q, c.qd]), (c.step % st.dfc_every) == 0)
        age = (c.step % st.dfc_every).astype(loop.dtype) / st.dfc_every  # in buffer samples
        past, available = dfc.delayed(buffer, params.dfc_delay / loop.dfc_dt - age,
                                      st.dfc_interpolate)
        return Delayed(buffer=buffer, past=past, available=available & (params.dfc_delay > 0))


class Estimate(NamedTuple):
    """What the sampled controller knows of the image task at a step."""
    e: Array         # (m,) px, s_d - s_image
    e_dot: Array     # (m,) px/s, its rate
    s_d_seen: Array  # (2, m) s_d at the frame's exposure time and s_d' half a frame before


def estimate(loop: Loop, c: LoopState, sensed: Sensed) -> Estimate:
    """The image error e = s_d - s_image and its rate e' (px, px/s) from the
    frame in use: s' from the last two frames (or the true L_J qd), and s_d
    at the frame's exposure time (``error_timing="image"``) or now."""
    st, frame_dt = loop.settings, loop.frame_dt
    with jax.named_scope("estimate"):
        # exposure time of the frame in use (frame j is taken at j * frame_dt); the
        # difference quotient estimates s' half a frame before it
        t_seen = (sensed.frame_count - loop.n_frames - st.camera_latency) * frame_dt

        def seen_path():
            sd_seen = loop.desired_value(t_seen)[0]
            sd_dot_seen = (loop.desired_rate(t_seen - 0.5 * frame_dt)[0] if loop.rate_at_frame
                           else jnp.zeros_like(sd_seen))
            return _stacked(sd_seen, sd_dot_seen).astype(c.s_d_seen.dtype)

        s_d_seen = (jax.lax.cond(sensed.new_frame, seen_path, lambda: c.s_d_seen)
                    if st.error_timing == "image" else c.s_d_seen)
        if st.image_velocity == "true":
            s_dot = ij.image_jacobian(loop.plant, loop.camera, c.q, loop.scenario.targets) @ c.qd
        else:
            s_dot = (sensed.s_seen - sensed.s_prev) / frame_dt
        if st.error_timing == "control":  # s_d and s_d' at the current time
            sd, sd_dot = c.s_d[0], c.s_d[1]
        else:
            sd = s_d_seen[0]
            sd_dot = c.s_d[1] if st.image_velocity == "true" else s_d_seen[1]
        return Estimate(e=sd - sensed.s_seen, e_dot=sd_dot - s_dot, s_d_seen=s_d_seen)


def control_law(loop: Loop, q: Array, qd: Array, e: Array, e_dot: Array, sd_dd: Array,
                delayed: Delayed, model_dynamics=None) -> ctl.ControlOutput:
    """The torque law (``settings.law``, default Eq. 24) from the joint state,
    the image error e and its rate e' (px, px/s) and s_d'' (px/s^2)."""
    st, n = loop.settings, loop.n
    with jax.named_scope("law"):
        past = delayed.past
        inp = ctl.ControlInput(q=q, qd=qd, e=e, e_dot=e_dot, sdd_desired=sd_dd,
                               qd_delayed=past[n:], dfc_available=delayed.available,
                               q_delayed=past[:n], model_dynamics=model_dynamics)
        torque_law = ctl.direct_visual_torque if st.law is None else st.law
        # a law of your own keeps the documented signature unless it is asked for another factor
        extra = {} if st.law is not None and st.weight_factor == "eigh" else dict(
            weight_factor=st.weight_factor)
        return torque_law(loop.model, loop.camera, loop.params, inp, loop.scenario.targets,
                          depth_scale=loop.realism.depth_scale,
                          manipulability_jacobian=st.manipulability,
                          sigma_ratio_min=st.sigma_ratio_min, **extra)


def predicted_state(loop: Loop, c: LoopState, shared=None):
    """The joint state half a hold ahead, h = control_every dt (s), the
    midpoint of the interval over which the new torque will be held:

        qdd   = M^-1 (tau_held - C qd - G)       (the controller's model, the torque it holds now)
        q_mid = q + (h / 2) qd + (h^2 / 8) qdd,   qd_mid = qd + (h / 2) qdd

    A law evaluated there instead of at the hold's start sees, to first
    order, the mean state over the hold (``settings.hold_prediction``)."""
    with jax.named_scope("predict"):
        terms = dyn.model_terms(loop.model, c.q, c.qd) if shared is None else shared
        qdd = dyn.joint_acceleration(terms.M, terms.bias, c.tau)
        h = loop.settings.control_every * loop.dt
        return c.q + 0.5 * h * c.qd + 0.125 * h * h * qdd, c.qd + 0.5 * h * qdd


def hold(loop: Loop, c: LoopState, out: ctl.ControlOutput, update: Array):
    """Zero-order hold and saturation: at a control update the law's torque,
    limited to tau_max (N m); between updates the held one. Returns (tau, w,
    singular)."""
    with jax.named_scope("hold"):
        tau = jnp.where(update, saturate(out.tau, loop.realism.tau_max, loop.settings.saturation),
                        c.tau)
        return (tau, jnp.where(update, out.w, c.w),
                jnp.where(update, out.singular, c.singular_now))


def plant(loop: Loop, c: LoopState, tau: Array, shared=None):
    """One integrator step of dt of the plant under the held torque tau minus
    friction: (q1, qd1). ``shared``: M and C qd + G at (c.q, c.qd) from the law,
    reused for the integrator's first stage when the plant is the model."""
    rl = loop.realism
    with jax.named_scope("plant"):
        t = c.step * loop.dt
        acc = lambda ts, q, qd: dyn.forward_dynamics(loop.plant, q, qd, tau - friction_torque(rl, qd))
        qdd0 = (None if shared is None else
                dyn.joint_acceleration(shared.M, shared.bias, tau - friction_torque(rl, c.qd)))
        return INTEGRATORS[loop.settings.integrator](acc, t, c.q, c.qd, loop.dt, qdd0=qdd0)


def continuous_plant(loop: Loop, c: LoopState, delayed: Delayed):
    """The ideal loop (``control="continuous"``): the law evaluated inside every
    integrator stage from the true image. Returns (q1, qd1, the law's output
    at the step's start, for the record)."""
    st, rl, targets = loop.settings, loop.realism, loop.scenario.targets
    with jax.named_scope("plant"):
        t = c.step * loop.dt

        def acc(ts, q, qd):
            s_true = ij.image_features(loop.plant, loop.camera, q, targets).s
            L = ij.image_jacobian(loop.plant, loop.camera, q, targets)
            sd, sd_dot, sd_dd = loop.desired(ts)
            out = control_law(loop, q, qd, sd - s_true, sd_dot - L @ qd, sd_dd, delayed)
            tau_a = saturate(out.tau, rl.tau_max, st.saturation) - friction_torque(rl, qd)
            return dyn.forward_dynamics(loop.plant, q, qd, tau_a)

        q1, qd1 = INTEGRATORS[st.integrator](acc, t, c.q, c.qd, loop.dt)
    s_dot = ij.image_jacobian(loop.plant, loop.camera, c.q, targets) @ c.qd
    out = control_law(loop, c.q, c.qd, c.s_d[0] - c.s, c.s_d[1] - s_dot, c.s_d[2], delayed)
    return q1, qd1, out


class Guarded(NamedTuple):
    """The step's outcome after the failure checks: the next state (frozen
    at the last good one from the first failure on), its features, and the
    failure code of this step and of the member so far (0: none)."""
    q: Array
    qd: Array
    tau: Array
    s: Array
    out_of_view: Array   # a feature of the unfrozen next state is out of view
    kinematics: Optional[dyn.Kinematics]
    failure_now: Array   # this step's failure (0: none)
    failure: Array       # the member's first failure so far (0: none; worst so far when only
                         # divergence freezes)
    frozen: Array        # the state stays at the last good one from now on


def guard(loop: Loop, c: LoopState, q1: Array, qd1: Array, tau: Array) -> Guarded:
    """The failure checks after a plant step: ``diverged`` (a non-finite state
    or torque, or |qd| > divergence_qd), ``out_of_view`` (a feature of q1 out
    of the image or behind the camera), ``joint_limit`` (q1 outside
    [q_min, q_max]). From a member's first failure on, its state stays at the
    last good one, with zero torque."""
    with jax.named_scope("guard"):
        s1, oov1, kin1 = features(loop, q1)
        diverged = (~jnp.all(jnp.isfinite(q1)) | ~jnp.all(jnp.isfinite(qd1))
                    | (jnp.max(jnp.abs(jnp.where(jnp.isfinite(qd1), qd1, 0.0)))
                       > loop.settings.divergence_qd)
                    | ~jnp.all(jnp.isfinite(tau)))
        limit = jnp.any((q1 < loop.scenario.q_min) | (q1 > loop.scenario.q_max))
        code = lambda name: jnp.asarray(FAILURE_CODES[name], jnp.int32)
        now = jnp.where(diverged, code("diverged"), jnp.where(
            oov1, code("out_of_view"), jnp.where(limit, code("joint_limit"), 0)))
        if loop.settings.freeze_on == "first_failure":
            failure = jnp.where(c.totals.failure > 0, c.totals.failure, now)
            frozen = failure > 0
        else:  # codes grow with severity: the worst so far; divergence alone freezes
            failure = jnp.maximum(c.totals.failure, now)
            frozen = failure == code("diverged")
        keep = lambda new, old: jnp.where(frozen, old, new)
        kin = None if kin1 is None else jax.tree.map(keep, kin1, c.kinematics)
        return Guarded(q=keep(q1, c.q), qd=keep(qd1, c.qd), tau=keep(tau, jnp.zeros_like(tau)),
                       s=keep(s1, c.s), out_of_view=oov1, kinematics=kin, failure_now=now,
                       failure=failure, frozen=frozen)


def accumulate(loop: Loop, tot: Totals, t1, err, g: Guarded, singular_now) -> Totals:
    """The running totals after a step: counted for t >= transient, before the first failure."""
    frozen = g.frozen
    live = (~frozen) & (t1 >= loop.scenario.transient - 0.5 * loop.dt)
    f = live.astype(loop.dtype)
    tau = g.tau
    return Totals(
        count=tot.count + f,
        err_sum=tot.err_sum + f * err,
        err_sq_sum=tot.err_sq_sum + f * err * err,
        err_max=jnp.where(live, jnp.maximum(tot.err_max, err), tot.err_max),
        tau_sq_sum=tot.tau_sq_sum + f * tau * tau,
        tau_abs_max=jnp.where(live, jnp.maximum(tot.tau_abs_max, jnp.abs(tau)), tot.tau_abs_max),
        singular=tot.singular | (singular_now & ~frozen),
        failure=g.failure,
        failure_time=jnp.where((g.failure > 0) & (tot.failure == 0), t1, tot.failure_time),
        frozen=frozen)


def record(loop: Loop, c: LoopState, g: Guarded, w, singular_now, sensed: Sensed,
           s_seen, delayed: Delayed, s_d_seen):
    """Metrics on the true image after the step, the next carry and the trace sample."""
    with jax.named_scope("record"):
        t1 = (c.step + 1) * loop.dt  # as the next step computes its t: its s_d is this one
        s1 = g.s
        s_d1 = desired_now(loop, t1).astype(c.s_d.dtype)  # t1 may promote a float32 path
        sd1 = s_d1[0]
        err = _pixel_error(sd1 - s1)
        totals = accumulate(loop, c.totals, t1, err, g, singular_now)
        carry = LoopState(step=c.step + 1, q=g.q, qd=g.qd, tau=g.tau, frames=sensed.frames,
                          frame_count=sensed.frame_count, dfc_buffer=delayed.buffer, w=w,
                          singular_now=singular_now, s=s1, out_of_view=g.out_of_view & ~g.frozen,
                          kinematics=g.kinematics, s_d=s_d1, s_d_seen=s_d_seen, totals=totals)
        sample = Trace(t=t1, q=g.q, qd=g.qd, tau=g.tau, s=s1, s_meas=s_seen, s_d=sd1, e=sd1 - s1,
                       w=w, singular=singular_now, out_of_view=g.out_of_view, failure=g.failure)
        return carry, sample


def loop_step(loop: Loop, c: LoopState):
    """One plant step of dt: ``(carry, None) -> (carry, Trace sample)``, the
    stages in their order."""
    st = loop.settings
    sensed = sense(loop, c)
    delayed = dfc_memory(loop, c)
    if st.control == "continuous":
        q1, qd1, out = continuous_plant(loop, c, delayed)
        tau = saturate(out.tau, loop.realism.tau_max, st.saturation)
        w, singular_now = out.w, out.singular
        s_seen, s_d_seen = c.s, c.s_d_seen
    else:
        est = estimate(loop, c, sensed)
        update = (c.step % st.control_every) == 0
        # The law (M, C qd + G and, from the same forward kinematics, L_J) and
        # the plant's first stage both read the model at (c.q, c.qd). When the
        # plant is the model, these are formed once and shared: inside the
        # scan XLA did not merge separate copies, and reverse-mode AD would
        # differentiate both.
        with jax.named_scope("law"):
            shared = (dyn.model_terms(loop.model, c.q, c.qd, c.kinematics) if st.exact_model
                      else None)
        if st.hold_prediction:  # the law at the hold's midpoint (its model terms are its own)
            q_law, qd_law = predicted_state(loop, c, shared)
            out = control_law(loop, q_law, qd_law, est.e, est.e_dot, c.s_d[2], delayed)
        else:
            out = control_law(loop, c.q, c.qd, est.e, est.e_dot, c.s_d[2], delayed, shared)
        tau, w, singular_now = hold(loop, c, out, update)
        q1, qd1 = plant(loop, c, tau, shared)
        s_seen, s_d_seen = sensed.s_seen, est.s_d_seen
    return record(loop, c, guard(loop, c, q1, qd1, tau), w, singular_now, sensed, s_seen, delayed,
                  s_d_seen)


def dfc_buffer_rows(settings: SimSettings) -> int:
    """Samples the DFC ring buffer of a run of ``settings`` holds: enough for
    its longest delay (``dfc.capacity_for``), or every sample the run pushes
    (ceil(steps / dfc_every)) when that is fewer, and at least 2.

    A run that pushes fewer samples than its longest delay spans never reads
    one that the longer buffer would still hold (nothing wraps round), so it
    reads the same samples; its carry, and the reverse pass's cotangent of
    it, which XLA copies whole every step, are that much smaller."""
    pushes = -(-settings.steps // settings.dfc_every)
    longest = dfc.capacity_for(settings.dfc_max_delay, settings.dfc_every * settings.dt)
    return max(min(longest, pushes), 2)


def initial_state(loop: Loop) -> LoopState:
    """The carry at t = 0. The image history before t = 0 continues the
    initial motion, so that finite-difference velocity and latency see a
    consistent past."""
    scenario, dtype, n, n_frames = loop.scenario, loop.dtype, loop.n, loop.n_frames
    m = scenario.targets.shape[0] * 2
    s0, oov0, kin0 = features(loop, scenario.q0)
    s0_dot = ij.image_jacobian(loop.plant, loop.camera, scenario.q0, scenario.targets) @ scenario.qd0
    past = jnp.arange(n_frames - 1, 0, -1, dtype=dtype) * loop.frame_dt  # oldest first
    history = quantize_pixels(s0 - past[:, None] * s0_dot, loop.settings.quantize)  # noise-free
    frames0 = jnp.concatenate([history, jnp.zeros((1, m), dtype)], axis=0)
    # frames0[:-1] hold t = -(F-1)..-1 frames; slot F-1 receives the frame at t = 0
    zeros_n = jnp.zeros(n, dtype)
    s_d0 = desired_now(loop, jnp.zeros((), dtype))
    capacity = dfc_buffer_rows(loop.settings)
    state = LoopState(
        step=jnp.zeros((), jnp.int32), q=scenario.q0, qd=scenario.qd0, tau=zeros_n,
        frames=frames0, frame_count=jnp.asarray(n_frames - 1, jnp.int32),
        dfc_buffer=dfc.init_buffer(capacity, 2 * n, dtype), w=jnp.zeros((), dtype),
        singular_now=jnp.zeros((), bool), s=s0, out_of_view=oov0, kinematics=kin0,
        s_d=s_d0,
        s_d_seen=jnp.zeros((2, m), s_d0.dtype),  # set at step 0, which always takes a frame
        totals=Totals(count=jnp.zeros((), dtype), err_sum=jnp.zeros((), dtype),
                      err_sq_sum=jnp.zeros((), dtype), err_max=jnp.zeros((), dtype),
                      tau_sq_sum=zeros_n, tau_abs_max=zeros_n, singular=jnp.zeros((), bool),
                      failure=jnp.zeros((), jnp.int32), failure_time=jnp.asarray(jnp.inf, dtype),
                      frozen=jnp.zeros((), bool)))
    # the parts that start as constants and vary per member from the first step on
    # (the step and frame counters stay shared)
    member = scenario.q0[0]
    return state._replace(
        tau=member_varying(state.tau, member), w=member_varying(state.w, member),
        singular_now=member_varying(state.singular_now, member),
        s_d_seen=member_varying(state.s_d_seen, member),
        dfc_buffer=state.dfc_buffer._replace(data=member_varying(state.dfc_buffer.data, member)),
        totals=member_varying(state.totals, member))


def member_varying(x, member: Array):
    """``x`` unchanged (``where(p, v, v)`` is ``v`` for every ``p``), but seen
    by ``vmap`` as varying with ``member``, any per-member scalar. Why: for a
    scan carry that starts as a constant and varies per member after one step,
    vmap's scan rule batches the loop body once to find that out and again with
    the carry batched; started batched, one pass. Without vmap it changes
    nothing. (The block's blank trace sample is not marked: marking it changed
    XLA's program and the float64 results in their last digits.)"""
    p = jnp.isfinite(member)
    return jax.tree.map(lambda v: jnp.where(p, v, v), x)


def blank_sample(c: LoopState) -> Trace:
    """A zero :class:`Trace` sample with the shapes and types that
    :func:`record` gives from the carry ``c``: the start value of a block's
    carried sample. Built from the carry rather than by tracing a step for its
    output shapes, which would trace the whole loop body a second time."""
    like = Trace(t=c.step * 1.0, q=c.q,  # t: as record's (step + 1) * dt, dt a Python float
                 qd=c.qd, tau=c.tau, s=c.s, s_meas=c.s,
                 s_d=c.s_d[0], e=c.s, w=c.w, singular=c.singular_now, out_of_view=c.out_of_view,
                 failure=c.totals.failure)
    return jax.tree.map(jnp.zeros_like, like)


def closed_loop(plant: Robot, model: Robot, camera: Camera, params: ctl.ControllerParams,
                scenario: Scenario, settings: SimSettings, realism: Optional[Realism] = None):
    """The closed loop as a discrete map: (initial carry, plant_step).

    ``plant_step(carry, None) -> (carry, Trace sample)`` advances one plant
    step of ``settings.dt`` (:func:`loop_step`). :func:`rollout` scans it;
    :mod:`jdvs.chaos` linearises it (Lyapunov exponents). Arguments as in
    :func:`rollout`.
    """
    loop = make_loop(plant, model, camera, params, scenario, settings, realism)
    return initial_state(loop), lambda c, _: loop_step(loop, c)


def rollout(plant: Robot, model: Robot, camera: Camera, params: ctl.ControllerParams,
            scenario: Scenario, settings: SimSettings, realism: Optional[Realism] = None) -> Rollout:
    """Simulate the closed loop for ``settings.duration`` seconds.

    ``plant`` integrates; ``model`` is what the controller believes (pass the
    same robot for a perfect model). ``realism`` adds noise, friction,
    saturation and depth error (default: none). Precondition:
    ``settings.validate()`` passed (``compiled_rollout`` does it).
    """
    carry0, plant_step = closed_loop(plant, model, camera, params, scenario, settings, realism)

    # The block keeps only its last sample, carried rather than stacked: a stacked
    # output would be written record_every times per block and read once.
    sample0 = blank_sample(carry0)

    step = lambda cs, _: (plant_step(cs[0], None), None)
    ckpt = settings.checkpoint
    if ckpt.kind == "per_step":
        # reverse mode recomputes each plant step from its stored carry: the step's
        # ~900 intermediate values then live within one iteration of the backward
        # loop instead of being stacked per block (one store each per step), for
        # the price of a carry per step (XLA keeps ~360-540 B per member-step of the paper
        # loop: 184 MB for 1024 members x 500 steps; no ring buffer)
        step = jax.checkpoint(step, prevent_cse=False)

    def block(c, _):
        if settings.sensitivity_window:
            c = truncate_sensitivity(c, settings.sensitivity_window)
        c, sample = jax.lax.scan(step, (c, sample0), None, length=settings.record_every)[0]
        return c, sample

    blocks = settings.steps // settings.record_every
    if ckpt.kind == "nested":
        block = jax.checkpoint(block)
    final, trace = nested_scan(block, carry0, blocks, ckpt.levels)
    return Rollout(trace=trace, totals=final.totals)


def truncate_sensitivity(c: LoopState, window: int) -> LoopState:
    """The carry with its loop state (not its running totals) cut from
    differentiation when ``c.step`` is a multiple of ``window``: a derivative
    then follows each sample's dependence on the parameters through at most
    ``window`` plant steps of the dynamics (the values are unchanged)."""
    cut = (c.step % window) == 0

    def leaf(x):
        if not jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating):
            return x
        return jnp.where(cut, jax.lax.stop_gradient(x), x)

    kept = {f: jax.tree.map(leaf, getattr(c, f)) for f in c._fields if f not in ("step", "totals")}
    return c._replace(**kept)


def nested_scan(f, carry, length: int, levels: int = 1):
    """``lax.scan(f, carry, None, length)`` as ``levels`` nested scans, each
    level but the innermost under ``jax.checkpoint``.

    Reverse mode then stores ~ levels * length^(1/levels) carries instead of
    ``length`` (for one more forward pass per level): it matters when the
    carry is large, as with a long DFC ring buffer. Outputs are stacked as by
    the flat scan. Factors are divisors of ``length`` near length^(1/levels);
    a level whose factor would be 1 or ``length`` is left out.
    """
    if levels <= 1 or length < 4:
        return jax.lax.scan(f, carry, None, length=length)
    outer = _divisor_near(length, length ** (1.0 / levels))
    if outer in (1, length):
        # no split (a prime length, or few blocks): the level would store nothing
        # less and add a copy of the step to the program (and a recomputation)
        return nested_scan(f, carry, length, levels - 1)
    inner = length // outer

    @jax.checkpoint
    def segment(c, _):
        return nested_scan(f, c, inner, levels - 1)

    final, ys = jax.lax.scan(segment, carry, None, length=outer)
    return final, jax.tree.map(lambda y: y.reshape((length,) + y.shape[2:]), ys)


def _divisor_near(n: int, target: float) -> int:
    """The divisor of n closest to ``target``."""
    return min((d for d in range(1, n + 1) if n % d == 0), key=lambda d: abs(d - target))


def compiled_rollout(plant: Robot, camera: Camera, params: ctl.ControllerParams,
                     scenario: Scenario, settings: SimSettings = SimSettings(), *,
                     model: Optional[Robot] = None,
                     realism: Optional[Realism] = None) -> Rollout:
    """Validated, jitted :func:`rollout` (model defaults to the plant). With
    ``settings.exact_model`` the loop integrates the model, so a plant that
    differs from it is refused rather than ignored."""
    settings.validate()
    model = plant if model is None else model
    if settings.exact_model and not same_parameters(plant, model):
        raise InputError("settings.exact_model = True, but the plant differs from the model: the "
                         "loop would integrate the model and ignore the plant; set "
                         "exact_model=False (runner.rollout_settings decides it from the data)")
    return _rollout_jit(plant, model, camera, params, scenario, settings, realism)


_rollout_jit = jax.jit(rollout, static_argnames=("settings",))
