"""The unrolled small-matrix algorithms equal their LAPACK counterparts, and the
automatic choice of them changes the control law only at rounding level."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jdvs import smallmat as sm

RNG = np.random.default_rng(7)


def _spd(n, cond):
    """Random SPD matrix with eigenvalues spread log-uniformly over [1, cond]."""
    Q, _ = np.linalg.qr(RNG.normal(size=(n, n)))
    lam = np.geomspace(1.0, cond, n) if n > 1 else np.ones(1)
    return (Q * lam) @ Q.T


@pytest.mark.parametrize("n", [1, 2, 3, 5])
@pytest.mark.parametrize("cond", [1.0, 1e3, 1e8])
def test_spd_solve_and_cholesky_match_lapack(n, cond):
    A = _spd(n, cond)
    b = RNG.normal(size=(n, 2))
    L = np.asarray(sm.cholesky(A, unroll=True))
    np.testing.assert_allclose(L, np.linalg.cholesky(A), rtol=1e-12, atol=1e-12 * np.abs(L).max())
    x = np.asarray(sm.spd_solve(A, b, unroll=True))
    # backward-stable: the residual is at rounding level of ||A|| ||x||
    assert np.abs(A @ x - b).max() <= 1e-13 * np.abs(A).max() * np.abs(x).max()
    np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-15 * cond * 100, atol=0)


@pytest.mark.parametrize("n", [2, 3, 4])
def test_solve_pivots(n):
    A = RNG.normal(size=(n, n))
    A[0, 0] = 1e-14  # a tiny leading pivot: without row swaps the solve loses everything
    b = RNG.normal(size=n)
    x = np.asarray(sm.solve(A, b, unroll=True))
    np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-11)
    np.testing.assert_allclose(np.asarray(sm.solve(A, b, unroll=False)), x, rtol=1e-11)


@pytest.mark.parametrize("lam", [(1.0, 2.0, 3.0), (2.0, 2.0, 5.0), (1.0, 1.0, 1.0),
                                 (1e-6, 1.0, 1e6), (4.0, 4.0 + 1e-9, 0.3)])
def test_jacobi_eigh_matches_lapack(lam):
    Q, _ = np.linalg.qr(RNG.normal(size=(3, 3)))
    A = (Q * np.asarray(lam)) @ Q.T
    w, V = (np.asarray(x) for x in sm.eigh(A, unroll=True))
    scale = max(lam)
    np.testing.assert_allclose((V * w) @ V.T, A, atol=1e-14 * scale)
    np.testing.assert_allclose(V.T @ V, np.eye(3), atol=1e-14)
    np.testing.assert_allclose(np.sort(w), np.linalg.eigvalsh(A), rtol=1e-12, atol=1e-15 * scale)


def test_jacobi_eigh_4x4_random():
    A = _spd(4, 1e4)
    w, V = (np.asarray(x) for x in sm.eigh(A, unroll=True, sweeps=6))  # 4x4 needs 6 sweeps
    np.testing.assert_allclose((V * w) @ V.T, A, atol=1e-14 * 1e4)
    np.testing.assert_allclose(np.sort(w), np.linalg.eigvalsh(A), rtol=1e-12)


@pytest.mark.parametrize("shape", [(5, 2), (3, 1), (4, 3)])
def test_qr_thin_matches_lapack_up_to_signs(shape):
    K = RNG.normal(size=shape)
    K[:, -1] = K[:, 0] + 1e-5 * K[:, -1]  # nearly dependent columns (cond ~1e5)
    Q, T = (np.asarray(x) for x in sm.qr_thin(K, unroll=True))
    Ql, Tl = np.linalg.qr(K)
    signs = np.sign(np.diag(Tl))
    np.testing.assert_allclose(Q.T @ Q, np.eye(shape[1]), atol=1e-14)
    np.testing.assert_allclose(Q @ T, K, atol=1e-14)
    np.testing.assert_allclose(T, signs[:, None] * Tl, rtol=1e-9, atol=1e-14)
    assert np.all(np.diag(T) > 0) and np.allclose(np.tril(T, -1), 0)


def test_upper_transposed_solve():
    T = np.triu(RNG.normal(size=(3, 3))) + 3 * np.eye(3)
    b = RNG.normal(size=3)
    np.testing.assert_allclose(np.asarray(sm.solve_upper_transposed(T, b, unroll=True)),
                               np.linalg.solve(T.T, b), rtol=1e-13)


@pytest.mark.parametrize("ratio", [1.0, 1e-3, 1e-7, 1e-12, 0.0])
def test_singular_value_ratio_closed_form(ratio):
    U, _ = np.linalg.qr(RNG.normal(size=(2, 2)))
    V, _ = np.linalg.qr(RNG.normal(size=(3, 3)))
    B = 250.0 * (U * np.asarray([1.0, ratio])) @ V[:2]
    r, s_max = (float(x) for x in sm.singular_value_ratio(B, unroll=True))
    # closed form (Cauchy-Binet determinant) keeps a tiny sigma_min's relative accuracy
    np.testing.assert_allclose(r, ratio, rtol=1e-8, atol=1e-15)
    np.testing.assert_allclose(s_max, 250.0, rtol=1e-13)
    r_l, s_l = (float(x) for x in sm.singular_value_ratio(B, unroll=False))
    np.testing.assert_allclose(s_l, s_max, rtol=1e-13)
    if ratio >= 1e-7:  # LAPACK's sigma_min carries an absolute error ~ eps sigma_max
        np.testing.assert_allclose(r_l, r, rtol=1e-6)
    assert float(sm.singular_value_ratio(np.zeros((2, 3)), unroll=True)[0]) == 0.0


def test_unrolled_gradients_match_lapack():
    """The fast path is differentiated by plain autodiff: its gradient equals LAPACK's."""
    A = _spd(3, 50.0)
    b = RNG.normal(size=3)
    # through a symmetric A = (S + S^T)/2: the unrolled Cholesky reads one
    # triangle and LAPACK's derivative symmetrises, equal on symmetric changes
    f = lambda S, unroll: jnp.sum(jnp.sin(sm.spd_solve(0.5 * (S + S.T), b, unroll=unroll)))
    g_u = jax.grad(f)(jnp.asarray(A), True)
    g_l = jax.grad(f)(jnp.asarray(A), False)
    np.testing.assert_allclose(np.asarray(g_u), np.asarray(g_l), rtol=1e-10, atol=1e-14)


