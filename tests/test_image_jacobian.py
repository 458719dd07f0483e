"""Image Jacobian L_J and bias L_J' qd against finite differences and
autodiff in time."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jdvs
from jdvs import camera as cam
from jdvs import dynamics as dyn
from jdvs import image_jacobian as ij
from jdvs import robots
from helpers import assert_rel, random_dh_robot

CAMERA = cam.Camera.create(fu=1082.3, fv=1073.7)  # fu != fv


def _setup(name, k):
    """A robot, a nominal pose and k static targets in front of its camera."""
    robot = {"paper_3r": robots.paper_3r, "puma560": robots.puma560}[name]()
    q0 = jnp.asarray({"paper_3r": [0.4, 1.0, -0.6],
                      "puma560": [0.2, -0.6, 0.4, 0.3, 0.7, -0.2]}[name])
    pix = jnp.asarray([[320.0, 265.0], [200.0, 150.0], [450.0, 330.0], [250.0, 380.0]])[:k]
    depth = jnp.asarray([1.0, 0.9, 1.2, 1.1])[:k]
    targets = cam.back_project(CAMERA, dyn.camera_pose(robot, q0), pix, depth)
    return robot, q0, targets


SETUPS = [("paper_3r", 1), ("paper_3r", 4), ("puma560", 4)]


def _states(robot, q0, count=4, seed=3):
    rng = np.random.default_rng(seed)
    return [(q0 + 0.05 * rng.normal(size=robot.n), rng.normal(size=robot.n),
             rng.normal(size=robot.n)) for _ in range(count)]


@pytest.mark.parametrize("name,k", SETUPS)
def test_image_jacobian_equals_finite_differences(name, k):
    robot, q0, targets = _setup(name, k)
    s_of = lambda q: ij.image_features(robot, CAMERA, q, targets).s
    for q, _, _ in _states(robot, q0):
        L = ij.image_jacobian(robot, CAMERA, q, targets)
        assert L.shape == (2 * k, robot.n)
        h = 1e-6
        fd = jnp.stack([(s_of(q + h * e) - s_of(q - h * e)) / (2 * h) for e in jnp.eye(robot.n)], 1)
        assert_rel(L, fd, 1e-6, what="L_J vs central differences")
        feats = ij.image_features(robot, CAMERA, q, targets)
        composed = cam.interaction_matrix(CAMERA, feats.s.reshape(-1, 2), feats.Z) @ dyn.jacobian(
            robot, q, "camera")
        assert_rel(L, composed, 1e-13, what="L_J == L_s J_cam")
        assert bool(jnp.all(feats.valid))


@pytest.mark.parametrize("name,k", SETUPS)
def test_image_acceleration_identity(name, k):
    """s'' = L_J qdd + L_J' qd along q(t) = q + qd t + qdd t^2 / 2, with qdd from
    forward dynamics under a random torque; s''(0) by autodiff in time."""
    robot, q0, targets = _setup(name, k)
    for q, qd, tau in _states(robot, q0):
        qdd = dyn.forward_dynamics(robot, q, qd, tau)
        s_t = lambda t: ij.image_features(robot, CAMERA, q + qd * t + 0.5 * qdd * t * t, targets).s
        sdd = jax.jacfwd(jax.jacfwd(s_t))(0.0)
        L, bias = ij.image_jacobian_and_bias(robot, CAMERA, q, qd, targets)
        assert_rel(L @ qdd + bias, sdd, 1e-8, what="s'' identity")
        sd = jax.jacfwd(s_t)(0.0)
        assert_rel(L @ qd, sd, 1e-12, what="s' = L_J qd")


def _bias_by_autodiff(robot, camera, q, qd, targets, depth_scale):
    """L_J' qd as the directional derivative of L_J(q) qd along qd (forward-mode AD)."""
    return jax.jvp(lambda x: ij.image_jacobian(robot, camera, x, targets, depth_scale) @ qd,
                   (q,), (qd,))[1]


