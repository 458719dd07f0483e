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
period multiplies the tracking error (README, "Rates", measured). A robot's
joint loop runs faster than its camera anyway.

Status per member: ``singular`` (the damped inverse took over), ``out_of_view``
(a feature left the image or went behind the camera), ``diverged`` (a
non-finite state or |qd| > ``divergence_qd``). A diverged member is frozen at
its last finite state and its metrics stop accumulating, so it never poisons a
batch or its gradient.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple, Optional, Union

import jax
import jax.numpy as jnp

from jdvs import controller as ctl
from jdvs.control import SIGMA_RATIO_MIN
from jdvs import dfc
from jdvs import dynamics as dyn
from jdvs import image_jacobian as ij
from jdvs import integrators
from jdvs.realism import Realism, friction_torque, quantize_pixels, saturate
from jdvs import trajectories as tr
from jdvs.camera import Camera, back_project
from jdvs.robot import Robot

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class SimSettings:
    """Static settings (hashable: they fix shapes and the compiled program)."""

    duration: float = 20.0             # s
    dt: float = 1e-3                   # plant step, s
    integrator: str = "rk4"
    control: str = "sampled"           # "sampled" or "continuous"
    control_every: int = 1             # plant steps per control update
    camera_every: int = 5              # plant steps per image
    camera_latency: int = 1            # frames between exposure and use
    image_velocity: str = "finite_difference"  # or "true"
    error_timing: str = "image"        # "image": s_d at the exposure time; "control": at now
    record_every: int = 10             # plant steps per trace sample
    dfc_every: int = 5                 # plant steps per stored DFC sample
    dfc_max_delay: float = 0.0         # s; sets the static ring-buffer length
    dfc_interpolate: bool = False      # round the delay (False) or interpolate
    manipulability: Optional[Union[str, tuple]] = "image"  # None skips grad w
    divergence_qd: float = 50.0        # rad/s
    sigma_ratio_min: float = SIGMA_RATIO_MIN  # singularity threshold (control.task_torque)
    quantize: str = "off"              # pixel quantisation: "off", "hard", "smooth"
    saturation: str = "hard"           # torque limit: "hard" (clip) or "smooth" (tanh)
    law: Optional[Callable] = None     # the torque law; None: controller.direct_visual_torque (Eq. 24).
                                       # Your own: same signature and ControlOutput (README,
                                       # "Your own controller or weight")
    checkpoint: int = 0                # reverse mode: 0 stores every step's intermediates,
                                       # 1 recomputes each step from its carry (memory ~ steps
                                       # carries), L >= 2 recomputes each record block and
                                       # nests the blocks L levels deep (memory ~ L (steps /
                                       # record_every)^(1/L) carries: for a large carry, DFC's)
    exact_model: bool = False          # the plant is the controller's model: the loop then uses
                                       # ``model`` for both, and M and C qd + G at the step's start
                                       # are formed once for the law and the plant (sampled control;
                                       # sweep.rollout_settings sets it from the data; the plant
                                       # argument is then not read)

    @property
    def steps(self) -> int:
        """Plant steps in the run: duration / dt."""
        return int(round(self.duration / self.dt))

    def validate(self) -> "SimSettings":
        """Raise ValueError naming the setting when the combination is unusable."""
        def need(cond, msg):
            if not cond:
                raise ValueError(msg)
        need(self.dt > 0, f"dt = {self.dt}: plant step must be > 0 s")
        need(self.duration > 0, f"duration = {self.duration}: must be > 0 s")
        need(self.integrator in integrators.INTEGRATORS,
             f"integrator = {self.integrator!r}: use one of {sorted(integrators.INTEGRATORS)}")
        need(self.control in ("sampled", "continuous"),
             f"control = {self.control!r}: use 'sampled' or 'continuous'")
        need(self.error_timing in ("image", "control"),
             f"error_timing = {self.error_timing!r}: use 'image' or 'control'")
        need(self.image_velocity in ("finite_difference", "true"),
             f"image_velocity = {self.image_velocity!r}: use 'finite_difference' or 'true'")
        for name in ("control_every", "camera_every", "record_every", "dfc_every"):
            need(int(getattr(self, name)) >= 1, f"{name} = {getattr(self, name)}: must be >= 1 step")
        need(self.quantize in ("off", "hard", "smooth"),
             f"quantize = {self.quantize!r}: use 'off', 'hard' or 'smooth'")
        need(self.saturation in ("hard", "smooth"),
             f"saturation = {self.saturation!r}: use 'hard' or 'smooth'")
        need(int(self.checkpoint) in (0, 1, 2, 3, 4),
             f"checkpoint = {self.checkpoint}: use 0 (off), 1 (per step) or 2-4 (nested record blocks)")
        need(self.law is None or callable(self.law),
             f"law = {self.law!r}: must be a function like controller.direct_visual_torque, or None")
        need(self.camera_latency >= 0, f"camera_latency = {self.camera_latency}: must be >= 0 frames")
        need(self.steps % self.record_every == 0,
             f"record_every = {self.record_every}: must divide the {self.steps} plant steps "
             "(duration / dt)")
        return self


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Scenario:
    """What one run tracks and where it starts (all traced leaves).

    path: desired image path. q0, qd0: initial joint state. targets (k, 3):
    static world points. transient: metrics start at t >= transient (s).
    """

    path: tr.FourierPath
    q0: Array
    qd0: Array
    targets: Array
    transient: Array

    def replace(self, **changes) -> "Scenario":
        """A copy with some fields replaced."""
        return dataclasses.replace(self, **changes)


