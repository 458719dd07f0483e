"""Udwadia's optimal tracking layer: the joint torque that realises a task
acceleration at least weighted cost.

Problem (plant ``M qdd = tau + F``, task ``A qdd = b``, A m x n with m <= n):

    minimise  tau^T W tau   subject to   A M^-1 (tau + F) = b,

W symmetric positive definite. With any factor R such that R R^T = W^-1
(so tau = R y turns the cost into |y|^2) and B = A M^-1 R, the minimiser is
the minimum-norm solution of B y = b - A M^-1 F:

    tau = R B^+ (b - A M^-1 F) + P tau_null,     P = R (I - B^+ B) R^-1.

P maps any torque into the set that leaves the task acceleration unchanged
(A M^-1 P = B (I - B^+ B) R^-1 = 0); the paper's brackets around P are
misprinted. tau does not depend on which factor R is used: R U with U
orthogonal gives the same B^+ B projector and the same tau.

The paper's full law (Eq. 24) is ``tau_null = C + G + tau_Mp = -F + tau_Mp``:
then R B^+ A M^-1 (-F) + P (-F) = -F, and

    tau = R B^+ b + (C + G) + P tau_Mp,

i.e. W only distributes the torque beyond gravity/Coriolis compensation.

Minimum-norm solve. For full row rank B, B^+ = B^T (B B^T)^-1. We do not form
B B^T (that squares the condition number); we take the thin QR factorisation
of B^T = Q T, so that B^+ c = Q T^-T c and B^+ B = Q Q^T: one triangular
solve, error of order cond(B) * eps, and a derivative that is defined wherever
B has full row rank (an SVD's derivative is not, at repeated singular values).
The damped variant used near singularities (:func:`task_torque`) factors the
stacked matrix [B^T; mu I] = [Q1; Q2] T instead, which gives
B^T (B B^T + mu^2 I)^-1 c = Q1 T^-T c by the same single solve; mu = 0 is the
exact law, evaluated by the same code path. Derivatives do not go through
the factorisation: a custom JVP (:func:`_min_norm_jvp`) differentiates
y = B^T G^-1 c, G = B B^T + mu^2 I = T^T T, in closed form with the same T
(forward and, by JAX's transpose of that JVP, reverse mode).

Weights (Section 4.1, symmetric readings): one continuous family

    W(a, D) = M^(-a/2) D M^(-a/2),     R(a, D) = M^(a/2) D^(-1/2),

a in [0, 2], D diagonal SPD, holds the paper's six named weights:
M^-2 = (2, I), DM^-2 = (2, D), M^-1 = (1, I), DM^-1 = (1, D), I = (0, I),
D = (0, D). A batch of different weights is one vmapped call of the family
over (a, D), with no branch.

D is accepted as an (n,) vector of the diagonal or an (n, n) diagonal matrix;
only the diagonal is read (a concrete non-diagonal matrix raises ValueError).

Factor methods (``FACTOR_METHODS``, :func:`weight_factor_by_method`): "eigh"
is R(a, D) above, M^(a/2) by an eigendecomposition of M, for any point of
the family. "cholesky" serves the paper's weights other than DM^-1 with no
eigendecomposition (LAPACK's eigh under vmap above 3x3):
R = M D^-1/2 (a = 2), L (a = 1, D = I, L L^T = M), D^-1/2 (a = 0). Both give
the same tau (factor independence); :func:`check_factor_method` says which
members a method serves.
"""

from __future__ import annotations

from typing import Optional, Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_factor, cho_solve, solve_triangular

from jdvs import smallmat
from jdvs.errors import InputError

Array = jax.Array

WEIGHT_NAMES = ("M^-2", "DM^-2", "M^-1", "DM^-1", "I", "D")
FACTOR_METHODS = ("eigh", "cholesky")  # how R with R R^T = W(a, D)^-1 is formed
# name -> (a, use_D) in W(a, D) = M^(-a/2) D M^(-a/2)
_WEIGHT_PARAMS = {
    "M^-2": (2.0, False),
    "DM^-2": (2.0, True),
    "M^-1": (1.0, False),
    "DM^-1": (1.0, True),
    "I": (0.0, False),
    "D": (0.0, True),
}

# Defaults of the singularity guard (see task_torque for the reasoning).
SIGMA_RATIO_MIN = 1e-6
DAMPING = 1e-2


# --------------------------------------------------------------------------
# Fractional powers of an SPD matrix.

