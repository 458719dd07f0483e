"""Run configuration: TOML files (``configs/*.toml``) loaded into typed,
validated, immutable objects.

A config has the sections ``[run]``, ``[robot]``, ``[camera]``,
``[controller]``, ``[realism]``, ``[start]``, ``[chaos]``, ``[tune]`` (what
``jdvs tune`` optimises and on which cases) and ``[tuned]`` (the numbers of
the ``tuned`` controller, written by ``jdvs tune``); every key is optional and
defaults to the value in the dataclass below (the defaults are the ideal
loop: every non-ideality off). Unknown sections and keys are rejected with
the closest valid name suggested; a bad value names the key and the allowed
range. ``to_dict`` gives back a plain dict that ``from_dict`` reloads to the
same object (the sweep echoes it into its JSON so a run can be repeated).
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import math
import os
import tomllib
from typing import Any, Optional

import tomli_w

from jdvs import law as ctl
from jdvs.errors import InputError
from jdvs.files import atomic_write
from jdvs.validate import read_text


class ConfigError(InputError):
    """A user error in a config file (one line, names the key)."""


# Sanity bounds that no physical setting reaches: a value past one is a typo or
# hostile input, refused before anything is built, compiled or allocated.
MAX_CONFIG_BYTES = 1 << 20          # a config file, bytes
MAX_STRING = 4096                   # a string value (a path, a name), characters
MAX_LIST = 10_000                   # items of a list value
MAX_COUNT = 10 ** 6                 # any count key without its own bound (seeds, periods, ...)
MAX_MEMBERS = 10 ** 7               # members of one sweep (controllers x omegas x paths x seeds)
MAX_STEPS = 10 ** 8                 # plant steps of one rollout (28 h at dt = 1 ms)
MAX_SEED = 2 ** 31 - 10 ** 6        # first seed: every drawn seed (offsets up to ~1e5) stays an int32


# [robot] preset names (jdvs.robots.PRESETS; listed here so that loading a
# config does not import the robot code)
ROBOT_PRESETS = ("paper_3r", "paper_3r_geared", "paper_3r_horizontal", "puma560", "panda")


def _field(default, doc: str, *, lo=None, hi=None, lo_open=False, choices=None, length=None,
           optional=False, row_length=None, inf_ok=False, kind=None):
    """A config key: its default, meaning and allowed values. ``optional``: a
    list key that may be empty (unset: the robot's own value); ``row_length``:
    a list of rows of that many numbers (e.g. [target] points); ``inf_ok``:
    +inf is a value (no limit); every other number must be finite; ``kind``:
    the element type of a list key whose default is empty (else read from the
    default)."""
    meta = dict(doc=doc, lo=lo, hi=hi, lo_open=lo_open, choices=choices, length=length,
                optional=optional, row_length=row_length, inf_ok=inf_ok, kind=kind)
    if isinstance(default, (list, tuple)):
        return dataclasses.field(default=tuple(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """what is simulated: horizon, steps and rates, the sweep's controllers x omegas x
    trajectories x seeds, precision."""
    duration: float = _field(20.0, "simulated time per run, s", lo=0.0, lo_open=True)
    transient: float = _field(0.0, "metrics start at this time, s", lo=0.0)
    transient_periods: float = _field(0.0, "metrics start this many path periods later (per member's "
                                      "omega; added to transient)", lo=0.0)
    dt: float = _field(1e-3, "plant integration step, s", lo=0.0, lo_open=True, hi=0.05)
    integrator: str = _field("rk4", "plant integrator", choices=("rk4", "semi_implicit_euler"))
    control: str = _field("sampled", "'sampled' (digital loop) or 'continuous' (ideal)",
                          choices=("sampled", "continuous"))
    control_rate_hz: float = _field(1000.0, "joint-rate control updates per s", lo=0.0, lo_open=True)
    record_dt: float = _field(0.01, "trace sample period, s", lo=0.0, lo_open=True)
    hold_prediction: bool = _field(False, "sampled control: evaluate the law at the state predicted "
                                   "for the middle of the torque hold")
    controllers: tuple = _field(ctl.PAPER_CONTROLLERS, "controller names ('ibvs': jdvs chaos only)",
                                choices=ctl.CONTROLLER_NAMES + ("tuned", "ibvs"))
    omegas: tuple = _field((0.5, 1.0, 2.0), "path angular speeds, rad/s", lo=0.0, lo_open=True)
    trajectories: tuple = _field(("circle", "rounded_square"), "image paths",
                                 choices=("circle", "rounded_square"))
    path_scale: float = _field(1.0, "size of the image paths relative to the paper's", lo=0.0,
                               lo_open=True)
    path_centre: tuple = _field((320.0, 265.0), "centre of the image paths, px (paper: 320, 265)",
                                length=2)
    seeds: int = _field(1, "noise / model-mismatch seeds per member", lo=1, hi=10 ** 5)
    seed: int = _field(0, "first seed: members draw seeds seed .. seed + seeds - 1 (jdvs tune and "
                       "its baselines shift every draw by it; CLI --seed)", lo=0, hi=MAX_SEED)
    dtype: str = _field("float64", "floating type of the simulation; float32: the measured speed mode "
                        "(sweeps, jdvs run / reproduce; jdvs chaos / tune refuse it; CLI --dtype)",
                        choices=("float64", "float32"))
    weight_factor: str = _field("eigh", "how the law forms R with R R^T = W^-1 (the same torque): "
                                "'eigh' (an eigendecomposition of M: every weight) or 'cholesky' "
                                "(none: M^-2, DM^-2, M^-1, I, D, previous; not DM^-1 or tuned)",
                                choices=("eigh", "cholesky"))
    periods_for_residual: int = _field(3, "periods in the periodicity residual", lo=1)
    chunk_size: int = _field(64, "members per compiled batch", lo=1)
    engine: str = _field("auto", "what runs a sweep's rollouts: 'auto' (the generated C kernel where "
                         "a C compiler builds it, else the XLA program), 'kernel' (jdvs.kernel, the "
                         "step as generated C: forward only, one process; an error where it cannot be "
                         "built) or 'xla' (the traced program)",
                         choices=("xla", "kernel", "auto"))


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    """the arm, its camera mount and its start pose."""
    preset: str = _field("", "robot model (jdvs.robots; unset: paper_3r, or the URDF arm when urdf "
                         "is given)", choices=("",) + ROBOT_PRESETS)
    urdf: str = _field("", "instead of preset: a URDF file, relative to the config file's folder "
                       "(or absolute; 'jdvs:data/NAME.urdf': one shipped with jdvs)")
    tip_link: str = _field("", "with urdf: the last link of the chain (the camera's link)")
    base_link: str = _field("", "with urdf: the link whose frame is the world (unset: the root)")
    camera_xyz: tuple = _field((), "camera frame origin in the tip link's frame, m (unset: 0)",
                               length=3, optional=True)
    camera_rpy: tuple = _field((), "camera frame orientation in the tip link's frame, rad (URDF "
                               "roll-pitch-yaw; the camera looks along its z; unset: 0)",
                               length=3, optional=True)
    armature: tuple = _field((), "reflected rotor inertia per joint, kg m^2, one value or n (unset: "
                             "the preset's, or 0 for a URDF)", lo=0.0, optional=True)
    home: tuple = _field((), "initial joint pose, rad, n values (resolves the redundancy; unset: "
                         "the preset's)", optional=True)
    joint_limits: bool = _field(False, "the robot's joint limits (preset or URDF) fail a member "
                                "that leaves them (status joint_limit)")
    continuous_joints: tuple = _field((), "with joint_limits: joints (1-based) that turn without "
                                      "limit (a slip ring, not a cable wrap; unset: none)", lo=1,
                                      optional=True, kind=int)

    @property
    def name(self) -> str:
        """The robot's name in messages: the preset, or the URDF file."""
        return self.preset or (os.path.basename(self.urdf) if self.urdf else "paper_3r")


@dataclasses.dataclass(frozen=True)
class TargetConfig:
    """the observed pattern: k points and an optional roll of the pattern along the path."""
    points: tuple = _field(((0.0, 0.0, 0.0),), "k points in the target's frame, m: the first is "
                           "the path's reference point; x, y along the image axes at home, z "
                           "away from the camera", row_length=3)
    roll_amplitude: float = _field(0.0, "roll of the pattern about its first point, rad amplitude "
                                   "at the path's frequency (in normalised image coordinates)")


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """the eye-in-hand pinhole camera, its frame rate and latency."""
    fu: float = _field(1082.3, "focal length, px", lo=0.0, lo_open=True)
    fv: float = _field(1073.7, "focal length, px", lo=0.0, lo_open=True)
    u0: float = _field(298.0, "principal point, px")
    v0: float = _field(225.0, "principal point, px")
    width: int = _field(640, "image width, px", lo=1)
    height: int = _field(480, "image height, px", lo=1)
    rate_hz: float = _field(200.0, "images per s", lo=0.0, lo_open=True)
    latency_frames: int = _field(1, "frames between exposure and use", lo=0)
    image_velocity: str = _field("finite_difference", "image velocity source",
                                 choices=("finite_difference", "true"))
    depth: float = _field(1.0, "distance of the target plane, m", lo=0.0, lo_open=True)


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """the gains of the direct visual law (Eq. 24), the weight D, null-space and DFC terms."""
    K_P: tuple = _field((0.1,), "image stiffness gain, 1/s^2: one value or 2k (per image row)",
                        lo=0.0)
    K_D: tuple = _field((0.5,), "image damping gain, 1/s: one value or 2k (per image row)", lo=0.0)
    ibvs_gain: float = _field(1.0, "image gain K of the kinematic ibvs law, 1/s", lo=0.0)
    D: tuple = _field(ctl.PAPER_D, "diagonal of D (the D weights)", lo=0.0, lo_open=True)
    k_Dr: float = _field(ctl.DEFAULT_K_DR, "null-space joint damping, N m s/rad", lo=0.0)
    k_Pr: float = _field(0.0, "null-space posture stiffness towards [robot] home, N m/rad", lo=0.0)
    alpha_r: float = _field(0.0, "manipulability gradient gain", lo=0.0)
    manipulability_sign: float = _field(1.0, "+1 climbs grad w, -1 as printed", choices=(1.0, -1.0))
    manipulability_jacobian: str = _field("image", "Jacobian of w: 'image' (L_J) or 'robot' (rows "
                                          "manipulability_rows of the world-frame geometric Jacobian)",
                                          choices=("image", "robot"))
    manipulability_rows: tuple = _field((0, 2, 4), "rows (0-5: v_x v_y v_z w_x w_y w_z) of the world "
                                        "Jacobian for 'robot' (paper_3r's plane of motion: 0, 2, 4)",
                                        lo=0, hi=5)
    dfc_gain: float = _field(0.0, "DFC lambda, 1/s", lo=0.0)
    dfc_projected: bool = _field(True, "project tau_DFC into the null space")
    dfc_position_gain: float = _field(0.0, "delayed position term lambda_q (ours), 1/s^2", lo=0.0)


@dataclasses.dataclass(frozen=True)
class RealismConfig:
    """non-idealities: image noise and rounding, friction, torque limits, depth and model error."""
    pixel_noise_std: float = _field(0.0, "image noise per coordinate, px", lo=0.0)
    quantize: str = _field("off", "pixel rounding", choices=("off", "hard", "smooth"))
    friction_viscous: tuple = _field((0.0,), "viscous friction per joint, N m s/rad", lo=0.0)
    friction_coulomb: tuple = _field((0.0,), "Coulomb friction per joint, N m", lo=0.0)
    coulomb_velocity: float = _field(0.01, "Coulomb smoothing velocity, rad/s", lo=0.0, lo_open=True)
    tau_max: tuple = _field((), "torque limit per joint, N m, one value or n (inf: none; unset: "
                            "the URDF's effort or the preset's, else none)", lo=0.0, lo_open=True,
                            optional=True, inf_ok=True)
    saturation: str = _field("hard", "torque limit style", choices=("hard", "smooth"))
    depth_scale: float = _field(1.0, "controller depth estimate / true depth", lo=0.0, lo_open=True)
    mass_rel: float = _field(0.0, "plant mass error, relative (uniform +-)", lo=0.0, hi=0.9)
    com_abs: float = _field(0.0, "plant centre-of-mass error, m (uniform +-)", lo=0.0)
    inertia_rel: float = _field(0.0, "plant inertia error, relative", lo=0.0, hi=0.9)
    armature_rel: float = _field(0.0, "plant armature error, relative", lo=0.0, hi=0.9)


@dataclasses.dataclass(frozen=True)
class StartConfig:
    """the initial state relative to the path."""
    offset_px: tuple = _field((0.0, 0.0), "initial image offset from s_d(0), px: 2 values (every "
                              "point) or 2k")
    at_rest: bool = _field(False, "start with qd = 0 (else qd = L_J^+ s_d'(0))")


@dataclasses.dataclass(frozen=True)
class ChaosConfig:
    """jdvs chaos: run length, DFC gains swept, Lyapunov estimate."""
    periods: int = _field(50, "run length of the chaos study, path periods", lo=2)
    measure_periods: int = _field(10, "last periods used for residual and Poincare spread", lo=1)
    dfc_lambdas: tuple = _field((0.5, 1.0, 2.0, 5.0), "DFC velocity gains swept, 1/s", lo=0.0)
    dfc_position_gains: tuple = _field((0.0,), "lambda_q per swept member (one value: all), 1/s^2",
                                       lo=0.0)
    tune_lambda_iterations: int = _field(0, "gradient steps on the DFC gain (ibvs), 0: off", lo=0)
    lyapunov_renorm_steps: int = _field(100, "plant steps between tangent renormalisations", lo=1)


TUNABLE = ("K_P", "K_D", "D", "a", "k_Dr", "k_Pr", "alpha_r", "dfc_gain")


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """jdvs tune: parameters, training / validation / held-out cases, optimiser, penalties."""
    controller: str = _field("DM^-2", "starting controller: its weight (a, D) and the [controller] gains",
                             choices=ctl.CONTROLLER_NAMES[:6])
    params: tuple = _field(("K_P", "K_D", "D", "a", "k_Dr"), "parameters tuned (others stay fixed)",
                           choices=TUNABLE)
    omega_range: tuple = _field((0.5, 3.0), "the operating range's speeds [lo, hi], rad/s: what the "
                                "gains are for; every member is drawn from it", lo=0.0, lo_open=True,
                                length=2)
    trajectories: tuple = _field(("circle", "rounded_square"), "the operating range's paths",
                                 choices=("circle", "rounded_square"))
    method: str = _field("gauss_newton", "the tuner: Levenberg-Marquardt on the residuals after the "
                         "global stage ('gauss_newton'), or Adam on the loss ('adam')",
                         choices=("gauss_newton", "adam"))
    search: str = _field("cmaes", "the tuner's global stage: CMA-ES from the start gains, or "
                         "scrambled Sobol candidates over the box", choices=("cmaes", "sobol"))
    budget: int = _field(512, "forward rollouts of the training batch per run of each method and "
                         "seed (a Jacobian or gradient counts its measured cost)", lo=1, hi=10 ** 6)
    jacobian_cost: float = _field(0.0, "a Jacobian's (Adam: a gradient's) cost in forward rollouts: "
                                  "0 measures it in each run, where the machine's timing moves the "
                                  "budget split and so the result; a number counts that on every "
                                  "run (the measurement is still reported)", lo=0.0)
    search_fraction: float = _field(0.5, "share of the tuner's budget spent on the global stage "
                                    "before the gradient refines its best (0: the pure gradient "
                                    "from the start gains)", lo=0.0, hi=1.0)
    refine_starts: int = _field(1, "global-stage points refined by the gradient in turn, best "
                                "first: a refinement that stalls leaves the rest of the budget to "
                                "the next distinct point", lo=1, hi=64)
    tuner_seeds: int = _field(3, "seeds of the tuner (search stage and training draws)", lo=1, hi=9)
    baseline_seeds: int = _field(5, "seeds of each baseline (random search, CMA-ES)", lo=1, hi=9)
    train_trajectories: tuple = _field((), "training paths (unset: the range's trajectories)",
                                       choices=("circle", "rounded_square"), optional=True)
    train_omegas: tuple = _field((), "training speeds, rad/s (unset: train_n_omegas drawn per path, "
                                 "one per equal stratum of omega_range)", lo=0.0, lo_open=True,
                                 optional=True)
    train_n_omegas: int = _field(4, "drawn training speeds per path: one near each end of "
                                 "omega_range, the rest one per equal stratum between", lo=1, hi=64)
    train_seeds: int = _field(1, "noise / mismatch draws per training case "
                              "(seeds [run] seed + 100 k + 0 .. for training set k)", lo=1, hi=64)
    train_offset_px: float = _field(3.0, "training members start this far off the path, px, in a "
                                    "drawn direction", lo=0.0, hi=200.0)
    train_duration: float = _field(3.0, "simulated time of a training rollout, s", lo=0.0, lo_open=True)
    validation_seeds: int = _field(1, "new draws of the training cases for Adam's early stopping "
                                   "(seeds [run] seed + 1000 + 100 k ..)", lo=1, hi=64)
    heldout_trajectories: tuple = _field((), "held-out paths (unset: the range's trajectories)",
                                         choices=("circle", "rounded_square"), optional=True)
    heldout_omegas: tuple = _field((), "held-out speeds, rad/s, inside omega_range (unset: "
                                   "heldout_n_omegas evenly spaced over it, its ends included)",
                                   lo=0.0, lo_open=True, optional=True)
    heldout_n_omegas: int = _field(4, "held-out speeds when heldout_omegas is unset", lo=2, hi=64)
    heldout_seeds: int = _field(2, "held-out draws (seeds [run] seed + 2000 ..)", lo=1, hi=64)
    heldout_duration: float = _field(10.0, "simulated time of a held-out rollout, s", lo=0.0, lo_open=True)
    iterations: int = _field(60, "Adam steps (at most; the budget may stop it earlier)", lo=1)
    learning_rate: float = _field(0.2, "adam step in the unconstrained (log) parameters", lo=0.0,
                                  lo_open=True)
    schedule: str = _field("cosine", "learning-rate schedule", choices=("cosine", "constant"))
    clip_norm: float = _field(1.0, "gradient clipping (global norm)", lo=0.0, lo_open=True)
    gradient: str = _field("auto", "'reverse' (checkpointed), 'forward' (jvp per parameter) or 'auto'",
                           choices=("auto", "reverse", "forward"))
    validate_every: int = _field(5, "optimiser steps between validation rollouts", lo=1)
    patience: int = _field(4, "validations without improvement before stopping", lo=1)
    checkpoint_every: int = _field(5, "optimiser steps between parameter checkpoints", lo=1)
    torque_weight: float = _field(100.0, "penalty, px^2, per squared relative RMS-torque rise beyond "
                                  "torque_tolerance (per joint, vs the starting gains)", lo=0.0)
    torque_tolerance: float = _field(0.15, "relative RMS-torque rise allowed without penalty", lo=0.0)
    saturation_weight: float = _field(0.0, "penalty, px^2, per squared peak torque beyond 0.9 tau_max",
                                      lo=0.0)
    periodicity_weight: float = _field(0.0, "penalty, px^2 per rad^2 of periodicity residual", lo=0.0)
    border_margin_px: float = _field(20.0, "training: features closer to the image border than "
                                     "this, px, are penalised (smoothly)", lo=0.0, lo_open=True)
    limit_margin: float = _field(0.05, "training: joints closer to a limit than this, rad, are "
                                 "penalised (smoothly)", lo=0.0, lo_open=True)
    sensitivity_window: float = _field(2.0, "Levenberg-Marquardt's Jacobian follows each error "
                                       "sample's dependence on the gains through at most this "
                                       "long, s (truncated sensitivities; 0: the whole rollout); "
                                       "the trust region accepts steps on the exact loss",
                                       lo=0.0)
    horizon_modes: float = _field(3.0, "the training rollout must hold this many time constants of "
                                  "the gains' slowest image-error mode (K_P, K_D)", lo=0.0, lo_open=True)
    horizon_weight: float = _field(100.0, "penalty, px^2, per squared log-unit by which the slowest "
                                   "mode is slower than horizon_modes / train_duration", lo=0.0)
    grad_check_steps: tuple = _field((1e-3, 1e-4, 1e-5), "finite-difference steps of the grad check "
                                     "(unconstrained units; the best agreement is reported)",
                                     lo=0.0, lo_open=True)


@dataclasses.dataclass(frozen=True)
class TunedConfig:
    """the numbers of the 'tuned' controller (written by jdvs tune into tuned.toml)."""
    a: float = _field(2.0, "weight exponent of W = M^(-a/2) D M^(-a/2)")
    D: tuple = _field((1.0,), "diagonal of D (normalised to geometric mean 1)", lo=0.0, lo_open=True)
    K_P: tuple = _field((0.1,), "image stiffness per image row, 1/s^2", lo=0.0)
    K_D: tuple = _field((0.5,), "image damping per image row, 1/s", lo=0.0)
    k_Dr: float = _field(ctl.DEFAULT_K_DR, "null-space joint damping, N m s/rad", lo=0.0)
    k_Pr: float = _field(0.0, "null-space posture stiffness towards [robot] home, N m/rad", lo=0.0)
    alpha_r: float = _field(0.0, "manipulability gradient gain", lo=0.0)
    dfc_gain: float = _field(0.0, "DFC lambda, 1/s", lo=0.0)


@dataclasses.dataclass(frozen=True)
class Config:
    """A whole config: one frozen dataclass per section (defaults: the ideal loop)."""
    run: RunConfig = RunConfig()
    robot: RobotConfig = RobotConfig()
    target: TargetConfig = TargetConfig()
    camera: CameraConfig = CameraConfig()
    controller: ControllerConfig = ControllerConfig()
    realism: RealismConfig = RealismConfig()
    start: StartConfig = StartConfig()
    chaos: ChaosConfig = ChaosConfig()
    tune: TuneConfig = TuneConfig()
    tuned: TunedConfig = TunedConfig()


_SECTION_TYPES = {"run": RunConfig, "robot": RobotConfig, "target": TargetConfig, "camera": CameraConfig,
                  "controller": ControllerConfig, "realism": RealismConfig, "start": StartConfig,
                  "chaos": ChaosConfig, "tune": TuneConfig, "tuned": TunedConfig}


def _unknown(kind: str, name: str, valid) -> ConfigError:
    close = difflib.get_close_matches(name, list(valid), n=1, cutoff=0.5)
    hint = f"; did you mean {close[0]!r}?" if close else f"; valid: {', '.join(valid)}"
    return ConfigError(f"unknown {kind} {name!r}{hint}")


def _check_scalar(key: str, value, meta: dict, kind: type):
    """One value of a key: its type, finite, in range, one of its choices."""
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} = {_shown(value)}: expected true or false")
        return value
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} = {_shown(value)}: expected a string")
        if len(value) > MAX_STRING or "\0" in value:
            raise ConfigError(f"{key}: a string of {len(value)} characters"
                              + (" with a NUL" if "\0" in value else "")
                              + f"; give at most {MAX_STRING} printable characters")
    elif isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{key} = {_shown(value)}: expected a number")
    elif isinstance(value, int) and abs(value) > 10 ** 18:
        raise ConfigError(f"{key} = {_shown(value)}: out of range")
    elif not math.isfinite(value) and not (meta["inf_ok"] and value == math.inf):
        raise ConfigError(f"{key} = {value}: must be a finite number")
    elif kind is int:
        if float(value) != int(value):
            raise ConfigError(f"{key} = {value!r}: expected an integer")
        value = int(value)
        if meta["hi"] is None and value > MAX_COUNT:
            raise ConfigError(f"{key} = {value}: must be <= {MAX_COUNT}")
    else:
        value = float(value)
    if meta["choices"] is not None and value not in meta["choices"]:
        raise ConfigError(f"{key} = {value!r}: use one of {list(meta['choices'])}")
    lo, hi = meta["lo"], meta["hi"]
    if lo is not None and (value < lo or (meta["lo_open"] and value == lo)):
        rel = ">" if meta["lo_open"] else ">="
        raise ConfigError(f"{key} = {value!r}: must be {rel} {lo}"
                          + (f" and <= {hi}" if hi is not None else ""))
    if hi is not None and value > hi:
        raise ConfigError(f"{key} = {value!r}: must be <= {hi}")
    return value


