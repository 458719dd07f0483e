"""Eye-in-hand image kinematics for static target points (paper Eq. 4-6).

Features are the pixel coordinates of k static world points seen by the camera
at the arm's tip, stacked as s = (u_1, v_1, ..., u_k, v_k) (2k,), px.

    s'   = L_J(q) qd,                      L_J = L_s(s, Z) J_cam(q)   (2k, n)
    s''  = L_J qdd + L_J'(q, qd) qd,       L_J' qd = d/dt(L_J) qd     (2k,)

J_cam is the geometric Jacobian of the camera frame in the camera's own axes
(dynamics.jacobian(frame="camera")), L_s the pixel interaction matrix
(camera.interaction_matrix). With the true depths Z, L_J = ds/dq exactly
(the target does not move, so s depends on q alone). The bias follows from
the product rule, in closed form (one forward kinematics, no second pass of
AD through it):

    L_J' qd = (d/dt L_s) xi + L_s xi',   xi = J_cam qd,  xi' = J_cam' qd

with xi' from dynamics.camera_twist_bias and d/dt L_s from the rates of the
normalised coordinates and the depth of each point, p_c' = -v - w x p_c.
The tests hold it to forward-mode AD of L_J(q) qd along qd (1e-12) and to
s'' = L_J qdd + L_J' qd by AD in time.

A controller that estimates depth passes ``depth_scale`` (the ratio of the
depth it believes to the true one): L_J then uses Z_hat = depth_scale Z in
L_s, as a real controller with a depth error would, and the bias is the
derivative of that same estimated L_J.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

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


def image_features(robot: Robot, camera: Camera, q: Array, targets: Array,
                   kinematics: Optional[dyn.Kinematics] = None) -> ImageState:
    """Pixel features of the world points ``targets`` (k, 3) seen at joint state q.

    ``kinematics``: forward_kinematics(robot, q) when the caller has it; None
    forms it here."""
    pose = dyn.camera_pose(robot, q) if kinematics is None else kinematics.camera
    return _features(camera, pose, targets)


def _features(camera: Camera, T_world_camera: Array, targets: Array) -> ImageState:
    uv, Z, valid = cam.project(camera, T_world_camera, targets)
    return ImageState(s=uv.reshape(-1), Z=Z, valid=valid)


def _estimated_depth(feats: ImageState, depth_scale) -> Array:
    # Z > 0 is a precondition; a point behind the camera gets a finite
    # stand-in depth so that the batch stays finite (valid flags it).
    return jnp.where(feats.Z > cam.Z_MIN, feats.Z, 1.0) * depth_scale


def image_jacobian(robot: Robot, camera: Camera, q: Array, targets: Array,
                   depth_scale: Array = 1.0) -> Array:
    """L_J(q) (2k, n) = L_s(s, depth_scale Z) J_cam(q): ds/dt = L_J qd (px/s)."""
    kin = dyn.forward_kinematics(robot, q)
    feats = _features(camera, kin.camera, targets)
    Ls = cam.interaction_matrix(camera, feats.s.reshape(-1, 2), _estimated_depth(feats, depth_scale))
    return Ls @ dyn.camera_jacobian(robot, kin, frame="camera")


def image_jacobian_and_bias(robot: Robot, camera: Camera, q: Array, qd: Array, targets: Array,
                            depth_scale: Array = 1.0, kinematics: Optional[dyn.Kinematics] = None
                            ) -> tuple[Array, Array]:
    """(L_J (2k, n), L_J' qd (2k,) px/s^2) at the state (q, qd).

    ``kinematics``: forward_kinematics(robot, q) when the caller has it (the
    closed loop shares one with M and C qd + G); None forms it here.

    L_J' qd = d/dt [L_J(q(t))] qd = (d/dt L_s) xi + L_s xi' (module docstring).
    Per point, with p_c = (X, Y, Z) in camera axes, p_c' = -v - w x p_c,
    x = X/Z, x' = (X' - x Z')/Z (y alike) and iz = 1/Z_hat, Z_hat =
    depth_scale Z, iz' = -iz Z'/Z, the rows of L_s = diag(fu, fv) L_xy
    (camera.interaction_matrix) change at the rates

        fu [-iz', 0, x' iz + x iz', x' y + x y', -2 x x', y']
        fv [0, -iz', y' iz + y iz', 2 y y', -(x' y + x y'), -x'].

    A point behind the camera keeps its stand-in depth 1 (Z' = 0 there), as in
    :func:`image_jacobian`.
    """
    kin = dyn.forward_kinematics(robot, q) if kinematics is None else kinematics
    feats = _features(camera, kin.camera, targets)
    J = dyn.camera_jacobian(robot, kin, frame="camera")
    xi = J @ qd
    xi_rate = dyn.camera_twist_bias(robot, kin, qd, frame="camera")
    p_c = cam.point_in_camera(kin.camera, targets)  # (k, 3)
    p_rate = -xi[:3] - jnp.cross(xi[3:], p_c)
    in_front = feats.Z > cam.Z_MIN
    Z = jnp.where(in_front, p_c[:, 2], 1.0)  # the depth that project divided by
    Z_rate = jnp.where(in_front, p_rate[:, 2], 0.0)
    x, y = p_c[:, 0] / Z, p_c[:, 1] / Z
    x_rate = (p_rate[:, 0] - x * Z_rate) / Z
    y_rate = (p_rate[:, 1] - y * Z_rate) / Z
    iz = 1.0 / (Z * depth_scale)
    iz_rate = -iz * Z_rate / Z
    zero = jnp.zeros_like(x)
    rate_u = camera.fu * jnp.stack([-iz_rate, zero, x_rate * iz + x * iz_rate,
                                    x_rate * y + x * y_rate, -2.0 * x * x_rate, y_rate], axis=-1)
    rate_v = camera.fv * jnp.stack([zero, -iz_rate, y_rate * iz + y * iz_rate,
                                    2.0 * y * y_rate, -(x_rate * y + x * y_rate), -x_rate], axis=-1)
    Ls_rate = jnp.stack([rate_u, rate_v], axis=-2).reshape(-1, 6)
    Ls = cam.interaction_matrix(camera, feats.s.reshape(-1, 2), _estimated_depth(feats, depth_scale))
    return Ls @ J, Ls_rate @ xi + Ls @ xi_rate
