"""Chaos estimators on systems whose answers are known."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jdvs import chaos

DT = 0.01


def _rk4_step(f):
    def step(j, x):
        k1 = f(x)
        k2 = f(x + DT / 2 * k1)
        k3 = f(x + DT / 2 * k2)
        k4 = f(x + DT * k3)
        return x + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return step


def _lorenz(x, sigma=10.0, rho=28.0, beta=8.0 / 3.0):
    return jnp.array([sigma * (x[1] - x[0]), x[0] * (rho - x[2]) - x[1], x[0] * x[1] - beta * x[2]])


@pytest.fixture(scope="module")
def lorenz_runs():
    step = _rk4_step(_lorenz)
    run = jax.jit(lambda x, n: chaos.lyapunov_spectrum(step, x, DT, n, k=3, renorm_every=10,
                                                        transient_steps=1000),
                  static_argnums=1)
    x0 = jnp.array([1.0, 1.0, 1.0])
    return run(x0, 40_000), run(x0, 80_000)


def test_lorenz_largest_exponent(lorenz_runs):
    """Published value 0.9056 (Sprott) for sigma 10, rho 28, beta 8/3."""
    short, long = lorenz_runs
    assert abs(float(long.exponents[0]) - 0.9056) < 0.05 * 0.9056
    # converged: two horizons agree within 5 %
    assert abs(float(short.exponents[0]) - float(long.exponents[0])) < 0.05 * float(long.exponents[0])


def test_lorenz_spectrum_sums_to_divergence(lorenz_runs):
    """Volume contraction: sum of exponents = trace of the Jacobian = -(sigma + 1 + beta);
    the flow direction gives a zero exponent."""
    _, long = lorenz_runs
    lam = np.asarray(long.exponents)
    assert lam.sum() == pytest.approx(-(10.0 + 1.0 + 8.0 / 3.0), rel=1e-3)
    assert abs(lam[1]) < 0.02
    assert lam[0] > lam[1] > lam[2]


def test_stable_linear_system_gives_its_eigenvalues():
    A = jnp.array([[-0.5, 2.0, 0.0], [0.0, -1.5, 1.0], [0.0, 0.0, -3.0]])  # eigenvalues -0.5, -1.5, -3
    step = _rk4_step(lambda x: A @ x)
    est = jax.jit(lambda x: chaos.lyapunov_spectrum(step, x, DT, 20_000, k=3, renorm_every=20))(
        jnp.array([1.0, -1.0, 0.5]))
    np.testing.assert_allclose(np.asarray(est.exponents), [-0.5, -1.5, -3.0], rtol=0.02)


def test_tangent_mask_excludes_bookkeeping():
    """A running sum that grows with the state must not enter the norm."""
    A = jnp.array([[-0.5, 0.0], [0.0, -2.0]])
    base = _rk4_step(lambda x: A @ x)

    def step(j, s):
        x = base(j, s["x"])
        return {"x": x, "total": s["total"] + 100.0 * x[0], "k": s["k"] + 1}

    x0 = {"x": jnp.array([1.0, 1.0]), "total": jnp.zeros(()), "k": jnp.zeros((), jnp.int32)}
    mask = lambda s: {"x": jnp.ones(2), "total": jnp.zeros(()), "k": s["k"]}
    est = jax.jit(lambda s: chaos.lyapunov_exponent(step, s, DT, 40_000, tangent_mask=mask))(x0)
    assert float(est.exponents[0]) == pytest.approx(-0.5, rel=0.02)


def test_strobe_and_spread():
    T = 2.0
    t = jnp.linspace(0.0, 20.0, 4001)
    periodic = jnp.stack([jnp.sin(2 * jnp.pi * t / T), jnp.cos(2 * jnp.pi * t / T)], axis=1)
    pts = chaos.strobe(t, periodic, T, 5)
    assert float(chaos.poincare_spread(pts)) < 1e-6
    # a drift of c rad per period: strobe points c apart on a line; spread = c sqrt((N^2 - 1) / 12)
    c = 0.1
    drifting = periodic + (c / T) * t[:, None] * jnp.array([1.0, 0.0])
    spread = float(chaos.poincare_spread(chaos.strobe(t, drifting, T, 5)))
    assert spread == pytest.approx(c * np.sqrt((25 - 1) / 12), rel=1e-6)
    # asking for more periods than the run holds gives NaN, not a clamped value
    assert np.isnan(np.asarray(chaos.strobe(t, periodic, T, 12))[0]).all()


def test_subharmonic_order():
    T = 2.0
    t = jnp.linspace(0.0, 60.0, 6001)
    # pose repeats every 3 laps, while joint 1 also winds one turn per 3 laps
    q = jnp.stack([jnp.sin(2 * jnp.pi * t / (3 * T)) - 2 * jnp.pi * t / (3 * T),
                   jnp.cos(2 * jnp.pi * t / T)], axis=1)
    assert int(chaos.subharmonic_order(t, q, T, 5)) == 3
    assert int(chaos.subharmonic_order(t, q[:, 1:], T, 5)) == 1
    irrational = jnp.sin(2 * jnp.pi * t / (np.sqrt(2) * T))[:, None]  # quasi-periodic
    assert int(chaos.subharmonic_order(t, irrational, T, 5, max_order=6)) == 0
