"""Delayed feedback control (paper Eq. 23) and its ring buffer of past velocities.

    tau_DFC(t) = M(q) lambda (qd(t - eps) - qd(t))   [+ M lambda_q (q(t - eps) - q(t)), ours]

vanishes on any joint motion that is periodic with period eps (non-invasive
control). Past joint velocities live in a fixed-size ring buffer sampled every
``dt`` seconds; the buffer length is static (it sets the largest delay), the
delay eps is per batch member (a traced number).

Delay resolution: eps / dt is in general not an integer (2513.27 samples at
omega = 0.5 rad/s and dt = 5 ms). ``interpolate=False`` rounds to the nearest
stored sample (delay error <= dt / 2); ``interpolate=True`` interpolates
linearly between the two samples that bracket t - eps (exact on motions that
are linear between samples). Before one full delay is stored there is no
history: the term is switched off (not replaced by -lambda M qd, which would be
plain damping).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jdvs.errors import InputError

Array = jax.Array


class DelayBuffer(NamedTuple):
    """Ring buffer of the last ``capacity`` samples.

    data:  (capacity, n) samples; the newest is at index (count - 1) % capacity.
    count: number of samples pushed so far (int32 scalar).
    """

    data: Array
    count: Array

    @property
    def capacity(self) -> int:
        """Stored samples (static: the buffer's length)."""
        return self.data.shape[0]


def init_buffer(capacity: int, n: int, dtype=jnp.float64) -> DelayBuffer:
    """An empty buffer for ``capacity`` samples of an n-vector."""
    if capacity < 2:
        raise InputError(f"capacity: need at least 2 samples, got {capacity}")
    return DelayBuffer(data=jnp.zeros((capacity, n), dtype), count=jnp.zeros((), jnp.int32))


def push(buffer: DelayBuffer, x: Array, when: Array = True) -> DelayBuffer:
    """Store a new sample, overwriting the oldest when full; ``when`` False
    leaves the buffer as it is (one row is rewritten either way, not the
    whole buffer selected)."""
    when = jnp.asarray(when)
    idx = buffer.count % buffer.capacity
    row = jnp.where(when, x, buffer.data[idx])
    return DelayBuffer(data=jax.lax.dynamic_update_index_in_dim(buffer.data, row, idx, 0),
                       count=buffer.count + when.astype(buffer.count.dtype))


def delayed(buffer: DelayBuffer, delay_samples: Array, interpolate: bool = False):
    """The sample ``delay_samples`` sample periods before the newest one.

    Returns (value (n,), available): ``available`` is False while fewer than
    delay_samples + 1 samples (rounded up, when interpolating) have been
    pushed, or when the delay exceeds capacity - 1; the value is then zeros.
    Delay 0 is the newest sample.
    """
    newest = buffer.count - 1
    cap = buffer.capacity
    if interpolate:
        lo = jnp.floor(delay_samples).astype(jnp.int32)
        frac = delay_samples - lo
        hi = lo + 1
        x_lo = buffer.data[(newest - lo) % cap]
        x_hi = buffer.data[(newest - hi) % cap]
        value = (1.0 - frac) * x_lo + frac * x_hi
        # hi is only needed when frac > 0
        need = jnp.where(frac > 0, hi, lo)
    else:
        need = jnp.round(delay_samples).astype(jnp.int32)
        value = buffer.data[(newest - need) % cap]
    available = (need <= newest) & (need <= cap - 1) & (delay_samples >= 0)
    return jnp.where(available, value, jnp.zeros_like(value)), available


def dfc_torque(M: Array, gain: Array, qd_delayed: Array, qd: Array, available: Array,
               position_gain: Array = 0.0, q_delayed: Array = None, q: Array = None) -> Array:
    """tau_DFC = M (lambda (qd(t - eps) - qd(t)) + lambda_q (q(t - eps) - q(t))) (N m),
    zero until one delay is stored.

    lambda (1/s) is the paper's Eq. 23. lambda_q (1/s^2, ``position_gain``)
    is our extension: the velocity term cannot see a drift q(t) = p(t) + d t / T
    (p periodic), whose velocity is periodic, while the position term can; both
    vanish on a motion that is periodic with period eps.
    """
    rate = gain * (qd_delayed - qd)
    if q_delayed is not None:
        rate = rate + position_gain * (q_delayed - q)
    return jnp.where(available, M @ rate, jnp.zeros_like(qd))


def capacity_for(max_delay_s: float, dt: float) -> int:
    """Static buffer length that holds delays up to ``max_delay_s`` at sample period dt."""
    return int(np.ceil(max_delay_s / dt)) + 2