def _shown(value) -> str:
    """A value in a message, cut to one short line (a hostile value may be huge)."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _element_type(default) -> type:
    if isinstance(default, tuple):
        if default and isinstance(default[0], tuple):
            return type(default[0][0])
        return type(default[0]) if default else float
    return type(default)


def _field_type(f: dataclasses.Field) -> type:
    """The element type of a key: from its default, or from its choices when
    the default is an empty list."""
    if f.metadata.get("kind") is not None:
        return f.metadata["kind"]
    if f.default == () and f.metadata.get("choices"):
        return type(f.metadata["choices"][0])
    return _element_type(f.default)


def _list_value(full: str, value, meta: dict, kind: type) -> tuple:
    """A list key's value: a scalar counts as one item; empty only where optional."""
    items = value if isinstance(value, list) else [value]
    if len(items) > MAX_LIST:
        raise ConfigError(f"{full}: {len(items)} values; give at most {MAX_LIST}")
    if not items:
        if meta["optional"]:
            return ()
        raise ConfigError(f"{full}: must not be empty")
    if meta["row_length"] is not None:
        rows = []
        for i, row in enumerate(items):
            if not isinstance(row, list) or len(row) != meta["row_length"]:
                raise ConfigError(f"{full}[{i}] = {_shown(row)}: expected a list of "
                                  f"{meta['row_length']} numbers")
            rows.append(tuple(_check_scalar(f"{full}[{i}]", v, meta, kind) for v in row))
        return tuple(rows)
    if meta["length"] is not None and len(items) != meta["length"]:
        raise ConfigError(f"{full}: expected {meta['length']} values, got {len(items)}")
    return tuple(_check_scalar(full, v, meta, kind) for v in items)


