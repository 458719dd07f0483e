"""Desired image paths: derivatives consistent, periodic, the shapes asked for."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jdvs import trajectories as tr
from helpers import assert_rel

PATHS = {
    "circle": lambda: tr.circle(1.0),
    "rounded_square": lambda: tr.rounded_square(2.0),
    "waypoints": lambda: tr.from_waypoints([[100, 100], [300, 120], [250, 300], [120, 260]], 0.5),
    "function": lambda: tr.FunctionPath(lambda t: jnp.stack([300 + 50 * jnp.sin(t), 200 + 20 * t ** 2])),
}


@pytest.mark.parametrize("name", sorted(PATHS))
def test_derivatives_equal_finite_differences(name):
    path = PATHS[name]()
    h = 1e-5
    for t in [0.0, 0.37, 1.9, 4.2]:
        s, sd, sdd = tr.desired(path, jnp.asarray(t))
        sp, sdp, _ = tr.desired(path, jnp.asarray(t + h))
        sm, sdm, _ = tr.desired(path, jnp.asarray(t - h))
        assert_rel(sd, (sp - sm) / (2 * h), 1e-7, what="s_d'")
        assert_rel(sdd, (sdp - sdm) / (2 * h), 1e-7, what="s_d''")


def test_circle_is_eq28():
    w = 0.5
    for t in [0.0, 1.0, 3.3]:
        s, _, _ = tr.desired(tr.circle(w), jnp.asarray(t))
        expect = [320 + 166 * np.cos(w * t + np.pi / 4), 265 + 160 * np.sin(w * t + np.pi / 4)]
        np.testing.assert_allclose(s, expect, rtol=1e-14)


@pytest.mark.parametrize("name", ["circle", "rounded_square", "waypoints"])
def test_periodic_with_period_two_pi_over_omega(name):
    path = PATHS[name]()
    T = float(path.period)
    for t in [0.0, 0.8, 2.5]:
        a = tr.desired(path, jnp.asarray(t))
        b = tr.desired(path, jnp.asarray(t + T))
        for x, y in zip(a, b):
            assert_rel(x, y, 1e-11)


def test_rounded_square_is_square_with_sharp_but_c2_corners():
    path = tr.rounded_square(1.0)
    t = jnp.linspace(0.0, float(path.period), 4001)
    s, sd, sdd = jax.vmap(lambda x: tr.desired(path, x))(t)
    u, v = np.asarray(s[:, 0]) - 320, np.asarray(s[:, 1]) - 265
    # the extent of Eq. 28: within a few px of the half-sides 166 x 160, no overshoot
    assert 155 < u.max() <= 167 and 150 < v.max() <= 161
    assert -167 <= u.min() < -155 and -161 <= v.min() < -150
    # sides are straight: on the right side's middle third, u stays ~ 166
    right = (np.abs(v) < 50) & (u > 0)
    assert np.abs(u[right] - u[right].mean()).max() < 4.0
    # corners are sharp-looking: peak |s_d"| well above a circle's (166 w^2 px/s^2)
    acc = np.linalg.norm(np.asarray(sdd), axis=1)
    assert acc.max() > 5 * 166.0  # measured: 1376 px/s^2 at omega = 1
    # and C2: s'' is continuous (its change per sample is bounded and small)
    assert np.abs(np.diff(np.asarray(sdd), axis=0)).max() < 0.05 * acc.max()


def test_paths_batch_as_arrays():
    paths = [tr.circle(w, harmonics=24) for w in (0.5, 1.0)] + [tr.rounded_square(2.0)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *paths)
    out = jax.vmap(lambda p: tr.desired(p, jnp.asarray(0.7)))(batch)
    for i, p in enumerate(paths):
        ref = tr.desired(p, jnp.asarray(0.7))
        for x, y in zip(out, ref):
            assert_rel(x[i], y, 1e-14)


@pytest.mark.parametrize("name", sorted(PATHS))
@pytest.mark.parametrize("orders", [(0,), (1,), (2,), (0, 2), (2, 0, 1)])
def test_selected_orders_equal_the_full_evaluation(name, orders):
    # the closed loop asks for the derivatives it reads only: each must be the
    # same row block of the full (s_d, s_d', s_d'') evaluation, in the order asked
    path = PATHS[name]()
    f = jax.jit(tr.desired_function(path, orders))
    for t in (0.0, 0.37, 4.2):
        full = tr.desired(path, jnp.asarray(t))
        part = f(jnp.asarray(t))
        assert len(part) == len(orders)
        for k, x in zip(orders, part):
            assert_rel(x, full[k], 1e-13)


@pytest.mark.parametrize("orders", [(), (3,), (0, -1)])
def test_bad_orders_rejected(orders):
    with pytest.raises(ValueError, match="orders"):
        tr.desired_function(tr.circle(1.0), orders)


def test_bad_omega_rejected():
    with pytest.raises(ValueError, match="omega"):
        tr.circle(0.0)
    with pytest.raises(ValueError, match="waypoints"):
        tr.from_waypoints([[0, 0], [1, 1]], 1.0)
