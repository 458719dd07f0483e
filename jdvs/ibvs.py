"""``ibvs``: the kinematic resolved-rate baseline, with delayed feedback on
joint positions.

A kinematic law commands joint velocity and assumes the joints follow it
exactly (an ideal inner velocity loop), so the closed loop is the first-order
system

    qd = L_J^+ (s_d' + K e) + (I - L_J^+ L_J) lambda (q(t - eps) - q(t)),
    e = s_d - s(q)                                             (px, rad/s)

with K (1/s) the image gain. The minimum-norm (pseudo-inverse) part is the
textbook case of non-repeatable joint motion on a cyclic path (Klein and
Huang 1983). The second term is delayed feedback control at the velocity
level: the kinematic counterpart of Eq. 23, acting on positions, projected in
the task null space so the image is untouched; it vanishes on a joint motion
that is periodic with period eps and is off until one delay has been stored.
The solve is :func:`jdvs.optimal.task_torque` with M = R = I (the same
damped minimum-norm inverse near singular poses).

State: (q, a ring buffer of past q); one plant step is one RK4 step of dt
with the delayed sample held over the step.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jdvs import optimal, dfc
from jdvs import image_jacobian as ij
from jdvs import trajectories as tr
from jdvs.camera import Camera
from jdvs.robot import Robot
from jdvs.sim import Scenario
from jdvs.errors import InputError

Array = jax.Array


class IbvsParams(NamedTuple):
    """K (m,) 1/s image gain; dfc_gain lambda 1/s; dfc_delay eps s."""

    K: Array
    dfc_gain: Array
    dfc_delay: Array


class IbvsState(NamedTuple):
    """Loop state of the kinematic law: plant step, q (n,) rad, the DFC ring buffer of past q, divergence flag."""
    step: Array
    q: Array
    buffer: dfc.DelayBuffer
    diverged: Array


class IbvsTrace(NamedTuple):
    """Decimated samples of an ibvs run (time on axis 0)."""
    t: Array       # (T,) s
    q: Array       # (T, n) rad
    e: Array       # (T, m) px, s_d - s
    singular: Array
    out_of_view: Array
    diverged: Array


def make_ibvs(K: float = 1.0, dfc_gain: float = 0.0, dfc_delay: float = 0.0, m: int = 2) -> IbvsParams:
    """Parameters of qd = L_J^+ (s_d' + K e) + DFC on q: image gain K (1/s, one per image row), DFC gain (1/s) and delay (s); all >= 0 (ValueError naming the key)."""
    for key, val in (("K", K), ("dfc_gain", dfc_gain), ("dfc_delay", dfc_delay)):
        if not np.isfinite(val) or val < 0:
            raise InputError(f"ibvs {key} = {val}: must be a finite number >= 0")
    f = lambda x: jnp.asarray(x, dtype=jnp.float64)
    return IbvsParams(K=f(K) * jnp.ones(m), dfc_gain=f(dfc_gain), dfc_delay=f(dfc_delay))


def ibvs_velocity(robot: Robot, camera: Camera, params: IbvsParams, scenario: Scenario, t: Array,
                  q: Array, q_delayed: Array, available: Array) -> tuple[Array, Array]:
    """(qd (n,) rad/s, singular) of the law above at time t."""
    s = ij.image_features(robot, camera, q, scenario.targets).s
    L = ij.image_jacobian(robot, camera, q, scenario.targets)
    sd, sd_dot, _ = tr.desired(scenario.path, t)
    v = sd_dot + params.K * (sd - s)
    z = jnp.where(available, params.dfc_gain * (q_delayed - q), jnp.zeros_like(q))
    eye = jnp.eye(q.shape[0], dtype=q.dtype)
    return optimal.task_torque(eye, jnp.zeros_like(q), L, v, eye, z)


def closed_loop(robot: Robot, camera: Camera, params: IbvsParams, scenario: Scenario, dt: float,
                max_delay: float, divergence_qd: float = 50.0):
    """(initial state, step) of the kinematic loop; step(state, None) ->
    (state, (q, e, singular, out_of_view, diverged)) after one RK4 step of dt."""
    n = robot.n
    capacity = dfc.capacity_for(max_delay, dt)

    def step(c: IbvsState, _):
        t = c.step * dt
        buffer = dfc.push(c.buffer, c.q)
        q_del, available = dfc.delayed(buffer, params.dfc_delay / dt)
        available = available & (params.dfc_delay > 0)
        law = lambda ts, q: ibvs_velocity(robot, camera, params, scenario, ts, q, q_del, available)
        f = lambda ts, q: law(ts, q)[0]
        k1, singular = law(t, c.q)
        k2 = f(t + dt / 2, c.q + dt / 2 * k1)
        k3 = f(t + dt / 2, c.q + dt / 2 * k2)
        k4 = f(t + dt, c.q + dt * k3)
        q1 = c.q + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        bad = ~jnp.all(jnp.isfinite(q1)) | (jnp.max(jnp.abs(k1)) > divergence_qd)
        diverged = c.diverged | bad
        q1 = jnp.where(diverged, c.q, q1)
        feat = ij.image_features(robot, camera, q1, scenario.targets)
        e = tr.desired(scenario.path, t + dt)[0] - feat.s
        out = (q1, e, singular & ~diverged, ~jnp.all(feat.valid) & ~diverged, diverged)
        return IbvsState(step=c.step + 1, q=q1, buffer=buffer, diverged=diverged), out

    state0 = IbvsState(step=jnp.zeros((), jnp.int32), q=scenario.q0,
                       buffer=dfc.init_buffer(capacity, n, scenario.q0.dtype),
                       diverged=jnp.zeros((), bool))
    return state0, step


def rollout(robot: Robot, camera: Camera, params: IbvsParams, scenario: Scenario, dt: float,
            steps: int, record_every: int, max_delay: float) -> IbvsTrace:
    """The kinematic loop over ``steps`` steps, recorded every ``record_every``
    (flags: whether the event happened within each recorded block)."""
    state0, step = closed_loop(robot, camera, params, scenario, dt, max_delay)

    def block(c, _):
        c, (q, e, sing, oov, div) = jax.lax.scan(step, c, None, length=record_every)
        return c, (q[-1], e[-1], jnp.any(sing), jnp.any(oov), div[-1])

    _, (q, e, sing, oov, div) = jax.lax.scan(block, state0, None, length=steps // record_every)
    t = dt * record_every * jnp.arange(1, steps // record_every + 1, dtype=q.dtype)
    return IbvsTrace(t=t, q=q, e=e, singular=sing, out_of_view=oov, diverged=div)
