"""Rotations: Rodrigues' formula against its defining properties."""

import jax.numpy as jnp
import numpy as np
import pytest

from jdvs import reference
from jdvs import transforms as tf


@pytest.mark.parametrize("seed", range(3))
def test_rotation_about_axis_is_a_rotation_that_fixes_its_axis(seed):
    rng = np.random.default_rng(seed)
    k = rng.normal(size=3)
    k /= np.linalg.norm(k)
    angle = rng.uniform(-np.pi, np.pi)
    R = np.asarray(tf.rotation_about_axis(jnp.asarray(k), angle))
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(R @ k, k, atol=1e-14)
    # a vector orthogonal to k turns by the angle, counter-clockwise about k
    u = np.cross(k, rng.normal(size=3))
    u /= np.linalg.norm(u)
    v = R @ u
    assert np.dot(u, v) == pytest.approx(np.cos(angle), abs=1e-14)
    assert np.dot(np.cross(u, v), k) == pytest.approx(np.sin(angle), abs=1e-14)


@pytest.mark.parametrize("seed", range(3))
def test_rotated_equals_the_product_with_the_rotation(seed):
    rng = np.random.default_rng(seed)
    k = rng.normal(size=3)
    k /= np.linalg.norm(k)
    R0 = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    angle = rng.uniform(-np.pi, np.pi)
    got = tf.rotated(jnp.asarray(R0), jnp.asarray(k), angle)
    # against the NumPy loop's Rodrigues (a matrix product for [k]x^2)
    np.testing.assert_allclose(got, R0 @ reference._rot(k, angle), atol=1e-14)


def test_homogeneous_of_one_pose_and_of_a_stack():
    R, p = np.eye(3, dtype=np.float32) * 2, np.arange(3, dtype=np.float32)
    T = tf.homogeneous(jnp.asarray(R), jnp.asarray(p))
    assert T.shape == (4, 4) and T.dtype == jnp.float32
    np.testing.assert_array_equal(T, np.block([[R, p[:, None]], [np.zeros((1, 3)), 1.0]]))
    rng = np.random.default_rng(0)
    R = rng.normal(size=(5, 3, 3))
    p = rng.normal(size=(5, 3))
    T = np.asarray(tf.homogeneous(jnp.asarray(R), jnp.asarray(p)))
    assert T.shape == (5, 4, 4)
    for i in range(5):
        np.testing.assert_array_equal(T[i], np.block([[R[i], p[i][:, None]], [np.zeros((1, 3)), 1.0]]))
