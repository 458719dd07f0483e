"""Rigid-body kinematics and dynamics of a serial chain, in world coordinates.

Equation of motion (joint space):

    M(q) qdd + C(q, qd) qd + G(q) = tau,

M the joint-space inertia matrix (armature on its diagonal), C the Coriolis
matrix (Christoffel-consistent: Mdot - 2C is skew-symmetric), G the gravity
torque. ``bias_forces`` = C qd + G. The paper writes the plant as
``M qdd = tau + F`` with ``F = -bias_forces``.

Algorithms (one per function, all shape-static, unrolled over the n joints,
which are few; no loop over time or batch):
  * ``forward_kinematics``: product of joint transforms (robot.py convention).
  * ``jacobian`` / ``camera_jacobian``: the camera frame's geometric Jacobian,
    and ``camera_twist_bias`` its rate J' qd (spatial cross products).
  * ``inverse_dynamics``: recursive Newton-Euler (RNEA), world frame, gravity
    as a fictitious base acceleration a_0 = -g.
  * ``mass_matrix``: composite rigid body algorithm (CRBA), composite
    inertias at the world origin: M_ij = S_i^T Ic_max(i,j) S_j.
  * ``coriolis_matrix``: the Christoffel-symbol form of M (forward-mode AD
    of the CRBA), the unique C that is built from M alone.
  * ``model_terms``: the kinematics, M and C qd + G at one state from one
    forward kinematics (what the closed loop reads every step).
  * ``forward_dynamics``: qdd = M^-1 (tau - C qd - G) by Cholesky.
Energies are computed from link velocities directly, not from M, so that the
tests can compare independent routes.

Armature J_m G^2 (reflected rotor inertia) enters M's diagonal and the
kinetic energy; the rotor's gyroscopic coupling is neglected (standard for
geared motors).
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from jdvs import smallmat
from jdvs import transforms as tf
from jdvs.robot import PRISMATIC, Robot
from jdvs.errors import InputError

Array = jax.Array


class Kinematics(NamedTuple):
    """World poses: ``links`` (n, 4, 4) of link frames 1..n, ``camera`` (4, 4);
    world joint axes ``axes`` z_i (n, 3); joint twists at the world origin
    ``twists`` S_i (n, 6), rows (v, w): revolute [p_i x z_i; z_i], prismatic
    [z_i; 0] (p_i the origin of link frame i)."""

    links: Array
    camera: Array
    axes: Array
    twists: Array


def forward_kinematics(robot: Robot, q: Array) -> Kinematics:
    """World poses of the link frames and the camera frame at joint position q.

    T_i = T_{i-1} origin_i J_i(q_i), kept as rotation R_i and translation p_i:

        p_i = p_{i-1} + R_{i-1} po_i,     R_i = R_{i-1} Ro_i Rot(axis_i, q_i),

    and R_i = R_{i-1} Ro_i, p_i += R_i axis_i q_i for a prismatic joint.
    Ro_i Rot(axis_i, q_i) is formed by :func:`transforms.rotated` (products of
    constants only), so a joint costs one batched 3x3 product (none for the
    first) and one batched matrix-vector product for p. The 4x4 matrices are assembled once at the end: 4x4 products
    multiply the constant bottom rows, and assembling each pose costs a
    concatenation. (This form made the paper loop 1.2-1.4x faster at batches
    512-1024 than the product of 4x4 joint transforms; benchmarks/HISTORY.md.)
    """
    Rs, ps = [], []
    R = p = None
    for i in range(robot.n):
        Ro, po = robot.origin[i, :3, :3], robot.origin[i, :3, 3]
        p = po if i == 0 else p + R @ po
        if robot.joint_types[i] == PRISMATIC:
            R = Ro if i == 0 else R @ Ro
            p = p + R @ (robot.axis[i] * q[i])
        else:
            local = tf.rotated(Ro, robot.axis[i], q[i])  # Ro_i Rot(axis_i, q_i)
            R = local if i == 0 else R @ local
        Rs.append(R)
        ps.append(p)
    links = tf.homogeneous(jnp.stack(Rs), jnp.stack(ps))
    camera = tf.homogeneous(R @ robot.tool[:3, :3], p + R @ robot.tool[:3, 3])
    z = jnp.einsum("nij,nj->ni", links[:, :3, :3], robot.axis)
    return Kinematics(links=links, camera=camera, axes=z,
                      twists=_motion_subspace(robot, z, links[:, :3, 3]))


def camera_pose(robot: Robot, q: Array) -> Array:
    """T_world_camera (4, 4)."""
    return forward_kinematics(robot, q).camera


def _motion_subspace(robot: Robot, z: Array, p: Array) -> Array:
    """Columns (n, 6) of joint twists at the world origin, rows (v, w):
    revolute [p x z; z], prismatic [z; 0]."""
    cols = []
    for i in range(robot.n):
        if robot.joint_types[i] == PRISMATIC:
            cols.append(jnp.concatenate([z[i], jnp.zeros(3, dtype=z.dtype)]))
        else:
            cols.append(jnp.concatenate([jnp.cross(p[i], z[i]), z[i]]))
    return jnp.stack(cols)


def jacobian(robot: Robot, q: Array, frame: str = "world") -> Array:
    """Geometric Jacobian (6, n) of the camera frame: [v; w] = J qd.

    v is the velocity of the camera frame's origin (m/s), w its angular
    velocity (rad/s). ``frame="world"`` expresses both in world axes,
    ``frame="camera"`` in the camera's axes (the twist an interaction matrix
    expects).
    """
    return camera_jacobian(robot, forward_kinematics(robot, q), frame)


def camera_jacobian(robot: Robot, kin: Kinematics, frame: str = "world") -> Array:
    """:func:`jacobian` from the poses ``kin`` = forward_kinematics(robot, q)."""
    S = kin.twists  # at the world origin
    pc = kin.camera[:3, 3]
    # shift the reference point from the world origin to the camera origin:
    # v_c = v_O + w x p_c
    Jv = S[:, :3] + jnp.cross(S[:, 3:], pc)
    J = jnp.concatenate([Jv.T, S[:, 3:].T], axis=0)
    if frame == "world":
        return J
    if frame == "camera":
        Rt = kin.camera[:3, :3].T
        return jnp.concatenate([Rt @ J[:3], Rt @ J[3:]], axis=0)
    raise InputError(f"frame: expected 'world' or 'camera', got {frame!r}")


def _motion_cross(a: Array, b: Array) -> Array:
    """Spatial motion cross product a x b of twists in (v, w) order:
    [w_a x v_b + v_a x w_b; w_a x w_b]."""
    return jnp.concatenate([jnp.cross(a[3:], b[:3]) + jnp.cross(a[:3], b[3:]),
                            jnp.cross(a[3:], b[3:])])


def camera_twist_bias(robot: Robot, kin: Kinematics, qd: Array, frame: str = "camera") -> Array:
    """J'(q, qd) qd (6,): the rate of the camera twist [v; w] = J qd at qdd = 0
    (m/s^2, rad/s^2), ``kin`` = forward_kinematics(robot, q).

    Joint i's twist at the world origin, S_i = [p_i x z_i; z_i] (revolute) or
    [z_i; 0] (prismatic), is fixed in link i-1, so S_i' = V_{i-1} x S_i with
    V_{i-1} = sum_{j<i} S_j qd_j the spatial velocity of link i-1; the
    spatial acceleration at qdd = 0 is A = sum_i (V_{i-1} x S_i) qd_i. The
    camera origin t, a point of the last link, then has the velocity
    v_t = V_v + w x t and the acceleration a_t = A_v + A_w x t + w x v_t.
    In world axes the rate is [a_t; A_w]. In the camera's axes (R its world
    orientation, R' = [w]x R) the product rule adds the rotation of the axes:
    d/dt (R^T v_t) = R^T a_t - (R^T w) x (R^T v_t), d/dt (R^T w) = R^T A_w.
    """
    S = kin.twists
    V = jnp.zeros(6, qd.dtype)
    A = jnp.zeros(6, qd.dtype)
    for i in range(robot.n):
        A = A + _motion_cross(V, S[i]) * qd[i]
        V = V + S[i] * qd[i]
    t = kin.camera[:3, 3]
    w = V[3:]
    v_t = V[:3] + jnp.cross(w, t)
    a_t = A[:3] + jnp.cross(A[3:], t) + jnp.cross(w, v_t)
    if frame == "world":
        return jnp.concatenate([a_t, A[3:]])
    if frame == "camera":
        R = kin.camera[:3, :3]
        v_c, w_c = v_t @ R, w @ R  # R^T v_t, R^T w
        return jnp.concatenate([a_t @ R - jnp.cross(w_c, v_c), A[3:] @ R])
    raise InputError(f"frame: expected 'world' or 'camera', got {frame!r}")


def _link_inertial(robot: Robot, links: Array) -> tuple[Array, Array]:
    """World centre-of-mass offsets c_i = R_i com_i (n, 3) and world inertias
    R_i I_i R_i^T (n, 3, 3)."""
    R = links[:, :3, :3]
    c = jnp.einsum("nij,nj->ni", R, robot.com)
    I = jnp.einsum("nij,njk,nlk->nil", R, robot.inertia, R)
    return c, I


def inverse_dynamics(robot: Robot, q: Array, qd: Array, qdd: Array) -> Array:
    """RNEA: tau = M(q) qdd + C(q, qd) qd + G(q) (N m or N per joint)."""
    kin = forward_kinematics(robot, q)
    return _newton_euler(robot, kin, _link_inertial(robot, kin.links), qd, qdd)


def _newton_euler(robot: Robot, kin: Kinematics, inertial: tuple[Array, Array],
                  qd: Array, qdd: Array) -> Array:
    """:func:`inverse_dynamics` from the kinematics and link inertials at q."""
    z, p = kin.axes, kin.links[:, :3, 3]
    c, I = inertial
    dt = qd.dtype
    w = jnp.zeros(3, dt)
    wd = jnp.zeros(3, dt)
    a = -robot.gravity.astype(dt)  # base acceleration that stands in for gravity
    p_prev = jnp.zeros(3, dt)
    f, nm = [], []
    for i in range(robot.n):
        r = p[i] - p_prev
        a = a + jnp.cross(wd, r) + jnp.cross(w, jnp.cross(w, r))
        if robot.joint_types[i] == PRISMATIC:
            a = a + 2.0 * jnp.cross(w, z[i] * qd[i]) + z[i] * qdd[i]
        else:
            wd = wd + z[i] * qdd[i] + jnp.cross(w, z[i] * qd[i])
            w = w + z[i] * qd[i]
        p_prev = p[i]
        ac = a + jnp.cross(wd, c[i]) + jnp.cross(w, jnp.cross(w, c[i]))
        f.append(robot.mass[i] * ac)
        nm.append(I[i] @ wd + jnp.cross(w, I[i] @ w))
    tau = [None] * robot.n
    F = jnp.zeros(3, dt)
    N = jnp.zeros(3, dt)
    for i in reversed(range(robot.n)):
        lever = (p[i + 1] - p[i]) if i + 1 < robot.n else jnp.zeros(3, dt)
        N = nm[i] + jnp.cross(c[i], f[i]) + N + jnp.cross(lever, F)
        F = f[i] + F
        proj = F if robot.joint_types[i] == PRISMATIC else N
        tau[i] = jnp.dot(z[i], proj)
    return jnp.stack(tau) + robot.armature * qdd


def bias_forces(robot: Robot, q: Array, qd: Array) -> Array:
    """C(q, qd) qd + G(q): the torque that holds qdd = 0 (= -F of the paper)."""
    return inverse_dynamics(robot, q, qd, jnp.zeros_like(q))


def gravity_forces(robot: Robot, q: Array) -> Array:
    """G(q) = dV/dq, the static torque that holds the arm against gravity."""
    zero = jnp.zeros_like(q)
    return inverse_dynamics(robot, q, zero, zero)


def mass_matrix(robot: Robot, q: Array) -> Array:
    """CRBA: joint-space inertia M(q) (n, n), symmetric positive definite
    when every joint moves some mass or has armature.

    M_ij = S_i . (Ic_j S_j) for i <= j, Ic_j the composite inertia of links
    j..n-1 at the world origin. A composite is kept as its mass m, first
    moment h = sum m_k c_k (world centres of mass) and rotational inertia
    about the origin I_O = sum (I_k + m_k (|c_k|^2 1 - c_k c_k^T)), which add
    up along the chain; its 6x6 spatial inertia [[m 1, -[h]x], [[h]x, I_O]]
    (twist order (v, w)) is applied to S_j = (v, w) without being formed:
    Ic S = (m v - h x w, h x v + I_O w).
    """
    kin = forward_kinematics(robot, q)
    return _composite_inertia(robot, kin, _link_inertial(robot, kin.links))


def _composite_inertia(robot: Robot, kin: Kinematics, inertial: tuple[Array, Array]) -> Array:
    """:func:`mass_matrix` from the kinematics and link inertials at q."""
    p, S = kin.links[:, :3, 3], kin.twists
    c, I = inertial
    dtype = S.dtype
    eye = jnp.eye(3, dtype=dtype)
    m_acc, h_acc, I_acc = 0.0, jnp.zeros(3, dtype), jnp.zeros((3, 3), dtype)
    F = [None] * robot.n
    for j in reversed(range(robot.n)):  # composites from the tip down
        cj = p[j] + c[j]
        m_acc = m_acc + robot.mass[j]
        h_acc = h_acc + robot.mass[j] * cj
        I_acc = I_acc + I[j] + robot.mass[j] * (jnp.dot(cj, cj) * eye - jnp.outer(cj, cj))
        v, w = S[j, :3], S[j, 3:]
        F[j] = jnp.concatenate([m_acc * v - jnp.cross(h_acc, w), jnp.cross(h_acc, v) + I_acc @ w])
    K = S @ jnp.stack(F).T  # K_ij = S_i . Ic_j S_j, M_ij for i <= j
    upper = jnp.arange(robot.n)[:, None] <= jnp.arange(robot.n)[None, :]
    return jnp.where(upper, K, K.T) + jnp.diag(robot.armature)


def link_com_jacobians(robot: Robot, q: Array) -> tuple[Array, Array]:
    """Jacobians of every link's centre-of-mass velocity and angular velocity,
    world axes: ``Jv`` (n, 3, n), ``Jw`` (n, 3, n); v_ci = Jv[i] qd."""
    kin = forward_kinematics(robot, q)
    c, _ = _link_inertial(robot, kin.links)
    S = kin.twists  # (n joints, 6)
    pc = kin.links[:, :3, 3] + c  # (n links, 3)
    Jw_all = S[:, 3:]
    # v at point x from twist at origin: v_O + w x x
    Jv_all = S[None, :, :3] + jnp.cross(Jw_all[None, :, :], pc[:, None, :])  # (link, joint, 3)
    mask = (jnp.arange(robot.n)[None, :] <= jnp.arange(robot.n)[:, None])[..., None]
    Jv = jnp.swapaxes(jnp.where(mask, Jv_all, 0.0), 1, 2)
    Jw = jnp.swapaxes(jnp.where(mask, jnp.broadcast_to(Jw_all, Jv_all.shape), 0.0), 1, 2)
    return Jv, Jw


def coriolis_matrix(robot: Robot, q: Array, qd: Array) -> Array:
    """Coriolis matrix from the Christoffel symbols of M (n, n):

        C_ij = 1/2 sum_k (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) qd_k
             = 1/2 (Mdot + K - K^T)_ij,   K = d(M(q) qd)/dq,  Mdot = dM/dq . qd,

    so C qd is the Coriolis/centripetal torque and Mdot - 2C = K^T - K is
    skew-symmetric. Both derivatives are forward-mode AD of the CRBA.
    """
    M_of = lambda x: mass_matrix(robot, x)
    Mdot = jax.jvp(M_of, (q,), (qd,))[1]
    K = jax.jacfwd(lambda x: M_of(x) @ qd)(q)
    return 0.5 * (Mdot + K - K.T)


class ModelTerms(NamedTuple):
    """What a controller and the plant read at one joint state (q, qd):
    ``kinematics`` = forward_kinematics(robot, q), ``M`` = M(q) (n, n),
    ``bias`` = C(q, qd) qd + G(q) (n,)."""

    kinematics: Kinematics
    M: Array
    bias: Array


def model_terms(robot: Robot, q: Array, qd: Array,
                kinematics: Optional[Kinematics] = None) -> ModelTerms:
    """:class:`ModelTerms` from one forward kinematics and one set of world
    link inertias, shared by the CRBA (M) and the RNEA (C qd + G).
    ``kinematics``: forward_kinematics(robot, q) when the caller has it (the
    closed loop carries the one its features at q were projected from).

    Why not ``mass_matrix`` and ``bias_forces``: inside a ``lax.scan`` body
    XLA did not merge their identical forward kinematics and world inertias
    (it does outside a loop), so the closed loop computed them twice per step;
    the image Jacobian reads the same kinematics (benchmarks/HISTORY.md).
    """
    with jax.named_scope("model_terms"):  # a stage's label in the compiled program
        kin = forward_kinematics(robot, q) if kinematics is None else kinematics
        inertial = _link_inertial(robot, kin.links)
        return ModelTerms(kinematics=kin, M=_composite_inertia(robot, kin, inertial),
                          bias=_newton_euler(robot, kin, inertial, qd, jnp.zeros_like(qd)))


def forward_dynamics(robot: Robot, q: Array, qd: Array, tau: Array) -> Array:
    """qdd = M(q)^-1 (tau - C qd - G) (rad/s^2 or m/s^2).

    Precondition: M(q) positive definite (every joint drives mass or armature).
    """
    terms = model_terms(robot, q, qd)
    return joint_acceleration(terms.M, terms.bias, tau)


def joint_acceleration(M: Array, bias: Array, tau: Array) -> Array:
    """qdd = M^-1 (tau - bias) from a formed M (n, n) and bias = C qd + G (n,):
    :func:`forward_dynamics` for a caller that already has both."""
    return smallmat.spd_solve(M, tau - bias)


def kinetic_energy(robot: Robot, q: Array, qd: Array) -> Array:
    """T = sum_i (m_i |v_ci|^2 + w_i^T I_i w_i) / 2 + sum_j armature_j qd_j^2 / 2 (J),
    from link velocities (not from M)."""
    Jv, Jw = link_com_jacobians(robot, q)
    kin = forward_kinematics(robot, q)
    _, I = _link_inertial(robot, kin.links)
    v = jnp.einsum("lij,j->li", Jv, qd)
    w = jnp.einsum("lij,j->li", Jw, qd)
    t_links = 0.5 * jnp.sum(robot.mass * jnp.sum(v * v, axis=1))
    t_links = t_links + 0.5 * jnp.einsum("li,lij,lj->", w, I, w)
    return t_links + 0.5 * jnp.sum(robot.armature * qd * qd)


def potential_energy(robot: Robot, q: Array) -> Array:
    """V = -sum_i m_i g . x_ci (J), zero at the world origin."""
    kin = forward_kinematics(robot, q)
    c, _ = _link_inertial(robot, kin.links)
    x = kin.links[:, :3, 3] + c
    return -jnp.sum(robot.mass * (x @ robot.gravity))


def total_energy(robot: Robot, q: Array, qd: Array) -> Array:
    """T + V (J)."""
    return kinetic_energy(robot, q, qd) + potential_energy(robot, q)
