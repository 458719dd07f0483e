"""Closed-loop rollout: the paper's tracking guarantee (Eq. 18) in the ideal
loop, invariance of the image error to the weight, batching and gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from jdvs import camera as cam
from jdvs import controller as ctl
from jdvs import robots, sim
from jdvs import trajectories as tr

ROBOT = robots.paper_3r()
CAMERA = cam.Camera()
HOME = jnp.asarray([-0.5, 2.0, 1.0])  # mid-workspace; no member reaches a singularity in 20 s
WEIGHTS = ("M^-2", "DM^-2", "M^-1", "DM^-1", "I", "D")
K_DR = 1.0
OFFSET = jnp.asarray([20.0, 0.0])  # px


def _ideal(dt, duration=20.0, integrator="rk4"):
    return sim.SimSettings(duration=duration, dt=dt, integrator=integrator, control="continuous",
                           camera_every=1, camera_latency=0, manipulability=None,
                           record_every=int(round(0.02 / dt)))


def _batch(settings, params, scenario):
    f = jax.jit(jax.vmap(lambda p: sim.rollout(ROBOT, ROBOT, CAMERA, p, scenario, settings)))
    return f(params)


def _error_ode(K_P, K_D, e0, t):
    """Independent solution of e'' + K_D e' + K_P e = 0, e(0) = e0, e'(0) = 0 (matrix exponential)."""
    A = np.array([[0.0, 1.0], [-K_P, -K_D]])
    return np.array([(scipy.linalg.expm(A * tt) @ [1.0, 0.0])[0] for tt in t])[:, None] * np.asarray(e0)


@pytest.fixture(scope="module")
def eq18_runs():
    scenario = sim.initial_scenario(ROBOT, CAMERA, tr.circle(1.0), HOME, offset_px=OFFSET)
    gains = [(0.1, 0.5), (100.0, 20.0)]
    params = ctl.stack_controllers([ctl.make_controller(nm, n=3, k_Dr=K_DR, K_P=kp, K_D=kd)
                                    for kp, kd in gains for nm in WEIGHTS])
    return gains, _batch(_ideal(1e-3), params, scenario)


def test_eq18_error_dynamics_in_the_ideal_loop(eq18_runs):
    gains, out = eq18_runs
    t = np.asarray(out.trace.t[0])
    e = np.asarray(out.trace.e)
    assert not np.asarray(out.totals.diverged).any()
    for g, (kp, kd) in enumerate(gains):
        expect = _error_ode(kp, kd, -OFFSET, t)
        for i, name in enumerate(WEIGHTS):
            dev = np.abs(e[g * 6 + i] - expect).max() / 20.0
            assert dev <= 0.01, f"{name} K_P={kp}: departs from Eq. 18 by {dev:.2%} of the peak"


def test_image_error_is_the_same_for_every_weight(eq18_runs):
    _, out = eq18_runs
    e = np.asarray(out.trace.e)
    for g in range(2):
        ref = e[g * 6]
        for i in range(1, 6):
            assert np.abs(e[g * 6 + i] - ref).max() <= 1e-3
    # but the joint motions do differ
    q = np.asarray(out.trace.q)
    assert np.abs(q[0] - q[4]).max() > 1e-2


def test_weight_differences_shrink_at_the_integrator_order():
    """Differences between weights (and null-space terms) are integration error:
    they shrink ~16x with RK4 when the step halves."""
    scenario = sim.initial_scenario(ROBOT, CAMERA, tr.circle(2.0), HOME, offset_px=OFFSET)
    params = ctl.stack_controllers([ctl.make_controller("M^-2", n=3, k_Dr=K_DR),
                                    ctl.make_controller("D", n=3, k_Dr=1.0)])
    for integrator, dts, lo, hi in [("rk4", (8e-3, 4e-3), 10.0, 24.0)]:
        diffs = []
        for dt in dts:
            out = _batch(_ideal(dt, duration=2.0, integrator=integrator), params, scenario)
            e = np.asarray(out.trace.e)
            diffs.append(np.abs(e[0] - e[1]).max())
        ratio = diffs[0] / diffs[1]
        assert lo < ratio < hi, f"{integrator}: difference shrank {ratio:.1f}x ({diffs})"


def test_vmapped_batch_equals_single_rollouts():
    settings = sim.SimSettings(duration=5.0, manipulability=None, record_every=50)
    names = ("M^-2", "D", "previous")
    omegas = (0.5, 2.0)
    members = [(nm, w) for nm in names for w in omegas]
    params = ctl.stack_controllers([ctl.make_controller(nm, n=3, k_Dr=K_DR) for nm, _ in members])
    scen = [sim.initial_scenario(ROBOT, CAMERA, tr.circle(w), HOME + 0.05 * i)
            for i, (_, w) in enumerate(members)]
    scen_b = jax.tree.map(lambda *x: jnp.stack(x), *scen)
    run = lambda p, s: sim.rollout(ROBOT, ROBOT, CAMERA, p, s, settings)
    batch = jax.jit(jax.vmap(run))(params, scen_b)
    single = jax.jit(run)
    for i in range(len(members)):
        p_i = jax.tree.map(lambda x: x[i], params)
        one = single(p_i, scen[i])
        for field in ("err_sum", "err_max", "tau_sq_sum", "count"):
            np.testing.assert_allclose(getattr(batch.totals, field)[i], getattr(one.totals, field),
                                       rtol=1e-9)


def test_gradient_through_the_rollout_matches_finite_differences():
    settings = sim.SimSettings(duration=0.3, manipulability=None, record_every=50)
    scenario = sim.initial_scenario(ROBOT, CAMERA, tr.circle(1.0), HOME, offset_px=OFFSET)
    base = ctl.make_controller("M^-1", n=3, k_Dr=K_DR)

    def loss(log_kp, log_kdr):
        p = base.replace(K_P=jnp.exp(log_kp) * jnp.ones(2), k_Dr=jnp.exp(log_kdr))
        out = sim.rollout(ROBOT, ROBOT, CAMERA, p, scenario, settings)
        return out.totals.err_sum / out.totals.count + 1e-3 * jnp.sum(out.totals.tau_sq_sum) / out.totals.count

    x = (jnp.log(0.5), jnp.log(K_DR))
    g = jax.jit(jax.grad(loss, argnums=(0, 1)))(*x)
    f = jax.jit(loss)
    for k in range(2):
        h = 1e-4
        xp = list(x); xm = list(x)
        xp[k] = xp[k] + h; xm[k] = xm[k] - h
        fd = (f(*xp) - f(*xm)) / (2 * h)
        assert abs(g[k] - fd) <= 1e-4 * max(abs(fd), 1e-8), (k, g[k], fd)
    assert abs(g[0]) > 0


def test_settings_errors_name_the_setting():
    with pytest.raises(ValueError, match="record_every"):
        sim.SimSettings(duration=1.0, record_every=7).validate()
    with pytest.raises(ValueError, match="integrator"):
        sim.SimSettings(integrator="euler").validate()


def test_periodicity_residual_uses_only_the_recorded_past():
    """Zero on a periodic motion, the known RMS on a linear drift, NaN (an
    empty table cell) when the trace is shorter than one period."""
    from jdvs import metrics as met
    t = jnp.arange(0.0, 10.0, 0.01)
    period = 2.0
    q_per = jnp.stack([jnp.sin(jnp.pi * t), jnp.cos(jnp.pi * t)], axis=1)
    assert float(met.periodicity_residual(t, q_per, period, 3)) < 1e-3  # interpolation error only
    q_drift = jnp.stack([0.1 * t, 0.0 * t], axis=1)  # q(t) - q(t - T) = 0.2 on joint 1
    np.testing.assert_allclose(float(met.periodicity_residual(t, q_drift, period, 3)),
                               0.2 / np.sqrt(2), rtol=1e-9)
    assert np.isnan(float(met.periodicity_residual(t, q_drift, 20.0, 1)))
