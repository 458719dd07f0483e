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


def _error_ode(K_P, K_D, e0, t):
    """Independent solution of e'' + K_D e' + K_P e = 0, e(0) = e0, e'(0) = 0 (matrix exponential)."""
    A = np.array([[0.0, 1.0], [-K_P, -K_D]])
    return np.array([(scipy.linalg.expm(A * tt) @ [1.0, 0.0])[0] for tt in t])[:, None] * np.asarray(e0)


IDEAL = "configs/ideal.toml"
# the ideal config's own gains (the paper's) and a fast pair
EQ18_GAINS = [(0.1, 0.5), (100.0, 20.0)]


def _ideal_sweep(kp, kd, dt, duration, controllers=WEIGHTS):
    """configs/ideal.toml (the Eq. 18 loop: continuous law, perfect model, an image
    every step) on the circle at 1 rad/s with gains (K_P, K_D): one member per weight.
    The gains are data: every gain pair runs the same compiled program."""
    c = cfgmod.replace(cfgmod.load(IDEAL), "camera", rate_hz=1.0 / dt)  # an image every step
    c = cfgmod.replace(c, "run", dt=dt, duration=duration, omegas=[1.0],
                       trajectories=["circle"], controllers=list(controllers),
                       control_rate_hz=1.0 / dt)
    c = cfgmod.replace(c, "controller", K_P=kp, K_D=kd)
    return c, sweep.run(sweep.build(c), progress=False, periods_for_residual=1)


@pytest.fixture(scope="module")
def eq18_runs():
    # 6 s: 1.5 decay times of the slow gain pair's error (e'' + 0.5 e' + 0.1 e = 0, roots
    # -0.25 +- 0.19i), and far into the fast pair's transient
    runs = [_ideal_sweep(kp, kd, 1e-3, 6.0) for kp, kd in EQ18_GAINS]
    assert [r.compilations for _, r in runs] == [1, 0]  # one program for both gain pairs
    return runs


def test_eq18_error_dynamics_in_the_ideal_loop(eq18_runs):
    for (kp, kd), (c, res) in zip(EQ18_GAINS, eq18_runs):
        e, t = res.trace.e, res.trace.t[0]
        assert not res.metrics.failure_time[np.isfinite(res.metrics.failure_time)].size
        expect = _error_ode(kp, kd, -np.asarray(c.start.offset_px), t)
        for i, name in enumerate(WEIGHTS):  # measured: <= 8e-10 of the 20 px offset
            dev = np.abs(e[i] - expect).max() / 20.0
            assert dev <= 1e-6, f"{name} K_P={kp}: departs from Eq. 18 by {dev:.1e} of the peak"


def test_ideal_config_is_the_eq18_loop(eq18_runs):
    """At the config's own gains the error follows the closed form to 1e-6 of
    the offset (measured <= 5e-10 over the 6 s; over 2 s, a 0.1 % depth error
    in the controller's model already departs by 9e-3 and a sampled law by
    9e-2), and the table's mean image error is the closed form's."""
    c, res = eq18_runs[0]
    assert (c.controller.K_P, c.controller.K_D) == ((0.1,), (0.5,))  # the file's own gains
    kp, kd = c.controller.K_P[0], c.controller.K_D[0]
    e0 = -np.asarray(c.start.offset_px)
    expect = _error_ode(kp, kd, e0, res.trace.t[0])
    peak = np.abs(e0).max()
    for i, member in enumerate(res.members):
        assert np.abs(res.trace.e[i] - expect).max() <= 1e-6 * peak, member
    # the tables' mean image error is the mean of |e(t_k)| over the plant steps
    # t_k = k dt, k = 1..steps: here the closed form times |e0| (one point)
    steps = int(round(c.run.duration / c.run.dt))
    x = _error_ode(kp, kd, [1.0], np.arange(1, steps + 1) * c.run.dt)[:, 0]
    analytic = np.mean(np.abs(x)) * np.linalg.norm(e0)
    rows = sweep.aggregate(sweep.member_rows(res))
    assert [r["status"] for r in rows] == ["ok"] * len(res.members)
    for r in rows:
        assert abs(r["mean_px_error"] - analytic) <= 1e-6 * peak, r["controller"]
        assert r["failure_time"] is None  # never failed


def test_image_error_is_the_same_for_every_weight(eq18_runs):
    for _, res in eq18_runs:
        e = res.trace.e
        for i in range(1, len(WEIGHTS)):
            assert np.abs(e[i] - e[0]).max() <= 1e-3
    # but the joint motions do differ
    q = eq18_runs[0][1].trace.q
    assert np.abs(q[0] - q[WEIGHTS.index("I")]).max() > 1e-2