def _parse_section(section: str, cls, table: dict):
    if not isinstance(table, dict):
        raise ConfigError(f"[{section}] must be a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values = {}
    for key, value in table.items():
        if key not in fields:
            raise _unknown(f"key in [{section}]", key, fields)
        f = fields[key]
        full = f"[{section}] {key}"
        kind = _field_type(f)
        if isinstance(f.default, tuple):
            value = _list_value(full, value, f.metadata, kind)
        else:
            value = _check_scalar(full, value, f.metadata, kind)
        values[key] = value
    return cls(**values)


def from_dict(data: dict) -> Config:
    """Validated Config from nested dicts (as TOML parses them)."""
    sections = {}
    for name, table in data.items():
        if name not in _SECTION_TYPES:
            raise _unknown("section", name, _SECTION_TYPES)
        sections[name] = _parse_section(name, _SECTION_TYPES[name], table)
    cfg = Config(**sections)
    _check_consistency(cfg)
    return cfg


def source_of(config) -> str:
    """What to record as a config's origin: its path, or a note that it was
    built in Python (the full config is echoed beside it either way)."""
    if isinstance(config, (str, os.PathLike)):
        return os.fspath(config)
    return "a Config built in Python (see the echoed config)"


def as_config(config) -> Config:
    """A Config from a Config (returned as is), a TOML file path or a dict of
    sections: the jobs and the Python API take any of the three."""
    if isinstance(config, Config):
        return config
    if isinstance(config, (str, os.PathLike)):
        return load(os.fspath(config))
    if isinstance(config, dict):
        return from_echo(config)
    raise ConfigError(f"config: expected a Config, a TOML path or a dict, got {type(config).__name__}")


def loads(text: str) -> Config:
    """Parse and validate TOML text."""
    try:
        return from_dict(tomllib.loads(text))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML ({exc})") from None


def dumps(cfg: Config, only_changed: bool = False, where: Optional[str] = None) -> str:
    """TOML text of a Config (``loads(dumps(c)) == c``); ``only_changed``:
    just the keys that differ from the defaults; ``where``: the folder the text
    is meant for, to which a [robot] urdf path is written relative (as ``load``
    reads it)."""
    data = echo(cfg, where)
    if only_changed:
        base = to_dict(Config())
        data = {s: {k: v for k, v in t.items() if v != base[s][k]} for s, t in data.items()}
        data = {s: t for s, t in data.items() if t}
    return to_toml(data)


def save(cfg: Config, path: str, only_changed: bool = False) -> str:
    """Write ``dumps(cfg)`` to ``path`` atomically; returns the path. A
    [robot] urdf path is written relative to the file's folder, as ``load``
    reads it."""
    atomic_write(path, dumps(cfg, only_changed, where=os.path.dirname(os.path.abspath(path))))
    return path


SHIPPED_PREFIX = "jdvs:"  # a [robot] urdf inside the installed package: jdvs:data/panda.urdf


def shipped_configs() -> dict[str, str]:
    """The configs that ship with jdvs (``jdvs/configs``, the repository's
    ``configs/``): name -> file, e.g. ``paper`` -> .../configs/paper.toml."""
    folder = os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs")
    names = sorted(f for f in os.listdir(folder) if f.endswith(".toml")) if os.path.isdir(folder) else []
    return {f[:-len(".toml")]: os.path.join(folder, f) for f in names}


def locate(path: str) -> str:
    """A config argument as a file: the path itself when it exists, else the
    shipped config of that name (``paper`` or ``paper.toml``)."""
    if os.path.exists(path):
        return path
    shipped = shipped_configs()
    name = path.removesuffix(".toml")
    if name in shipped:
        return shipped[name]
    raise ConfigError(f"{path}: no such config file (nor a shipped config; those are "
                      f"{', '.join(shipped) or 'missing from this install'})")


def urdf_file(urdf: str) -> str:
    """The file a [robot] urdf names: as is, or inside the jdvs package for ``jdvs:...``."""
    if urdf.startswith(SHIPPED_PREFIX):
        rel = urdf[len(SHIPPED_PREFIX):]
        package = os.path.dirname(os.path.abspath(__file__))
        where = os.path.normpath(os.path.join(package, rel))
        if os.path.commonpath([where, package]) != package:
            raise ConfigError(f"[robot] urdf = {urdf!r}: a shipped file lies inside jdvs; "
                              "give a path without '..'")
        return where
    return urdf


def load(path: str) -> Config:
    """Load and validate a TOML config; errors carry the file name."""
    path = locate(os.fspath(path))
    text = read_text(path, "config file", MAX_CONFIG_BYTES, ConfigError)
    try:
        cfg = loads(text)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    urdf = cfg.robot.urdf
    if urdf and not urdf.startswith(SHIPPED_PREFIX) and not os.path.isabs(urdf):
        # relative to the config file's folder; held absolute, so that no later change of
        # working directory moves it (writers make it relative again: ``echo``)
        where = os.path.abspath(os.path.join(os.path.dirname(path), urdf))
        cfg = dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, urdf=where))
    return cfg