def initial_scenario(robot: Robot, camera: Camera, path: tr.FourierPath, q_home, *,
                     depth: float = 1.0, offset_px=0.0, at_rest: bool = False,
                     qd0=None, transient: float = 0.0) -> Scenario:
    """Start at the joint pose ``q_home`` on the path.

    The target points are placed so that the image at q_home is
    s(0) = s_d(0) + offset_px, at ``depth`` m along each ray (paper: 1 m):
    the inverse kinematics is solved by construction, and the redundancy is
    resolved by the choice of ``q_home``. The initial velocity is the
    minimum-norm joint velocity with the path's image velocity,
    qd(0) = L_J^+ s_d'(0), unless ``at_rest`` (qd = 0) or ``qd0`` is given.
    """
    q_home = jnp.asarray(q_home, dtype=jnp.float64)
    s0, sd0, _ = tr.desired(path, jnp.asarray(0.0))
    uv = (s0 + jnp.asarray(offset_px, dtype=jnp.float64)).reshape(-1, 2)
    Z = jnp.full(uv.shape[0], depth, dtype=jnp.float64)
    targets = back_project(camera, dyn.camera_pose(robot, q_home), uv, Z)
    if qd0 is not None:
        qd = jnp.asarray(qd0, dtype=jnp.float64)
    elif at_rest:
        qd = jnp.zeros_like(q_home)
    else:
        L = ij.image_jacobian(robot, camera, q_home, targets)
        qd = jnp.linalg.pinv(L) @ sd0
    return Scenario(path=path, q0=q_home, qd0=qd, targets=targets,
                    transient=jnp.asarray(transient, dtype=jnp.float64))


# ---------------------------------------------------------------------------
# Trace and running metrics.

class Trace(NamedTuple):
    """Decimated samples (T = steps / record_every), at the end of each block."""

    t: Array          # (T,) s
    q: Array          # (T, n) rad
    qd: Array         # (T, n) rad/s
    tau: Array        # (T, n) N m, applied
    s: Array          # (T, m) px, true features
    s_meas: Array     # (T, m) px, the image the controller used (noise, latency)
    s_d: Array        # (T, m) px
    e: Array          # (T, m) px, s_d - s (true)
    w: Array          # (T,) manipulability at the last control update
    singular: Array   # (T,) bool
    out_of_view: Array  # (T,) bool
    diverged: Array   # (T,) bool


class Totals(NamedTuple):
    """Running sums over plant steps with t >= transient, before divergence."""

    count: Array       # steps counted
    err_sum: Array     # sum of the mean Euclidean pixel error over points
    err_sq_sum: Array
    err_max: Array
    tau_sq_sum: Array  # (n,)
    tau_abs_max: Array  # (n,)
    singular: Array    # ever
    out_of_view: Array
    diverged: Array
    diverged_at: Array  # s (inf if never)


class Rollout(NamedTuple):
    """What a rollout returns: the decimated trace and the running totals (the metrics' input)."""
    trace: Trace
    totals: Totals


