"""Image Jacobian L_J and bias L_J' qd against finite differences and
autodiff in time."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jdvs import camera as cam
from jdvs import dynamics as dyn
from jdvs import image_jacobian as ij
from jdvs import robots
from helpers import targets_seen, assert_rel, random_dh_robot

CAMERA = cam.Camera.create(fu=1082.3, fv=1073.7)  # fu != fv



def _setup(name, k):
    """A robot, a nominal pose and k static targets in front of its camera."""
    robot = {"paper_3r": robots.paper_3r, "puma560": robots.puma560}[name]()
    q0 = jnp.asarray({"paper_3r": [0.4, 1.0, -0.6],
                      "puma560": [0.2, -0.6, 0.4, 0.3, 0.7, -0.2]}[name])
    pix = jnp.asarray([[320.0, 265.0], [200.0, 150.0], [450.0, 330.0], [250.0, 380.0]])[:k]
    depth = jnp.asarray([1.0, 0.9, 1.2, 1.1])[:k]
    return robot, q0, targets_seen(CAMERA, robot, q0, pix, depth)


SETUPS = [("paper_3r", 1), ("paper_3r", 4), ("puma560", 4)]


def _states(robot, q0, count=4, seed=3):
    rng = np.random.default_rng(seed)
    return [(q0 + 0.05 * rng.normal(size=robot.n), rng.normal(size=robot.n),
             rng.normal(size=robot.n)) for _ in range(count)]


@jax.jit  # one program per robot and k for the four states (eager: op by op)
def _jacobian_fd_composed(robot, q, targets):
    """L_J, its central differences and L_s J_cam at q, and the features' valid flags."""
    s_of = jax.vmap(lambda x: ij.image_features(robot, CAMERA, x, targets).s)  # over the steps
    h = 1e-6
    fd = ((s_of(q + h * jnp.eye(robot.n)) - s_of(q - h * jnp.eye(robot.n))) / (2 * h)).T
    feats = ij.image_features(robot, CAMERA, q, targets)
    composed = cam.interaction_matrix(CAMERA, feats.s.reshape(-1, 2), feats.Z) @ dyn.jacobian(
        robot, q, "camera")
    return ij.image_jacobian(robot, CAMERA, q, targets), fd, composed, feats.valid


@pytest.mark.parametrize("name,k", SETUPS)
def test_image_jacobian_equals_finite_differences(name, k):
    robot, q0, targets = _setup(name, k)
    for q, _, _ in _states(robot, q0):
        L, fd, composed, valid = _jacobian_fd_composed(robot, q, targets)
        assert L.shape == (2 * k, robot.n)
        assert_rel(L, fd, 1e-6, what="L_J vs central differences")
        assert_rel(L, composed, 1e-13, what="L_J == L_s J_cam")
        assert bool(jnp.all(valid))


@jax.jit  # one program per robot and k for the four states (eager: op by op)
def _acceleration_terms(robot, q, qd, tau, targets):
    """qdd from forward dynamics, L_J and L_J' qd, and s', s'' at t = 0 along
    q(t) = q + qd t + qdd t^2 / 2 by autodiff in time."""
    qdd = dyn.forward_dynamics(robot, q, qd, tau)
    s_t = lambda t: ij.image_features(robot, CAMERA, q + qd * t + 0.5 * qdd * t * t, targets).s
    L, bias = ij.image_jacobian_and_bias(robot, CAMERA, q, qd, targets)
    return qdd, L, bias, jax.jacfwd(s_t)(0.0), jax.jacfwd(jax.jacfwd(s_t))(0.0)


@pytest.mark.parametrize("name,k", SETUPS)
def test_image_acceleration_identity(name, k):
    """s'' = L_J qdd + L_J' qd along q(t) = q + qd t + qdd t^2 / 2, with qdd from
    forward dynamics under a random torque; s''(0) by autodiff in time."""
    robot, q0, targets = _setup(name, k)
    for q, qd, tau in _states(robot, q0):
        qdd, L, bias, sd, sdd = _acceleration_terms(robot, q, qd, tau, targets)
        assert_rel(L @ qdd + bias, sdd, 1e-8, what="s'' identity")
        assert_rel(L @ qd, sd, 1e-12, what="s' = L_J qd")


def _bias_by_autodiff(robot, camera, q, qd, targets, depth_scale):
    """L_J' qd as the directional derivative of L_J(q) qd along qd (forward-mode AD)."""
    return jax.jvp(lambda x: ij.image_jacobian(robot, camera, x, targets, depth_scale) @ qd,
                   (q,), (qd,))[1]


