"""Fixed-step integrators for the plant  q' = qd,  qd' = qdd(t, q, qd).

Both are single steps, pure and shape-static, so the simulator can scan them.
``acceleration(t, q, qd) -> qdd`` closes over whatever holds constant during
the step (a zero-order-held torque) or evaluates a continuous-time control law
at each stage.
"""

from __future__ import annotations

from typing import Callable, Optional

import jax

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

    ``qdd0``: qdd(t, q, qd) when the caller has it (the first stage)."""
    h = 0.5 * dt
    k1q, k1v = qd, (acceleration(t, q, qd) if qdd0 is None else qdd0)
    k2q, k2v = qd + h * k1v, acceleration(t + h, q + h * k1q, qd + h * k1v)
    k3q, k3v = qd + h * k2v, acceleration(t + h, q + h * k2q, qd + h * k2v)
    k4q, k4v = qd + dt * k3v, acceleration(t + dt, q + dt * k3q, qd + dt * k3v)
    q_next = q + dt / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q)
    qd_next = qd + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return q_next, qd_next


INTEGRATORS = {"rk4": rk4, "semi_implicit_euler": semi_implicit_euler}