class LoopState(NamedTuple):
    """State of the closed loop between plant steps: the plant (q, qd), the
    held torque, the camera's frame ring, the DFC buffer, the true features
    at q (and, when the plant is the model, the kinematics they were projected
    from), the desired path at the current step and at the frame in use
    (functions of time only, carried so that each is evaluated once), and
    running totals."""

    step: Array
    q: Array
    qd: Array
    tau: Array
    frames: Array         # (F, m) ring of images, newest at (frame_count - 1) % F
    frame_count: Array
    dfc_buffer: dfc.DelayBuffer
    w: Array
    singular_now: Array
    s: Array              # (m,) true features at q (the end of the previous step)
    out_of_view: Array    # () at q
    kinematics: Optional[dyn.Kinematics]  # forward_kinematics(model, q), which s was
                          # projected from (exact model, sampled control, no
                          # checkpointing; None otherwise)
    s_d: Array            # (3, m) s_d, s_d', s_d'' at t = step dt (s_d' 0 where unread)
    s_d_seen: Array       # (2, m) s_d at the exposure time of the frame in use, s_d' half a
                          # frame before it (what the finite-difference velocity estimates;
                          # 0 where unread)
    totals: Totals


def _pixel_error(e: Array) -> Array:
    """Mean over points of the Euclidean image error (px).

    The norm's derivative is taken as 0 at e = 0 (the run starts exactly on
    the path), where the plain norm's would be NaN and poison gradients."""
    sq = jnp.sum(e.reshape(-1, 2) ** 2, axis=1)
    pos = sq > 0
    return jnp.mean(jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0))


