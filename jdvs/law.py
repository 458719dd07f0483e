"""The direct visual servoing law (paper Eq. 24) with its controllers as data.

At each control update, from encoder readings (q, qd), the last image error
e = s_d - s and its rate e' (px, px/s), and the delayed velocity for DFC:

    s_r''  = s_d'' + K_D e' + K_P e                       (Eq. 14; e'' + K_D e' + K_P e = 0)
    b      = s_r'' - L_J' qd                              (task A qdd = b with A = L_J)
    tau_Mp = -k_Dr qd - k_Pr (q - q_rest) + sign alpha_r grad w(q)
                                                          (Eq. 22 plus a posture term, sign an option)
    tau    = R B^+ b + C + G + P (null_space tau_Mp + dfc_projected tau_DFC)
             + (1 - dfc_projected) tau_DFC                (Eq. 24)

with R = M^(a/2) D^(-1/2) the factor of the weight W(a, D) (optimal.py),
B = L_J M^-1 R and P = R (I - B^+ B) R^-1. M, C, G and L_J come from the
controller's *nominal* robot model; the plant may differ (model mismatch).

Every controller of the paper is a point in one parameter pytree
(:class:`ControllerParams`): the six weights are (a, D) = (2, I), (2, D),
(1, I), (1, D), (0, I), (0, D); ``previous`` (image-space computed torque,
tau = M L_J^+ (s_r'' - L_J' qd) + C + G + P (-k_Dr qd), our reading of the
paper's ref. 4) is (2, I) with the same null-space joint damping and no
chaos compensation (no DFC, no manipulability or posture term): the ``M^-2``
law without chaos compensation. ``previous_undamped`` drops the null-space
term too (an ablation: with nothing acting on the self-motion of a redundant
arm it drifts into singular poses, as Hsu, Hauser and Sastry 1989 showed for
pseudo-inverse control). So all of them run side by side in one vmapped call
without retracing. ``ibvs`` is a kinematic
law with its own state and lives in :mod:`jdvs.ibvs`.

Manipulability w = sqrt(det(J J^T)) of the task Jacobian J: the image
Jacobian L_J (``manipulability="image"``) or chosen rows of the world
geometric Jacobian (a tuple such as (0, 2, 4): the in-plane (x, z, phi_y)
rows of ``paper_3r``). Its gradient is taken of the smooth w^2 = det(J J^T)
and divided by 2 sqrt(w^2 + delta^2), delta = 1e-6 of w's scale: equal to
grad w away from singularities, finite at them (grad of sqrt at 0 is not).
The printed Eq. 22 has sign = -1, which *lowers* w; sign = +1 (our default)
climbs the gradient and keeps the arm away from singular poses - the intent
the paper states.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional, Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np

from jdvs import optimal, dfc
from jdvs import dynamics as dyn
from jdvs import image_jacobian as ij
from jdvs.camera import Camera
from jdvs.robot import Robot
from jdvs.errors import InputError

Array = jax.Array

CONTROLLER_NAMES = ("M^-2", "DM^-2", "M^-1", "DM^-1", "I", "D", "previous", "previous_undamped")
PAPER_CONTROLLERS = CONTROLLER_NAMES[:7]  # the rows of the paper's Tables 1 and 2

# Paper Section 4.2: K_P = 0.1 I, K_D = 0.5 I; D weights joint 1 twice joints 2, 3.
PAPER_K_P = 0.1
PAPER_K_D = 0.5
PAPER_D = (2.0, 1.0, 1.0)
# Not given in the paper; chosen on paper_3r (see docs/concepts.md).
DEFAULT_K_DR = 0.05      # N m s / rad
DEFAULT_ALPHA_R = 0.0    # manipulability gradient gain, off unless asked
DEFAULT_DFC_GAIN = 0.0   # lambda, 1/s


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ControllerParams:
    """Numbers of one direct visual controller (all traced leaves).

    a:  weight exponent of W(a, D) = M^(-a/2) D M^(-a/2), in [0, 2].
    D:  (n,) positive diagonal of D (scale-free: tau does not change when D is scaled).
    K_P, K_D: (m,) diagonal image gains, 1/s^2 and 1/s (m = 2 k).
    k_Dr: joint damping in the null space, N m s / rad.
    k_Pr: posture stiffness in the null space, N m / rad (not in the paper; 0
        gives Eq. 22). It pulls the self-motion towards ``q_rest`` (n,), rad;
        the angle difference is not wrapped, so a joint that has wound k turns
        is pulled back through them (the intent: no winding).
    alpha_r: manipulability gradient gain (N m per unit of w per rad).
    manipulability_sign: +1 climbs grad w (avoid singularities), -1 as printed.
    null_space: 1 adds P tau_Mp, 0 drops it (``previous``).
    dfc_gain: lambda of Eq. 23, 1/s.  dfc_delay: eps of Eq. 23, s.
    dfc_position_gain: lambda_q, 1/s^2, of the delayed position term (ours, not
        the paper's; 0 gives Eq. 23), see :func:`jdvs.dfc.dfc_torque`.
    dfc_projected: 1 projects tau_DFC into the task null space (cannot disturb
        the image task), 0 adds it as printed.
    """

    a: Array
    D: Array
    K_P: Array
    K_D: Array
    k_Dr: Array
    k_Pr: Array
    q_rest: Array
    alpha_r: Array
    manipulability_sign: Array
    null_space: Array
    dfc_gain: Array
    dfc_delay: Array
    dfc_position_gain: Array
    dfc_projected: Array

    def replace(self, **changes) -> "ControllerParams":
        """A copy with some fields replaced (e.g. a=jnp.asarray(1.5) for another weight of the family)."""
        return dataclasses.replace(self, **changes)


def make_controller(name: str, *, n: int, m: int = 2, D: Sequence[float] = PAPER_D,
                    K_P=PAPER_K_P, K_D=PAPER_K_D, k_Dr=DEFAULT_K_DR, k_Pr=0.0, q_rest=None,
                    alpha_r=DEFAULT_ALPHA_R,
                    manipulability_sign=1.0, dfc_gain=DEFAULT_DFC_GAIN, dfc_delay=0.0,
                    dfc_projected=True, dfc_position_gain=0.0) -> ControllerParams:
    """The named controller (``CONTROLLER_NAMES``) for n joints and m image rows.

    Scalars broadcast to the diagonal gains. ``D`` is used by the D-weights
    only. ``q_rest`` defaults to zeros. ``previous`` ignores k_Pr, alpha_r
    and DFC (it has none of them); ``previous_undamped`` ignores k_Dr too.
    """
    if name not in CONTROLLER_NAMES:
        raise InputError(f"controller: unknown name {name!r}; use one of {CONTROLLER_NAMES}")
    if name in ("previous", "previous_undamped"):
        a, use_D = 2.0, False
    else:
        a, use_D = optimal.weight_params(name)
    D_vec = np.broadcast_to(np.asarray(D, dtype=np.float64), (n,)) if use_D else np.ones(n)
    if np.any(D_vec <= 0):
        raise InputError(f"D = {list(D_vec)}: weights must be > 0")
    gains = {}
    for key, val in (("K_P", K_P), ("K_D", K_D)):
        arr = np.broadcast_to(np.asarray(val, dtype=np.float64), (m,))
        if np.any(arr < 0):
            raise InputError(f"{key} = {list(arr)}: image gains must be >= 0")
        gains[key] = arr
    q_rest_vec = np.zeros(n) if q_rest is None else np.asarray(q_rest, dtype=np.float64)
    if q_rest_vec.shape != (n,) or not np.all(np.isfinite(q_rest_vec)):
        raise InputError(f"q_rest = {q_rest}: expected {n} finite joint angles (rad)")
    for key, val in (("k_Dr", k_Dr), ("k_Pr", k_Pr), ("alpha_r", alpha_r), ("dfc_gain", dfc_gain),
                     ("dfc_delay", dfc_delay), ("dfc_position_gain", dfc_position_gain)):
        if not np.isfinite(val) or val < 0:
            raise InputError(f"{key} = {val}: must be a finite number >= 0")
    on = not name.startswith("previous")  # chaos compensation and the posture term
    damped = name != "previous_undamped"   # the null-space term
    f = lambda x: jnp.asarray(x, dtype=jnp.float64)
    return ControllerParams(
        a=f(a), D=f(D_vec), K_P=f(gains["K_P"]), K_D=f(gains["K_D"]),
        k_Dr=f(k_Dr if damped else 0.0), k_Pr=f(k_Pr if on else 0.0), q_rest=f(q_rest_vec),
        alpha_r=f(alpha_r if on else 0.0),
        manipulability_sign=f(np.sign(manipulability_sign) or 1.0),
        null_space=f(1.0 if damped else 0.0), dfc_gain=f(dfc_gain if on else 0.0),
        dfc_delay=f(dfc_delay), dfc_projected=f(1.0 if dfc_projected else 0.0),
        dfc_position_gain=f(dfc_position_gain if on else 0.0))


def stack_controllers(controllers: Sequence[ControllerParams]) -> ControllerParams:
    """One batched pytree from several controllers (leading axis = controller)."""
    return jax.tree.map(lambda *x: jnp.stack(x), *controllers)


# ---------------------------------------------------------------------------
# Manipulability.

ManipulabilityJacobian = Union[str, tuple, None]


def task_jacobian(robot: Robot, camera: Camera, q: Array, targets: Array,
                  which: ManipulabilityJacobian = "image") -> Array:
    """The Jacobian whose manipulability the null-space term shapes."""
    if isinstance(which, str):
        if which != "image":
            raise InputError(f"manipulability: expected 'image' or a tuple of rows, got {which!r}")
        return ij.image_jacobian(robot, camera, q, targets)
    J = dyn.jacobian(robot, q, frame="world")
    # the rows by static slices: a gather (and, in its gradient, a scatter-add)
    # would stand where a selection is known while tracing
    return jnp.stack([J[int(i)] for i in which])


def manipulability(J: Array) -> Array:
    """w = sqrt(det(J J^T)) (Yoshikawa), for J (r, n) with r <= n."""
    return jnp.sqrt(jnp.maximum(jnp.linalg.det(J @ J.T), 0.0))


def manipulability_gradient(robot: Robot, camera: Camera, q: Array, targets: Array,
                            which: ManipulabilityJacobian = "image") -> tuple[Array, Array]:
    """(w, guarded grad_q w) with grad w = grad(w^2) / (2 sqrt(w^2 + delta^2)).

    delta = 1e-6 (||J||_F^2 / r)^(r/2), a millionth of w's natural scale, so the
    guard is invisible away from singular poses and keeps the gradient finite
    at them.
    """
    def w2_fn(x):
        J = task_jacobian(robot, camera, x, targets, which)
        return jnp.linalg.det(J @ J.T), J

    (w2, J), g2 = jax.value_and_grad(w2_fn, has_aux=True)(q)
    r = J.shape[0]
    scale = jax.lax.stop_gradient((jnp.sum(J * J) / r) ** (r / 2))
    w2 = jnp.maximum(w2, 0.0)
    grad = g2 / (2.0 * jnp.sqrt(w2 + (1e-6 * scale) ** 2))
    # w itself is reported, not differentiated (d sqrt / dx is infinite at 0)
    return jax.lax.stop_gradient(jnp.sqrt(w2)), grad


# ---------------------------------------------------------------------------
# The law.

class ControlInput(NamedTuple):
    """What the controller knows at one update.

    q, qd: encoder joint position and velocity. e, e_dot: image error s_d - s
    and its rate (px, px/s). sdd_desired: s_d'' (px/s^2). qd_delayed,
    dfc_available: DFC's velocity one delay ago and whether it exists.
    """

    q: Array
    qd: Array
    e: Array
    e_dot: Array
    sdd_desired: Array
    qd_delayed: Array
    dfc_available: Array
    q_delayed: Optional[Array] = None  # for the delayed position term; None: off
    # dynamics.model_terms of the controller's model at (q, qd) (kinematics, M,
    # C qd + G), when the caller has them (the simulator shares them with a plant
    # that is the model, so that they are formed, and differentiated, once);
    # None: the law forms them
    model_dynamics: Optional[dyn.ModelTerms] = None


class ControlOutput(NamedTuple):
    """tau (n,) N m; singular: the damped inverse took over; w: manipulability."""

    tau: Array
    singular: Array
    w: Array


def direct_visual_torque(robot: Robot, camera: Camera, params: ControllerParams,
                         inp: ControlInput, targets: Array, *, depth_scale: Array = 1.0,
                         manipulability_jacobian: ManipulabilityJacobian = "image",
                         sigma_ratio_min: float = optimal.SIGMA_RATIO_MIN,
                         weight_factor: str = "eigh") -> ControlOutput:
    """Eq. 24 at one control update, from the controller's nominal ``robot``.

    ``targets`` (k, 3) are the world points the image features belong to; the
    controller uses them (with ``depth_scale`` on the depth) only to form L_J
    and L_J' qd at the measured joint state, as a real controller forms them
    from its camera model and depth estimate. ``manipulability_jacobian=None``
    drops the alpha_r grad w term (and its cost); w is then reported as 0.
    ``weight_factor``: how R with R R^T = W^-1 is formed
    (:func:`optimal.weight_factor_by_method`; the same tau either way).
    """
    q, qd = inp.q, inp.qd
    # the named scopes label the stages in the compiled program (benchmarks/step_stages.py)
    terms = dyn.model_terms(robot, q, qd) if inp.model_dynamics is None else inp.model_dynamics
    M, bias = terms.M, terms.bias  # bias = C qd + G = -F
    with jax.named_scope("image_jacobian"):
        L, Ldot_qd = ij.image_jacobian_and_bias(robot, camera, q, qd, targets, depth_scale,
                                                terms.kinematics)
    s_r_dd = inp.sdd_desired + params.K_D * inp.e_dot + params.K_P * inp.e
    b = s_r_dd - Ldot_qd
    with jax.named_scope("manipulability"):
        if manipulability_jacobian is None:  # no member uses alpha_r: skip its 2nd derivatives
            w, grad_w = jnp.zeros((), q.dtype), jnp.zeros_like(q)
        else:
            w, grad_w = manipulability_gradient(robot, camera, q, targets, manipulability_jacobian)
    tau_mp = -params.k_Dr * qd - params.k_Pr * (q - params.q_rest) + params.manipulability_sign * params.alpha_r * grad_w
    with jax.named_scope("dfc"):
        tau_dfc = dfc.dfc_torque(M, params.dfc_gain, inp.qd_delayed, qd, inp.dfc_available,
                                 params.dfc_position_gain, inp.q_delayed, q)
    tau_null = bias + params.null_space * tau_mp + params.dfc_projected * tau_dfc
    with jax.named_scope("weight"):
        R = optimal.weight_factor_by_method(weight_factor, params.a, params.D, M)
    with jax.named_scope("solve"):
        tau, singular = optimal.task_torque(M, -bias, L, b, R, tau_null,
                                            sigma_ratio_min=sigma_ratio_min)
    return ControlOutput(tau=tau + (1.0 - params.dfc_projected) * tau_dfc, singular=singular, w=w)
