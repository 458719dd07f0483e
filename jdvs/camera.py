"""Pinhole camera: projection of world points and the point interaction matrix.

Frames. The camera frame has its origin at the optical centre, z along the
optical axis (into the scene), x towards +u (image right) and y towards +v
(image down). Its world pose is ``T_world_camera`` (4x4, transforms.py
convention), so a world point p_w has camera coordinates

    p_c = (X, Y, Z) = R^T (p_w - t),   T_world_camera = [[R, t], [0, 1]].

Projection (no lens distortion; fu and fv may differ):

    u = u0 + fu X / Z,   v = v0 + fv Y / Z          (px),

with the focal lengths fu, fv and the principal point (u0, v0) in pixels.
Pixel coordinates are continuous: the image covers 0 <= u <= width and
0 <= v <= height.

Pytree rule (as for :class:`jdvs.Robot`): every field of :class:`Camera` is a
traced leaf, so cameras can be batched with vmap and the intrinsics
differentiated. The functions here are pure, shape-static and never raise
under jit: invalid geometry (a point behind the camera) is reported through
the ``valid`` mask, not by an exception.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jdvs.errors import InputError

Array = jax.Array

# The paper's camera (Section 4.2): 640x480 px at 200 images per second.
PAPER_FU = 1082.3
PAPER_FV = 1073.7
PAPER_U0 = 298.0
PAPER_V0 = 225.0
PAPER_WIDTH = 640.0
PAPER_HEIGHT = 480.0

# Smallest depth (m) at which a point counts as in front of the camera. It
# keeps 1/Z - and with it the interaction matrix - bounded: a feature closer
# than 1 mm to the optical centre is not a physical measurement.
Z_MIN = 1e-3


def _scalar(value: float):
    # A fresh array per instance: dataclass defaults must not be shared arrays.
    return dataclasses.field(default_factory=lambda: jnp.asarray(value, dtype=jnp.float64))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics; the defaults are the paper's camera.

    Attributes:
      fu, fv: focal lengths in pixels along u and v (> 0).
      u0, v0: principal point, px.
      width, height: image size, px (> 0); the image is [0, width] x [0, height].

    All fields are jax arrays (scalars, or equally shaped arrays for a batch of
    cameras to vmap over). Build from concrete numbers with
    :meth:`Camera.create`, which validates; the raw constructor does not.
    """

    fu: Array = _scalar(PAPER_FU)
    fv: Array = _scalar(PAPER_FV)
    u0: Array = _scalar(PAPER_U0)
    v0: Array = _scalar(PAPER_V0)
    width: Array = _scalar(PAPER_WIDTH)
    height: Array = _scalar(PAPER_HEIGHT)

    @classmethod
    def create(
        cls,
        *,
        fu=PAPER_FU,
        fv=PAPER_FV,
        u0=PAPER_U0,
        v0=PAPER_V0,
        width=PAPER_WIDTH,
        height=PAPER_HEIGHT,
    ) -> "Camera":
        """Validated constructor from concrete numbers.

        Raises ValueError naming the field and the fix when a value is not a
        finite number, a focal length or image size is not > 0, or the fields'
        shapes do not broadcast together. Array inputs give a batch of cameras
        (every field broadcast to the common shape).
        """
        values = {}
        for name, value in dict(fu=fu, fv=fv, u0=u0, v0=v0, width=width,
                                height=height).items():
            try:
                arr = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise InputError(f"{name}: expected a number, got {value!r} ({exc})") from None
            if not np.all(np.isfinite(arr)):
                raise InputError(f"{name}: contains NaN or inf; give a finite number of pixels")
            values[name] = arr
        for name in ("fu", "fv"):
            if np.any(values[name] <= 0):
                raise InputError(f"{name} = {values[name]}: focal length must be > 0 px; "
                                 "give the focal length in pixels (f / pixel size)")
        for name in ("width", "height"):
            if np.any(values[name] <= 0):
                raise InputError(f"{name} = {values[name]}: image size must be > 0 px")
        try:
            arrays = np.broadcast_arrays(*values.values())
        except ValueError:
            shapes = {k: v.shape for k, v in values.items()}
            raise InputError(f"fu, fv, u0, v0, width, height: shapes {shapes} do not "
                             "broadcast; give scalars or equally shaped arrays") from None
        return cls(**{k: jnp.asarray(a, dtype=jnp.float64) for k, a in zip(values, arrays)})

    def replace(self, **changes) -> "Camera":
        """A copy with some fields replaced (no validation: use under jit)."""
        return dataclasses.replace(self, **changes)


