"""Each non-ideality does exactly what it says, and a diverging member never
touches the others."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jdvs import camera as cam
from jdvs import law as ctl
from jdvs import dynamics as dyn
from jdvs import image_jacobian as ij
from jdvs import integrators
from jdvs import metrics as met
from jdvs import realism as rl
from jdvs import robots, sim
from jdvs import trajectories as tr

ROBOT = robots.paper_3r()
CAMERA = cam.Camera()
HOME = jnp.asarray([-0.5, 2.0, 1.0])
SCENARIO = sim.initial_scenario(ROBOT, CAMERA, tr.circle(1.0), HOME)
PARAMS = ctl.make_controller("M^-1", n=3, k_Dr=1.0)


def _sampled(duration=0.5, **kw):
    # semi-implicit Euler: no test here is about the integrator (the non-idealities
    # act on the image and the torque), and its rollouts compile in about half of
    # RK4's time
    return sim.SimSettings(**dict(dict(duration=duration, manipulability=None, record_every=1,
                                       integrator="semi_implicit_euler"), **kw))


def test_latency_is_exactly_n_frames():
    for latency in (0, 1, 3):
        st = _sampled(camera_latency=latency, camera_every=5)
        out = sim.compiled_rollout(ROBOT, CAMERA, PARAMS, SCENARIO, st)
        s_true, s_meas = np.asarray(out.trace.s), np.asarray(out.trace.s_meas)
        # during step k (t = k dt) the newest frame is j = k // 5, exposed at 5 j dt;
        # the controller uses frame j - latency, exposed at step 5 (j - latency),
        # whose true image is trace.s at index 5 (j - latency) - 1 (trace.s is after each step)
        checked = 0
        for k in range(len(s_meas)):
            exp_step = 5 * (k // 5 - latency)
            if exp_step >= 1:
                np.testing.assert_array_equal(s_meas[k], s_true[exp_step - 1])
                checked += 1
        assert checked > 50
        # and not the frame before or after
        k = 200
        other = 5 * (k // 5 - latency - 1) - 1
        assert np.abs(s_meas[k] - s_true[other]).max() > 1e-3


@pytest.mark.parametrize("style", ["hard", "smooth"])
def test_torque_never_exceeds_its_limit(style):
    tau_max = jnp.asarray([3.0, 2.0, 1.0])  # below gravity at joint 1: the limit binds
    realism = rl.Realism.ideal(3).replace(tau_max=tau_max)
    out = sim.compiled_rollout(ROBOT, CAMERA, PARAMS, SCENARIO, _sampled(saturation=style), realism=realism)
    tau = np.abs(np.asarray(out.trace.tau))
    assert np.all(tau <= np.asarray(tau_max) + 1e-12)
    assert tau[:, 0].max() > 0.95 * 3.0  # it did bind


def test_smooth_saturation_is_exact_below_its_knee_and_twice_differentiable_at_it():
    """Against the law's torque: unchanged up to 0.8 tau_max, bounded by tau_max,
    odd and increasing; at the knee the first derivative tends to 1 and the
    second to 0 from above (autodiff against the closed form 1 - tanh(u)^2)."""
    L = jnp.asarray([20.0, 12.0, 4.0, jnp.inf])
    sat = lambda tau: rl.saturate(tau, L, "smooth")
    k = rl.SMOOTH_SATURATION_KNEE
    below = jnp.asarray([-0.8, -0.3, 0.0, 0.79999]) * jnp.asarray([20.0, 12.0, 4.0, 1.0])
    np.testing.assert_array_equal(sat(below), below)  # bit for bit
    big = jnp.asarray([1e3, -1e3, 5.0, 1e6])
    out = np.asarray(sat(big))
    np.testing.assert_allclose(np.abs(out[:2]), [20.0, 12.0], rtol=1e-12)
    assert 0.99 * 4.0 < out[2] < 4.0 and out[3] == 1e6  # 1.25 tau_max; no limit: the identity
    x = jnp.linspace(-3.0, 3.0, 601)[:, None] * L[None, :3]
    y = jax.vmap(lambda t: rl.saturate(t, L[:3], "smooth"))(x)
    np.testing.assert_array_equal(y, -jax.vmap(lambda t: rl.saturate(t, L[:3], "smooth"))(-x))
    assert np.all(np.diff(np.asarray(y), axis=0) > 0) and np.all(np.abs(np.asarray(y)) < np.asarray(L[:3]))
    one = lambda t: rl.saturate(t, jnp.asarray(4.0), "smooth")
    d1, d2 = jax.grad(one), jax.grad(jax.grad(one))
    span = (1.0 - k) * 4.0
    for delta in (1e-3, 1e-2, 1e-1):
        u = delta / span
        assert float(d1(k * 4.0 + delta)) == pytest.approx(1.0 - np.tanh(u) ** 2, rel=1e-12)
        assert abs(float(d1(k * 4.0 + delta)) - 1.0) <= 1.01 * u ** 2
        assert abs(float(d2(k * 4.0 + delta))) <= 2.01 * u / span
        assert float(d1(k * 4.0 - delta)) == 1.0 and float(d2(k * 4.0 - delta)) == 0.0


def test_friction_dissipates():
    realism = rl.Realism.ideal(3).replace(friction_viscous=jnp.asarray([0.02, 0.02, 0.01]),
                                          friction_coulomb=jnp.asarray([0.05, 0.05, 0.02]))
    qd = jax.random.normal(jax.random.PRNGKey(1), (1000, 3))
    power = -jnp.sum(jax.vmap(lambda v: rl.friction_torque(realism, v))(qd) * qd, axis=1)
    assert float(power.max()) <= 0.0
    # a passive arm with friction (no gravity) loses energy monotonically
    robot = ROBOT.replace(gravity=jnp.zeros(3))
    acc = lambda t, q, v: dyn.forward_dynamics(robot, q, v, -rl.friction_torque(realism, v))
    q, v = HOME, jnp.asarray([2.0, -1.0, 3.0])
    @jax.jit
    def step(q, v):  # one RK4 step and the kinetic energy after it, in one program
        q, v = integrators.rk4(acc, 0.0, q, v, 1e-3)
        return q, v, dyn.kinetic_energy(robot, q, v)

    energies = []
    for _ in range(300):
        q, v, T = step(q, v)
        energies.append(float(T))
    assert np.all(np.diff(energies) < 0)
    assert energies[-1] < 0.9 * energies[0]


def test_pixel_noise_has_the_configured_mean_and_spread():
    std = 0.7
    realism = rl.Realism.ideal(3).replace(pixel_noise_std=jnp.asarray(std))
    st = _sampled(duration=4.0, camera_latency=0)
    out = sim.compiled_rollout(ROBOT, CAMERA, PARAMS, SCENARIO, st, realism=realism)
    s_true, s_meas = np.asarray(out.trace.s), np.asarray(out.trace.s_meas)
    idx = np.arange(5, len(s_meas), 5)  # first step of each frame: that frame is in use
    noise = (s_meas[idx] - s_true[idx - 1]).ravel()
    n = noise.size
    assert abs(noise.mean()) < 4 * std / np.sqrt(n)
    assert abs(noise.std() / std - 1.0) < 4 / np.sqrt(2 * n)
    # a different key gives a different draw
    out2 = sim.compiled_rollout(ROBOT, CAMERA, PARAMS, SCENARIO, st,
                        realism=realism.replace(key=jax.random.PRNGKey(7)))
    assert np.abs(np.asarray(out2.trace.s_meas) - s_meas).max() > 0.1


@pytest.mark.parametrize("style", ["hard", "smooth"])
def test_quantised_pixels_are_integers(style):
    realism = rl.Realism.ideal(3).replace(pixel_noise_std=jnp.asarray(0.3))
    out = sim.compiled_rollout(ROBOT, CAMERA, PARAMS, SCENARIO, _sampled(quantize=style, duration=0.2),
                       realism=realism)
    s = np.asarray(out.trace.s_meas)
    np.testing.assert_array_equal(s, np.round(s))
    assert np.abs(np.asarray(out.trace.s) - np.round(np.asarray(out.trace.s))).max() > 0.1


def test_straight_through_quantisation_keeps_the_gradient():
    g = jax.grad(lambda x: jnp.sum(rl.quantize_pixels(x, "smooth") ** 2))(jnp.asarray([1.3, 2.6]))
    np.testing.assert_allclose(g, 2 * np.asarray([1.0, 3.0]))
    assert float(jnp.sum(jax.grad(lambda x: jnp.sum(rl.quantize_pixels(x, "hard")))(jnp.ones(2)))) == 0


def test_mismatch_changes_the_plant_but_not_the_controller_model():
    plant = rl.perturbed_robot(ROBOT, jax.random.PRNGKey(3), mass_rel=0.2, com_abs=0.01,
                               inertia_rel=0.2, armature_rel=0.2)
    assert np.abs(np.asarray(plant.mass - ROBOT.mass)).max() > 1e-3
    assert np.abs(np.asarray(plant.armature - ROBOT.armature)).max() > 1e-3
    st = _sampled(duration=0.01, camera_latency=0, camera_every=1, image_velocity="true")
    out = sim.compiled_rollout(plant, CAMERA, PARAMS, SCENARIO, st, model=ROBOT)

    @jax.jit  # one program for both models (their numbers differ, not their structure)
    def torque_with(model):
        """The law at t = 0 from the true image, evaluated with ``model``."""
        s, sd, sdd = tr.desired(SCENARIO.path, jnp.asarray(0.0))
        s_img = ij.image_features(plant, CAMERA, SCENARIO.q0, SCENARIO.targets).s
        L = ij.image_jacobian(plant, CAMERA, SCENARIO.q0, SCENARIO.targets)
        inp = ctl.ControlInput(q=SCENARIO.q0, qd=SCENARIO.qd0, e=s - s_img,
                               e_dot=sd - L @ SCENARIO.qd0, sdd_desired=sdd,
                               qd_delayed=jnp.zeros(3), dfc_available=jnp.asarray(False))
        return ctl.direct_visual_torque(model, CAMERA, PARAMS, inp, SCENARIO.targets,
                                        manipulability_jacobian=None).tau
    tau0 = np.asarray(out.trace.tau[0])
    np.testing.assert_allclose(tau0, np.asarray(torque_with(ROBOT)), rtol=1e-9, atol=1e-9)
    assert np.abs(tau0 - np.asarray(torque_with(plant))).max() > 1e-3
    # and the plant, not the model, is what moves
    acc = lambda t, q, v: dyn.forward_dynamics(plant, q, v, jnp.asarray(tau0))
    q1, _ = integrators.INTEGRATORS[st.integrator](acc, 0.0, SCENARIO.q0, SCENARIO.qd0, st.dt)
    np.testing.assert_allclose(np.asarray(out.trace.q[0]), np.asarray(q1), rtol=1e-12, atol=1e-14)


def test_depth_error_divides_only_the_translational_columns():
    """With depth_scale c the controller's L_s uses Z_hat = c Z: its translational
    columns (1/Z) shrink by c, its rotational ones (depth-free) stay."""
    feats = ij.image_features(ROBOT, CAMERA, HOME, SCENARIO.targets)
    uv = feats.s.reshape(-1, 2)
    Ls = cam.interaction_matrix(CAMERA, uv, feats.Z)
    Ls2 = cam.interaction_matrix(CAMERA, uv, 2.0 * feats.Z)
    np.testing.assert_allclose(Ls2[:, :3], Ls[:, :3] / 2.0, rtol=1e-14)
    np.testing.assert_allclose(Ls2[:, 3:], Ls[:, 3:], rtol=1e-14)
    J = dyn.jacobian(ROBOT, HOME, frame="camera")
    np.testing.assert_allclose(ij.image_jacobian(ROBOT, CAMERA, HOME, SCENARIO.targets, 2.0),
                               Ls2 @ J, rtol=1e-12)


def test_failing_members_freeze_and_leave_the_others_untouched():
    """Member 1 diverges (absurd gains), member 3 leaves a joint-2 window
    around its start (joint_limit): each is frozen from its first failure on,
    its error taken up to then, and members 0 and 2 are bit for bit as in a
    batch without them."""
    st = _sampled(duration=1.0, record_every=10)
    good = [ctl.make_controller("M^-1", n=3, k_Dr=1.0), ctl.make_controller("D", n=3, k_Dr=1.0)]
    absurd = ctl.make_controller("M^-2", n=3, k_Dr=1.0, K_P=1e9, K_D=1e5)
    window = np.asarray([[-10.0, 10.0], [HOME[1] - 0.02, HOME[1] + 0.02], [-10.0, 10.0]])
    limited = sim.initial_scenario(ROBOT, CAMERA, tr.circle(1.0), HOME, joint_limits=window)
    scen = jax.tree.map(lambda *x: jnp.stack(x), *([SCENARIO] * 3 + [limited]))

    def rollout(p, s):
        out = sim.rollout(ROBOT, ROBOT, CAMERA, p, s, st)
        return met.compute_metrics(out, s.path.period, 1), out.trace

    run = jax.jit(jax.vmap(rollout))
    # the reference batch swaps the failing members for benign ones (same shape:
    # the same compiled program), so members 0 and 2 see everything but the failures
    with_bad, trace = run(ctl.stack_controllers([good[0], absurd, good[1], good[0]]), scen)
    without, twin_trace = run(ctl.stack_controllers([good[0], good[0], good[1], good[0]]),
                     jax.tree.map(lambda *x: jnp.stack(x), *([SCENARIO] * 4)))
    assert met.status_name(with_bad.status[1]) == "diverged"
    assert np.isfinite(float(with_bad.failure_time[1]))
    assert met.status_name(with_bad.status[3]) == "joint_limit"
    t_fail = float(with_bad.failure_time[3])
    q, t = np.asarray(trace.q[3]), np.asarray(trace.t[3])
    assert 0.0 < t_fail < 1.0 and np.all(np.abs(q[:, 1] - HOME[1]) <= 0.02 + 1e-12)  # never beyond
    frozen = t >= t_fail + 10 * st.dt
    assert frozen.sum() > 5 and np.all(q[frozen] == q[frozen][0])  # frozen at its last good state
    assert np.all(np.asarray(trace.tau[3])[frozen] == 0.0)
    # up to the failure it is its unlimited twin (member 3 of the reference batch)
    assert float(with_bad.max_px_error[3]) <= float(without.max_px_error[3]) + 1e-12
    # freeze_on = "divergence" (tuning): the limited member goes on, flagged, with its
    # twin's whole run; the diverged one still freezes
    go_on = dataclasses.replace(st, freeze_on="divergence")
    m2, trace2 = jax.jit(jax.vmap(lambda p, s: (lambda out: (met.compute_metrics(
        out, s.path.period, 1), out.trace))(sim.rollout(ROBOT, ROBOT, CAMERA, p, s, go_on))))(
        ctl.stack_controllers([good[0], absurd, good[1], good[0]]), scen)
    assert [met.status_name(s) for s in np.asarray(m2.status)] == ["ok", "diverged", "ok", "joint_limit"]
    assert float(m2.failure_time[3]) == t_fail
    np.testing.assert_array_equal(np.asarray(trace2.q[3]), np.asarray(twin_trace.q[3]))
    assert float(m2.mean_px_error[3]) == float(without.mean_px_error[3])
    live = np.asarray(twin_trace.t[3]) < t_fail - 10 * st.dt
    np.testing.assert_array_equal(q[live], np.asarray(twin_trace.q[3])[live])
    with_bad = jax.tree.map(lambda x: x[:3], with_bad)
    without = jax.tree.map(lambda x: x[:3], without)
    for field in ("mean_px_error", "rms_px_error", "max_px_error", "rms_torque", "peak_torque",
                  "periodicity_residual"):
        a, b = np.asarray(getattr(with_bad, field)), np.asarray(getattr(without, field))
        np.testing.assert_allclose(a[[0, 2]], b[[0, 2]], rtol=1e-12, err_msg=field)
        if field != "periodicity_residual":  # NaN here: the 1 s run is shorter than a period
            assert np.all(np.isfinite(a[[0, 2]]))
    assert np.isfinite(float(with_bad.mean_px_error[1]))  # its metrics up to the divergence
    assert float(with_bad.periodicity_residual[1]) == np.inf  # frozen is not periodic
    assert [met.status_name(s) for s in np.asarray(without.status)] == ["ok", "ok", "ok"]