def test_law_fast_path_equals_lapack_path(monkeypatch):
    """The automatic choice (unrolled for the 3-joint arm) against LAPACK
    everywhere, for the whole direct visual law (Eq. 24) of every paper weight
    at random states: the same torque to rounding level. (The rollout built on
    it is held to an independent NumPy loop in tests/test_reference.py.)"""
    from jdvs import camera as cam, law as ctl, robots
    robot, camera = robots.paper_3r(), cam.Camera()
    targets = jnp.asarray([[0.3, -0.1, 1.2]])
    params = ctl.stack_controllers([ctl.make_controller(nm, n=3, k_Dr=1.0, k_Pr=0.2, dfc_gain=2.0)
                                    for nm in ctl.CONTROLLER_NAMES])
    q = jnp.asarray(RNG.uniform(-2, 2, (len(ctl.CONTROLLER_NAMES), 3)))
    qd = jnp.asarray(RNG.normal(size=(len(ctl.CONTROLLER_NAMES), 3)))

    def law(p, q, qd):
        inp = ctl.ControlInput(q=q, qd=qd, e=jnp.asarray([3.0, -2.0]), e_dot=jnp.asarray([1.0, 0.5]),
                               sdd_desired=jnp.asarray([0.2, -0.1]), qd_delayed=0.9 * qd,
                               dfc_available=jnp.asarray(True), q_delayed=q + 0.01)
        return ctl.direct_visual_torque(robot, camera, p, inp, targets).tau

    fast = np.asarray(jax.jit(jax.vmap(law))(params, q, qd))
    monkeypatch.setattr(sm, "UNROLL_MAX_N", 0)
    slow = np.asarray(jax.jit(jax.vmap(law))(params, q, qd))
    assert np.isfinite(fast).all()
    np.testing.assert_allclose(fast, slow, rtol=1e-10, atol=1e-12 * np.abs(slow).max())
