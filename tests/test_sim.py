"""Closed-loop rollout: the paper's tracking guarantee (Eq. 18) in the ideal
loop, invariance of the image error to the weight, batching and gradients."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from jdvs import camera as cam
from jdvs import config as cfgmod
from jdvs import law as ctl
from jdvs import robots, sim, sweep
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


EQ18_GAINS = [(0.1, 0.5), (100.0, 20.0)]


def _eq18_scenario():
    return sim.initial_scenario(ROBOT, CAMERA, tr.circle(1.0), HOME, offset_px=OFFSET)


def _eq18_params(names):
    return ctl.stack_controllers([ctl.make_controller(nm, n=3, k_Dr=K_DR, K_P=kp, K_D=kd)
                                  for kp, kd in EQ18_GAINS for nm in names])


@pytest.fixture(scope="module")
def eq18_runs():
    return EQ18_GAINS, _batch(_ideal(1e-3), _eq18_params(WEIGHTS), _eq18_scenario())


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


def test_weight_differences_shrink_at_the_integrator_order(eq18_runs):
    """Differences between weights (and null-space terms) are integration error:
    they shrink ~16x with RK4 when the step halves. The 1 ms runs are the Eq. 18
    fixture's (its first 2 s), so only the 2 ms run compiles here; measured
    16.1x and 16.2x for the two gain pairs (about 8e-6 px and 4e-7 px at 2 ms)."""
    gains, fine = eq18_runs
    pair = ("M^-2", "D")
    coarse = _batch(_ideal(2e-3, duration=2.0), _eq18_params(pair), _eq18_scenario())
    T = coarse.trace.t.shape[1]  # the same sample times t = 0.02 .. 2 s
    np.testing.assert_allclose(np.asarray(coarse.trace.t[0]), np.asarray(fine.trace.t[0, :T]),
                               rtol=0, atol=1e-9)
    e_fine, e_coarse = np.asarray(fine.trace.e)[:, :T], np.asarray(coarse.trace.e)
    for g, (kp, _) in enumerate(gains):
        i, j = (g * len(WEIGHTS) + WEIGHTS.index(nm) for nm in pair)
        diffs = (np.abs(e_coarse[2 * g] - e_coarse[2 * g + 1]).max(), np.abs(e_fine[i] - e_fine[j]).max())
        ratio = diffs[0] / diffs[1]
        assert 10.0 < ratio < 24.0, f"K_P={kp}: difference shrank {ratio:.1f}x ({diffs})"


def test_vmapped_batch_equals_single_rollouts():
    # semi-implicit Euler: batching is what is tested, not the integrator (its
    # programs compile in about half of RK4's time)
    settings = sim.SimSettings(duration=2.0, integrator="semi_implicit_euler", manipulability=None,
                               record_every=50)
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
    # Reverse mode through the scan, the law and the metrics is what is tested,
    # not the integrator: semi-implicit Euler, whose adjoint compiles in ~60 % of
    # RK4's time. The central differences use the values of the same compiled
    # value_and_grad (one compilation, not a second one for the loss alone).
    settings = sim.SimSettings(duration=0.3, integrator="semi_implicit_euler", manipulability=None,
                               record_every=50)
    scenario = sim.initial_scenario(ROBOT, CAMERA, tr.circle(1.0), HOME, offset_px=OFFSET)
    base = ctl.make_controller("M^-1", n=3, k_Dr=K_DR)

    def loss(log_kp, log_kdr):
        p = base.replace(K_P=jnp.exp(log_kp) * jnp.ones(2), k_Dr=jnp.exp(log_kdr))
        out = sim.rollout(ROBOT, ROBOT, CAMERA, p, scenario, settings)
        return out.totals.err_sum / out.totals.count + 1e-3 * jnp.sum(out.totals.tau_sq_sum) / out.totals.count

    x = (jnp.log(0.5), jnp.log(K_DR))
    value_and_grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    f = lambda *y: value_and_grad(*y)[0]
    _, g = value_and_grad(*x)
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
    # checkpointing is a strategy, not an integer
    with pytest.raises(ValueError, match=r"checkpoint = 1: use Checkpoint.none\(\)"):
        sim.SimSettings(checkpoint=1).validate()
    with pytest.raises(ValueError, match=r"Checkpoint.nested\(1\): levels must be 2, 3 or 4"):
        sim.SimSettings(checkpoint=sim.Checkpoint.nested(1)).validate()
    for ck in (sim.Checkpoint.none(), sim.Checkpoint.per_step(), sim.Checkpoint.nested(3)):
        assert sim.SimSettings(checkpoint=ck).validate().checkpoint == ck


def _tiny_member(mass_scale=1.0):
    scenario = sim.initial_scenario(ROBOT, CAMERA, tr.circle(1.0), HOME)
    params = ctl.make_controller("DM^-2", n=3, k_Dr=K_DR)
    plant = ROBOT.replace(mass=ROBOT.mass * mass_scale)
    settings = sim.SimSettings(duration=0.02, integrator="semi_implicit_euler", manipulability=None,
                               record_every=10)
    return plant, params, scenario, settings


def test_compiled_rollout_refuses_an_exact_model_flag_with_another_plant():
    plant, params, scenario, settings = _tiny_member(mass_scale=1.1)
    exact = dataclasses.replace(settings, exact_model=True)
    with pytest.raises(ValueError, match="exact_model = True, but the plant differs"):
        sim.compiled_rollout(plant, CAMERA, params, scenario, exact, model=ROBOT)
    # the comparison it rests on: equal robots, a batch of them, and one number changed
    from jdvs.robot import same_parameters
    batch_of_two = jax.tree.map(lambda x: jnp.stack([x, x]), ROBOT)
    assert same_parameters(ROBOT, ROBOT) and same_parameters(batch_of_two, ROBOT)
    assert not same_parameters(plant, ROBOT)
    assert not same_parameters(ROBOT.replace(tool=ROBOT.tool.at[0, 3].add(1e-12)), ROBOT)


def _name_stacks(jaxpr) -> set:
    """The name scopes of every equation of a jaxpr, sub-jaxprs (scan, cond) included."""
    names = set()
    for eqn in jaxpr.eqns:
        names.add(str(eqn.source_info.name_stack).split("/")[0])
        for value in eqn.params.values():
            for sub in value if isinstance(value, (list, tuple)) else [value]:
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    names |= _name_stacks(inner)
    return names


def test_the_loop_stages_are_named_in_the_traced_program():
    """A profile reads by stage: each stage's operations carry its scope name."""
    plant, params, scenario, settings = _tiny_member()
    for control in ("sampled", "continuous"):
        st = dataclasses.replace(settings, control=control)
        jaxpr = jax.make_jaxpr(lambda *a: sim.rollout(*a, st))(plant, ROBOT, CAMERA, params, scenario)
        stages = {"sense", "dfc_memory", "law", "plant", "guard", "record"}
        stages |= {"estimate", "hold"} if control == "sampled" else set()
        assert stages <= _name_stacks(jaxpr.jaxpr), (control, stages - _name_stacks(jaxpr.jaxpr))