def to_dict(cfg: Config) -> dict:
    """Plain nested dict (lists for tuples), as TOML would parse it."""
    out = {}
    for name in _SECTION_TYPES:
        sec = getattr(cfg, name)
        d = {}
        for f in dataclasses.fields(sec):
            v = getattr(sec, f.name)
            d[f.name] = _plain(v)
        out[name] = d
    return out


def echo(cfg: Config, where: Optional[str] = None) -> dict:
    """``to_dict(cfg)`` as a file in folder ``where`` records it: a [robot] urdf
    path relative to that folder (``jdvs:`` names as they are), so that the
    record stays true when the folders move together. ``where`` None: as held."""
    data = to_dict(cfg)
    urdf = cfg.robot.urdf
    if where is not None and urdf and not urdf.startswith(SHIPPED_PREFIX):
        data["robot"]["urdf"] = os.path.relpath(os.path.abspath(urdf), os.path.abspath(where))
    return data


def content_echo(cfg: Config) -> dict:
    """``to_dict(cfg)`` with a [robot] urdf path replaced by the sha256 of the
    file's bytes: what a resumed job must match (the same arm, wherever its
    file lies; an edited file is another arm)."""
    data = to_dict(cfg)
    if cfg.robot.urdf:
        path = urdf_file(cfg.robot.urdf)
        try:
            with open(path, "rb") as fh:
                data["robot"]["urdf"] = "sha256:" + hashlib.sha256(fh.read()).hexdigest()
        except OSError as exc:
            raise ConfigError(f"[robot] urdf = {cfg.robot.urdf!r}: cannot read it "
                              f"({exc.strerror or exc})") from None
    return data


