"""Rigid transforms: 3x3 rotations and 4x4 homogeneous matrices.

All functions are pure, shape-static and differentiable. A homogeneous
matrix ``T_a_b`` maps coordinates in frame b to frame a:
``p_a = T_a_b[:3, :3] @ p_b + T_a_b[:3, 3]``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

Array = jnp.ndarray


def _levi_civita() -> np.ndarray:
    eps = np.zeros((3, 3, 3))
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        eps[i, j, k], eps[i, k, j] = 1.0, -1.0
    return eps


# [v]x_ij = -eps_ijk v_k
_SKEW_BASIS = -_levi_civita()


def skew(v: Array) -> Array:
    """[v]x, the 3x3 matrix with ``skew(v) @ u == cross(v, u)``.

    Formed as sum_k E_k v_k with the constant basis E_k = [e_k]x (entries are
    exact: one nonzero term each): 3 jaxpr equations instead of ~40 for nine
    scalars stacked into a matrix (benchmarks/HISTORY.md, "Fourth pass").
    """
    return jnp.sum(_SKEW_BASIS.astype(v.dtype) * v, axis=-1)


def _rodrigues_terms(axis: Array) -> tuple[Array, Array]:
    """([k]x, [k]x^2) of the unit vector k = ``axis``, with
    [k]x^2 = k k^T - (k . k) I (exact for axis-aligned k; no matrix product)."""
    eye = jnp.eye(3, dtype=axis.dtype)
    return skew(axis), axis[:, None] * axis[None, :] - jnp.sum(axis * axis) * eye


def rotation_about_axis(axis: Array, angle: Array) -> Array:
    """Rodrigues: rotation by ``angle`` (rad) about the unit vector ``axis``,
    R = I + sin(angle) [k]x + (1 - cos(angle)) [k]x^2 (:func:`rotated` of I)."""
    return rotated(jnp.eye(3, dtype=axis.dtype), axis, angle)


def rotated(R0: Array, axis: Array, angle: Array) -> Array:
    """R0 @ rotation_about_axis(axis, angle), as
    R0 + sin(angle) (R0 [k]x) + (1 - cos(angle)) (R0 [k]x^2).

    For a constant R0 and axis (a robot's joint origin), the two products are
    of constants and the angle enters by scalar multiples: no product of a
    constant with a batched matrix, which XLA CPU runs as a transposed copy and
    a matrix multiply per call (benchmarks/HISTORY.md, "Fifth pass").
    """
    K, K2 = _rodrigues_terms(axis)
    return R0 + jnp.sin(angle) * (R0 @ K) + (1.0 - jnp.cos(angle)) * (R0 @ K2)


def homogeneous(rotation: Array, translation: Array) -> Array:
    """4x4 matrix [[R, p], [0, 1]]; R (..., 3, 3) and p (..., 3) give (..., 4, 4)."""
    top = jnp.concatenate([rotation, translation[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=top.dtype),
                              (*top.shape[:-2], 1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


# --- Concrete (numpy) builders used by the constructors -------------------
# Robot constructors run once on concrete numbers, so these stay in numpy.

def np_rot_x(angle: float) -> np.ndarray:
    """4x4 rotation about x by angle (rad), numpy."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def np_rot_z(angle: float) -> np.ndarray:
    """4x4 rotation about z by angle (rad), numpy."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])


def np_trans(x: float, y: float, z: float) -> np.ndarray:
    """4x4 translation by (x, y, z) m, numpy."""
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def np_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF rpy: R = Rz(yaw) Ry(pitch) Rx(roll) (fixed axes x, y, z), 3x3."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx
