"""Dense linear algebra for the few-by-few matrices of an arm, unrolled at trace time.

Why: under ``vmap`` on a CPU, every LAPACK call (``cholesky``, ``eigh``,
``qr``, ``svd``, ``solve``) becomes a loop over the batch that calls LAPACK
once per member; the paper's loop made 14 such calls per plant step. The
functions here are the same algorithms written element by element, with
Python loops over the (static, small) matrix indices. They trace to plain
elementwise arithmetic on the batch, which XLA fuses and vectorises
(measured in benchmarks/HISTORY.md).

Every function takes one matrix (no leading axes; ``vmap`` adds the batch).
``unroll=None`` (the default) picks the unrolled algorithm for matrices up
to ``UNROLL_MAX_N`` (``EIGH_MAX_N`` for eigh) and LAPACK above; True/False
force one. Tests (tests/test_smallmat.py) hold each unrolled algorithm to
its LAPACK counterpart.

Algorithms:
  * ``cholesky``: Cholesky-Banachiewicz, A = L L^T (A SPD).
  * ``cho_solve``: forward then back substitution with L.
  * ``solve``: Gaussian elimination with partial pivoting (row swaps by
    ``where``), then back substitution.
  * ``solve_upper_transposed``: T^T x = b for upper-triangular T.
  * ``eigh``: cyclic Jacobi rotations (Rutishauser's formulas), a fixed
    number of sweeps; convergence is quadratic, so ``JACOBI_SWEEPS`` = 4
    sweeps reach rounding level for n <= 3 (tested, including repeated and
    widely spread eigenvalues; 4x4 needs 6). Eigenvalues come unsorted.
  * ``qr_thin``: classical Gram-Schmidt applied twice ("twice is enough",
    Giraud et al. 2005): Q orthonormal to rounding level for full-rank input.
  * ``singular_value_ratio``: sigma_min / sigma_max of a 1- or 2-row matrix
    in closed form, with det(B B^T) from Cauchy-Binet (a sum of squared 2x2
    minors), so that a tiny sigma_min has no cancellation; of a 3- to 6-row
    matrix from the triangle T of a QR of B^T, by repeated squaring of
    T^T T and of (T^T T)^-1 (the ratio < 4e-4 high, see the function).

Sizes: the 7-joint arm with 3 image points (n = 7, m = 6) is unrolled
(``UNROLL_MAX_N`` = 7). Jitted and vmapped (batch 1024), a 7x7 compiles in
0.4 s (cholesky), 0.6-0.7 s (spd_solve with 6 right-hand sides) and 1.5-2.6 s
(solve: the pivoting's selects), the 6-row singular_value_ratio in 1.4-2 s;
benchmarks/smallmat_scaling.py.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array

UNROLL_MAX_N = 7   # largest dimension unrolled (trace size grows as n^3); 7: a 7-joint arm
EIGH_MAX_N = 3     # Jacobi: n^2 rotations of O(n) per sweep; a jitted, vmapped 4x4
                   # with 6 sweeps took XLA 3.4 min to compile (3x3 with 4: seconds)
JACOBI_SWEEPS = 4  # 3x3: rounding level after 4 sweeps on 2000 random matrices with
                   # eigenvalues spread over 1e-6..1e6 or clustered to 1e-12 (a check not kept)
RATIO_MAX_M = 6    # singular_value_ratio: closed form to 2 rows, squaring to 6 (3 image points)
RATIO_SQUARINGS = 11  # p = 2^11: lambda_max of a PSD m x m (m <= 6) to < 0.82 / p = 4.0e-4
RATIO_FLOOR = 1e-15   # T's diagonal floor, relative to max |b_ij| = 1: T^-1 stays finite


def _use_unrolled(unroll, shape, limit=None) -> bool:
    """The choice for ``unroll=None``: unrolled when every dimension <= limit
    (default ``UNROLL_MAX_N``, read at trace time so that tests can move it)."""
    if unroll is not None:
        return bool(unroll)
    return max(shape) <= (UNROLL_MAX_N if limit is None else limit)


def _dot(x: Array, y: Array) -> Array:
    """x . y of two short vectors as written-out multiply-adds (a dot under
    vmap would be a batched-GEMM call of its own)."""
    acc = x[0] * y[0]
    for i in range(1, x.shape[0]):
        acc = acc + x[i] * y[i]
    return acc


def _rows(A: Array) -> list:
    return [[A[i, j] for j in range(A.shape[1])] for i in range(A.shape[0])]


def _matrix(a: list) -> Array:
    return jnp.stack([jnp.stack(row) for row in a])


def cholesky(A: Array, unroll=None) -> Array:
    """Lower-triangular L with L L^T = A (A symmetric positive definite, (n, n))."""
    if not _use_unrolled(unroll, A.shape):
        return jnp.linalg.cholesky(A)
    n = A.shape[0]
    a = _rows(A)
    zero = jnp.zeros((), A.dtype)
    L = [[zero] * n for _ in range(n)]
    for j in range(n):
        d = a[j][j] - sum((L[j][k] * L[j][k] for k in range(j)), zero)
        L[j][j] = jnp.sqrt(d)
        inv = 1.0 / L[j][j]
        for i in range(j + 1, n):
            L[i][j] = (a[i][j] - sum((L[i][k] * L[j][k] for k in range(j)), zero)) * inv
    return _matrix(L)


def _forward(L: list, b: list) -> list:
    y = []
    for i in range(len(b)):
        acc = b[i]
        for k in range(i):
            acc = acc - L[i][k] * y[k]
        y.append(acc / L[i][i])
    return y


def _backward(U: list, b: list) -> list:
    n = len(b)
    x = [None] * n
    for i in reversed(range(n)):
        acc = b[i]
        for k in range(i + 1, n):
            acc = acc - U[i][k] * x[k]
        x[i] = acc / U[i][i]
    return x


def cho_solve(L: Array, b: Array, unroll=None) -> Array:
    """x with (L L^T) x = b, L from :func:`cholesky`; b (n,) or (n, k)."""
    if not _use_unrolled(unroll, L.shape):
        return jax.scipy.linalg.cho_solve((L, True), b)
    n = L.shape[0]
    l = _rows(L)
    lt = [[l[j][i] for j in range(n)] for i in range(n)]
    return jnp.stack(_backward(lt, _forward(l, [b[i] for i in range(n)])))


def spd_solve(A: Array, b: Array, unroll=None) -> Array:
    """x with A x = b for symmetric positive definite A (Cholesky); b (n,) or (n, k)."""
    return cho_solve(cholesky(A, unroll), b, unroll)


def solve_upper_transposed(T: Array, b: Array, unroll=None) -> Array:
    """x with T^T x = b, T (m, m) upper triangular; b (m,) or (m, k)."""
    if not _use_unrolled(unroll, T.shape):
        return jax.scipy.linalg.solve_triangular(T, b, trans="T", lower=False)
    m = T.shape[0]
    t = _rows(T)
    lower = [[t[j][i] for j in range(m)] for i in range(m)]
    return jnp.stack(_forward(lower, [b[i] for i in range(m)]))


def solve(A: Array, b: Array, unroll=None) -> Array:
    """x with A x = b for a general nonsingular A (n, n); b (n,) or (n, k).

    Partial pivoting: at column j the row of largest |a_ij| (i >= j) is swapped
    up by ``where``, so the elimination never divides by a small pivot when a
    larger one exists (the LAPACK getrf choice).
    """
    if not _use_unrolled(unroll, A.shape):
        return jnp.linalg.solve(A, b)
    n = A.shape[0]
    a = _rows(A)
    rhs = [b[i] for i in range(n)]
    for j in range(n):
        # pivot: bring the largest remaining |a_ij| to row j by pairwise swaps
        for i in range(j + 1, n):
            swap = jnp.abs(a[i][j]) > jnp.abs(a[j][j])
            a[j], a[i] = ([jnp.where(swap, x, y) for x, y in zip(a[i], a[j])],
                          [jnp.where(swap, y, x) for x, y in zip(a[i], a[j])])
            rhs[j], rhs[i] = jnp.where(swap, rhs[i], rhs[j]), jnp.where(swap, rhs[j], rhs[i])
        inv = 1.0 / a[j][j]
        for i in range(j + 1, n):
            f = a[i][j] * inv
            a[i] = [a[i][k] - f * a[j][k] for k in range(n)]
            rhs[i] = rhs[i] - f * rhs[j]
    return jnp.stack(_backward(a, rhs))


def eigh(A: Array, unroll=None, sweeps: int = JACOBI_SWEEPS) -> tuple[Array, Array]:
    """(lam (n,), V (n, n)) with A = V diag(lam) V^T, A symmetric; lam unsorted.

    Each rotation zeroes a_pq with t = tan(phi) the smaller root of
    t^2 + 2 theta t - 1 = 0, theta = (a_qq - a_pp) / (2 a_pq); an a_pq that
    is already 0 gives t = 0 (no rotation, no 0/0). LAPACK's are ascending.
    """
    if not _use_unrolled(unroll, A.shape, min(EIGH_MAX_N, UNROLL_MAX_N)):
        return jnp.linalg.eigh(A)
    n = A.shape[0]
    a = _rows(A)
    one = jnp.ones((), A.dtype)
    zero = jnp.zeros((), A.dtype)
    v = [[one if i == j else zero for j in range(n)] for i in range(n)]
    for _ in range(sweeps):
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = a[p][q]
                skip = apq == 0
                theta = (a[q][q] - a[p][p]) / (2.0 * jnp.where(skip, 1.0, apq))
                t = jnp.where(theta >= 0, 1.0, -1.0) / (jnp.abs(theta) + jnp.sqrt(theta * theta + 1.0))
                t = jnp.where(skip, 0.0, t)
                c = jax.lax.rsqrt(t * t + 1.0)
                s = t * c
                app, aqq = a[p][p] - t * apq, a[q][q] + t * apq
                for r in range(n):
                    if r in (p, q):
                        continue
                    arp, arq = a[r][p], a[r][q]
                    a[r][p] = a[p][r] = c * arp - s * arq
                    a[r][q] = a[q][r] = s * arp + c * arq
                a[p][p], a[q][q] = app, aqq
                a[p][q] = a[q][p] = zero
                for r in range(n):
                    vrp, vrq = v[r][p], v[r][q]
                    v[r][p] = c * vrp - s * vrq
                    v[r][q] = s * vrp + c * vrq
    return jnp.stack([a[i][i] for i in range(n)]), _matrix(v)


def qr_thin(K: Array, unroll=None) -> tuple[Array, Array]:
    """(Q (r, m), T (m, m) upper triangular) with K = Q T, K (r, m) of full column rank.

    The factorisation is unique up to the signs of T's diagonal: LAPACK's may
    be negative, the unrolled one's is positive.
    """
    r, m = K.shape
    if not _use_unrolled(unroll, (m,)):
        return jnp.linalg.qr(K)
    cols = [K[:, j] for j in range(m)]
    q = []
    T = [[jnp.zeros((), K.dtype)] * m for _ in range(m)]
    for j in range(m):
        w = cols[j]
        for _ in range(2):  # reorthogonalise once: orthogonality to rounding level
            for k in range(j):
                proj = _dot(q[k], w)
                T[k][j] = T[k][j] + proj
                w = w - proj * q[k]
        T[j][j] = jnp.sqrt(_dot(w, w))
        q.append(w / T[j][j])
    return jnp.stack(q, axis=1), _matrix(T)


def singular_value_ratio(B: Array, unroll=None) -> tuple[Array, Array]:
    """(sigma_min / sigma_max, sigma_max) of B (m, n), m <= n; (0, 0) for B = 0.

    Unrolled for m <= ``RATIO_MAX_M`` = 6 (LAPACK's SVD above):

    For m = 2 with G = B B^T: sigma_max^2 = tr G / 2 + sqrt(((g11 - g22)/2)^2 + g12^2)
    and sigma_min sigma_max = sqrt(det G), det G = sum_{j<k} (b1j b2k - b1k b2j)^2.

    For 3 <= m <= 6, :func:`_ratio_by_squaring`: the ratio is < 4.0e-4
    (relative) high and sigma_max < 2.0e-4 low, plus an absolute error of
    ~1e-15 sigma_max in sigma_min (the QR's rounding and the floor on T's
    diagonal): 4e-4 relative on a ratio down to ~1e-11; a rank-deficient B
    gives ~1e-15 instead of 0. A continuous function of B (no branch but the
    B = 0 guard); its autodiff derivative is the estimator's, not the SVD's
    (optimal.singularity_damping holds the ratio constant anyway).
    """
    m, n = B.shape
    if not _use_unrolled(unroll, (m,), min(RATIO_MAX_M, UNROLL_MAX_N)) or m > RATIO_MAX_M:
        s = jnp.linalg.svd(B, compute_uv=False)  # descending
        safe = jnp.where(s[0] > 0, s[0], 1.0)
        return jnp.where(s[0] > 0, s[-1] / safe, 0.0), s[0]
    if m > 2:
        return _ratio_by_squaring(B)
    if m == 1:
        s = jnp.sqrt(_dot(B[0], B[0]))
        return jnp.where(s > 0, 1.0, 0.0).astype(B.dtype), s
    b1, b2 = B[0], B[1]
    g11, g22, g12 = _dot(b1, b1), _dot(b2, b2), _dot(b1, b2)
    lam_max = 0.5 * (g11 + g22) + jnp.sqrt(0.25 * (g11 - g22) ** 2 + g12 * g12)
    det = sum((b1[j] * b2[k] - b1[k] * b2[j]) ** 2 for j in range(n) for k in range(j + 1, n))
    safe = jnp.where(lam_max > 0, lam_max, 1.0)
    return jnp.where(lam_max > 0, jnp.sqrt(det) / safe, 0.0), jnp.sqrt(lam_max)


def _lambda_max(G: Array, squarings: int) -> Array:
    """Largest eigenvalue of each PSD G (..., m, m), tr G > 0, by repeated squaring:

        X_0 = G / tr G,  X_{k+1} = X_k^2 / tr(X_k^2),  lambda = tr(G X_K) = tr(G^(p+1)) / tr(G^p),

    p = 2^K: a mean of the eigenvalues weighted by lambda_i^p, so lambda <=
    lambda_max and 1 - lambda / lambda_max = sum_i x_i^p (1 - x_i) / (1 + sum_i x_i^p),
    x_i = lambda_i / lambda_max over the other m - 1, which is < 0.82 / p for
    m <= 6 whatever the gap (largest with all x_i equal, at x = 1 - ~1/p).
    tr(X_k^2) >= 1/m: no overflow or underflow.

    Array products, not unrolled scalars: a vmapped squaring of scalars compiled
    in 15 s (6x6, 12 squarings) and ran slower than the batched products.
    """
    def normalised(X):
        return X / jnp.trace(X, axis1=-2, axis2=-1)[..., None, None]
    X = normalised(G)
    for _ in range(squarings):
        X = normalised(X @ X)
    return jnp.sum(G * X, axis=(-2, -1))


def _mgs_triangle(K: Array, floor: float = 0.0) -> Array:
    """T (m, m) upper triangular with K = Q T, K (r, m), by modified Gram-Schmidt
    (right-looking: each q_j is taken out of all later columns at once); T's
    diagonal then raised to at least ``floor``.

    MGS's T is as accurate as Householder's (Bjorck and Paige 1992: K + E = Q' T
    with Q' orthonormal, |E| ~ eps |K|), though its Q is not orthonormal for
    ill-conditioned K; only T is used. An exactly dependent column (zero
    remainder) gives a zero row of T instead of 0/0.
    """
    m = K.shape[1]
    rows = []
    for j in range(m):
        col, rest = K[:, 0], K[:, 1:]
        t = jnp.sqrt(_dot(col, col))
        q = col / jnp.where(t > 0, t, 1.0)
        r = q @ rest
        K = rest - q[:, None] * r[None, :]
        rows.append(jnp.concatenate([jnp.zeros(j, K.dtype), jnp.maximum(t, floor)[None], r]))
    return jnp.stack(rows)


def _upper_inverse(T: Array) -> Array:
    """S = T^-1 for upper-triangular T (m, m), column by column:
    s_jj = 1 / t_jj, s_ij = -(sum_{i<k<=j} t_ik s_kj) / t_ii."""
    m = T.shape[0]
    t = _rows(T)
    zero = jnp.zeros((), T.dtype)
    S = [[zero] * m for _ in range(m)]
    for j in range(m):
        S[j][j] = 1.0 / t[j][j]
        for i in reversed(range(j)):
            S[i][j] = -sum((t[i][k] * S[k][j] for k in range(i + 1, j + 1)), zero) / t[i][i]
    return _matrix(S)


def _ratio_by_squaring(B: Array) -> tuple[Array, Array]:
    """(sigma_min / sigma_max, sigma_max) of B (m, n), 3 <= m <= n, without an SVD.

    B^T = Q T (modified Gram-Schmidt of B scaled to max |b_ij| = 1), so
    B B^T = T^T T (Q' orthonormal) and

        sigma_max^2 = lambda_max(T^T T),   sigma_min^-2 = lambda_max(S S^T),  S = T^-1,

    each by :func:`_lambda_max` with p = 2^11 (< 4.0e-4 low), so sigma_max is
    < 2.0e-4 low, sigma_min < 2.0e-4 high and the ratio < 4.0e-4 high.
    Working from T keeps a small sigma_min's relative accuracy (cond(T) =
    cond(B); T^T T, its square, is never inverted). T's diagonal is floored
    at ``RATIO_FLOOR``: an exactly rank-deficient B gives a finite S and a
    ratio ~1e-15 (Weyl: the floor moves sigma_min by <= 1e-15 of B's scale,
    1e-7 relative at a ratio of 1e-8). Computed in float64 whatever B's
    dtype: with the floor, S reaches ~1e94, past float32's range.
    """
    work = jnp.float64 if jax.config.jax_enable_x64 else B.dtype  # jdvs turns x64 on
    scale = jnp.max(jnp.abs(B)).astype(work)
    nonzero = scale > 0
    Bs = B.astype(work) / jnp.where(nonzero, scale, 1.0)  # the floor is relative; S cannot overflow
    T = _mgs_triangle(Bs.T, RATIO_FLOOR)
    S = _upper_inverse(T)
    lam = _lambda_max(jnp.stack([T.T @ T, S @ S.T]), RATIO_SQUARINGS)  # (sigma_max^2, sigma_min^-2)
    ratio = jnp.where(nonzero, jax.lax.rsqrt(lam[0] * lam[1]), 0.0)
    s_max = jnp.where(nonzero, jnp.sqrt(lam[0]) * scale, 0.0)
    return ratio.astype(B.dtype), s_max.astype(B.dtype)