def closed_loop(plant: Robot, model: Robot, camera: Camera, params: ctl.ControllerParams,
                scenario: Scenario, settings: SimSettings, realism: Optional[Realism] = None):
    """The closed loop as a discrete map: (initial carry, plant_step).

    ``plant_step(carry, None) -> (carry, Trace sample)`` advances one plant
    step of ``settings.dt``. :func:`rollout` scans it; :mod:`jdvs.chaos`
    linearises it (Lyapunov exponents). Arguments as in :func:`rollout`.
    """
    st = settings
    if st.exact_model:  # one robot: the compiler merges the law's and the plant's dynamics
        plant = model
    rl = Realism.ideal(plant.n) if realism is None else realism
    n, m = plant.n, scenario.targets.shape[0] * 2
    dt = st.dt
    frame_dt = st.camera_every * dt
    integrate = integrators.INTEGRATORS[st.integrator]
    n_frames = st.camera_latency + 2
    dfc_dt = st.dfc_every * dt
    capacity = max(dfc.capacity_for(st.dfc_max_delay, dfc_dt), 2)
    dtype = scenario.q0.dtype

    # Not under reverse-mode checkpointing, which stores the carry per step or
    # block: there the forward kinematics is recomputed instead.
    carry_kinematics = st.exact_model and st.control == "sampled" and st.checkpoint == 0

    def features(q):
        """(s, out of view, the kinematics at q to carry or None). With an exact
        model the next step's law and plant read the same forward kinematics at q: carried,
        it is formed once per step instead of twice (XLA does not merge the two
        copies across scan iterations)."""
        kin = dyn.forward_kinematics(plant, q) if carry_kinematics else None
        f = ij.image_features(plant, camera, q, scenario.targets, kinematics=kin)
        return f.s, ~jnp.all(f.valid), kin

    # The path is evaluated once per plant step (at the step's end, carried to the
    # next step) and once per frame (at the frame's exposure time, carried between
    # frames), not at every use: it is the loop's largest item of arithmetic.
    # Each evaluation sums only the series its readers use: at each step s_d and
    # s_d'' (s_d' too for continuous control, error_timing "control" or the true
    # image velocity); at each frame s_d (error_timing "image") and s_d' (with the
    # finite-difference velocity). An unread s_d' is carried as 0.
    desired = tr.desired_function(scenario.path)
    stacked = lambda *xs: jnp.stack(xs)
    rate_now = (st.control == "continuous" or st.error_timing == "control"
                or st.image_velocity == "true")
    rate_at_frame = st.error_timing == "image" and st.image_velocity != "true"
    step_orders = (0, 1, 2) if rate_now else (0, 2)
    desired_step = desired if rate_now else tr.desired_function(scenario.path, step_orders)
    desired_value = tr.desired_function(scenario.path, (0,))
    desired_rate = tr.desired_function(scenario.path, (1,))

    def desired_now(t):
        """(3, m): s_d, s_d', s_d'' at t (s_d' = 0 unless rate_now)."""
        d = dict(zip(step_orders, desired_step(t)))
        return stacked(d[0], d[1] if rate_now else jnp.zeros_like(d[0]), d[2])

    def law(q, qd, e, e_dot, sd_dd, past, available, model_dynamics=None):
        """The control law from the image error e = s_d - s and its rate e' (px, px/s)."""
        inp = ctl.ControlInput(q=q, qd=qd, e=e, e_dot=e_dot,
                               sdd_desired=sd_dd, qd_delayed=past[n:], dfc_available=available,
                               q_delayed=past[:n], model_dynamics=model_dynamics)
        torque_law = ctl.direct_visual_torque if st.law is None else st.law
        return torque_law(model, camera, params, inp, scenario.targets, depth_scale=rl.depth_scale,
                          manipulability_jacobian=st.manipulability,
                          sigma_ratio_min=st.sigma_ratio_min)

    def plant_step(c: LoopState, _):
        t = c.step * dt
        # camera: expose a new frame every camera_every steps. The noise is drawn
        # under lax.cond, only for a new frame: the step counter is the same for
        # every member, so under vmap this stays a branch, not a select
        s_now = c.s
        new_frame = (c.step % st.camera_every) == 0
        idx = c.frame_count % n_frames
        def expose(frames):
            noise = jax.random.normal(jax.random.fold_in(rl.key, c.frame_count), s_now.shape, dtype)
            s_meas = quantize_pixels(s_now + rl.pixel_noise_std * noise, st.quantize)
            return jax.lax.dynamic_update_index_in_dim(frames, s_meas, idx, 0)
        frames = jax.lax.cond(new_frame, expose, lambda frames: frames, c.frames)
        frame_count = c.frame_count + new_frame.astype(c.frame_count.dtype)
        newest = frame_count - 1
        s_seen = frames[(newest - st.camera_latency) % n_frames]
        s_prev = frames[(newest - st.camera_latency - 1) % n_frames]
        # DFC: store (q, qd) every dfc_every steps *before* reading, and count
        # the newest sample's age, so that the sample read is eps old (to the
        # buffer's resolution) and the term vanishes on an eps-periodic motion
        buffer = dfc.push(c.dfc_buffer, jnp.concatenate([c.q, c.qd]), (c.step % st.dfc_every) == 0)
        age = (c.step % st.dfc_every).astype(dtype) / st.dfc_every  # in buffer samples
        past, available = dfc.delayed(buffer, params.dfc_delay / dfc_dt - age, st.dfc_interpolate)
        available = available & (params.dfc_delay > 0)

        if st.control == "continuous":
            def acc(ts, q, qd):
                s_true = ij.image_features(plant, camera, q, scenario.targets).s
                L = ij.image_jacobian(plant, camera, q, scenario.targets)
                sd, sd_dot, sd_dd = desired(ts)
                out = law(q, qd, sd - s_true, sd_dot - L @ qd, sd_dd, past, available)
                tau_a = saturate(out.tau, rl.tau_max, st.saturation) - friction_torque(rl, qd)
                return dyn.forward_dynamics(plant, q, qd, tau_a)
            q1, qd1 = integrate(acc, t, c.q, c.qd, dt)
            s_dot = ij.image_jacobian(plant, camera, c.q, scenario.targets) @ c.qd
            out = law(c.q, c.qd, c.s_d[0] - s_now, c.s_d[1] - s_dot, c.s_d[2], past, available)
            tau, w, singular_now = saturate(out.tau, rl.tau_max, st.saturation), out.w, out.singular
            s_seen, s_d_seen = s_now, c.s_d_seen
        else:
            # exposure time of the frame in use (frame j is taken at j * frame_dt); the
            # difference quotient estimates s' half a frame before it
            t_seen = (frame_count - n_frames - st.camera_latency) * frame_dt
            def seen_path():
                sd_seen = desired_value(t_seen)[0]
                sd_dot_seen = (desired_rate(t_seen - 0.5 * frame_dt)[0] if rate_at_frame
                               else jnp.zeros_like(sd_seen))
                return stacked(sd_seen, sd_dot_seen).astype(c.s_d_seen.dtype)
            s_d_seen = (jax.lax.cond(new_frame, seen_path, lambda: c.s_d_seen)
                        if st.error_timing == "image" else c.s_d_seen)
            if st.image_velocity == "true":
                s_dot = ij.image_jacobian(plant, camera, c.q, scenario.targets) @ c.qd
            else:
                s_dot = (s_seen - s_prev) / frame_dt
            if st.error_timing == "control":  # s_d and s_d' at the current time
                sd, sd_dot = c.s_d[0], c.s_d[1]
            else:
                sd = s_d_seen[0]
                sd_dot = c.s_d[1] if st.image_velocity == "true" else s_d_seen[1]
            update = (c.step % st.control_every) == 0
            # The law (M, C qd + G and, from the same forward kinematics, L_J) and
            # the plant's first stage both read the model at (c.q, c.qd). When the
            # plant is the model, these are formed once and shared: inside the
            # scan XLA did not merge separate copies, and reverse-mode AD would
            # differentiate both.
            shared = dyn.model_terms(model, c.q, c.qd, c.kinematics) if st.exact_model else None
            out = law(c.q, c.qd, sd - s_seen, sd_dot - s_dot, c.s_d[2], past, available, shared)
            tau = jnp.where(update, saturate(out.tau, rl.tau_max, st.saturation), c.tau)
            w = jnp.where(update, out.w, c.w)
            singular_now = jnp.where(update, out.singular, c.singular_now)
            acc = lambda ts, q, qd: dyn.forward_dynamics(plant, q, qd, tau - friction_torque(rl, qd))
            qdd0 = (None if shared is None else
                    dyn.joint_acceleration(shared.M, shared.bias, tau - friction_torque(rl, c.qd)))
            q1, qd1 = integrate(acc, t, c.q, c.qd, dt, qdd0=qdd0)

        # divergence: freeze the member at its last finite state
        bad = (~jnp.all(jnp.isfinite(q1)) | ~jnp.all(jnp.isfinite(qd1))
               | (jnp.max(jnp.abs(jnp.where(jnp.isfinite(qd1), qd1, 0.0))) > st.divergence_qd)
               | ~jnp.all(jnp.isfinite(tau)))
        diverged = c.totals.diverged | bad
        q1 = jnp.where(diverged, c.q, q1)
        qd1 = jnp.where(diverged, c.qd, qd1)
        tau = jnp.where(diverged, jnp.zeros_like(tau), tau)

        # metrics on the true image after the step
        t1 = (c.step + 1) * dt  # as the next step computes its t: its s_d is this one
        s1, oov1, kin1 = features(q1)
        s_d1 = desired_now(t1).astype(c.s_d.dtype)  # t1 may promote a float32 path
        sd1 = s_d1[0]
        err = _pixel_error(sd1 - s1)
        live = (~diverged) & (t1 >= scenario.transient - 0.5 * dt)
        tot = c.totals
        f = live.astype(dtype)
        totals = Totals(
            count=tot.count + f,
            err_sum=tot.err_sum + f * err,
            err_sq_sum=tot.err_sq_sum + f * err * err,
            err_max=jnp.where(live, jnp.maximum(tot.err_max, err), tot.err_max),
            tau_sq_sum=tot.tau_sq_sum + f * tau * tau,
            tau_abs_max=jnp.where(live, jnp.maximum(tot.tau_abs_max, jnp.abs(tau)), tot.tau_abs_max),
            singular=tot.singular | (singular_now & ~diverged),
            out_of_view=tot.out_of_view | (oov1 & ~diverged),
            diverged=diverged,
            diverged_at=jnp.where(bad & ~tot.diverged, t1, tot.diverged_at))
        carry = LoopState(step=c.step + 1, q=q1, qd=qd1, tau=tau, frames=frames,
                       frame_count=frame_count, dfc_buffer=buffer, w=w,
                       singular_now=singular_now, s=s1, out_of_view=oov1, kinematics=kin1,
                       s_d=s_d1,
                       s_d_seen=s_d_seen, totals=totals)
        sample = Trace(t=t1, q=q1, qd=qd1, tau=tau, s=s1, s_meas=s_seen, s_d=sd1, e=sd1 - s1, w=w,
                       singular=singular_now, out_of_view=oov1, diverged=diverged)
        return carry, sample


    # The image history before t = 0 continues the initial motion, so that
    # finite-difference velocity and latency see a consistent past.
    s0, oov0, kin0 = features(scenario.q0)
    s0_dot = ij.image_jacobian(plant, camera, scenario.q0, scenario.targets) @ scenario.qd0
    past = jnp.arange(n_frames - 1, 0, -1, dtype=dtype) * frame_dt  # oldest first
    history = quantize_pixels(s0 - past[:, None] * s0_dot, st.quantize)  # noise-free
    frames0 = jnp.concatenate([history, jnp.zeros((1, m), dtype)], axis=0)
    # frames0[:-1] hold t = -(F-1)..-1 frames; slot F-1 receives the frame at t = 0
    zeros_n = jnp.zeros(n, dtype)
    s_d0 = desired_now(jnp.zeros((), dtype))
    carry0 = LoopState(
        step=jnp.zeros((), jnp.int32), q=scenario.q0, qd=scenario.qd0, tau=zeros_n,
        frames=frames0, frame_count=jnp.asarray(n_frames - 1, jnp.int32),
        dfc_buffer=dfc.init_buffer(capacity, 2 * n, dtype), w=jnp.zeros((), dtype),
        singular_now=jnp.zeros((), bool), s=s0, out_of_view=oov0, kinematics=kin0,
        s_d=s_d0,
        s_d_seen=jnp.zeros((2, m), s_d0.dtype),  # set at step 0, which always takes a frame
        totals=Totals(count=jnp.zeros((), dtype), err_sum=jnp.zeros((), dtype),
                      err_sq_sum=jnp.zeros((), dtype), err_max=jnp.zeros((), dtype),
                      tau_sq_sum=zeros_n, tau_abs_max=zeros_n, singular=jnp.zeros((), bool),
                      out_of_view=jnp.zeros((), bool), diverged=jnp.zeros((), bool),
                      diverged_at=jnp.asarray(jnp.inf, dtype)))
    return carry0, plant_step