@jax.jit  # one program per chain for both depth scales (eager: op by op)
def _bias_checks(robot, q, qd, pix, depth, depth_scale):
    """The targets at (pix, depth) seen from q, their valid flags, L_J and L_J' qd
    in closed form, L_J alone and L_J' qd by forward-mode AD."""
    targets = cam.back_project(CAMERA, dyn.camera_pose(robot, q), pix, depth)
    L, bias = ij.image_jacobian_and_bias(robot, CAMERA, q, qd, targets, depth_scale)
    return (ij.image_features(robot, CAMERA, q, targets).valid, L, bias,
            ij.image_jacobian(robot, CAMERA, q, targets, depth_scale),
            _bias_by_autodiff(robot, CAMERA, q, qd, targets, depth_scale))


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
        for depth_scale in (1.0, 1.07):
            valid, L, bias, L_alone, bias_ad = _bias_checks(
                robot, q, qd, pix, jnp.asarray([1.0, -0.5, 1.3]), depth_scale)
            assert not bool(valid[1])
            assert_rel(L, L_alone, 1e-13)
            assert_rel(bias, bias_ad, 1e-12,
                       what=f"bias, {robot.joint_types}, depth_scale {depth_scale}")


@jax.jit  # one program instead of its operations one by one
def _scaled_depth_jacobians(robot, q, targets):
    """L_J with depth_scale 1.3, and L_s(s, 1.3 Z) J_cam."""
    feats = ij.image_features(robot, CAMERA, q, targets)
    Ls = cam.interaction_matrix(CAMERA, feats.s.reshape(-1, 2), 1.3 * feats.Z)
    return (ij.image_jacobian(robot, CAMERA, q, targets, depth_scale=1.3),
            Ls @ dyn.jacobian(robot, q, "camera"))


def test_depth_scale_enters_the_interaction_matrix():
    robot, q0, targets = _setup("paper_3r", 1)
    assert_rel(*_scaled_depth_jacobians(robot, q0, targets), 1e-13)


def test_jit_vmap_grad_multi_point():
    robot, q0, targets = _setup("puma560", 4)
    states = _states(robot, q0, count=3)
    Q = jnp.stack([s[0] for s in states])
    QD = jnp.stack([s[1] for s in states])
    f = lambda r, q, qd: ij.image_jacobian_and_bias(r, CAMERA, q, qd, targets)
    ref = [f(robot, Q[i], QD[i]) for i in range(3)]  # eager: the reference for jit and vmap
    Lj, bj = jax.jit(f)(robot, Q[0], QD[0])
    assert_rel(Lj, ref[0][0], 1e-13)
    assert_rel(bj, ref[0][1], 1e-13)
    # vmap and grad are checked under jit (eager, each batched op would compile and run alone)
    Lv, bv = jax.jit(jax.vmap(f, in_axes=(None, 0, 0)))(robot, Q, QD)
    for i in range(3):
        assert_rel(Lv[i], ref[i][0], 1e-13)
        assert_rel(bv[i], ref[i][1], 1e-13)
    # vmap over cameras with different focal lengths
    cams = jax.vmap(lambda fu: CAMERA.replace(fu=fu))(jnp.array([900.0, 1082.3, 1300.0]))
    Lc = jax.jit(jax.vmap(lambda c: ij.image_jacobian(robot, c, Q[0], targets)))(cams)
    assert_rel(Lc[2], ij.image_jacobian(robot, CAMERA.replace(fu=jnp.asarray(1300.0)), Q[0], targets),
               1e-13)
    # grad of a scalar of the bias w.r.t. the link masses is zero (kinematics
    # only) and w.r.t. q matches central differences
    g_mass = jax.jit(jax.grad(lambda mass: jnp.sum(ij.image_jacobian_and_bias(
        robot.replace(mass=mass), CAMERA, Q[0], QD[0], targets)[1] ** 2)))(robot.mass)
    assert g_mass.shape == (robot.n,) and not np.any(np.asarray(g_mass))
    g = jax.jit(lambda q: jnp.sum(ij.image_jacobian_and_bias(robot, CAMERA, q, QD[0], targets)[1] ** 2))
    gq = jax.jit(jax.grad(g))(Q[0])
    h = 1e-6
    fd = jnp.array([(g(Q[0] + h * e) - g(Q[0] - h * e)) / (2 * h) for e in jnp.eye(robot.n)])
    assert_rel(gq, fd, 1e-6, what="grad of bias")