def test_weight_differences_shrink_at_the_integrator_order(eq18_runs):
    """Differences between weights (and null-space terms) are integration error:
    they shrink ~16x with RK4 when the step halves. The 1 ms runs are the Eq. 18
    fixture's (their first 2 s), so only the 2 ms runs compile here (one program
    for both gain pairs)."""
    pair = ("M^-2", "D")
    for (kp, kd), (_, fine) in zip(EQ18_GAINS, eq18_runs):
        _, coarse = _ideal_sweep(kp, kd, 2e-3, 2.0, controllers=pair)
        T = coarse.trace.t.shape[1]  # the same sample times t = 0.02 .. 2 s
        np.testing.assert_allclose(coarse.trace.t[0], fine.trace.t[0, :T], rtol=0, atol=1e-9)
        i, j = (WEIGHTS.index(nm) for nm in pair)
        diffs = (np.abs(coarse.trace.e[0] - coarse.trace.e[1]).max(),
                 np.abs(fine.trace.e[i, :T] - fine.trace.e[j, :T]).max())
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


def _hand_made_rollout(err, tau, **totals):
    """A Rollout whose totals are the running sums of the per-step image errors
    ``err`` (k,) px and torques ``tau`` (k, n) N m, as the loop accumulates them
    (``totals`` overrides), over a 4 s trace of q periodic with period 2 s."""
    from jdvs.loop_types import Rollout, Totals, Trace

    err, tau = np.asarray(err, float), np.asarray(tau, float)
    t = np.linspace(0.01, 4.0, 400)
    q = np.stack([np.sin(np.pi * t), np.cos(np.pi * t)], axis=1)
    zeros = np.zeros((len(t), 2))
    trace = Trace(t=t, q=q, qd=zeros, tau=zeros, s=zeros, s_meas=zeros, s_d=zeros, e=zeros,
                  w=np.zeros(len(t)), singular=np.zeros(len(t), bool),
                  out_of_view=np.zeros(len(t), bool), failure=np.zeros(len(t), int))
    sums = dict(count=float(len(err)), err_sum=err.sum(), err_sq_sum=(err ** 2).sum(),
                err_max=err.max(initial=0.0), tau_sq_sum=(tau ** 2).sum(axis=0),
                tau_abs_max=np.abs(tau).max(axis=0, initial=0.0), singular=False, failure=0,
                failure_time=np.inf, frozen=False)
    return Rollout(trace=trace, totals=Totals(**jax.tree.map(jnp.asarray, {**sums, **totals})))


def test_metrics_are_the_means_over_the_counted_steps():
    """The tables' image errors and torques from a hand-made run of 5 counted
    steps: the mean, RMS and maximum over those steps (numpy's); a member with
    no counted step (it failed before the window opened) has NaN, not 0."""
    from jdvs import metrics as met

    err = [3.0, 1.0, 4.0, 1.5, 5.0]
    tau = [[1.0, -2.0], [0.5, 3.0], [-4.0, 1.0], [2.0, 0.0], [1.5, -1.0]]
    m = met.compute_metrics(_hand_made_rollout(err, tau), 2.0, 1)
    got = {k: np.asarray(v) for k, v in m._asdict().items()}
    tau = np.asarray(tau)
    np.testing.assert_allclose(got["mean_px_error"], np.mean(err), rtol=1e-15)
    np.testing.assert_allclose(got["rms_px_error"], np.sqrt(np.mean(np.square(err))), rtol=1e-15)
    np.testing.assert_allclose(got["max_px_error"], np.max(err), rtol=0)
    np.testing.assert_allclose(got["rms_torque"], np.sqrt(np.mean(tau ** 2, axis=0)), rtol=1e-15)
    np.testing.assert_allclose(got["peak_torque"], np.abs(tau).max(axis=0), rtol=0)
    assert int(got["status"]) == 0 and np.isinf(got["failure_time"])
    assert float(got["periodicity_residual"]) < 1e-3  # periodic: interpolation error only
    none = met.compute_metrics(_hand_made_rollout([], np.zeros((0, 2)), failure=2, failure_time=0.1,
                                                  frozen=True), 2.0, 1)
    for name in ("mean_px_error", "rms_px_error", "max_px_error", "rms_torque", "peak_torque"):
        assert np.all(np.isnan(np.asarray(getattr(none, name)))), name
    assert met.status_name(none.status) == "joint_limit" and float(none.failure_time) == 0.1
    assert np.isinf(float(none.periodicity_residual))  # frozen: reported as inf


