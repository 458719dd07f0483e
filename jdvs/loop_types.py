"""The closed loop's data: static settings, the scenario, the loop's state
between plant steps, the recorded trace and the running totals.

:mod:`jdvs.sim` is the loop that maps them; :mod:`jdvs.metrics` reads
``Rollout``. ``SimSettings`` and ``Checkpoint`` are static (hashable: they fix
shapes and the compiled program); the others are pytrees of traced arrays.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple, Optional, Union

import jax

from jdvs import dfc
from jdvs import dynamics as dyn
from jdvs import integrators
from jdvs import trajectories as tr
from jdvs.optimal import FACTOR_METHODS, SIGMA_RATIO_MIN, factor_method_error
from jdvs.errors import InputError

Array = jax.Array

# A member's status: ``ok``, ``singular`` (the damped inverse took over; a flag,
# the run goes on), or its first failure, which freezes it: ``joint_limit`` (a
# joint left [q_min, q_max]), ``out_of_view`` (a feature left the image or went
# behind the camera), ``diverged`` (a non-finite state or torque, or |qd| >
# divergence_qd). Several failures at one step: the last named wins.
STATUSES = ("ok", "singular", "joint_limit", "out_of_view", "diverged")
FAILURE_CODES = {name: STATUSES.index(name) for name in STATUSES[2:]}


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    """How reverse mode trades memory for recomputation in the rollout's scan.

    * ``Checkpoint.none()``: every step's intermediate values are stored
      (fastest; memory ~ steps x ~900 values per member).
    * ``Checkpoint.per_step()``: each plant step is recomputed from its stored
      carry (memory ~ steps carries; the step's intermediates live within one
      iteration of the backward loop).
    * ``Checkpoint.nested(levels)``, levels 2-4: each record block is
      recomputed, the blocks nested ``levels`` deep (memory ~ levels x
      (steps / record_every)^(1 / levels) carries): for a large carry, such
      as DFC's ring buffer.

    Forward mode and plain evaluation are unaffected.
    """

    kind: str = "none"   # "none", "per_step" or "nested"
    levels: int = 1      # scan nesting depth: 1, or 2-4 for "nested"

    @classmethod
    def none(cls) -> "Checkpoint":
        """Store everything (no recomputation)."""
        return cls("none", 1)

    @classmethod
    def per_step(cls) -> "Checkpoint":
        """Recompute each plant step from its carry."""
        return cls("per_step", 1)

    @classmethod
    def nested(cls, levels: int) -> "Checkpoint":
        """Recompute record blocks, nested ``levels`` (2-4) deep."""
        return cls("nested", int(levels))

    def validate(self) -> "Checkpoint":
        """Raise ValueError naming the field when kind and levels do not fit."""
        if self.kind not in ("none", "per_step", "nested"):
            raise InputError(f"Checkpoint.kind = {self.kind!r}: use Checkpoint.none(), "
                             "Checkpoint.per_step() or Checkpoint.nested(levels)")
        if self.kind == "nested" and self.levels not in (2, 3, 4):
            raise InputError(f"Checkpoint.nested({self.levels}): levels must be 2, 3 or 4")
        if self.kind != "nested" and self.levels != 1:
            raise InputError(f"Checkpoint({self.kind!r}, levels={self.levels}): only nested "
                             "checkpointing has levels")
        return self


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
    sigma_ratio_min: float = SIGMA_RATIO_MIN  # singularity threshold (optimal.task_torque)
    weight_factor: str = "eigh"        # R with R R^T = W^-1 (optimal.FACTOR_METHODS): "eigh", any
                                       # (a, D); "cholesky", no eigh, for a in {0, 1, 2} with D = 1
                                       # at a = 1 (optimal.check_factor_method); d/da is then 0
    quantize: str = "off"              # pixel quantisation: "off", "hard", "smooth"
    saturation: str = "hard"           # torque limit: "hard" (clip) or "smooth" (tanh knee)
    law: Optional[Callable] = None     # the torque law; None: controller.direct_visual_torque (Eq. 24).
                                       # Your own: same signature and ControlOutput (docs/your-robot.md,
                                       # "Your own controller or weight")
    checkpoint: Checkpoint = Checkpoint()  # reverse-mode memory strategy (Checkpoint.none())
    freeze_on: str = "first_failure"   # "first_failure": any failure freezes the member (tables);
                                       # "divergence": only divergence does, and out_of_view /
                                       # joint_limit members go on with their error and gradient
                                       # (tuning: a lost member's gradient still points back)
    sensitivity_window: int = 0        # plant steps; > 0: derivatives see the dynamics of at most
                                       # this long (the carry's state is cut from differentiation
                                       # at every multiple, its running totals are not): truncated
                                       # sensitivities, a low-variance model for long chaotic
                                       # rollouts (jdvs tune's Jacobian); 0: exact derivatives
    hold_prediction: bool = False      # sampled control: the law is evaluated at the joint state
                                       # predicted for the middle of the hold (sim.predicted_state)
    exact_model: bool = False          # the plant is the controller's model: the loop then uses
                                       # ``model`` for both, and M and C qd + G at the step's start
                                       # are formed once for the law and the plant (sampled control;
                                       # runner.rollout_settings sets it from the data; the plant
                                       # argument is then not read, and sim.compiled_rollout
                                       # checks that it equals the model)

    @property
    def steps(self) -> int:
        """Plant steps in the run: duration / dt."""
        return int(round(self.duration / self.dt))

    def validate(self) -> "SimSettings":
        """Raise ValueError naming the setting when the combination is unusable."""
        def need(cond, msg):
            if not cond:
                raise InputError(msg)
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
        need(self.freeze_on in ("first_failure", "divergence"),
             f"freeze_on = {self.freeze_on!r}: use 'first_failure' or 'divergence'")
        need(self.saturation in ("hard", "smooth"),
             f"saturation = {self.saturation!r}: use 'hard' or 'smooth'")
        need(self.weight_factor in FACTOR_METHODS, factor_method_error(self.weight_factor))
        need(isinstance(self.checkpoint, Checkpoint),
             f"checkpoint = {self.checkpoint!r}: use Checkpoint.none(), Checkpoint.per_step() or "
             "Checkpoint.nested(levels)")
        self.checkpoint.validate()
        need(self.law is None or callable(self.law),
             f"law = {self.law!r}: must be a function like controller.direct_visual_torque, or None")
        need(self.camera_latency >= 0, f"camera_latency = {self.camera_latency}: must be >= 0 frames")
        need(self.steps % self.record_every == 0,
             f"record_every = {self.record_every}: must divide the {self.steps} plant steps "
             "(duration / dt)")
        need(self.sensitivity_window >= 0 and self.sensitivity_window % self.record_every == 0,
             f"sensitivity_window = {self.sensitivity_window}: must be 0 or a multiple of "
             f"record_every = {self.record_every} plant steps (it cuts between trace samples)")
        return self


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Scenario:
    """What one run tracks and where it starts (all traced leaves).

    path: desired image path. q0, qd0: initial joint state. targets (k, 3):
    static world points. transient: metrics start at t >= transient (s).
    q_min, q_max (n,): joint limits (rad); leaving them is the ``joint_limit``
    failure (+-inf: none).
    """

    path: tr.FourierPath
    q0: Array
    qd0: Array
    targets: Array
    transient: Array
    q_min: Array
    q_max: Array

    def replace(self, **changes) -> "Scenario":
        """A copy with some fields replaced."""
        return dataclasses.replace(self, **changes)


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
    out_of_view: Array  # (T,) bool, a feature was out of view (the step that failed on it)
    failure: Array    # (T,) int, the member's first failure so far (index into
                      # metrics.STATUSES; 0: none); the state is frozen from it on


class Totals(NamedTuple):
    """Running sums over plant steps with t >= transient, before the first failure."""

    count: Array       # steps counted
    err_sum: Array     # sum of the mean Euclidean pixel error over points
    err_sq_sum: Array
    err_max: Array
    tau_sq_sum: Array  # (n,)
    tau_abs_max: Array  # (n,)
    singular: Array    # ever, before the first failure
    failure: Array     # int, the first failure (index into metrics.STATUSES; 0: none); with
                       # freeze_on = "divergence" the worst so far
    failure_time: Array  # s, the time of the first failure (inf if none)
    frozen: Array      # the state stopped at a failure (metrics stop accumulating)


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


