"""Udwadia's optimal law checked against its defining properties (constraint,
optimality), the paper's closed forms written out independently in numpy,
factor independence, the weight family, gradients against finite differences,
and the singularity guard.

Speed: compiling is what costs here, so each problem shape is compiled once
(``_solve``: every weight and factor of one problem in a single jitted call,
vmapped over the factors) and the numpy-side checks reuse the result.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import jdvs  # noqa: F401  (float64)
from jdvs import optimal as ctl
from helpers import assert_rel, rel_err

NAMES = ctl.WEIGHT_NAMES
# (n, m), m <= n: n from 2 to 7, m from 1 to 4, and a square task (P = 0)
SHAPES = [(2, 1), (3, 3), (5, 2), (7, 4)]
SEEDS = (0, 1)
CASES = [(n, m, s) for (n, m) in SHAPES for s in SEEDS]
IDS = [f"n{n}m{m}s{s}" for n, m, s in CASES]


def _orthogonal(rng, n):
    Q, Rq = np.linalg.qr(rng.normal(size=(n, n)))
    return Q * np.sign(np.diag(Rq))


def _problem(n, m, seed):
    """A well-conditioned random problem: M SPD with distinct eigenvalues in
    [0.5, 5], A with singular values in [1, 3], D diagonal in [0.5, 2]."""
    rng = np.random.default_rng(1000 * n + 10 * m + seed)
    Q = _orthogonal(rng, n)
    M = Q @ np.diag(np.sort(rng.uniform(0.5, 5.0, n))) @ Q.T
    M = 0.5 * (M + M.T)
    A = _orthogonal(rng, m) @ np.hstack([np.diag(rng.uniform(1.0, 3.0, m)), np.zeros((m, n - m))]) \
        @ _orthogonal(rng, n)
    return dict(M=M, A=A, F=rng.normal(size=n), b=rng.normal(size=m), d=rng.uniform(0.5, 2.0, n),
                t=rng.normal(size=n), U=_orthogonal(rng, n), rng=rng)


@jax.jit
def _solve_jit(M, F, A, b, d, t, U):
    Rs = jnp.stack([ctl.weight_factor(s, M, d) for s in NAMES])
    Ws = jnp.stack([ctl.weight_matrix(s, M, d) for s in NAMES])
    R_chol = jax.vmap(ctl.factor_from_weight)(Ws)
    by_R = jax.vmap(lambda R: (ctl.udwadia_torque(M, F, A, b, R=R),
                               ctl.udwadia_torque(M, F, A, b, R=R, tau_null=t)))
    by_W = jax.vmap(lambda W: (ctl.udwadia_torque(M, F, A, b, W),
                               ctl.udwadia_torque(M, F, A, b, W, tau_null=t)))
    k = len(NAMES)
    tau, tau_t = by_R(jnp.concatenate([Rs, R_chol, Rs @ U]))
    tau_W, tau_W_t = by_W(Ws)
    guarded, flags = jax.vmap(lambda R: ctl.task_torque(M, F, A, b, R, t))(Rs)
    return dict(R=Rs, W=Ws, R_chol=R_chol, tau=tau[:k], tau_t=tau_t[:k],
                tau_chol=tau[k:2 * k], tau_chol_t=tau_t[k:2 * k],
                tau_U=tau[2 * k:], tau_U_t=tau_t[2 * k:], tau_W=tau_W, tau_W_t=tau_W_t,
                guarded=guarded, flags=flags)


@functools.lru_cache(maxsize=None)
def _solve(n, m, seed):
    p = _problem(n, m, seed)
    out = _solve_jit(*(p[k] for k in ("M", "F", "A", "b", "d", "t", "U")))
    return p, {k: np.asarray(v) for k, v in out.items()}


# --------------------------------------------------------------------------
# Defining properties.

@pytest.mark.parametrize("n,m,seed", CASES, ids=IDS)
def test_constraint_holds_for_all_weights(n, m, seed):
    p, out = _solve(n, m, seed)
    M, A, F, b = p["M"], p["A"], p["F"], p["b"]
    AMinv = A @ np.linalg.inv(M)
    scale = max(np.linalg.norm(b), np.linalg.norm(AMinv @ F), 1.0)
    for key in ("tau", "tau_t", "tau_W", "tau_W_t", "guarded"):
        for i, name in enumerate(NAMES):
            resid = np.linalg.norm(AMinv @ (out[key][i] + F) - b) / scale
            assert resid <= 1e-9, f"{name} ({key}): residual {resid:.2e}"


@pytest.mark.parametrize("n,m,seed", [c for c in CASES if c[1] < c[0]],
                         ids=[i for c, i in zip(CASES, IDS) if c[1] < c[0]])
def test_optimality_no_feasible_perturbation_lowers_cost(n, m, seed):
    p, out = _solve(n, m, seed)
    M, A, rng = p["M"], p["A"], np.random.default_rng(seed)
    L = A @ np.linalg.inv(M)
    N = np.eye(n) - np.linalg.pinv(L) @ L  # projector onto {delta: A M^-1 delta = 0}
    deltas = (N @ rng.normal(size=(n, 64))).T
    assert np.linalg.norm(L @ deltas.T) <= 1e-12 * np.linalg.norm(deltas) * np.linalg.norm(L)
    for i, name in enumerate(NAMES):
        W, tau = out["W"][i], out["tau"][i]
        cost = tau @ W @ tau
        for delta in deltas:
            # first order: tau is W-orthogonal to every feasible direction
            assert abs(tau @ W @ delta) <= 1e-10 * np.sqrt(cost * (delta @ W @ delta)), name
            for eps in (1.0, 1e-2, 1e-3):
                moved = tau + eps * delta
                assert moved @ W @ moved >= cost * (1 - 1e-14), f"{name}: eps={eps} lowers the cost"
        # the test has teeth: another weight's minimiser is feasible but not optimal for this W
        other = out["tau"][(i + 2) % len(NAMES)]  # a weight with a different power of M
        worst = max(abs(other @ W @ dl) / np.sqrt((other @ W @ other) * (dl @ W @ dl)) for dl in deltas)
        assert worst > 1e-3, f"{name}: a wrong tau passed the optimality check"


# --------------------------------------------------------------------------
# Closed forms (numpy, independent of the module; L = A, (..) = b - A M^-1 F).

@pytest.mark.parametrize("n,m,seed", CASES, ids=IDS)
def test_closed_forms(n, m, seed):
    p, out = _solve(n, m, seed)
    M, A, F, b, d, t = p["M"], p["A"], p["F"], p["b"], p["d"], p["t"]
    inv = np.linalg.inv
    Mi = inv(M)
    Di = np.diag(1.0 / d)
    c = b - A @ Mi @ F
    Mh = np.real(scipy.linalg.sqrtm(M))  # Schur-based, not eigh
    Mhi = inv(Mh)
    closed = {
        "M^-2": M @ np.linalg.pinv(A) @ c,                              # Eq. 25
        "DM^-2": M @ Di @ A.T @ inv(A @ Di @ A.T) @ c,                  # Eq. 27
        "M^-1": A.T @ inv(A @ Mi @ A.T) @ c,                            # operational space
        "DM^-1": Mh @ Di @ Mhi @ A.T @ inv(A @ Mhi @ Di @ Mhi @ A.T) @ c,
        "I": np.linalg.pinv(A @ Mi) @ c,
        "D": Di @ Mi @ A.T @ inv(A @ Mi @ Di @ Mi @ A.T) @ c,
    }
    weights = {"M^-2": Mi @ Mi, "DM^-2": Mi @ np.diag(d) @ Mi, "M^-1": Mi,
               "DM^-1": Mhi @ np.diag(d) @ Mhi, "I": np.eye(n), "D": np.diag(d)}
    L = A @ Mi
    for i, name in enumerate(NAMES):
        tau = out["tau"][i]
        assert_rel(tau, closed[name], 1e-10, what=f"closed form {name}")
        # the Lagrange form of the same minimiser: W^-1 L^T (L W^-1 L^T)^-1 (..)
        Wi = inv(weights[name])
        assert_rel(tau, Wi @ L.T @ inv(L @ Wi @ L.T) @ c, 1e-10, what=f"Lagrange {name}")
        assert_rel(out["W"][i], weights[name], 1e-12, what=f"weight_matrix {name}")
        # Eq. 24 identity: tau_null = -F + tau_Mp gives R B^+ b + (C + G) + P tau_Mp,
        # i.e. P tau_null = R (I - B^+ B) R^-1 tau_null with the numpy pseudo-inverse
        R = out["R"][i]
        B = L @ R
        Bp = np.linalg.pinv(B)
        P = R @ (np.eye(n) - Bp @ B) @ inv(R)
        assert_rel(out["tau_t"][i], tau + P @ t, 1e-10, floor=np.linalg.norm(t), what=f"P {name}")
        assert_rel(R @ Bp @ (A @ Mi @ F) + P @ F, F, 1e-10, what=f"Eq. 20 {name}")
    # null-space part for M^-2 (Eq. 25): P tau_null = M (I - L^+ L) M^-1 tau_null
    Pt = out["tau_t"][0] - out["tau"][0]
    Pt_closed = M @ (np.eye(n) - np.linalg.pinv(A) @ A) @ Mi @ t
    assert_rel(Pt, Pt_closed, 1e-10, floor=np.linalg.norm(t), what="M^-2 projector")


# --------------------------------------------------------------------------
# Factors.

@pytest.mark.parametrize("n,m,seed", CASES, ids=IDS)
def test_factor_independence(n, m, seed):
    p, out = _solve(n, m, seed)
    for i, name in enumerate(NAMES):
        Wi = np.linalg.inv(out["W"][i])
        for key in ("R", "R_chol"):
            R = out[key][i]
            assert_rel(R @ R.T, Wi, 1e-11, what=f"{name} {key} R R^T = W^-1")
        for null in ("", "_t"):
            ref = out["tau_W" + null][i]  # W given directly
            for key in ("tau", "tau_chol", "tau_U"):  # closed factor, Cholesky factor, R U
                assert_rel(out[key + null][i], ref, 1e-10, what=f"{name} {key}{null}")
    # teeth: a non-orthogonal change of factor is a different weight (numpy R B^+ c)
    M, A, F, b = p["M"], p["A"], p["F"], p["b"]
    if m < n:
        RS = out["R"][2] @ np.diag(np.linspace(1.0, 3.0, n))
        L = A @ np.linalg.inv(M)
        tau_RS = RS @ np.linalg.pinv(L @ RS) @ (b - L @ F)
        assert_rel(L @ (tau_RS + F), b, 1e-10, what="R S is feasible")
        assert rel_err(tau_RS, out["tau"][2]) > 1e-6


def test_exactly_one_of_W_and_R():
    p = _problem(3, 2, 0)
    M, A, F, b = p["M"], p["A"], p["F"], p["b"]
    with pytest.raises(ValueError, match="exactly one"):
        ctl.udwadia_torque(M, F, A, b)
    with pytest.raises(ValueError, match="exactly one"):
        ctl.udwadia_torque(M, F, A, b, np.eye(3), R=np.eye(3))
    with pytest.raises(ValueError, match="exactly one"):
        jax.jit(lambda M: ctl.udwadia_torque(M, F, A, b))(M)


def test_weight_name_and_D_errors():
    M = _problem(3, 2, 0)["M"]
    with pytest.raises(ValueError, match="valid names: M\\^-2, DM\\^-2, M\\^-1, DM\\^-1, I, D"):
        ctl.weight_matrix("M^-3", M, None)
    with pytest.raises(ValueError, match="valid names"):
        ctl.weight_params("previous")
    with pytest.raises(ValueError, match="valid names"):
        ctl.family_batch(["M^-2", "m^-2"], 3)
    with pytest.raises(ValueError, match="needs D"):
        ctl.weight_factor("DM^-2", M)
    with pytest.raises(ValueError, match="diagonal"):
        ctl.weight_matrix("D", M, np.ones((3, 3)))
    with pytest.raises(ValueError, match="shape"):
        ctl.weight_matrix("D", M, np.ones(4))
    # D as a vector or as a diagonal matrix: the same weight
    d = np.array([2.0, 1.0, 1.0])
    assert_rel(ctl.weight_factor("DM^-2", M, d), ctl.weight_factor("DM^-2", M, np.diag(d)), 0.0)
    assert_rel(ctl.weight_matrix("D", M, d), np.diag(d), 0.0)


# --------------------------------------------------------------------------
# The continuous family.

@jax.jit
def _family_jit(M, F, A, b, d, t):
    a, Ds = ctl.family_batch(NAMES, M.shape[0], d)
    Ws = jax.vmap(ctl.family_weight, (0, 0, None))(a, Ds, M)
    Rs = jax.vmap(ctl.family_factor, (0, 0, None))(a, Ds, M)
    tau = jax.vmap(lambda a, D: ctl.udwadia_torque(
        M, F, A, b, R=ctl.family_factor(a, D, M), tau_null=t))(a, Ds)
    return a, Ds, Ws, Rs, tau


def test_family_matches_named_weights():
    n, m, seed = 7, 4, 1
    p, out = _solve(n, m, seed)
    a, Ds, Ws, Rs, tau = (np.asarray(x) for x in _family_jit(
        *(p[k] for k in ("M", "F", "A", "b", "d", "t"))))
    np.testing.assert_array_equal(a, [2, 2, 1, 1, 0, 0])
    for i, name in enumerate(NAMES):
        np.testing.assert_array_equal(Ds[i], p["d"] if ctl.weight_params(name)[1] else np.ones(n))
        assert_rel(Ws[i], out["W"][i], 1e-12, what=f"family weight {name}")
        assert_rel(Rs[i] @ Rs[i].T, np.linalg.inv(out["W"][i]), 1e-11, what=f"family factor {name}")
        # one vmapped computation over (a, D) = the six separate named calls
        assert_rel(tau[i], out["tau_t"][i], 1e-10, what=f"vmapped family {name}")


def _fd_sweep(f, x, dx, exact, label):
    """Best relative error of central differences (f(x + h dx) - f(x - h dx)) / 2h
    over h = 1e-2 .. 1e-7 (printed: run pytest -s to see the sweep)."""
    errs = []
    for h in 10.0 ** -np.arange(2, 8):
        fd = (f(x + h * dx) - f(x - h * dx)) / (2 * h)
        errs.append(rel_err(fd, exact))
        print(f"{label}: h={h:.0e} rel err {errs[-1]:.2e}")
    return min(errs)


def _family_tau(M, F, A, b, t, a, D):
    return ctl.udwadia_torque(M, F, A, b, R=ctl.family_factor(a, D, M), tau_null=t)


_family_tau_jit = jax.jit(_family_tau)
_family_jac_fwd = jax.jit(jax.jacfwd(_family_tau, argnums=(5, 6)))
_family_jac_rev = jax.jit(jax.jacrev(_family_tau, argnums=(5, 6)))


def test_family_gradient_matches_finite_differences():
    n, m, seed = 5, 2, 0
    p = _problem(n, m, seed)
    args = tuple(p[k] for k in ("M", "F", "A", "b", "t"))
    d, e = p["d"], p["rng"].normal(size=n)
    for a0 in (0.4, 1.3, 2.0):
        J_a, J_D = (np.asarray(x) for x in _family_jac_fwd(*args, a0, d))
        R_a, R_D = _family_jac_rev(*args, a0, d)
        assert_rel(R_a, J_a, 1e-12, what="jacrev vs jacfwd (a)")
        assert_rel(R_D, J_D, 1e-12, what="jacrev vs jacfwd (D)")
        f_a = lambda x: np.asarray(_family_tau_jit(*args, x, d))
        assert _fd_sweep(f_a, a0, 1.0, J_a, f"d tau/da at a={a0}") <= 1e-6
        f_d = lambda x: np.asarray(_family_tau_jit(*args, a0, x))
        assert _fd_sweep(f_d, d, e, J_D @ e, f"d tau/dD . e at a={a0}") <= 1e-6


@jax.jit
def _spd_power_jvp(M, p, dM, dp):
    return jax.jvp(ctl.spd_power, (M, p), (dM, dp))


@pytest.mark.parametrize("eigs", [(0.7, 1.9, 4.2), (2.0, 2.0, 3.0), (1.5, 1.5, 1.5)],
                         ids=["distinct", "repeated", "scalar"])
def test_spd_power_value_and_gradient(eigs):
    """Values, and the derivative in M and p, at repeated eigenvalues too."""
    rng = np.random.default_rng(7)
    n = len(eigs)
    Q = _orthogonal(rng, n)
    M = Q @ np.diag(eigs) @ Q.T
    M = 0.5 * (M + M.T)
    E = rng.normal(size=(n, n))
    E = E + E.T
    zero = np.zeros((n, n))
    f = jax.jit(ctl.spd_power)
    S = np.asarray(f(M, 0.5))
    assert_rel(S @ S, M, 1e-13, what="square root")
    assert_rel(f(M, -1.0), np.linalg.inv(M), 1e-13, what="inverse")
    assert_rel(f(M, 0.0), np.eye(n), 1e-14, what="M^0")
    for pw in (0.5, -1.0, 1.7):
        _, jM = _spd_power_jvp(M, pw, E, 0.0)
        assert np.all(np.isfinite(jM))
        assert _fd_sweep(lambda X: np.asarray(f(X, pw)), M, E, jM, f"dM^{pw}/dM {eigs}") <= 1e-6
        _, jp = _spd_power_jvp(M, pw, zero, 1.0)
        assert _fd_sweep(lambda q: np.asarray(f(M, q)), pw, 1.0, jp, f"dM^p/dp at p={pw}") <= 1e-6
    # reverse mode through the custom JVP: grad of |M^1/2|_F^2 = tr(M) is I
    g = jax.jit(jax.grad(lambda X: jnp.sum(ctl.spd_power(X, 0.5) ** 2)))(M)
    assert_rel(g, np.eye(n), 1e-12, what="grad tr(M)")


# --------------------------------------------------------------------------
# The least-squares solve's derivative: the custom JVP of _damped_min_norm
# against autodiff through the unrolled QR (_plain_min_norm, the same numbers).

MIN_NORM_SHAPES = [(2, 3), (2, 7), (6, 7)]  # (m, n): image rows x joints, the 7-joint arm's 6 rows
MIN_NORM_CASES = [(m, n, z, mu) for m, n in MIN_NORM_SHAPES for z in (False, True) for mu in (0.0, 0.5)]
MIN_NORM_IDS = [f"m{m}n{n}-{'z' if z else 'noz'}-mu{mu}" for m, n, z, mu in MIN_NORM_CASES]


def _min_norm_problem(m, n, with_z, mu):
    """Arguments (B, c[, z], mu) with B's singular values in [1, 3], a tangent
    of each (mu's too) and a cotangent of each output; and the function of
    them, custom (``_damped_min_norm``) or plain (``_plain_min_norm``)."""
    rng = np.random.default_rng(100 * m + n)
    B = _orthogonal(rng, m) @ np.hstack([np.diag(rng.uniform(1.0, 3.0, m)), np.zeros((m, n - m))]) \
        @ _orthogonal(rng, n)
    args = (B, rng.normal(size=m)) + ((rng.normal(size=n),) if with_z else ()) + (mu,)
    tangents = tuple(rng.normal(size=np.shape(a)) for a in args)
    cotangents = (rng.normal(size=n),) + ((rng.normal(size=n),) if with_z else ())

    def fn(impl):
        if with_z:
            return lambda B, c, z, mu: impl(B, c, z, mu)
        return lambda B, c, mu: (impl(B, c, None, mu)[0],)
    return args, tangents, cotangents, fn


@pytest.mark.parametrize("m,n,with_z,mu", MIN_NORM_CASES, ids=MIN_NORM_IDS)
def test_min_norm_rule_equals_autodiff_through_qr(m, n, with_z, mu):
    """jvp and vjp of the closed-form rule = those of the unrolled Gram-Schmidt
    (1e-10); its primal = the plain computation's, bit for bit. mu's tangent
    is nonzero: the rule is the derivative in mu as well."""
    args, tangents, cotangents, fn = _min_norm_problem(m, n, with_z, mu)
    custom, plain = fn(ctl._damped_min_norm), fn(ctl._plain_min_norm)
    out, d_custom = jax.jvp(custom, args, tangents)
    _, d_plain = jax.jvp(plain, args, tangents)
    for o, p in zip(out, plain(*args)):
        np.testing.assert_array_equal(o, p)  # the primal is today's, not a re-derivation
    for k, (dc, dp) in enumerate(zip(d_custom, d_plain)):
        assert_rel(dc, dp, 1e-10, what=f"jvp output {k}")
    # reverse mode: JAX transposes the rule; per input, against the whole cotangent's
    # scale (d/dmu is ~1e-17 rather than 0 through the QR at mu = 0)
    ct_custom = jax.vjp(custom, *args)[1](cotangents)
    ct_plain = jax.vjp(plain, *args)[1](cotangents)
    scale = np.linalg.norm(np.concatenate([np.ravel(x) for x in ct_plain]))
    for k, (gc, gp) in enumerate(zip(ct_custom, ct_plain)):
        assert_rel(gc, gp, 1e-10, floor=scale, what=f"vjp input {k}")
    # the comparison has teeth: every input's derivative is a sizeable part of the whole
    # (mu's only where mu > 0: y and z_perp depend on mu^2)
    for k, gp in enumerate(ct_plain[:-1] if mu == 0.0 else ct_plain):
        assert np.linalg.norm(gp) > 1e-2 * scale, f"input {k}: a zero derivative tests nothing"


@pytest.mark.parametrize("m,n,with_z,mu", MIN_NORM_CASES, ids=MIN_NORM_IDS)
def test_min_norm_rule_check_grads(m, n, with_z, mu):
    """The rule against finite differences in both modes (jax.test_util.check_grads)."""
    from jax.test_util import check_grads
    args, _, _, fn = _min_norm_problem(m, n, with_z, mu)
    check_grads(fn(ctl._damped_min_norm), args, order=1, modes=("fwd", "rev"))


def _guarded_loss(M, F, A, b, R, t):
    tau, _ = ctl.task_torque(M, F, A, b, R, t)
    return jnp.sum(jnp.sin(tau))


def _guarded_derivatives():
    """jit(vmap) of the forward- and reverse-mode derivative of task_torque in (A, R, t),
    traced with whichever ``ctl._damped_min_norm`` is in place."""
    fwd = jax.jit(jax.vmap(jax.jacfwd(_guarded_loss, argnums=(2, 4, 5)), (None, None, 0, None, None, None)))
    rev = jax.jit(jax.vmap(jax.grad(_guarded_loss, argnums=(2, 4, 5)), (None, None, 0, None, None, None)))
    return fwd, rev


def test_task_torque_derivative_under_jit_and_vmap_is_the_qr_autodiff(monkeypatch):
    """Through task_torque, jitted and vmapped over a regular and a singular
    (damped, mu > 0) A: both modes equal autodiff through the QR (the plain
    solve put in place of the rule) to 1e-10."""
    n, m = 3, 2
    p, out = _solve(n, m, 0)
    M, F, A, b, t, R = p["M"], p["F"], p["A"], p["b"], p["t"], out["R"][1]  # DM^-2
    A_dep = A.copy()
    A_dep[1] = 2.0 * A_dep[0]
    As = np.stack([A, A_dep])
    fwd, rev = _guarded_derivatives()
    custom = [fwd(M, F, As, b, R, t), rev(M, F, As, b, R, t)]
    monkeypatch.setattr(ctl, "_damped_min_norm", ctl._plain_min_norm)
    fwd, rev = _guarded_derivatives()  # new functions: traced again, with the plain solve
    plain = [fwd(M, F, As, b, R, t), rev(M, F, As, b, R, t)]
    flags = np.asarray(jax.vmap(lambda A: ctl.task_torque(M, F, A, b, R, t)[1])(As))
    assert list(flags) == [False, True]
    for mode, gc, gp in zip(("jacfwd", "grad"), custom, plain):
        for k, (x, y) in enumerate(zip(gc, gp)):
            for i in range(2):
                assert np.isfinite(np.asarray(x[i])).all()
                assert_rel(x[i], y[i], 1e-10, what=f"{mode} member {i} argument {k}")


# --------------------------------------------------------------------------
# Singularity guard.

def _task_loss(M, F, A, b, R, t):
    tau, _ = ctl.task_torque(M, F, A, b, R, t)
    return jnp.sum(tau * jnp.arange(1.0, tau.shape[0] + 1))


@jax.jit
def _singular_jit(M, F, A, b, d, t, Rs):
    tau, flag = jax.vmap(lambda R: ctl.task_torque(M, F, A, b, R))(Rs)
    tau_t, flag_t = jax.vmap(lambda R: ctl.task_torque(M, F, A, b, R, t))(Rs)
    grads = jax.vmap(lambda R: jax.grad(_task_loss, argnums=(0, 1, 2, 3, 4, 5))(M, F, A, b, R, t))(Rs)
    a, Ds = ctl.family_batch(NAMES, M.shape[0], d)
    fam = jax.vmap(jax.grad(lambda a, D: _task_loss(M, F, A, b, ctl.family_factor(a, D, M), t),
                            argnums=(0, 1)))(a, Ds)
    B = jax.vmap(lambda R: A @ jnp.linalg.solve(M, R))(Rs)
    mu, _ = jax.vmap(ctl.singularity_damping)(B)
    return tau, flag, tau_t, flag_t, grads, fam, mu


def test_singular_A_gives_finite_torque_and_gradient():
    # 5 joints, 3 rows: redundant, and the 3- to 6-row sigma ratio. The kernels are the
    # same loops for every n (7 x 7 values: test_smallmat, test_factor_methods_...[7-6]);
    # this test takes 15 s cold at (5, 3) and 52 s at (7, 4), nearly all of it compiling
    n, m = 5, 3
    p, out = _solve(n, m, 0)
    M, A, F, b, d, t, Rs = p["M"], p["A"], p["F"], p["b"], p["d"], p["t"], out["R"]
    A_dep = A.copy()
    A_dep[-1] = 2.0 * A_dep[0]  # dependent rows: rank m - 1
    for label, As in (("rank-deficient", A_dep), ("zero", np.zeros_like(A))):
        tau, flag, tau_t, flag_t, grads, fam, mu = jax.tree.map(
            np.asarray, _singular_jit(M, F, As, b, d, t, Rs))
        assert flag.all() and flag_t.all(), f"{label}: flag not set"
        assert np.isfinite(tau).all() and np.isfinite(tau_t).all(), f"{label}: tau not finite"
        assert all(np.isfinite(g).all() for g in grads), f"{label}: gradient not finite"
        assert all(np.isfinite(g).all() for g in fam), f"{label}: family gradient not finite"
        # it is damped least squares B^T (B B^T + mu^2 I)^-1 with the documented mu
        Mi = np.linalg.inv(M)
        c = b - As @ Mi @ F
        for i, name in enumerate(NAMES):
            R = Rs[i]
            B = As @ Mi @ R
            s = np.linalg.svd(B, compute_uv=False)
            assert_rel(mu[i], ctl.DAMPING * (s[0] if s[0] > 0 else 1.0), 1e-6, what=f"mu {name}")
            Bd = B.T @ np.linalg.inv(B @ B.T + mu[i] ** 2 * np.eye(m))
            assert_rel(tau[i], R @ Bd @ c, 1e-9, floor=1e-9, what=f"{label} {name} DLS")
            assert_rel(tau_t[i], R @ Bd @ c + R @ (np.eye(n) - Bd @ B) @ np.linalg.inv(R) @ t, 1e-9,
                       what=f"{label} {name} DLS + null")
        if label == "zero":  # no task torque; the null-space torque passes unchanged
            assert np.abs(tau).max() == 0.0
            for i in range(len(NAMES)):
                assert_rel(tau_t[i], t, 1e-13, what="A = 0")


@jax.jit
def _threshold_jit(M, F, b, t, As, Rs):
    def one(A, R):
        guarded = ctl.task_torque(M, F, A, b, R, t)
        exact = ctl.udwadia_torque(M, F, A, b, R=R, tau_null=t)
        g_guarded = jax.grad(lambda A: jnp.sum(ctl.task_torque(M, F, A, b, R, t)[0]))(A)
        g_exact = jax.grad(lambda A: jnp.sum(ctl.udwadia_torque(M, F, A, b, R=R, tau_null=t)))(A)
        return guarded, exact, g_guarded, g_exact
    return jax.vmap(one)(As, Rs)


def test_threshold_is_exact_above_and_continuous_below():
    n, m = 3, 3
    p, out = _solve(n, m, 1)
    M, F, b, t, rng = p["M"], p["F"], p["b"], p["t"], p["rng"]
    r_min = ctl.SIGMA_RATIO_MIN
    Rs = out["R"]

    def with_ratio(ratio):
        """A = B R^-1 M, so that B = A M^-1 R has singular values 3 ... 3 ratio."""
        s = np.linspace(3.0, 3.0 * ratio, m)
        Bs = [_orthogonal(rng, m) @ np.hstack([np.diag(s), np.zeros((m, n - m))]) @ _orthogonal(rng, n)
              for _ in NAMES]
        return np.stack([B @ np.linalg.inv(R) @ M for B, R in zip(Bs, Rs)])

    # just above: not flagged, and the law itself. Eagerly both run the same
    # operations, so they agree to the last bit; compiled separately, XLA may
    # reorder sums, which cond(B) = 1e6 amplifies to ~1e-10.
    A_above = with_ratio(1.01 * r_min)
    guarded, flag = jax.vmap(lambda A, R: ctl.task_torque(M, F, A, b, R, t))(A_above, Rs)
    exact = jax.vmap(lambda A, R: ctl.udwadia_torque(M, F, A, b, R=R, tau_null=t))(A_above, Rs)
    assert not np.asarray(flag).any(), "flagged above the threshold"
    for i, name in enumerate(NAMES):
        assert_rel(guarded[i], exact[i], 1e-12, what=f"{name} above threshold")
    (g, gf), exact, gg, ge = _threshold_jit(M, F, b, t, A_above, Rs)
    assert not np.asarray(gf).any()
    for i, name in enumerate(NAMES):
        assert_rel(g[i], exact[i], 1e-9, what=f"{name} above threshold (jit)")
        assert_rel(gg[i], ge[i], 1e-9, what=f"{name} gradient above threshold (jit)")
    # just below: flagged, and continuous with the exact law (mu starts at 0)
    (g, gf), exact, gg, _ = _threshold_jit(M, F, b, t, with_ratio((1 - 1e-7) * r_min), Rs)
    assert np.asarray(gf).all(), "not flagged below the threshold"
    assert np.isfinite(np.asarray(gg)).all()
    for i, name in enumerate(NAMES):
        assert_rel(g[i], exact[i], 1e-4, what=f"{name} continuity at the threshold")
    # far below: the damped torque stays bounded where the exact one explodes
    (g, gf), exact, gg, _ = _threshold_jit(M, F, b, t * 0.0, with_ratio(1e-12), Rs)
    assert np.asarray(gf).all() and np.isfinite(np.asarray(gg)).all()
    for i, name in enumerate(NAMES):
        assert np.linalg.norm(g[i]) < 1e-3 * np.linalg.norm(exact[i]), name


@pytest.mark.parametrize("n,m,seed", CASES, ids=IDS)
def test_regular_problem_is_not_flagged(n, m, seed):
    _, out = _solve(n, m, seed)
    assert not out["flags"].any()
    for i, name in enumerate(NAMES):
        assert_rel(out["guarded"][i], out["tau_t"][i], 1e-13, what=name)


# --------------------------------------------------------------------------
# Batching and compilation.

def _one(M, F, A, b, a, d, t):
    R = ctl.family_factor(a, d, M)
    return ctl.udwadia_torque(M, F, A, b, R=R, tau_null=t), ctl.task_torque(M, F, A, b, R, t)


def test_vmap_over_problems_equals_loop_and_jit():
    n, m, k = 4, 2, 6
    ps = [_problem(n, m, s) for s in range(k)]
    stack = lambda key: jnp.stack([jnp.asarray(p[key]) for p in ps])
    M, A, F, b, d, t = (stack(x) for x in ("M", "A", "F", "b", "d", "t"))
    a = jnp.linspace(0.0, 2.0, k)
    batched = jax.jit(jax.vmap(_one))
    single = jax.jit(_one)
    A_sing = A.at[0].set(0.0).at[1, 1].set(3.0 * A[1, 0])  # members 0 and 1 singular
    for AA in (A, A_sing):
        tau_b, (tt_b, flag_b) = batched(M, F, AA, b, a, d, t)
        assert np.isfinite(np.asarray(tt_b)).all()
        for i in range(k):
            tau_i, (tt_i, flag_i) = single(M[i], F[i], AA[i], b[i], a[i], d[i], t[i])
            assert_rel(tt_b[i], tt_i, 1e-13, what=f"vmap task_torque {i}")
            assert bool(flag_b[i]) == bool(flag_i)
            if not bool(flag_i):
                assert_rel(tau_b[i], tau_i, 1e-13, what=f"vmap udwadia {i}")
    assert list(np.asarray(flag_b)) == [True, True] + [False] * (k - 2)


def test_shapes_are_checked_with_the_field_named():
    M, F, A, b = jnp.eye(3), jnp.zeros(3), jnp.ones((2, 3)), jnp.zeros(2)
    assert ctl.udwadia_torque(M, F, A, b, jnp.eye(3)).shape == (3,)
    for bad, name in (((jnp.ones(3), F, A, b), "M: expected the"), ((M, jnp.zeros(2), A, b), "F: "),
                      ((M, F, jnp.ones((2, 4)), b), "A: "), ((M, F, A, jnp.zeros(3)), "b: ")):
        with pytest.raises(AssertionError, match=name):
            ctl.udwadia_torque(*bad, jnp.eye(3))
        with pytest.raises(AssertionError, match=name):
            ctl.task_torque(*bad, jnp.eye(3))


# --------------------------------------------------------------------------
# Factor methods: "cholesky" (no eigendecomposition) against "eigh".

CHOLESKY_WEIGHTS = ("M^-2", "DM^-2", "M^-1", "I", "D")  # the paper's weights that "cholesky" serves


@jax.jit
def _factor_methods_jit(M, F, A, b, d, t):
    a, Ds = ctl.family_batch(CHOLESKY_WEIGHTS, M.shape[0], d)
    out = {}
    for method in ctl.FACTOR_METHODS:  # each vmapped over members of different a
        Rs = jax.vmap(lambda a, D: ctl.weight_factor_by_method(method, a, D, M))(a, Ds)
        out[method] = dict(
            R=Rs, task=jax.vmap(lambda R: ctl.task_torque(M, F, A, b, R, t)[0])(Rs),
            udwadia=jax.vmap(lambda R: ctl.udwadia_torque(M, F, A, b, R=R, tau_null=t))(Rs))
    return out


@pytest.mark.parametrize("n,m", [(3, 2), (7, 6)])
def test_factor_methods_give_the_same_torque(n, m):
    p = _problem(n, m, 0)
    M, d = p["M"], p["d"]
    out = jax.tree.map(np.asarray, _factor_methods_jit(*(p[k] for k in ("M", "F", "A", "b", "d", "t"))))
    Di = np.diag(1.0 / d)
    W_inv = {"M^-2": M @ M, "DM^-2": M @ Di @ M, "M^-1": M, "I": np.eye(n), "D": Di}  # closed forms
    for i, name in enumerate(CHOLESKY_WEIGHTS):
        for method in ctl.FACTOR_METHODS:
            R = out[method]["R"][i]
            assert_rel(R @ R.T, W_inv[name], 1e-11, what=f"{method} R R^T = W^-1 ({name})")
        for key in ("task", "udwadia"):
            assert_rel(out["cholesky"][key][i], out["eigh"][key][i], 1e-10, what=f"{key} torque {name}")
    # the factors themselves differ (L vs M^1/2): the torques agree by factor independence
    assert rel_err(out["cholesky"]["R"][2], out["eigh"]["R"][2]) > 1e-2


def _factor_loss(method, S, F, A, b, t, a, D):
    M = 0.5 * (S + S.T)
    tau, _ = ctl.task_torque(M, F, A, b, ctl.weight_factor_by_method(method, a, D, M), t)
    return jnp.sum(jnp.sin(tau))


@jax.jit
def _factor_grads(S, F, A, b, t):
    a = jnp.asarray([2.0, 1.0])
    D = jnp.ones((2, S.shape[0]))
    grad = lambda method: jax.vmap(jax.grad(functools.partial(_factor_loss, method)),
                                   (None,) * 5 + (0, 0))(S, F, A, b, t, a, D)
    return grad("cholesky"), grad("eigh")


# (5, 2): the unrolled kernels are the same loops for every n, so a 7-joint arm's
# gradient is this one's with longer loops (its values: test_factor_methods_...[7-6]);
# (7, 2) compiles several times longer, (7, 6) both gradients 3 min
@pytest.mark.parametrize("n,m", [(3, 2), (5, 2)])
def test_cholesky_factor_gradient_is_the_laws(n, m):
    """d tau / dM through the Cholesky factor: finite, and equal to the eigh
    factor's (tau is the same function of M for a = 2 and a = 1, D = 1)."""
    p = _problem(n, m, 1)
    g_chol, g_eigh = (np.asarray(x) for x in _factor_grads(*(p[k] for k in ("M", "F", "A", "b", "t"))))
    assert np.isfinite(g_chol).all()
    for i, a in enumerate((2, 1)):
        assert np.abs(g_chol[i]).max() > 1e-3  # not a zero gradient
        assert_rel(g_chol[i], g_eigh[i], 1e-8, what=f"gradient a={a}")


def test_check_factor_method_names_the_member_and_the_fix():
    n, d = 3, np.array([3.0, 1.0, 0.5])
    a, Ds = (np.asarray(x) for x in ctl.family_batch(CHOLESKY_WEIGHTS, n, d))
    ctl.check_factor_method("cholesky", a, Ds)  # the five it serves
    a6, D6 = (np.asarray(x) for x in ctl.family_batch(NAMES, n, d))
    ctl.check_factor_method("eigh", a6, D6)  # eigh serves every member
    with pytest.raises(ValueError, match=r'member 3 has a = 1\.0, D = \[3\.0, 1\.0, 0\.5\]: '
                                         r'use weight_factor = "eigh"'):
        ctl.check_factor_method("cholesky", a6, D6)  # DM^-1: (1, D != 1)
    with pytest.raises(ValueError, match=r"member 1 has a = 1\.5.*\"eigh\""):
        ctl.check_factor_method("cholesky", [2.0, 1.5], np.ones((2, n)))
    with pytest.raises(ValueError, match="member 0 has a = 1.0"):
        ctl.check_factor_method("cholesky", 1.0, [1.0, 2.0, 1.0])  # one member: scalar a, (n,) D
    for bad in (lambda: ctl.check_factor_method("qr", a, Ds),
                lambda: ctl.weight_factor_by_method("qr", 2.0, d, np.eye(n))):
        with pytest.raises(ValueError, match="weight_factor = 'qr': use one of 'eigh', 'cholesky'"):
            bad()
    from jdvs.loop_types import SimSettings
    SimSettings(weight_factor="cholesky").validate()
    with pytest.raises(ValueError, match="weight_factor = 'qr'"):
        SimSettings(weight_factor="qr").validate()


def test_cholesky_factor_refused_members_are_nan_under_jit():
    """Traced, a member outside the method cannot raise: its factor is NaN,
    so that its torque is non-finite rather than that of another weight."""
    M = _problem(3, 2, 0)["M"]
    a = jnp.asarray([1.5, 1.0, 1.0, 2.0])
    D = jnp.asarray([[1.0, 1.0, 1.0], [2.0, 1.0, 1.0], [1.0, 1.0, 1.0], [2.0, 1.0, 1.0]])
    R = np.asarray(jax.jit(jax.vmap(ctl.cholesky_factor, (0, 0, None)))(a, D, M))
    assert np.isnan(R[:2]).all() and np.isfinite(R[2:]).all()


def test_direct_visual_torque_takes_the_factor_method():
    """law.direct_visual_torque(weight_factor=...): the same Eq. 24 torque for
    the paper arm's controllers that "cholesky" serves."""
    from jdvs import camera as cam, law, robots
    robot, camera = robots.paper_3r(), cam.Camera()
    targets = jnp.asarray([[0.3, -0.1, 1.2]])
    names = [nm for nm in law.CONTROLLER_NAMES if nm != "DM^-1"]
    params = law.stack_controllers([law.make_controller(nm, n=3, k_Dr=1.0, k_Pr=0.2) for nm in names])
    ctl.check_factor_method("cholesky", np.asarray(params.a), np.asarray(params.D))
    rng = np.random.default_rng(5)
    q, qd = rng.uniform(-2, 2, (len(names), 3)), rng.normal(size=(len(names), 3))

    @jax.jit
    def both(params, q, qd):
        def one(p, q, qd, method):
            inp = law.ControlInput(q=q, qd=qd, e=jnp.asarray([3.0, -2.0]), e_dot=jnp.asarray([1.0, 0.5]),
                                   sdd_desired=jnp.asarray([0.2, -0.1]), qd_delayed=qd,
                                   dfc_available=jnp.asarray(False))
            return law.direct_visual_torque(robot, camera, p, inp, targets, manipulability_jacobian=None,
                                            weight_factor=method).tau
        return [jax.vmap(functools.partial(one, method=m))(params, q, qd) for m in ctl.FACTOR_METHODS]

    tau_eigh, tau_chol = (np.asarray(x) for x in both(params, q, qd))
    assert np.isfinite(tau_chol).all()
    for i, name in enumerate(names):
        assert_rel(tau_chol[i], tau_eigh[i], 1e-10, what=f"law torque {name}")
