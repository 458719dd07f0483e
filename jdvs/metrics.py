"""What the tables report, from a rollout's running totals and trace.

Image error is the Euclidean pixel distance |s_d - s| per feature point,
averaged over points, sampled at every plant step from t >= transient until
the end, or until the member's first failure (``failure_time``). Torques are
the applied ones.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jdvs.loop_types import STATUSES, Rollout  # noqa: F401  (STATUSES: a status's code is its index)

Array = jax.Array


class Metrics(NamedTuple):
    """Per-member summary of a rollout over t >= transient, before the first failure (see compute_metrics)."""
    mean_px_error: Array       # px
    rms_px_error: Array        # px
    max_px_error: Array        # px
    rms_torque: Array          # (n,) N m
    peak_torque: Array         # (n,) N m
    periodicity_residual: Array  # rad
    status: Array              # int index into STATUSES: the first failure, else singular or ok
    failure_time: Array        # s, inf if none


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


def status_code(singular: Array, failure: Array) -> Array:
    """Index into STATUSES: the first failure (a code > 1), else 1 if the
    damped inverse took over, else 0 (ok)."""
    return jnp.where(failure > 0, failure, jnp.where(singular, 1, 0))


def compute_metrics(out: Rollout, period: Array, n_periods: int = 3) -> Metrics:
    """Metrics of one rollout (vmap for a batch). ``period`` (s) is the path's.
    A member that failed before its metrics window opened has no samples:
    its errors and torques are NaN (empty cells in the tables), not 0."""
    tot = out.totals
    count = jnp.maximum(tot.count, 1.0)
    some = lambda x: jnp.where(tot.count > 0, x, jnp.nan)
    return Metrics(
        mean_px_error=some(tot.err_sum / count),
        rms_px_error=some(jnp.sqrt(tot.err_sq_sum / count)),
        max_px_error=some(tot.err_max),
        rms_torque=some(jnp.sqrt(tot.tau_sq_sum / count)),
        peak_torque=some(tot.tau_abs_max),
        # a frozen (failed) member would look perfectly periodic: report inf
        periodicity_residual=jnp.where(tot.frozen, jnp.inf, periodicity_residual(
            out.trace.t, out.trace.q, period, n_periods)),
        status=status_code(tot.singular, tot.failure),
        failure_time=tot.failure_time)


def failed(status):
    """Whether a status code (array or int) is a failure, which froze the member."""
    return status >= STATUSES.index("joint_limit")


def row_tracked(row: dict) -> bool:
    """Whether a result row (its ``status`` by name) is tracked: ok or singular, not failed."""
    return not failed(STATUSES.index(row["status"]))


def status_name(code) -> str:
    """The name in STATUSES of a status code (0 ok, 1 singular, 2 joint_limit, 3 out_of_view, 4 diverged)."""
    return STATUSES[int(code)]