def _paper_batch(**realism):
    """A short paper.toml sweep (2 controllers x 2 paths), optionally with [realism]
    changes. Semi-implicit Euler: what the tests on it check (when the law sees
    the path, the exact-model flag) does not depend on the integrator, and its
    programs compile in about half of RK4's time."""
    c = cfgmod.replace(cfgmod.load("configs/paper_no_dfc.toml"), "run", duration=0.3,
                       integrator="semi_implicit_euler", controllers=["M^-1", "previous"],
                       omegas=[2.0])
    if realism:
        c = cfgmod.replace(c, "realism", **realism)
    return sweep.build(c)


@functools.partial(jax.jit, static_argnames="settings")
def _rollouts(plant, model, camera, params, scenario, realism, settings):
    run = lambda p, a, s, r: sim.rollout(p, model, camera, a, s, settings, r)
    return jax.vmap(run)(plant, params, scenario, realism)


def _run_batch(batch, settings):
    """One compilation per settings (and shapes), shared by batches with other values."""
    return _rollouts(batch.plant, batch.model, batch.camera, batch.params, batch.scenario,
                     batch.realism, settings)


def _probe_law(probe):
    """The paper's law, with w replaced by ``probe(inp)``: what the law was given."""
    def law(robot, camera, params, inp, targets, **kw):
        return ctl.direct_visual_torque(robot, camera, params, inp, targets, **kw)._replace(w=probe(inp))
    return law


