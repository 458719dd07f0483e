"""What the tables report, from a rollout's running totals and trace.

Image error is the Euclidean pixel distance |s_d - s| per feature point,
averaged over points, sampled at every plant step from t >= transient until
the end (or until the member diverged). Torques are the applied ones.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jdvs.loop_types import Rollout

Array = jax.Array

STATUSES = ("ok", "singular", "out_of_view", "diverged")  # worst last


class Metrics(NamedTuple):
    """Per-member summary of a rollout over t >= transient, before divergence (see compute_metrics)."""
    mean_px_error: Array       # px
    rms_px_error: Array        # px
    max_px_error: Array        # px
    rms_torque: Array          # (n,) N m
    peak_torque: Array         # (n,) N m
    periodicity_residual: Array  # rad
    status: Array              # int index into STATUSES (worst wins)
    diverged_at: Array         # s, inf if never


def periodicity_residual(t: Array, q: Array, period: Array, n_periods: int = 3) -> Array:
    """RMS over the last ``n_periods`` periods of q(t) - q(t - period) (rad).

    ``t`` (T,) uniform sample times, ``q`` (T, n); q(t - period) by linear
    interpolation of the trace. Zero for a joint motion periodic with
    ``period``. Only samples whose t - period lies inside the trace count (no
    extrapolated past); a trace shorter than one period gives NaN, which the
    tables write as an empty cell.
    """
    t_end = t[-1]
    window = (t >= t_end - n_periods * period) & (t - period >= t[0])
    past = jax.vmap(lambda col: jnp.interp(t - period, t, col), in_axes=1, out_axes=1)(q)
    d2 = jnp.sum((q - past) ** 2, axis=1)
    count = jnp.sum(window)
    rms = jnp.sqrt(jnp.sum(jnp.where(window, d2, 0.0)) / (jnp.maximum(count, 1) * q.shape[1]))
    return jnp.where(count > 0, rms, jnp.nan)


def status_code(singular: Array, out_of_view: Array, diverged: Array) -> Array:
    """Index into STATUSES of the worst event that happened."""
    return jnp.where(diverged, 3, jnp.where(out_of_view, 2, jnp.where(singular, 1, 0)))


def compute_metrics(out: Rollout, period: Array, n_periods: int = 3) -> Metrics:
    """Metrics of one rollout (vmap for a batch). ``period`` (s) is the path's."""
    tot = out.totals
    count = jnp.maximum(tot.count, 1.0)
    return Metrics(
        mean_px_error=tot.err_sum / count,
        rms_px_error=jnp.sqrt(tot.err_sq_sum / count),
        max_px_error=tot.err_max,
        rms_torque=jnp.sqrt(tot.tau_sq_sum / count),
        peak_torque=tot.tau_abs_max,
        # a frozen (diverged) member would look perfectly periodic: report inf
        periodicity_residual=jnp.where(tot.diverged, jnp.inf, periodicity_residual(
            out.trace.t, out.trace.q, period, n_periods)),
        status=status_code(tot.singular, tot.out_of_view, tot.diverged),
        diverged_at=tot.diverged_at)


def status_name(code) -> str:
    """The name in STATUSES of a status code (0 ok, 1 singular, 2 out_of_view, 3 diverged)."""
    return STATUSES[int(code)]