def _plain(v):
    """Tuples (nested too) as lists, as TOML parses them."""
    return [_plain(x) for x in v] if isinstance(v, (tuple, list)) else v


def to_toml(data: dict) -> str:
    """TOML text of a ``to_dict``-shaped dict (tables of scalars and lists),
    written by ``tomli_w`` (strings escaped as the TOML specification asks)."""
    return tomli_w.dumps({section: {k: _plain(v) for k, v in table.items()}
                          for section, table in data.items()})


def _inline_value(v) -> str:
    """One value as inline TOML (``[a, b]`` for a sequence), for the key reference."""
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_inline_value(x) for x in v) + "]"
    return tomli_w.dumps({"v": v}).split(" = ", 1)[1].strip()


def from_echo(data: dict) -> Config:
    """Inverse of ``to_dict``, also after a JSON round trip (restores "inf")."""
    def fix(v):
        if isinstance(v, (list, tuple)):
            return [fix(x) for x in v]
        return {"inf": math.inf, "-inf": -math.inf}.get(v, v) if isinstance(v, str) else v
    return from_dict({s: {k: fix(v) for k, v in t.items()} for s, t in data.items()})


def require_float64(cfg: Config, job: str) -> None:
    """Jobs whose numbers need float64 refuse the float32 speed mode (a clear
    error, not a silent switch back)."""
    if cfg.run.dtype != "float64":
        raise ConfigError(f"[run] dtype = {cfg.run.dtype!r}: {job} runs in float64 only (its Lyapunov "
                          "exponents / finite-difference gradient checks need it); drop --dtype or "
                          "set dtype = \"float64\"")


