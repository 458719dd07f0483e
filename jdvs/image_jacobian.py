"""Eye-in-hand image kinematics for static target points (paper Eq. 4-6).

Features are the pixel coordinates of k static world points seen by the camera
at the arm's tip, stacked as s = (u_1, v_1, ..., u_k, v_k) (2k,), px.

    s'   = L_J(q) qd,                      L_J = L_s(s, Z) J_cam(q)   (2k, n)
    s''  = L_J qdd + L_J'(q, qd) qd,       L_J' qd = d/dt(L_J) qd     (2k,)

J_cam is the geometric Jacobian of the camera frame in the camera's own axes
(dynamics.jacobian(frame="camera")), L_s the pixel interaction matrix
(camera.interaction_matrix). With the true depths Z, L_J = ds/dq exactly
(the target does not move, so s depends on q alone), and the bias L_J' qd is
the directional derivative of L_J(q) qd along qd, computed exactly by
forward-mode AD: no finite differences, no hand-derived Hessians.

A controller that estimates depth passes ``depth_scale`` (the ratio of the
depth it believes to the true one): L_J then uses Z_hat = depth_scale Z in
L_s, as a real controller with a depth error would, and the bias is the
derivative of that same estimated L_J.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jdvs import camera as cam
from jdvs import dynamics as dyn
from jdvs.camera import Camera
from jdvs.robot import Robot

Array = jax.Array


class ImageState(NamedTuple):
    """Features at one joint state: s (2k,) px, depths Z (k,) m, valid (k,)."""

    s: Array
    Z: Array
    valid: Array


def image_features(robot: Robot, camera: Camera, q: Array, targets: Array) -> ImageState:
    """Pixel features of the world points ``targets`` (k, 3) seen at joint state q."""
    uv, Z, valid = cam.project(camera, dyn.camera_pose(robot, q), targets)
    return ImageState(s=uv.reshape(-1), Z=Z, valid=valid)


def image_jacobian(robot: Robot, camera: Camera, q: Array, targets: Array,
                   depth_scale: Array = 1.0) -> Array:
    """L_J(q) (2k, n) = L_s(s, depth_scale Z) J_cam(q): ds/dt = L_J qd (px/s)."""
    feats = image_features(robot, camera, q, targets)
    uv = feats.s.reshape(-1, 2)
    # Z > 0 is a precondition; a point behind the camera gets a finite
    # stand-in depth so that the batch stays finite (valid flags it).
    Z = jnp.where(feats.Z > cam.Z_MIN, feats.Z, 1.0) * depth_scale
    return cam.interaction_matrix(camera, uv, Z) @ dyn.jacobian(robot, q, frame="camera")


def image_jacobian_and_bias(robot: Robot, camera: Camera, q: Array, qd: Array, targets: Array,
                            depth_scale: Array = 1.0) -> tuple[Array, Array]:
    """(L_J (2k, n), L_J' qd (2k,) px/s^2) at the state (q, qd), in one jvp pass.

    L_J' qd = d/dt [L_J(q(t))] qd = (D_q L_J . qd) qd.
    """
    L, dL = jax.jvp(lambda x: image_jacobian(robot, camera, x, targets, depth_scale), (q,), (qd,))
    return L, dL @ qd