def rollout(plant: Robot, model: Robot, camera: Camera, params: ctl.ControllerParams,
            scenario: Scenario, settings: SimSettings, realism: Optional[Realism] = None) -> Rollout:
    """Simulate the closed loop for ``settings.duration`` seconds.

    ``plant`` integrates; ``model`` is what the controller believes (pass the
    same robot for a perfect model). ``realism`` adds noise, friction,
    saturation and depth error (default: none). Precondition:
    ``settings.validate()`` passed (``simulate`` does it).
    """
    carry0, plant_step = closed_loop(plant, model, camera, params, scenario, settings, realism)

    # The block keeps only its last sample, carried rather than stacked: a stacked
    # output would be written record_every times per block and read once.
    sample0 = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype),
                           jax.eval_shape(plant_step, carry0, None)[1])

    step = lambda cs, _: (plant_step(cs[0], None), None)
    if settings.checkpoint == 1:
        # reverse mode recomputes each plant step from its stored carry: the step's
        # ~900 intermediate values then live within one iteration of the backward
        # loop instead of being stacked per block (one store each per step), for
        # the price of a carry per step (XLA keeps ~360-540 B per member-step of the paper
        # loop: 184 MB for 1024 members x 500 steps; no ring buffer)
        step = jax.checkpoint(step, prevent_cse=False)

    def block(c, _):
        c, sample = jax.lax.scan(step, (c, sample0), None, length=settings.record_every)[0]
        return c, sample

    blocks = settings.steps // settings.record_every
    if settings.checkpoint >= 2:
        block = jax.checkpoint(block)
    final, trace = nested_scan(block, carry0, blocks, max(int(settings.checkpoint), 1))
    return Rollout(trace=trace, totals=final.totals)


