"""Dense linear algebra for the few-by-few matrices of an arm, unrolled at trace time.

Why: under ``vmap`` on a CPU, every LAPACK call (``cholesky``, ``eigh``,
``qr``, ``svd``, ``solve``) becomes a loop over the batch that calls LAPACK
once per member; the paper's loop made 14 such calls per plant step. The
functions here are the same algorithms written element by element, with
Python loops over the (static, small) matrix indices. They trace to plain
elementwise arithmetic on the batch, which XLA fuses and vectorises
(measured in benchmarks/README.md).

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
    minors), so that a tiny sigma_min has no cancellation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array

UNROLL_MAX_N = 6   # largest dimension unrolled (trace size grows as n^3)
EIGH_MAX_N = 3     # Jacobi: n^2 rotations of O(n) per sweep; a jitted, vmapped 4x4
                   # with 6 sweeps took XLA 3.4 min to compile (3x3 with 4: seconds)
JACOBI_SWEEPS = 4  # 3x3: rounding level after 4 sweeps on 2000 random matrices with
                   # eigenvalues spread over 1e-6..1e6 or clustered to 1e-12 (a check not kept)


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

    Unrolled for m <= 2 (LAPACK's SVD above):

    For m = 2 with G = B B^T: sigma_max^2 = tr G / 2 + sqrt(((g11 - g22)/2)^2 + g12^2)
    and sigma_min sigma_max = sqrt(det G), det G = sum_{j<k} (b1j b2k - b1k b2j)^2.
    """
    m, n = B.shape
    if not _use_unrolled(unroll, (m,), min(2, UNROLL_MAX_N)) or m > 2:
        s = jnp.linalg.svd(B, compute_uv=False)  # descending
        safe = jnp.where(s[0] > 0, s[0], 1.0)
        return jnp.where(s[0] > 0, s[-1] / safe, 0.0), s[0]
    if m == 1:
        s = jnp.sqrt(_dot(B[0], B[0]))
        return jnp.where(s > 0, 1.0, 0.0).astype(B.dtype), s
    b1, b2 = B[0], B[1]
    g11, g22, g12 = _dot(b1, b1), _dot(b2, b2), _dot(b1, b2)
    lam_max = 0.5 * (g11 + g22) + jnp.sqrt(0.25 * (g11 - g22) ** 2 + g12 * g12)
    det = sum((b1[j] * b2[k] - b1[k] * b2[j]) ** 2 for j in range(n) for k in range(j + 1, n))
    safe = jnp.where(lam_max > 0, lam_max, 1.0)
    return jnp.where(lam_max > 0, jnp.sqrt(det) / safe, 0.0), jnp.sqrt(lam_max)