def intrinsic_matrix(camera: Camera) -> Array:
    """K = [[fu, 0, u0], [0, fv, v0], [0, 0, 1]] (3x3): [u, v, 1]^T ~ K p_c.

    For one camera (scalar fields); vmap it over a batch of cameras.
    """
    zero, one = jnp.zeros_like(camera.fu), jnp.ones_like(camera.fu)
    return jnp.array([[camera.fu, zero, camera.u0],
                      [zero, camera.fv, camera.v0],
                      [zero, zero, one]])


def point_in_camera(T_world_camera: Array, points_world: Array) -> Array:
    """Camera-frame coordinates p_c = R^T (p_w - t) (m), shape (..., 3).

    ``points_world`` (..., 3) in the world frame; ``T_world_camera`` (4, 4).
    """
    R, t = T_world_camera[:3, :3], T_world_camera[:3, 3]
    # Row form of R^T (p - t): (p - t) @ R, batched over the leading axes.
    return (points_world - t) @ R


def project(
    camera: Camera,
    T_world_camera: Array,
    points_world: Array,
    *,
    z_min: float = Z_MIN,
) -> tuple[Array, Array, Array]:
    """Pixel coordinates of world points: ``(uv (k, 2) px, Z (k,) m, valid (k,))``.

    u = u0 + fu X/Z, v = v0 + fv Y/Z with (X, Y, Z) = :func:`point_in_camera`.
    ``valid`` = Z > z_min (m, default :data:`Z_MIN`) and 0 <= u <= width and
    0 <= v <= height. ``Z`` is the true depth (negative behind the camera).

    For a point with Z <= z_min the division uses Z = 1 instead, so ``uv`` and
    every gradient stay finite (a NaN there would poison a batched rollout or
    its gradient even when masked); its ``uv`` is meaningless and
    ``valid`` is False. Leading batch axes of ``points_world`` are kept.
    """
    p = point_in_camera(T_world_camera, points_world)
    X, Y, Z = p[..., 0], p[..., 1], p[..., 2]
    in_front = Z > z_min
    # Double-where trick: the unused branch must be finite too, or its
    # gradient (0 * inf) becomes NaN.
    Z_safe = jnp.where(in_front, Z, jnp.ones_like(Z))
    u = camera.u0 + camera.fu * X / Z_safe
    v = camera.v0 + camera.fv * Y / Z_safe
    valid = (in_front & (u >= 0) & (u <= camera.width) & (v >= 0) & (v <= camera.height))
    return jnp.stack([u, v], axis=-1), Z, valid


def interaction_matrix(camera: Camera, uv: Array, Z: Array) -> Array:
    """Pixel point interaction matrix L (2k, 6): d(uv)/dt = L [v; w].

    (v, w) is the camera's twist (m/s, rad/s) expressed in the camera frame,
    translation first; the world points are static. Rows are interleaved per
    point (u_1, v_1, u_2, v_2, ...). With normalised coordinates
    x = (u - u0)/fu, y = (v - v0)/fv,

        L_xy = [[-1/Z,    0, x/Z,    x y, -(1 + x^2),  y],
                [   0, -1/Z, y/Z, 1 + y^2,      -x y, -x]],

    L = diag(fu, fv) L_xy per point (the ViSP / Corke ``visjac_p``
    convention; fu != fv handled exactly).

    Precondition: Z > 0 (m) for every point. Under jit nothing is checked;
    Z = 0 gives inf, so mask points with ``project``'s ``valid`` first.
    ``uv`` (..., k, 2) and ``Z`` (..., k); leading batch axes are kept.
    """
    x = (uv[..., 0] - camera.u0) / camera.fu
    y = (uv[..., 1] - camera.v0) / camera.fv
    iz = 1.0 / Z
    zero = jnp.zeros_like(x)
    row_u = camera.fu * jnp.stack([-iz, zero, x * iz, x * y, -(1.0 + x * x), y], axis=-1)
    row_v = camera.fv * jnp.stack([zero, -iz, y * iz, 1.0 + y * y, -x * y, -x], axis=-1)
    L = jnp.stack([row_u, row_v], axis=-2)  # (..., k, 2, 6)
    return L.reshape(L.shape[:-3] + (-1, 6))


def back_project(camera: Camera, T_world_camera: Array, uv: Array, Z: Array) -> Array:
    """World points (k, 3) that project to pixels ``uv`` (k, 2) at depths ``Z`` (k,) m.

    Inverse of :func:`project`: p_c = (Z (u - u0)/fu, Z (v - v0)/fv, Z),
    p_w = R p_c + t.
    """
    x = (uv[..., 0] - camera.u0) / camera.fu
    y = (uv[..., 1] - camera.v0) / camera.fv
    p_c = jnp.stack([x * Z, y * Z, Z], axis=-1)
    R, t = T_world_camera[:3, :3], T_world_camera[:3, 3]
    return p_c @ R.T + t