def nested_scan(f, carry, length: int, levels: int = 1):
    """``lax.scan(f, carry, None, length)`` as ``levels`` nested scans, each
    level but the innermost under ``jax.checkpoint``.

    Reverse mode then stores ~ levels * length^(1/levels) carries instead of
    ``length`` (for one more forward pass per level): it matters when the
    carry is large, as with a long DFC ring buffer. Outputs are stacked as by
    the flat scan. Factors are divisors of ``length`` near length^(1/levels).
    """
    if levels <= 1 or length < 4:
        return jax.lax.scan(f, carry, None, length=length)
    outer = _divisor_near(length, length ** (1.0 / levels))
    inner = length // outer

    @jax.checkpoint
    def segment(c, _):
        return nested_scan(f, c, inner, levels - 1)

    final, ys = jax.lax.scan(segment, carry, None, length=outer)
    return final, jax.tree.map(lambda y: y.reshape((length,) + y.shape[2:]), ys)


def _divisor_near(n: int, target: float) -> int:
    """The divisor of n closest to ``target``."""
    return min((d for d in range(1, n + 1) if n % d == 0), key=lambda d: abs(d - target))


def simulate(plant: Robot, camera: Camera, params: ctl.ControllerParams, scenario: Scenario,
             settings: SimSettings = SimSettings(), *, model: Optional[Robot] = None,
             realism: Optional[Realism] = None) -> Rollout:
    """Validated, jitted :func:`rollout` (model defaults to the plant)."""
    settings.validate()
    model = plant if model is None else model
    return _rollout_jit(plant, model, camera, params, scenario, settings, realism)


_rollout_jit = jax.jit(rollout, static_argnames=("settings",))