@jax.custom_jvp
def _spd_power(M: Array, p: Array) -> Array:
    lam, V = smallmat.eigh(M)
    return (V * lam**p) @ V.T


@_spd_power.defjvp
def _spd_power_jvp(primals, tangents):
    # Daleckii-Krein: for f(M) = V diag(f(lam)) V^T,
    #   df = V (G o (V^T dM V)) V^T,  G_ij = (f_i - f_j)/(lam_i - lam_j), G_ii = f'(lam_i).
    # Written this way the derivative exists at repeated eigenvalues too (the
    # matrix function is smooth there; only the eigenvectors are not), where
    # differentiating eigh itself divides by lam_i - lam_j = 0.
    M, p = primals
    dM, dp = tangents
    lam, V = smallmat.eigh(M)
    lam_p = lam**p
    out = (V * lam_p) @ V.T
    log_lam = jnp.log(lam)
    # (l_i^p - l_j^p)/(l_i - l_j) = l_j^(p-1) expm1(p d)/expm1(d), d = log(l_i/l_j):
    # no cancellation for close eigenvalues; the series p (1 + (p-1) d/2) below
    # |d| = 1e-6 is exact to O(d^2) and avoids 0/0 (double where: both finite).
    d = log_lam[:, None] - log_lam[None, :]
    close = jnp.abs(d) < 1e-6
    d_safe = jnp.where(close, 1.0, d)
    ratio = jnp.where(close, p * (1.0 + 0.5 * (p - 1.0) * d),
                      jnp.expm1(p * d_safe) / jnp.expm1(d_safe))
    G = lam[None, :] ** (p - 1.0) * ratio
    dM_eig = V.T @ (0.5 * (dM + dM.T)) @ V  # eigh reads the symmetric part of M
    d_eig = G * dM_eig + jnp.diag(lam_p * log_lam * dp)
    return out, V @ d_eig @ V.T


def spd_power(M: Array, p) -> Array:
    """M^p = V diag(lam^p) V^T for symmetric positive definite M (eigh of M).

    Differentiable in M and p. The derivative in M is the Daleckii-Krein
    formula (a custom JVP), which stays finite and correct at repeated
    eigenvalues; plain autodiff through ``eigh`` would divide by
    lam_i - lam_j there. Higher derivatives go through ``eigh`` and are
    ill-defined at repeated eigenvalues. Precondition: M SPD (lam > 0); an
    eigenvalue <= 0 gives NaN or inf.
    """
    M = jnp.asarray(M)
    return _spd_power(M, jnp.asarray(p, dtype=M.dtype))


# --------------------------------------------------------------------------
# Weights.

def weight_params(name: str) -> tuple[float, bool]:
    """(a, use_D) of a named weight in W(a, D) = M^(-a/2) D M^(-a/2)."""
    try:
        return _WEIGHT_PARAMS[name]
    except (KeyError, TypeError):
        raise InputError(f"unknown weight {name!r}; valid names: {', '.join(WEIGHT_NAMES)}") from None


def _diag_vector(D, n: int, name: str) -> Array:
    """The diagonal of D, given as an (n,) vector or an (n, n) diagonal matrix."""
    if D is None:
        raise InputError(f"weight {name!r} needs D: give its diagonal (n,) or a diagonal (n, n) matrix")
    D = jnp.asarray(D)
    if D.ndim == 2:
        if D.shape != (n, n):
            raise InputError(f"D: expected shape ({n},) or ({n}, {n}), got {D.shape}")
        if not isinstance(D, jax.core.Tracer):  # only a concrete D can be checked
            Dn = np.asarray(D)
            if np.any(Dn - np.diag(np.diag(Dn))):
                raise InputError("D must be diagonal; give its diagonal as an (n,) vector")
        return jnp.diagonal(D)
    if D.shape != (n,):
        raise InputError(f"D: expected shape ({n},) or ({n}, {n}), got {D.shape}")
    return D


def family_weight(a, D, M: Array) -> Array:
    """W(a, D) = M^(-a/2) diag(D) M^(-a/2) (n, n); D the (n,) diagonal."""
    S = spd_power(M, -0.5 * jnp.asarray(a, dtype=M.dtype))
    return (S * D[None, :]) @ S


def family_factor(a, D, M: Array) -> Array:
    """R(a, D) = M^(a/2) diag(D)^(-1/2) (n, n), so R R^T = W(a, D)^-1."""
    return spd_power(M, 0.5 * jnp.asarray(a, dtype=M.dtype)) * jax.lax.rsqrt(D)[None, :]