def per_joint(values: tuple, n: int, key: str, each: str = "one per joint") -> tuple:
    """A per-joint setting: one value for all joints or exactly n (``each``
    says what the n are, for the error: e.g. the image rows of a gain)."""
    if len(values) == 1:
        return tuple(values) * n
    if len(values) != n:
        raise ConfigError(f"{key}: expected 1 or {n} values ({each}), got {len(values)}")
    return tuple(values)


def _check_consistency(cfg: Config) -> None:
    run, cam = cfg.run, cfg.camera
    steps = run.duration / run.dt
    if steps > MAX_STEPS:
        raise ConfigError(f"[run] duration = {run.duration}: {steps:.3g} steps of dt = {run.dt} s; "
                          f"a rollout is at most {MAX_STEPS:.0e} steps")
    members = len(run.controllers) * len(run.omegas) * len(run.trajectories) * run.seeds
    if members > MAX_MEMBERS:
        raise ConfigError(f"[run] controllers x omegas x trajectories x seeds = {members} members; "
                          f"a sweep is at most {MAX_MEMBERS:.0e}: split it into several configs")
    if abs(steps - round(steps)) > 1e-6:
        raise ConfigError(f"[run] duration = {run.duration}: must be a whole number of dt = {run.dt} s steps")
    if run.transient >= run.duration:
        raise ConfigError(f"[run] transient = {run.transient}: must be < duration = {run.duration}")
    for key, rate in (("[camera] rate_hz", cam.rate_hz), ("[run] control_rate_hz", run.control_rate_hz)):
        k = 1.0 / (rate * run.dt)
        if abs(k - round(k)) > 1e-6 or round(k) < 1:
            raise ConfigError(f"{key} = {rate}: its period must be a whole number of dt = {run.dt} s steps")
    k = run.record_dt / run.dt
    if abs(k - round(k)) > 1e-6 or round(k) < 1 or round(steps) % round(k) != 0:
        raise ConfigError(f"[run] record_dt = {run.record_dt}: must be a whole number of dt steps "
                          "that divides the run")
    if cfg.chaos.measure_periods + 1 > cfg.chaos.periods:
        raise ConfigError(f"[chaos] measure_periods = {cfg.chaos.measure_periods}: must be at most "
                          f"periods - 1 = {cfg.chaos.periods - 1}")
    rb = cfg.robot
    if rb.preset and rb.urdf:
        raise ConfigError(f"[robot] preset = {rb.preset!r} and urdf = {rb.urdf!r}: give one of them")
    for key in ("tip_link", "base_link"):
        if getattr(rb, key) and not rb.urdf:
            raise ConfigError(f"[robot] {key}: only read with urdf; remove it or give urdf")
    if rb.urdf and not rb.tip_link:
        raise ConfigError("[robot] tip_link: a URDF robot needs the last link of its chain; "
                          "add tip_link = \"<link name>\"")
    if len(set(run.controllers)) != len(run.controllers):
        raise ConfigError("[run] controllers: names repeat")
    tu = cfg.tune
    for key, seconds in (("[tune] train_duration", tu.train_duration),
                         ("[tune] heldout_duration", tu.heldout_duration),
                         ("[chaos] periods", cfg.chaos.periods * 2 * math.pi / min(run.omegas))):
        if seconds / run.dt > MAX_STEPS:
            raise ConfigError(f"{key}: {seconds / run.dt:.3g} steps of dt = {run.dt} s; a rollout "
                              f"is at most {MAX_STEPS:.0e} steps")
    if len(set(tu.params)) != len(tu.params):
        raise ConfigError("[tune] params: names repeat")
    for key in ("train_duration", "heldout_duration"):
        k = getattr(tu, key) / run.record_dt
        if abs(k - round(k)) > 1e-6:
            raise ConfigError(f"[tune] {key} = {getattr(tu, key)}: must be a whole number of "
                              f"[run] record_dt = {run.record_dt} s")