@pytest.mark.parametrize("error_timing", ["image", "control"])
def test_law_sees_the_path_at_its_own_times(error_timing):
    # the loop evaluates s_d once per step and once per frame and carries both;
    # what the law receives must be s_d'' at the update time and s_d at the
    # exposure time of the frame in use (or at the update time, "control"),
    # checked against direct evaluations of the path (rounded square member)
    batch = _paper_batch()
    i = next(k for k, m in enumerate(batch.members) if m.trajectory == "rounded_square")
    path = jax.tree.map(lambda x: x[i], batch.scenario.path)
    st = dataclasses.replace(batch.settings, error_timing=error_timing)
    dt, ce, lat = st.dt, st.camera_every, st.camera_latency
    # sample j holds the last step of its block: k = (j + 1) record_every - 1, at t = k dt
    k = np.arange(1, st.steps // st.record_every + 1) * st.record_every - 1
    t_law = k * dt
    t_seen = (k // ce - lat) * ce * dt if error_timing == "image" else t_law
    desired = jax.vmap(lambda x: jnp.stack(tr.desired(path, x)))
    # one probe (one compilation): s_d'' (u of point 1) + e (v of point 1), whose
    # expected value is s_d''(t_law) + s_d(t_seen) - s_seen, s_seen the trace's s_meas
    out = _run_batch(batch, dataclasses.replace(
        st, law=_probe_law(lambda inp: inp.sdd_desired[0] + inp.e[1])))
    expected = desired(t_law)[:, 2, 0] + desired(t_seen)[:, 0, 1] - np.asarray(out.trace.s_meas[i, :, 1])
    np.testing.assert_allclose(out.trace.w[i], expected, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(out.trace.t[i], (k + 1) * dt, rtol=1e-15)


def test_exact_model_path_equals_the_generic_loop():
    """With the plant equal to the model, the law and the plant share one M and
    C qd + G (formed once, so AD differentiates them once): the rollout and its
    derivative along a direction of (K_P, K_D) (forward mode: the linear map
    that reverse mode transposes) equal the generic loop's, which forms them twice."""
    batch = _paper_batch()
    assert sweep.rollout_settings(batch).exact_model  # no model error drawn: plants are the model
    x, v = jnp.ones(2), jnp.asarray([1.0, -0.5])
    generic_settings = dataclasses.replace(batch.settings, exact_model=False)
    exact_settings = dataclasses.replace(batch.settings, exact_model=True)
    generic, d_generic = _rollouts_and_tangents(batch, generic_settings, x, v)
    exact, d_exact = _rollouts_and_tangents(batch, exact_settings, x, v)
    for a, b in zip(jax.tree.leaves(exact), jax.tree.leaves(generic)):
        np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=1e-12, atol=1e-12)
    assert np.max(np.abs(d_generic.totals.err_sum)) > 0
    for a, b in zip(jax.tree.leaves(d_exact), jax.tree.leaves(d_generic)):
        if jnp.issubdtype(a.dtype, jnp.inexact):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-9)
    # a drawn mass error: the plant differs from the model, so the generic loop runs
    perturbed = _paper_batch(mass_rel=0.01)
    assert not sweep.rollout_settings(perturbed).exact_model
    # and the flag would have changed the physics (the check is not vacuous); the same
    # two programs, with the perturbed plants as data
    a, _ = _rollouts_and_tangents(perturbed, generic_settings, x, v)
    b, _ = _rollouts_and_tangents(perturbed, exact_settings, x, v)
    assert np.max(np.abs(np.asarray(a.trace.q) - np.asarray(b.trace.q))) > 1e-9


@functools.partial(jax.jit, static_argnames="settings")
def _jvp_rollouts(plant, model, camera, params, scenario, realism, settings, x, v):
    """The batch's rollouts at gains (K_P, K_D) scaled by x, and their derivative along v."""
    def run(scale):
        p = params.replace(K_P=params.K_P * scale[0], K_D=params.K_D * scale[1])
        return jax.vmap(lambda pl, a, s, r: sim.rollout(pl, model, camera, a, s, settings, r))(
            plant, p, scenario, realism)
    return jax.jvp(run, (x,), (v,))


def _rollouts_and_tangents(batch, settings, x, v):
    return _jvp_rollouts(batch.plant, batch.model, batch.camera, batch.params, batch.scenario,
                         batch.realism, settings, x, v)


def test_hold_prediction_brings_the_sampled_loop_towards_the_continuous_one():
    """With every other delay removed (a camera frame per plant step, no
    latency, the true image velocity, a perfect model), what separates the
    sampled loop from the continuous one (Eq. 18) is the torque hold, here
    1 ms at the 1 kHz joint rate. Evaluating the law at the hold's predicted midpoint
    (sim.predicted_state) must remove most of that difference in the image
    error, measured against the continuous loop's trace."""
    common = dict(duration=3.0, dt=1e-3, camera_every=1, camera_latency=0, image_velocity="true",
                  manipulability=None, record_every=10)
    params = ctl.make_controller("M^-1", n=3, k_Dr=K_DR)
    scen = sim.initial_scenario(ROBOT, CAMERA, tr.circle(2.0), HOME)
    run = lambda st: jax.jit(lambda p: sim.rollout(ROBOT, ROBOT, CAMERA, p, scen, st))(params)
    ref = np.asarray(run(sim.SimSettings(control="continuous", **common)).trace.e)
    gap = {}
    for predict in (False, True):
        e = np.asarray(run(sim.SimSettings(hold_prediction=predict, **common)).trace.e)
        gap[predict] = float(np.sqrt(np.mean((e - ref) ** 2)))
    assert gap[False] > 1.0  # the hold matters at this speed (px; results/loop_rates.json)
    assert gap[True] < 0.3 * gap[False], gap


def test_a_run_shorter_than_its_longest_delay_reads_what_a_whole_delay_buffer_would():
    """The ring buffer holds only the samples a run pushes when that is fewer than
    its longest delay spans (sim.dfc_buffer_rows): a 1.5 s run at omega 2 and 6 rad/s
    (delays 3.14 s and 1.05 s: the fast member's DFC acts from 1.05 s on) equals
    the first 1.5 s of a 3.2 s run, whose buffer spans the whole 3.14 s."""
    c = cfgmod.replace(cfgmod.load("configs/paper.toml"), "run", duration=1.5,
                       integrator="semi_implicit_euler", controllers=["M^-1"], omegas=[2.0, 6.0],
                       trajectories=["circle"], transient_periods=0.0)
    short = sweep.build(c)
    long_ = sweep.build(cfgmod.replace(c, "run", duration=3.2))
    one = lambda tree: sweep.member(tree, 0)
    caps = [sim.closed_loop(one(b.plant), b.model, b.camera, one(b.params), one(b.scenario),
                            b.settings, one(b.realism))[0].dfc_buffer.capacity for b in (short, long_)]
    assert caps == [sim.dfc_buffer_rows(b.settings) for b in (short, long_)]
    assert caps == [300, 631]  # the 1.5 s run pushes 300 samples; ceil(3.14 s / 5 ms) + 2 rows
    a = _run_batch(short, short.settings).trace
    b = _run_batch(long_, long_.settings).trace
    T = a.t.shape[-1]
    np.testing.assert_array_equal(np.asarray(a.t), np.asarray(b.t)[:, :T])
    np.testing.assert_allclose(np.asarray(a.q), np.asarray(b.q)[:, :T], rtol=0, atol=1e-13)
    # the comparison covers DFC acting: without it the fast member moves otherwise
    off = sweep.build(cfgmod.replace(c, "controller", dfc_gain=0.0))
    q_off = np.asarray(_run_batch(off, short.settings).trace.q)
    assert np.max(np.abs(q_off[1] - np.asarray(a.q)[1])) > 1e-3