def cholesky_factor(a, D, M: Array) -> Array:
    """R with R R^T = W(a, D)^-1 for a in {0, 1, 2}, D = 1 where a = 1 (n, n):

        R = M D^-1/2 (a = 2),   L (a = 1, L L^T = M = W^-1),   D^-1/2 (a = 0),

    L = smallmat.cholesky(M), the branch chosen by ``where`` on a (a batch
    may mix them). Other (a, D) give NaN, so that a misused member shows as
    non-finite, never as a wrong torque; check_factor_method refuses them up
    front. Derivatives in M (and the state through M) are those of the law;
    in a and D they are not those of the family (zero in a; at a = 1 the
    D = 1 point is fixed, so a gradient in D there is meaningless).
    """
    a = jnp.asarray(a, dtype=M.dtype)
    D = jnp.asarray(D, dtype=M.dtype)
    L = smallmat.cholesky(M)
    eye = jnp.eye(M.shape[-1], dtype=M.dtype)
    S = jnp.where(a == 2.0, M,
                  jnp.where((a == 1.0) & jnp.all(D == 1.0), L,
                            jnp.where(a == 0.0, eye, jnp.nan)))
    return S * jax.lax.rsqrt(D)[None, :]


def weight_factor_by_method(method: str, a, D, M: Array) -> Array:
    """R with R R^T = W(a, D)^-1 by ``method``: "eigh" (:func:`family_factor`,
    any a, D) or "cholesky" (:func:`cholesky_factor`, the paper's weights but DM^-1)."""
    if method == "eigh":
        return family_factor(a, D, M)
    if method == "cholesky":
        return cholesky_factor(a, D, M)
    raise InputError(factor_method_error(method))


def factor_method_error(method) -> str:
    """The one-line error for a ``weight_factor`` that is not in ``FACTOR_METHODS``."""
    return f"weight_factor = {method!r}: use one of {', '.join(map(repr, FACTOR_METHODS))}"


def check_factor_method(method: str, a, D) -> None:
    """Raise ValueError unless ``method`` serves every member: a (k,) and D
    (k, n) concrete (a scalar a with an (n,) D is one member). "eigh" serves
    all; "cholesky" needs a in {0, 1, 2} and D = 1 wherever a = 1."""
    if method not in FACTOR_METHODS:
        raise InputError(factor_method_error(method))
    if method == "eigh":
        return
    a = np.asarray(a, dtype=float).reshape(-1)
    D = np.asarray(D, dtype=float).reshape(a.size, -1)
    for i, (ai, di) in enumerate(zip(a, D)):
        if ai not in (0.0, 1.0, 2.0) or (ai == 1.0 and np.any(di != 1.0)):
            raise InputError(
                f"weight_factor = {method!r} serves a in {{0, 1, 2}} with D = 1 where a = 1 "
                f"(M^-2, DM^-2, M^-1, I, D); member {i} has a = {float(ai)!r}, D = {di.tolist()}: "
                'use weight_factor = "eigh"')


def family_batch(names: Sequence[str], n: int, D=None) -> tuple[Array, Array]:
    """Stacked family parameters of named weights: a (k,) and D (k, n).

    Names without D get D = ones. ``jax.vmap(family_factor, (0, 0, None))(a, D, M)``
    then builds all k factors in one computation.
    """
    params = [weight_params(s) for s in names]
    d = None if not any(use for _, use in params) else _diag_vector(D, n, "D")
    ones = jnp.ones(n)
    a = jnp.array([p[0] for p in params])
    Ds = jnp.stack([d if use else ones for _, use in params])
    return a, Ds


def weight_matrix(name: str, M: Array, D=None) -> Array:
    """The named weight W (n, n): M^-2, M^-1 D M^-1, M^-1, M^-1/2 D M^-1/2, I, D.

    Integer powers come from a Cholesky solve, half powers from
    :func:`spd_power`; :func:`family_weight` gives the same matrices.
    """
    a, use_D = weight_params(name)
    n = M.shape[-1]
    d = _diag_vector(D, n, name) if use_D else jnp.ones(n, dtype=M.dtype)
    if a == 2.0:
        S = cho_solve(cho_factor(M), jnp.eye(n, dtype=M.dtype))  # M^-1
        S = 0.5 * (S + S.T)
    elif a == 1.0:
        S = spd_power(M, -0.5)
    else:
        return jnp.diag(d).astype(M.dtype)
    return (S * d[None, :]) @ S