def describe(markdown: bool = False) -> str:
    """Every key with its default, allowed values and meaning: plain text, or
    the markdown tables of docs/config-reference.md (``jdvs config --reference``)."""
    lines = []
    for name, sec_cls in _SECTION_TYPES.items():
        if markdown:
            lines += [f"**[{name}]** {' '.join(sec_cls.__doc__.split()).rstrip('.')}",
                      "", "| key | default | allowed | meaning |", "|---|---|---|---|"]
        else:
            lines.append(f"[{name}]")
        for f in dataclasses.fields(sec_cls):
            default = _inline_value(f.default)
            if markdown:
                doc = f.metadata["doc"].replace("|", "\\|")
                lines.append(f"| `{f.name}` | `{default}` | {_allowed(f.metadata)} | {doc} |")
            else:
                lines.append(f"  {f.name} = {default}  # {f.metadata['doc']}")
        if markdown:
            lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def _allowed(meta: dict) -> str:
    """The value constraint of a key, as text."""
    if meta["choices"] is not None:
        return ", ".join(f"`{c}`" for c in meta["choices"])
    parts = []
    if meta["lo"] is not None:
        parts.append(f"{'>' if meta['lo_open'] else '>='} {meta['lo']:g}")
    if meta["hi"] is not None:
        parts.append(f"<= {meta['hi']:g}")
    if meta["length"] is not None:
        parts.append(f"{meta['length']} values")
    return ", ".join(parts) or "any"


def ideal_variant(cfg: Config) -> Config:
    """The config's ideal loop (the paper's Eq. 18 premises): every
    non-ideality off ([realism] defaults, an image every plant step, no
    latency, the true image velocity), the continuous law, started on the path
    (no [start] offset) with the path's velocity. Robot, target, paths and
    gains are kept."""
    d = to_dict(cfg)
    d["realism"] = to_dict(Config())["realism"]
    d["realism"]["tau_max"] = cfg.realism.tau_max  # limits stay (unset: the robot's own)
    d["run"].update(control="continuous")
    d["camera"].update(rate_hz=1.0 / cfg.run.dt, latency_frames=0, image_velocity="true")
    d["start"].update(offset_px=[0.0, 0.0], at_rest=False)
    return from_echo(d)


def replace(cfg: Config, section: str, **changes: Any) -> Config:
    """A copy of cfg with keys of one section changed (validated again)."""
    d = to_dict(cfg)
    d[section].update({k: _plain(v) for k, v in changes.items()})
    return from_echo(d)