def test_image_bias_closed_form_equals_autodiff():
    """The closed-form L_J' qd against forward-mode AD of L_J(q) qd on random
    chains with prismatic joints, a depth error, and one point behind the camera
    (its stand-in depth must be held constant as in L_J)."""
    rng = np.random.default_rng(11)
    chains = [robots.paper_3r(), robots.puma560()] + [random_dh_robot(rng, n) for n in (2, 4, 6)]
    pix = jnp.asarray([[320.0, 265.0], [200.0, 150.0], [450.0, 330.0]])
    for robot in chains:
        q = jnp.asarray(rng.normal(size=robot.n) * 0.5)
        qd = jnp.asarray(rng.normal(size=robot.n))
        T = dyn.camera_pose(robot, q)
        targets = cam.back_project(CAMERA, T, pix, jnp.asarray([1.0, -0.5, 1.3]))
        assert not bool(ij.image_features(robot, CAMERA, q, targets).valid[1])
        for depth_scale in (1.0, 1.07):
            L, bias = ij.image_jacobian_and_bias(robot, CAMERA, q, qd, targets, depth_scale)
            assert_rel(L, ij.image_jacobian(robot, CAMERA, q, targets, depth_scale), 1e-13)
            assert_rel(bias, _bias_by_autodiff(robot, CAMERA, q, qd, targets, depth_scale), 1e-12,
                       what=f"bias, {robot.joint_types}, depth_scale {depth_scale}")


def test_depth_scale_enters_the_interaction_matrix():
    robot, q0, targets = _setup("paper_3r", 1)
    feats = ij.image_features(robot, CAMERA, q0, targets)
    Ls = cam.interaction_matrix(CAMERA, feats.s.reshape(-1, 2), 1.3 * feats.Z)
    assert_rel(ij.image_jacobian(robot, CAMERA, q0, targets, depth_scale=1.3),
               Ls @ dyn.jacobian(robot, q0, "camera"), 1e-13)


def test_jit_vmap_grad_multi_point():
    robot, q0, targets = _setup("puma560", 4)
    states = _states(robot, q0, count=3)
    Q = jnp.stack([s[0] for s in states])
    QD = jnp.stack([s[1] for s in states])
    f = lambda r, q, qd: ij.image_jacobian_and_bias(r, CAMERA, q, qd, targets)
    ref = [f(robot, Q[i], QD[i]) for i in range(3)]
    Lj, bj = jax.jit(f)(robot, Q[0], QD[0])
    assert_rel(Lj, ref[0][0], 1e-13)
    assert_rel(bj, ref[0][1], 1e-13)
    Lv, bv = jax.vmap(f, in_axes=(None, 0, 0))(robot, Q, QD)
    for i in range(3):
        assert_rel(Lv[i], ref[i][0], 1e-13)
        assert_rel(bv[i], ref[i][1], 1e-13)
    # vmap over cameras with different focal lengths
    cams = jax.vmap(lambda fu: CAMERA.replace(fu=fu))(jnp.array([900.0, 1082.3, 1300.0]))
    Lc = jax.vmap(lambda c: ij.image_jacobian(robot, c, Q[0], targets))(cams)
    assert_rel(Lc[2], ij.image_jacobian(robot, CAMERA.replace(fu=jnp.asarray(1300.0)), Q[0], targets),
               1e-13)
    # grad of a scalar of the bias w.r.t. the link masses is zero (kinematics
    # only) and w.r.t. q matches central differences
    g_mass = jax.grad(lambda mass: jnp.sum(ij.image_jacobian_and_bias(
        robot.replace(mass=mass), CAMERA, Q[0], QD[0], targets)[1] ** 2))(robot.mass)
    assert g_mass.shape == (robot.n,) and not np.any(np.asarray(g_mass))
    g = lambda q: jnp.sum(ij.image_jacobian_and_bias(robot, CAMERA, q, QD[0], targets)[1] ** 2)
    gq = jax.grad(g)(Q[0])
    h = 1e-6
    fd = jnp.array([(g(Q[0] + h * e) - g(Q[0] - h * e)) / (2 * h) for e in jnp.eye(robot.n)])
    assert_rel(gq, fd, 1e-6, what="grad of bias")