def weight_factor(name: str, M: Array, D=None) -> Array:
    """A factor R of the named weight (R R^T = W^-1): M, M D^-1/2, M^1/2,
    M^1/2 D^-1/2, I, D^-1/2."""
    a, use_D = weight_params(name)
    n = M.shape[-1]
    d = _diag_vector(D, n, name) if use_D else jnp.ones(n, dtype=M.dtype)
    if a == 2.0:
        S = M
    elif a == 1.0:
        S = spd_power(M, 0.5)
    else:
        S = jnp.eye(n, dtype=M.dtype)
    return S * jax.lax.rsqrt(d)[None, :]


def factor_from_weight(W: Array) -> Array:
    """R = L^-T for W = L L^T (Cholesky): R R^T = L^-T L^-1 = W^-1."""
    L = jnp.linalg.cholesky(W)
    return solve_triangular(L.T, jnp.eye(W.shape[-1], dtype=W.dtype), lower=False)


# --------------------------------------------------------------------------
# The law.

def _task_terms(M: Array, F: Array, A: Array, b: Array, R: Array) -> tuple[Array, Array]:
    """B = A M^-1 R (m, n) and c = b - A M^-1 F (m,)."""
    AMinv = smallmat.spd_solve(M, A.T).T  # A M^-1 (M symmetric)
    return AMinv @ R, b - AMinv @ F


def _stacked_qr(B: Array, mu: Array) -> tuple[Array, Array]:
    """(Q1 (n, m), T (m, m)) of the thin QR [B^T; mu I] = [Q1; Q2] T."""
    m, n = B.shape
    K = jnp.concatenate([B.T, mu * jnp.eye(m, dtype=B.dtype)], axis=0)
    Q, T = smallmat.qr_thin(K)
    return Q[:n], T


def _plain_min_norm(B: Array, c: Array, z: Optional[Array], mu) -> tuple[Array, Optional[Array]]:
    """y = B^# c and (I - B^# B) z with B^# = B^T (B B^T + mu^2 I)^-1, through the QR.

    mu = 0 gives the pseudo-inverse B^+ (B full row rank). Thin QR of the
    stacked [B^T; mu I] = [Q1; Q2] T: B^T = Q1 T and B B^T + mu^2 I = T^T T,
    so B^# c = Q1 T^-T c and B^# B = Q1 Q1^T. Differentiated as written
    (through the unrolled Gram-Schmidt): the reference for :func:`_damped_min_norm`.
    """
    Q1, T = _stacked_qr(B, jnp.asarray(mu, dtype=B.dtype))
    y = Q1 @ smallmat.solve_upper_transposed(T, c)
    if z is None:
        return y, None
    return y, z - Q1 @ (Q1.T @ z)


def _solve_upper(T: Array, b: Array) -> Array:
    """x with T x = b, T (m, m) upper triangular; b (m,) or (m, k).

    By the reversal J (J^2 = I): T x = b is (J T J)(J x) = J b with J T J lower
    triangular, i.e. the transposed solve of the upper-triangular J T^T J, so
    smallmat's unrolled/LAPACK choice carries over.
    """
    return smallmat.solve_upper_transposed(T.T[::-1, ::-1], b[::-1])[::-1]


def _min_norm_jvp(B: Array, c: Array, z: Optional[Array], mu: Array, dB: Array, dc: Array,
                  dz: Optional[Array], dmu: Array) -> tuple[tuple, tuple]:
    """Primal and tangent of (y, z_perp) = (B^T G^-1 c, z - B^T G^-1 B z),
    G = B B^T + mu^2 I = T^T T, from the primal's own QR (z, dz None: y only).

    With w = G^-1 c, u = G^-1 B z and dG = dB B^T + B dB^T + 2 mu dmu I:

        dy      = dB^T w + B^T G^-1 (dc - dG w)
                = dB^T w + Q1 T^-T (dc - dB y - B dB^T w - 2 mu dmu w),
        dz_perp = dz - dB^T u - B^T G^-1 (dB z + B dz - dG u)
                = a - Q1 T^-T (dB z_perp + B a - 2 mu dmu u),   a = dz - dB^T u,

    using B^T G^-1 = Q1 T^-T and B^T u = B^T G^-1 B z = z - z_perp. Every
    tangent enters linearly, through products with primal values and one
    transposed triangular solve: the rule transposes, so reverse mode uses it
    too. w = T^-1 (T^-T c) and u = T^-1 (Q1^T z) cost one back substitution.
    """
    Q1, T = _stacked_qr(B, mu)
    s = smallmat.solve_upper_transposed(T, c)
    y = Q1 @ s  # the primal, operation for operation as _plain_min_norm
    if z is None:
        w = _solve_upper(T, s)
        r = dc - dB @ y - B @ (dB.T @ w) - 2.0 * mu * dmu * w
        return (y,), (dB.T @ w + Q1 @ smallmat.solve_upper_transposed(T, r),)
    q = Q1.T @ z
    z_perp = z - Q1 @ q
    wu = _solve_upper(T, jnp.stack([s, q], axis=1))  # (w, u): one solve, two right-hand sides
    w, u = wu[:, 0], wu[:, 1]
    a = dz - dB.T @ u
    r = jnp.stack([dc - dB @ y - B @ (dB.T @ w) - 2.0 * mu * dmu * w,
                   dB @ z_perp + B @ a - 2.0 * mu * dmu * u], axis=1)
    d = Q1 @ smallmat.solve_upper_transposed(T, r)  # B^T G^-1 on both at once
    return (y, z_perp), (dB.T @ w + d[:, 0], a - d[:, 1])


