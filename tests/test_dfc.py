"""Ring buffer and delayed feedback term."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jdvs import dfc


def _fill(samples, capacity):
    buf = dfc.init_buffer(capacity, samples.shape[1])
    buf, _ = jax.lax.scan(lambda b, x: (dfc.push(b, x), None), buf, samples)
    return buf


def test_delayed_value_rounded_and_interpolated_for_a_batch_of_delays():
    rng = np.random.default_rng(0)
    samples = jnp.asarray(rng.normal(size=(137, 3)))  # more than capacity: wraps around
    buf = _fill(samples, capacity=64)
    newest = 136
    delays = jnp.asarray([0.0, 1.0, 2.4, 2.6, 17.5, 40.25, 62.0])
    val_r, ok_r = jax.vmap(lambda d: dfc.delayed(buf, d, interpolate=False))(delays)
    val_i, ok_i = jax.vmap(lambda d: dfc.delayed(buf, d, interpolate=True))(delays)
    assert bool(jnp.all(ok_r)) and bool(jnp.all(ok_i))
    for j, d in enumerate(np.asarray(delays)):
        np.testing.assert_array_equal(val_r[j], samples[newest - int(np.round(d))])
        lo = int(np.floor(d))
        frac = d - lo
        expect = (1 - frac) * samples[newest - lo] + frac * samples[newest - lo - 1]
        np.testing.assert_allclose(val_i[j], expect, rtol=1e-14, atol=1e-14)


def test_not_available_before_one_delay_or_beyond_capacity():
    samples = jnp.ones((10, 2))
    buf = _fill(samples, capacity=32)  # 10 samples stored: delays 0..9 exist
    for d, expect in [(9.0, True), (9.4, True), (9.6, False), (10.0, False)]:
        val, ok = dfc.delayed(buf, jnp.asarray(d))
        assert bool(ok) == expect, d
        if not expect:
            np.testing.assert_array_equal(val, 0.0)
    _, ok = dfc.delayed(buf, jnp.asarray(9.5), interpolate=True)
    assert not bool(ok)  # needs sample 10 too
    big = _fill(jnp.ones((100, 2)), capacity=32)
    assert not bool(dfc.delayed(big, jnp.asarray(40.0))[1])  # longer than the buffer holds


def test_dfc_torque_vanishes_on_periodic_motion_and_before_one_delay():
    dt, period = 0.005, 0.5  # 100 samples per period
    t = jnp.arange(400) * dt
    qd = jnp.stack([jnp.sin(2 * jnp.pi * t / period), jnp.cos(4 * jnp.pi * t / period)], 1)
    M = jnp.array([[2.0, 0.3], [0.3, 1.0]])
    buf = dfc.init_buffer(dfc.capacity_for(period, dt), 2)
    taus, oks = [], []
    for i in range(400):
        buf = dfc.push(buf, qd[i])
        past, ok = dfc.delayed(buf, jnp.asarray(period / dt))
        taus.append(dfc.dfc_torque(M, 3.0, past, qd[i], ok))
        oks.append(bool(ok))
    taus = np.asarray(taus)
    assert not any(oks[:100]) and all(oks[100:])
    np.testing.assert_array_equal(taus[:100], 0.0)  # off, not -lambda M qd
    assert np.abs(taus[100:]).max() < 1e-12
    # a non-periodic motion gives a non-zero term once the delay has passed
    qd2 = qd * (1 + t[:, None])
    buf = _fill(qd2, 256)
    past, ok = dfc.delayed(buf, jnp.asarray(period / dt))
    assert np.abs(np.asarray(dfc.dfc_torque(M, 3.0, past, qd2[-1], ok))).max() > 1.0


def test_interpolated_delay_on_non_integer_period():
    """eps / dt = 2513.27 (omega = 0.5, 5 ms): interpolation error is O(dt^2)."""
    dt, omega = 0.005, 0.5
    eps = 2 * np.pi / omega
    t = jnp.arange(2600) * dt
    qd = jnp.sin(omega * t)[:, None]
    buf = _fill(qd, dfc.capacity_for(eps, dt))
    past_i, _ = dfc.delayed(buf, jnp.asarray(eps / dt), interpolate=True)
    past_r, _ = dfc.delayed(buf, jnp.asarray(eps / dt), interpolate=False)
    err_i = abs(float(past_i[0] - qd[-1, 0]))
    err_r = abs(float(past_r[0] - qd[-1, 0]))
    assert err_i < (omega * dt) ** 2  # linear interpolation of a sinusoid
    assert err_r < omega * dt / 2 + 1e-12 and err_i < err_r


def test_delayed_position_term_sees_a_drift_that_the_velocity_term_cannot():
    """q(t) = p(t) + d t / T with p T-periodic: qd is periodic, so the paper's
    velocity term is zero, while the position term gives -lambda_q M d."""
    dt, period = 0.005, 0.5
    t = jnp.arange(300) * dt
    d = jnp.array([0.3, -0.1])
    q = jnp.stack([jnp.sin(2 * jnp.pi * t / period), jnp.cos(2 * jnp.pi * t / period)], 1) + d * t[:, None] / period
    qd = jnp.stack([jnp.cos(2 * jnp.pi * t / period), -jnp.sin(2 * jnp.pi * t / period)], 1) * 2 * jnp.pi / period \
        + d / period
    M = jnp.array([[2.0, 0.3], [0.3, 1.0]])
    buf = _fill(jnp.concatenate([q, qd], axis=1), 256)
    past, ok = dfc.delayed(buf, jnp.asarray(period / dt))
    vel_only = dfc.dfc_torque(M, 3.0, past[2:], qd[-1], ok)
    both = dfc.dfc_torque(M, 3.0, past[2:], qd[-1], ok, 4.0, past[:2], q[-1])
    assert np.abs(np.asarray(vel_only)).max() < 1e-9
    np.testing.assert_allclose(np.asarray(both), np.asarray(-4.0 * (M @ d)), rtol=1e-9)
