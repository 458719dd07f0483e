"""Fixed-step integrators for the plant  q' = qd,  qd' = qdd(t, q, qd).

Both are single steps, pure and shape-static, so the simulator can scan them.
``acceleration(t, q, qd) -> qdd`` closes over whatever holds constant during
the step (a zero-order-held torque) or evaluates a continuous-time control law
at each stage.
"""

from __future__ import annotations

from typing import Callable, Optional

import jax
import jax.numpy as jnp

Array = jax.Array
Acceleration = Callable[[Array, Array, Array], Array]


def semi_implicit_euler(acceleration: Acceleration, t, q: Array, qd: Array, dt: float,
                        qdd0: Optional[Array] = None):
    """Symplectic Euler: qd+ = qd + dt qdd(t, q, qd);  q+ = q + dt qd+. First order.

    ``qdd0``: qdd(t, q, qd) when the caller has it (the only stage here)."""
    qd_next = qd + dt * (acceleration(t, q, qd) if qdd0 is None else qdd0)
    return q + dt * qd_next, qd_next


def rk4(acceleration: Acceleration, t, q: Array, qd: Array, dt: float,
        qdd0: Optional[Array] = None):
    """Classical fourth-order Runge-Kutta on x = (q, qd). Local error O(dt^5).

        k_i = (qd + c_i kv_(i-1),  qdd(t + c_i, q + c_i kq_(i-1), qd + c_i kv_(i-1))),
        c = (0, dt/2, dt/2, dt),
        x+ = x + dt/6 (k_1 + 2 k_2 + 2 k_3 + k_4).

    ``qdd0``: qdd(t, q, qd) when the caller has it (the first stage).

    The stages are one traced ``acceleration`` in a scan over c, not four
    inlined copies: the plant's dynamics (and, in the continuous loop, the
    whole control law) is traced, lowered and compiled once per step. Stage 1
    at c = 0 (q + 0 kq = q) and the same final sum keep the arithmetic of the
    inlined form (benchmarks/rk4_stages.py compares the two).
    """
    h = 0.5 * dt

    def stage(k_prev, c):
        kq, kv = k_prev
        k = (qd + c * kv, acceleration(t + c, q + c * kq, qd + c * kv))
        return k, k

    if qdd0 is None:
        _, (kq, kv) = jax.lax.scan(stage, (jnp.zeros_like(q), jnp.zeros_like(qd)),
                                   jnp.asarray([0.0, h, h, dt], dtype=q.dtype))
        (k1q, k2q, k3q, k4q), (k1v, k2v, k3v, k4v) = kq, kv
    else:
        _, ((k2q, k3q, k4q), (k2v, k3v, k4v)) = jax.lax.scan(
            stage, (qd, qdd0), jnp.asarray([h, h, dt], dtype=q.dtype))
        k1q, k1v = qd, qdd0
    q_next = q + dt / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q)
    qd_next = qd + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return q_next, qd_next


INTEGRATORS = {"rk4": rk4, "semi_implicit_euler": semi_implicit_euler}