@jax.custom_jvp
def _min_norm_y(B: Array, c: Array, mu: Array) -> tuple[Array]:
    return (_plain_min_norm(B, c, None, mu)[0],)


@jax.custom_jvp
def _min_norm_yz(B: Array, c: Array, z: Array, mu: Array) -> tuple[Array, Array]:
    return _plain_min_norm(B, c, z, mu)


@_min_norm_y.defjvp
def _min_norm_y_jvp(primals, tangents):
    (B, c, mu), (dB, dc, dmu) = primals, tangents
    return _min_norm_jvp(B, c, None, mu, dB, dc, None, dmu)


@_min_norm_yz.defjvp
def _min_norm_yz_jvp(primals, tangents):
    (B, c, z, mu), (dB, dc, dz, dmu) = primals, tangents
    return _min_norm_jvp(B, c, z, mu, dB, dc, dz, dmu)


def _damped_min_norm(B: Array, c: Array, z: Optional[Array], mu) -> tuple[Array, Optional[Array]]:
    """y = B^# c and (I - B^# B) z with B^# = B^T (B B^T + mu^2 I)^-1 (:func:`_plain_min_norm`'s
    numbers), differentiated by the closed form of :func:`_min_norm_jvp`.

    Why a custom JVP: autodiff through the unrolled Gram-Schmidt writes out
    the derivative of every projection (two passes over m(m-1)/2 pairs of
    length-(n + m) columns). At the Panda's 6 x 7, vmapped, that derivative
    alone took XLA 28 s (forward mode) and 1.5-2.5 min (reverse) to compile,
    the closed form 3 s; the Panda's tuning gradients compile ~1.2x faster
    (benchmarks/law_jvp_compile.py). The closed form is a few products and
    one triangular solve with the factor the primal already has, exact
    wherever the law is defined (B B^T + mu^2 I nonsingular), in B, c, z and
    mu, and about as accurate as autodiff through the QR (~cond(B) eps relative).
    """
    mu = jnp.asarray(mu, dtype=B.dtype)
    if z is None:
        return _min_norm_y(B, c, mu)[0], None
    return _min_norm_yz(B, c, z, mu)


def _resolve_factor(W: Optional[Array], R: Optional[Array]) -> Array:
    if (W is None) == (R is None):
        raise InputError("give exactly one of W (SPD weight) or R (factor with R R^T = W^-1)")
    return factor_from_weight(W) if R is None else R


def _assemble(R: Array, y: Array, z_perp: Optional[Array]) -> Array:
    return R @ y if z_perp is None else R @ (y + z_perp)


def _check_task_shapes(M: Array, F: Array, A: Array, b: Array) -> None:
    """Shapes of Udwadia's problem, checked at trace time: M (n, n), F (n,), A (m, n), b (m,)."""
    n = M.shape[-1] if M.ndim == 2 else None
    chex.assert_shape(M, (n, n), custom_message="M: expected the (n, n) mass matrix")
    chex.assert_shape(F, (n,), custom_message="F: expected the (n,) force term (e.g. -(C qd + G))")
    chex.assert_shape(A, (None, n), custom_message="A: expected the (m, n) task Jacobian")
    chex.assert_shape(b, (A.shape[0],), custom_message="b: expected the (m,) task acceleration")


