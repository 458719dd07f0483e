"""Periodicity, Poincare sections and Lyapunov exponents of a closed loop.

On a periodic image path s_d(t + T) = s_d(t) the closed loop is a
T-periodic system, so its joint motion can be periodic (q(t + T) = q(t)),
quasi-periodic (drifting along the self-motion forever) or chaotic. Three
measures tell them apart:

* periodicity residual, RMS over the last N periods of q(t) - q(t - T) (rad;
  :func:`jdvs.metrics.periodicity_residual`);
* the stroboscopic Poincare map q_j = q(t_0 + j T) and its spread, the RMS
  distance of the last N strobe points from their mean (rad): a point for a
  T-periodic motion, a closed curve for a quasi-periodic one, a cloud for a
  chaotic one;
* the largest Lyapunov exponent (1/s) of the discrete closed-loop map
  x_{k+1} = f_k(x_k) by tangent propagation (Benettin et al. 1980): a tangent
  vector v is pushed through the map with forward-mode AD, v_{k+1} =
  (df_k/dx) v_k, renormalised every few steps, and

      lambda_1 = (1 / (K dt)) sum_j log ||v_j||   (before each renormalisation)

  Positive for chaos, zero for a neutral drift, negative (the slowest
  contraction rate) for an attracting periodic orbit. The spectrum comes the
  same way with several tangent vectors re-orthonormalised by QR.

The estimators take any step function over a pytree state, so they are tested
on systems with known exponents (Lorenz, linear) before they are trusted on the
arm (``tests/test_chaos.py``).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jdvs import sim
from jdvs.metrics import periodicity_residual
from jdvs.errors import InputError

Array = jax.Array

__all__ = ["periodicity_residual", "strobe", "poincare_spread", "subharmonic_order", "LyapunovEstimate",
           "lyapunov_exponent", "lyapunov_spectrum", "loop_tangent_mask", "closed_loop_lyapunov"]


# ---------------------------------------------------------------------------
# Poincare sections.

def strobe(t: Array, q: Array, period: Array, n_points: int) -> Array:
    """The last ``n_points`` stroboscopic samples q(t_end - j T), oldest first.

    t (T,) s, increasing; q (T, n). Values between trace samples are linearly
    interpolated. Strobe times before t[0] are NaN (the run is too short).
    """
    t_end = t[-1]
    times = t_end - period * jnp.arange(n_points - 1, -1, -1, dtype=t.dtype)
    points = jax.vmap(lambda col: jnp.interp(times, t, col), in_axes=1, out_axes=1)(q)
    return jnp.where((times >= t[0])[:, None], points, jnp.nan)


def poincare_spread(points: Array) -> Array:
    """RMS distance of strobe points (N, n) from their mean (rad)."""
    centred = points - jnp.mean(points, axis=0)
    return jnp.sqrt(jnp.mean(jnp.sum(centred * centred, axis=1)))


def subharmonic_order(t: Array, q: Array, period: Array, n_periods: int, max_order: int = 12,
                      tol: float = 1e-3) -> Array:
    """Smallest k <= max_order with the pose periodic over k periods, else 0.

    The residual of q(t) - q(t - k T) wrapped to (-pi, pi] (revolute joints:
    q and q + 2 pi are the same pose) over the last ``n_periods`` periods must
    be below ``tol`` rad. k = 1: T-periodic up to whole turns; k > 1: a
    subharmonic (the pose repeats every k laps of the image path); 0: no
    repetition found, quasi-periodic or chaotic.
    """
    def wrapped_residual(k):
        past = jax.vmap(lambda col: jnp.interp(t - k * period, t, col), in_axes=1, out_axes=1)(q)
        d = jnp.angle(jnp.exp(1j * (q - past)))
        window = (t >= t[-1] - n_periods * period) & (t - k * period >= t[0])
        d2 = jnp.where(window[:, None], d * d, 0.0)
        rms = jnp.sqrt(jnp.sum(d2) / (jnp.maximum(jnp.sum(window), 1) * q.shape[1]))
        return jnp.where(jnp.sum(window) > 0, rms, jnp.inf)

    ks = jnp.arange(1, max_order + 1)
    res = jax.vmap(wrapped_residual)(ks.astype(t.dtype))
    hit = res < tol
    return jnp.where(jnp.any(hit), ks[jnp.argmax(hit)], 0)


# ---------------------------------------------------------------------------
# Lyapunov exponents.

class LyapunovEstimate(NamedTuple):
    """exponents (k,) in 1/s, largest first; running (B, k): the estimate after
    each renormalisation block (its convergence); times (B,) s."""

    exponents: Array
    running: Array
    times: Array


def _split(x):
    """Float leaves (the state that tangents live on) and the rest."""
    leaves, treedef = jax.tree.flatten(x)
    is_float = [jnp.issubdtype(jnp.result_type(l), jnp.inexact) for l in leaves]
    return [l for l, f in zip(leaves, is_float) if f], [l for l, f in zip(leaves, is_float) if not f], \
        (treedef, is_float)


def _join(floats, others, spec):
    treedef, is_float = spec
    fi, oi = iter(floats), iter(others)
    return jax.tree.unflatten(treedef, [next(fi) if f else next(oi) for f in is_float])


def lyapunov_spectrum(step: Callable, x0, dt: float, n_steps: int, *, k: int = 1,
                      renorm_every: int = 10, transient_steps: int = 0,
                      tangent_mask: Callable = None, seed: int = 0) -> LyapunovEstimate:
    """The k largest Lyapunov exponents of the map x_{j+1} = step(j, x_j).

    ``step(j, x)`` advances the pytree state x by one step of dt seconds (j is
    the step index, for time-varying maps). Tangents live on the float leaves;
    ``tangent_mask(x)``, if given, returns a pytree of the same structure with
    1 on the float leaves that make up the dynamical state and 0 on
    bookkeeping leaves (running sums), whose tangents are dropped at every
    step (so they never enter the norm). ``transient_steps`` advance the
    state before measuring. ``n_steps`` must be a multiple of renorm_every.
    """
    if n_steps % renorm_every:
        raise InputError(f"n_steps = {n_steps}: must be a multiple of renorm_every = {renorm_every}")

    x = jax.lax.fori_loop(0, transient_steps, step, x0) if transient_steps else x0
    floats, others, spec = _split(x)
    if tangent_mask is None:
        mask = [jnp.ones_like(f) for f in floats]
    else:
        mask = _split(tangent_mask(x))[0]
    sizes = [int(np.prod(np.shape(f))) for f in floats]

    def to_vec(tan):
        return jnp.concatenate([(t * m).ravel() for t, m in zip(tan, mask)])

    def from_vec(v):
        out, i = [], 0
        for f, s in zip(floats, sizes):
            out.append(v[i:i + s].reshape(jnp.shape(f)).astype(f.dtype))
            i += s
        return out

    dim = sum(sizes)
    rng = np.random.default_rng(seed)
    V = jnp.asarray(rng.standard_normal((dim, k)))
    V = V * jnp.concatenate([m.ravel() for m in mask])[:, None]  # only the masked state
    V, _ = jnp.linalg.qr(V)
    n_blocks = n_steps // renorm_every

    def one_step(carry, j):
        fl, ot, V = carry

        def f(fl_):
            floats_next, others_next, _ = _split(step(transient_steps + j, _join(fl_, ot, spec)))
            return floats_next, others_next

        fl_next, f_lin, ot_next = jax.linearize(f, fl, has_aux=True)
        V_next = jax.vmap(lambda v: to_vec(f_lin(from_vec(v))), in_axes=1, out_axes=1)(V)
        return (fl_next, ot_next, V_next), None

    def block(carry, b):
        fl, ot, V = carry
        (fl, ot, V), _ = jax.lax.scan(one_step, (fl, ot, V), b * renorm_every + jnp.arange(renorm_every))
        Q, R = jnp.linalg.qr(V)
        return (fl, ot, Q), jnp.log(jnp.abs(jnp.diag(R)))

    _, logs = jax.lax.scan(block, (floats, others, V), jnp.arange(n_blocks))
    times = dt * renorm_every * jnp.arange(1, n_blocks + 1)
    running = jnp.cumsum(logs, axis=0) / times[:, None]
    return LyapunovEstimate(exponents=running[-1], running=running, times=times)


def lyapunov_exponent(step: Callable, x0, dt: float, n_steps: int, **kwargs) -> LyapunovEstimate:
    """The largest Lyapunov exponent (k = 1 of :func:`lyapunov_spectrum`)."""
    return lyapunov_spectrum(step, x0, dt, n_steps, k=1, **kwargs)


# ---------------------------------------------------------------------------
# The closed loop of jdvs.

def loop_tangent_mask(state):
    """1 on the closed loop's dynamical state (q, qd, held torque, frame ring,
    DFC buffer, held w; the features and, when carried, the kinematics at q,
    which the next step reads, so their tangents must propagate), 0 on
    its running totals (bookkeeping) and on the carried desired path (a
    function of time only)."""
    ones = lambda x: jnp.ones_like(x) if jnp.issubdtype(x.dtype, jnp.inexact) else x
    zeros = lambda x: jnp.zeros_like(x) if jnp.issubdtype(x.dtype, jnp.inexact) else x
    masked = jax.tree.map(ones, state)
    return masked._replace(totals=jax.tree.map(zeros, state.totals), s_d=zeros(state.s_d),
                           s_d_seen=zeros(state.s_d_seen))


def closed_loop_lyapunov(plant, model, camera, params, scenario, settings, realism=None, *,
                         renorm_every: int = 100, k: int = 1) -> LyapunovEstimate:
    """Largest Lyapunov exponent(s) (1/s) of the jdvs closed loop over
    ``settings.duration`` (the same discrete map that :func:`jdvs.sim.rollout`
    scans, delay buffer included, so DFC's infinite-dimensional state is in)."""
    state0, plant_step = sim.closed_loop(plant, model, camera, params, scenario, settings, realism)
    n_steps = (settings.steps // renorm_every) * renorm_every
    return lyapunov_spectrum(lambda j, s: plant_step(s, None)[0], state0, settings.dt, n_steps,
                             k=k, renorm_every=renorm_every, tangent_mask=loop_tangent_mask)