def udwadia_torque(M: Array, F: Array, A: Array, b: Array, W: Optional[Array] = None, *,
                   R: Optional[Array] = None, tau_null: Optional[Array] = None) -> Array:
    """tau = R B^+ (b - A M^-1 F) + R (I - B^+ B) R^-1 tau_null (n,),  B = A M^-1 R.

    The minimiser of tau^T W tau subject to A M^-1 (tau + F) = b (Eq. 9) when
    ``tau_null`` is None. Give exactly one of ``W`` (SPD; R = L^-T from its
    Cholesky factor) or ``R`` (any factor with R R^T = W^-1). M SPD (n, n),
    F (n,), A (m, n), b (m,).

    Precondition: A has full row rank (m <= n). At a rank-deficient A the
    triangular solve divides by zero and tau is not finite: use
    :func:`task_torque` in a simulation.
    """
    _check_task_shapes(M, F, A, b)
    R = _resolve_factor(W, R)
    B, c = _task_terms(M, F, A, b, R)
    z = None if tau_null is None else smallmat.solve(R, tau_null)
    y, z_perp = _damped_min_norm(B, c, z, 0.0)
    return _assemble(R, y, z_perp)


def singularity_damping(B: Array, *, sigma_ratio_min: float = SIGMA_RATIO_MIN,
                        damping: float = DAMPING) -> tuple[Array, Array]:
    """(mu, singular) of the damped law for B (m, n), from r = sigma_min/sigma_max of B:

        singular = r < sigma_ratio_min,
        mu = damping * sigma_max * (1 - (r / sigma_ratio_min)^2)   if singular, else 0.

    mu rises from 0 at the threshold to ``damping * sigma_max`` at an exactly
    singular B, so tau is continuous across the threshold (variable damping
    in the manner of Maciejewski and Klein) and the damped gain
    s/(s^2 + mu^2) along a direction of singular value s stays of order
    1/(sigma_ratio_min sigma_max), the largest gain of the exact law.
    B = 0 gives r = 0 and mu = ``damping`` (in B's units, sigma_max being 0).

    Both outputs are held constant under differentiation (``stop_gradient``):
    the switch and the damping schedule are choices, not model, and the
    derivative of an SVD is not defined at repeated singular values (B = 0,
    or two zero singular values).
    """
    r, s_max = smallmat.singular_value_ratio(jax.lax.stop_gradient(B))
    scale = jnp.where(s_max > 0, s_max, 1.0)
    singular = r < sigma_ratio_min
    mu = jnp.where(singular, damping * scale * (1.0 - (r / sigma_ratio_min) ** 2), 0.0)
    return mu, singular


def task_torque(M: Array, F: Array, A: Array, b: Array, R: Array,
                tau_null: Optional[Array] = None, *, sigma_ratio_min: float = SIGMA_RATIO_MIN,
                damping: float = DAMPING) -> tuple[Array, Array]:
    """The law of :func:`udwadia_torque` (factor R) made safe for simulation:
    (tau (n,), singular ()).

    Above the threshold (sigma_min/sigma_max of B = A M^-1 R at least
    ``sigma_ratio_min``) tau is the exact law, by the same computation as
    :func:`udwadia_torque`. Below it, B^+ is replaced by the damped
    least-squares inverse B^T (B B^T + mu^2 I)^-1 with mu from
    :func:`singularity_damping`, and ``singular`` is True; the projector
    becomes R (I - B^# B) R^-1. tau and its gradient are finite everywhere,
    A = 0 and rank-deficient A included: there is one solve, whose
    regulariser is chosen by ``where``; it never runs on a singular matrix,
    so no NaN can leak through the unselected side.

    Threshold, default 1e-6: above it cond(B) <= 1e6, so the exact branch
    keeps at least ~9 significant digits in float64 (error ~ cond * eps =
    2e-10), while the torque it asks along the weakest task direction is
    already 1e6 times that along the strongest - far past any actuator - so
    the guard changes nothing in ordinary operation, near-singular poses
    included. The test is on B (the matrix that is inverted) rather than A,
    which bounds the error of the exact branch for every weight. For float32
    use a larger threshold (~1e-3). ``damping`` (default 1e-2) is mu at an
    exactly singular B relative to sigma_max, the usual scale of
    damped least squares.
    """
    _check_task_shapes(M, F, A, b)
    B, c = _task_terms(M, F, A, b, R)
    mu, singular = singularity_damping(B, sigma_ratio_min=sigma_ratio_min, damping=damping)
    z = None if tau_null is None else smallmat.solve(R, tau_null)
    y, z_perp = _damped_min_norm(B, c, z, mu)
    return _assemble(R, y, z_perp), singular
