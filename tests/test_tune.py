"""jdvs tune: parameter transforms, Levenberg-Marquardt on problems with known
solutions, the residuals' Jacobian against central differences and against
reverse mode, the failure score, budgets and seeds of every method, the
operating range, Adam's exact resume, tuned.toml."""

import json
import math
import os
import tomllib

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree
import numpy as np
import pytest

from jdvs import config as cfgmod
from jdvs import law as ctl
from jdvs import metrics as met
from jdvs import sim, sweep, tune

# configs/paper_no_dfc.toml made smooth (tanh-knee saturation, no rounding), with every
# non-ideality that has a derivative: noise, latency, finite-difference image
# velocity, depth error, mass mismatch, friction, torque limits; DFC and the
# manipulability term on so that every tunable number acts (fast paths: the
# DFC delay, one period, must be shorter than the run).
with open(os.path.join(os.path.dirname(__file__), "..", "configs", "paper_no_dfc.toml"), "rb") as fh:
    PAPER = tomllib.load(fh)
OVERRIDES = {
    "run": {"duration": 1.0, "integrator": "semi_implicit_euler", "periods_for_residual": 1},
    "controller": {"K_P": 30.0, "K_D": 10.0, "k_Dr": 0.5, "alpha_r": 1e-6, "dfc_gain": 0.5},
    "realism": {"mass_rel": 0.05, "friction_viscous": [1e-4], "saturation": "smooth"},
    "tune": {"controller": "DM^-1", "params": list(cfgmod.TUNABLE), "omega_range": [6.0, 9.0],
             "trajectories": ["circle"], "heldout_omegas": [6.0, 9.0],
             "train_omegas": [7.0, 8.0], "train_seeds": 1, "train_duration": 1.0, "iterations": 4,
             "validate_every": 2, "checkpoint_every": 1, "patience": 10, "learning_rate": 0.02},
}
CONFIG = {k: {**PAPER.get(k, {}), **OVERRIDES.get(k, {})} for k in set(PAPER) | set(OVERRIDES)}
DEVICES = 1


@pytest.fixture(scope="module")
def setup():
    c = cfgmod.from_dict(CONFIG)
    t = c.tune
    cases = [tune.members.Case("circle", w, 0, (0.0, 0.0)) for w in t.train_omegas]
    problem = tune.problem(c, cases, t.train_duration, DEVICES, checkpoint=sim.Checkpoint.none())
    theta0 = tune.from_params(sweep.member(problem.batch.params, 0), t.params)
    return c, problem, theta0


@pytest.mark.parametrize("length", [60, 7])
def test_nested_checkpointed_scan_equals_the_flat_scan(length):
    """Values, stacked outputs and gradients of sim.nested_scan at 1-4 levels
    against lax.scan, on a nonlinear map (60 = 3 * 4 * 5; 7 is prime)."""
    def f(c, _):
        x, k = c
        y = jnp.sin(x) * k + 0.1 * x ** 2
        return (y, k), y

    def run(k, levels):
        (x, _), ys = sim.nested_scan(jax.checkpoint(f), (jnp.asarray(0.3), k), length, levels)
        return x + jnp.sum(ys * jnp.arange(length))

    ref, g_ref = jax.value_and_grad(lambda k: run(k, 1))(0.9)
    (_, _), ys_ref = jax.lax.scan(f, (jnp.asarray(0.3), 0.9), None, length=length)
    for levels in (2, 3, 4):
        val, g = jax.value_and_grad(lambda k: run(k, levels))(0.9)
        assert val == pytest.approx(float(ref), rel=1e-14)
        assert g == pytest.approx(float(g_ref), rel=1e-12)
        ys = sim.nested_scan(f, (jnp.asarray(0.3), 0.9), length, levels)[1]
        np.testing.assert_array_equal(ys, ys_ref)


def test_transforms_round_trip_and_keep_values_valid():
    base = ctl.make_controller("DM^-1", n=3, K_P=[0.3, 40.0], K_D=[2.0, 0.5], k_Dr=0.2)
    names = ("K_P", "K_D", "D", "a", "k_Dr", "alpha_r", "dfc_gain")
    theta = tune.from_params(base, names)
    back = tune.to_params(theta, base)
    np.testing.assert_allclose(back.K_P, base.K_P, rtol=1e-14)
    np.testing.assert_allclose(back.K_D, base.K_D, rtol=1e-14)
    np.testing.assert_allclose(float(back.a), float(base.a), rtol=1e-14)
    # D only up to scale (tau is scale-free in D): geometric mean 1, same ratios
    assert math.isclose(float(np.prod(back.D)), 1.0, rel_tol=1e-12)
    np.testing.assert_allclose(back.D / back.D[1], base.D / base.D[1], rtol=1e-12)
    # terms that start switched off start at the floors instead (log 0 does not exist)
    assert math.isclose(float(back.alpha_r), tune.FLOORS["alpha_r"], rel_tol=1e-12)
    assert math.isclose(float(back.dfc_gain), tune.FLOORS["dfc_gain"], rel_tol=1e-12)
    # any unconstrained point gives valid numbers
    wild = {k: jnp.full(np.shape(v), 10.0) for k, v in theta.items()}
    p = tune.to_params(wild, base)
    assert np.all(np.asarray(p.K_P) > 0) and -1.0 < float(p.a) < 3.0 and np.all(np.asarray(p.D) > 0)
    assert math.isclose(float(tune.to_params({"a": jnp.asarray(-40.0)}, base).a), -1.0, abs_tol=1e-12)


def test_residual_jacobian_equals_central_differences_and_reverse_mode(setup):
    """dR/dx (forward mode, box coordinates) against central differences of R
    along each coordinate, and 2 J^T R against the reverse-mode gradient of
    the loss in theta, carried to x by the chain rule of theta_from_unit."""
    c, problem, theta0 = setup
    x0 = tune.params.flat(tune.unit_from_theta(theta0))
    x0 = np.clip(x0, 0.05, 0.95)  # inside the box: both differences stay inside
    layout = tune.layout_of(theta0)
    template = {k: np.asarray(v) for k, v in theta0.items()}
    theta_of = lambda x: tune.params.theta_at(template, x)
    R, J, _ = tune.residuals_and_jacobian(problem, x0, layout, c.tune, DEVICES, 1)
    h = 1e-5
    fn = tune.objective.jacobian_fn(tune.objective.runner.rollout_settings(problem.batch), 1, c.tune,
                                    DEVICES, layout)
    np.testing.assert_allclose(tune.objective.residuals_at(problem, theta_of(x0), c.tune, DEVICES, 1),
                               R, rtol=1e-12, atol=1e-12 * np.max(np.abs(R)))
    worst = 0.0
    for j in range(x0.size):
        e = np.zeros(x0.size)
        e[j] = h
        # the differences from the forward program alone (a rollout, not a Jacobian, each)
        up = tune.objective.residuals_at(problem, theta_of(x0 + e), c.tune, DEVICES, 1)
        dn = tune.objective.residuals_at(problem, theta_of(x0 - e), c.tune, DEVICES, 1)
        fd = (up - dn) / (2 * h)
        worst = max(worst, np.max(np.abs(fd - J[:, j])) / max(np.max(np.abs(J[:, j])), 1e-12))
    assert worst < 1e-5
    assert fn is tune.objective.jacobian_fn(tune.objective.runner.rollout_settings(problem.batch), 1,
                                            c.tune, DEVICES, layout)  # one program, cached
    # truncated sensitivities: the same residuals; the samples before the first cut keep
    # their exact derivatives, later ones lose the dependence through older dynamics
    window = cfgmod.replace(c, "tune", sensitivity_window=0.3).tune
    R_w, J_w, _ = tune.residuals_and_jacobian(problem, x0, layout, window, DEVICES, 1, exact=False)
    # (another program: equal up to its rounding, as the forward program's R above)
    np.testing.assert_allclose(R_w, R, rtol=1e-12, atol=1e-12 * np.max(np.abs(R)))
    settings = problem.batch.settings
    T = settings.steps // settings.record_every
    k2 = problem.batch.scenario.path.centre.shape[-1]  # 2 k image rows per sample
    per_member = R.size // len(problem.batch.members)
    exact_samples = int(round(0.3 / settings.dt)) // settings.record_every
    for i in range(len(problem.batch.members)):
        rows = slice(i * per_member, i * per_member + T * k2)
        head = slice(i * per_member, i * per_member + exact_samples * k2)
        np.testing.assert_allclose(J_w[head], J[head], rtol=1e-12, atol=1e-12 * np.max(np.abs(J)))
        assert np.max(np.abs(J_w[rows] - J[rows])) > 1e-6 * np.max(np.abs(J[rows]))
    theta = theta_of(x0)
    loss, g, _ = tune.value_and_gradient(problem, theta, c.tune, DEVICES, 1, "reverse")
    assert loss == pytest.approx(float(R @ R), rel=1e-12)
    unravel = ravel_pytree({k: jnp.asarray(v) for k, v in template.items()})[1]
    flat_theta = lambda x: ravel_pytree(tune.theta_from_unit(unravel(x)))[0]
    dtheta_dx = np.asarray(jax.jacfwd(flat_theta)(jnp.asarray(x0)))
    g_x = dtheta_dx.T @ np.asarray(ravel_pytree(g)[0])
    np.testing.assert_allclose(2.0 * J.T @ R, g_x, rtol=1e-8, atol=1e-10 * np.max(np.abs(g_x)))


def test_the_loss_terms_add_up_to_the_loss_and_split_it_where_the_residuals_do(setup):
    """objective.loss_terms_at: the terms sum to the training loss; at the start
    gains the torque term is 0 (the reference torque is theirs) and the horizon
    term equals the bound computed on the host from K_P, K_D, k_Dr and M(q0)."""
    from jdvs import dynamics as dyn

    c, problem, theta0 = setup
    t = c.tune
    terms = tune.objective.loss_terms_at(problem, theta0, t, DEVICES, 1)
    loss, m = tune.evaluate(problem, theta0, t, DEVICES, 1)
    assert sum(terms.values()) == pytest.approx(loss, rel=1e-12)
    assert terms["torque"] == 0.0 and terms["failure"] == 0.0 and terms["tracking"] > 0.0
    p = tune.to_params(theta0, sweep.member(problem.batch.params, 0))
    K_P, K_D = np.asarray(p.K_P, float), np.asarray(p.K_D, float)
    disc = 0.25 * K_D ** 2 - K_P
    gains = np.where(disc > 0, K_P / (0.5 * K_D + np.sqrt(np.abs(disc))), 0.5 * K_D)
    need = math.log(t.horizon_modes / t.train_duration)
    expect = []
    for q0 in np.asarray(problem.batch.scenario.q0):
        lam = np.max(np.linalg.eigvalsh(np.asarray(dyn.mass_matrix(problem.batch.model, jnp.asarray(q0)))))
        rates = np.append(gains, float(p.k_Dr) / lam)
        expect.append(t.horizon_weight * np.sum(np.maximum(need - np.log(rates), 0.0) ** 2))
    assert min(expect) > 0.0  # the bound acts here (k_Dr's mode), so the split is tested
    assert terms["horizon"] == pytest.approx(float(np.mean(expect)), rel=1e-9)


def test_forward_mode_equals_reverse_mode(setup):
    c, problem, theta0 = setup
    fwd = tune.value_and_gradient(problem, theta0, c.tune, DEVICES, 1, "forward")
    rev = tune.value_and_gradient(problem, theta0, c.tune, DEVICES, 1, "reverse")
    assert fwd[0] == pytest.approx(rev[0], rel=1e-12)
    for k in theta0:
        np.testing.assert_allclose(fwd[1][k], rev[1][k], rtol=1e-8, atol=1e-12)


def test_a_failed_member_scores_above_every_ok_member_and_keeps_a_gradient(setup):
    """Member 1 starts at 80 rad/s (beyond divergence_qd): it diverges and
    scores above the largest score an ok member can reach (4 d^2: tracking and
    three margins, each at most d^2); its gradient is finite, and the ok
    member's score is the same as in a batch without the failure."""
    c, problem, theta0 = setup
    b = problem.batch
    bad = problem._replace(batch=b._replace(scenario=b.scenario.replace(
        qd0=b.scenario.qd0.at[1].set(80.0))))
    fn = tune.objective.forward_fn(tune.objective.runner.rollout_settings(b), 1, c.tune, DEVICES, False)
    s_bad, m = tune.objective.call(fn, theta0, tune.objective.args_of(bad))
    s_good, m_good = tune.objective.call(fn, theta0, tune.objective.args_of(problem))
    d = tune.image_diagonal(b.camera)
    assert m.status[1] == met.STATUSES.index("diverged") and m_good.status[0] == 0
    assert s_bad[1] > 4 * d * d > s_good[0]
    assert s_bad[0] == pytest.approx(float(s_good[0]), rel=1e-12)
    _, g, _ = tune.value_and_gradient(bad, theta0, c.tune, DEVICES, 1, "forward")
    assert all(np.all(np.isfinite(g[k])) for k in g)
    # held out, a failed member scores the image diagonal, never its pre-failure error or NaN
    held = tune.heldout_scores(m._replace(mean_px_error=np.asarray([1.0, np.nan])), d)
    np.testing.assert_array_equal(held, [1.0, d])


def test_an_interrupted_run_resumes_exactly(setup, tmp_path):
    c, problem, theta0 = setup
    t = c.tune
    kw = dict(devices=DEVICES, n_periods=1, mode="reverse", progress=False,
              config_echo=cfgmod.to_dict(c))
    full = tune.optimise(problem, problem, theta0, t, checkpoint_path=str(tmp_path / "a.json"), **kw)

    def interrupt(k):
        if k == 1:
            raise KeyboardInterrupt

    path = str(tmp_path / "b.json")
    with pytest.raises(KeyboardInterrupt):
        tune.optimise(problem, problem, theta0, t, checkpoint_path=path, on_iteration=interrupt, **kw)
    resumed = tune.optimise(problem, problem, theta0, t, checkpoint_path=path, resume=True, **kw)
    assert len(full["history"]) == len(resumed["history"]) == t.iterations
    for a, b in zip(full["history"], resumed["history"]):
        assert a["loss"] == b["loss"] and a["params"] == b["params"]
    assert full["best"] == resumed["best"]
    # the objective went down (adam on a smooth objective, small steps)
    assert full["history"][-1]["loss"] < full["history"][0]["loss"]
    other = cfgmod.to_dict(cfgmod.replace(c, "tune", learning_rate=0.05))
    with pytest.raises(ValueError, match="another config"):
        tune.optimise(problem, problem, theta0, cfgmod.replace(c, "tune", learning_rate=0.05).tune,
                      checkpoint_path=path, resume=True, **{**kw, "config_echo": other})


def test_resume_recognises_its_config_after_the_json_round_trip(tmp_path):
    """The checkpoint stores inf as "inf" (sweep.write_json): the default
    unlimited tau_max must still count as the same config, a changed key not."""
    echo = cfgmod.to_dict(cfgmod.replace(cfgmod.Config(), "realism", tau_max=[float("inf")]))
    assert echo["realism"]["tau_max"] == [float("inf")]
    sweep.write_json(str(tmp_path / "c.json"), dict(config=echo))
    saved = json.loads((tmp_path / "c.json").read_text())["config"]
    assert saved["realism"]["tau_max"] == ["inf"]
    assert tune.same_config(saved, echo)
    assert not tune.same_config(saved, cfgmod.to_dict(cfgmod.replace(cfgmod.from_echo(echo), "tune",
                                                                     learning_rate=0.05)))
    assert not tune.same_config({"nope": 1}, echo)


def test_tuned_toml_loads_and_gives_the_tuned_controller(tmp_path):
    c = cfgmod.from_dict(CONFIG)
    start = ctl.make_controller("DM^-1", n=3, K_P=2.0, K_D=3.0, k_Dr=0.5)
    theta = tune.to_theta({"K_P": [30.0, 20.0], "K_D": [9.0, 8.0], "D": [1.0, 3.0, 2.0], "a": 1.5,
                           "k_Dr": 0.1, "k_Pr": 0.3, "alpha_r": 0.02, "dfc_gain": 0.7})
    d = cfgmod.to_dict(c)
    d["run"]["controllers"] = ["M^-2", "tuned"]
    # the tuned row alone needs grad w and DFC; its posture stiffness is [tuned]'s, not [controller]'s
    d["controller"].update(alpha_r=0.0, dfc_gain=0.0, k_Pr=0.05)
    d["tuned"] = tune.tuned_section(theta, start)
    path = tmp_path / "tuned.toml"
    path.write_text(cfgmod.to_toml(d))
    loaded = cfgmod.load(str(path))
    assert cfgmod.to_dict(loaded)["tuned"] == cfgmod.to_dict(cfgmod.from_echo(d))["tuned"]
    assert loaded.tuned != cfgmod.TunedConfig()  # the section is really there
    got = sweep.controller_from_config(loaded, "tuned", 1.0, 3)
    want = tune.to_params(theta, start)
    for k in ("K_P", "K_D", "D", "a", "k_Dr", "k_Pr", "alpha_r", "dfc_gain"):
        np.testing.assert_allclose(getattr(got, k), getattr(want, k), rtol=1e-12)
    assert float(sweep.controller_from_config(loaded, "M^-2", 1.0, 3).k_Pr) == 0.05
    s = sweep.settings_from_config(loaded)
    assert s.dfc_max_delay > 0 and s.manipulability == "image"
    batch = sweep.build(loaded, trajectories=["circle"])
    assert [m.controller for m in batch.members][:2] == ["M^-2", "tuned"]


def test_tune_config_errors_name_the_key():
    with pytest.raises(cfgmod.ConfigError, match="did you mean 'train_omegas'"):
        cfgmod.from_dict({"tune": {"train_omega": [1.0]}})
    with pytest.raises(cfgmod.ConfigError, match=r"\[tune\] params"):
        cfgmod.from_dict({"tune": {"params": ["K_P", "gain"]}})
    with pytest.raises(cfgmod.ConfigError, match="train_duration"):
        cfgmod.from_dict({"tune": {"train_duration": 0.015}})


# ---------------------------------------------------------------------------
# The methods on problems with known answers (no rollouts).

def test_levenberg_marquardt_solves_linear_least_squares_in_one_step():
    rng = np.random.default_rng(0)
    A, b = rng.normal(size=(20, 4)), rng.normal(size=20)
    res = tune.levenberg_marquardt(lambda x: A @ x - b,
                                   lambda x: (A @ x - b, A), np.zeros(4), budget=100,
                                   jacobian_cost=1.0, delta0=1e6)
    exact = np.linalg.lstsq(A, b, rcond=None)[0]
    first = [h for h in res.history if h["accepted"]][1]  # the state after one step
    assert first["f"] == pytest.approx(float(np.sum((A @ exact - b) ** 2)), rel=1e-12)
    np.testing.assert_allclose(res.x, exact, rtol=1e-10, atol=1e-12)


def test_levenberg_marquardt_minimises_rosenbrock_and_respects_the_box():
    r = lambda x: np.array([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])
    jac = lambda x: (r(x), np.array([[-20.0 * x[0], 10.0], [-1.0, 0.0]]))
    res = tune.levenberg_marquardt(r, jac, np.array([-1.2, 1.0]), budget=1000, jacobian_cost=1.0)
    np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-8)
    assert res.stopped == "converged"
    boxed = tune.levenberg_marquardt(r, jac, np.array([-1.2, 0.5]),
                                     budget=1000, jacobian_cost=1.0, lower=[-2.0, -2.0],
                                     upper=[0.5, 0.5])
    assert np.all(boxed.x <= 0.5 + 1e-15) and boxed.x[0] == pytest.approx(0.5, abs=1e-6)


def test_a_trial_across_a_jump_leaves_the_levenberg_marquardt_model_as_it_was():
    """A linear residual with a wall (a member that fails: residuals of 1e3)
    beyond |x| = 0.3: the first trial, the Gauss-Newton step, hits the wall
    and is rejected, and the second trial is the trust-region step of the
    *exact* model in the region shrunk to a quarter, not of a model bent by
    the secant through the wall. A smooth secant does update the model."""
    rng = np.random.default_rng(1)
    A, b = rng.normal(size=(6, 3)), rng.normal(size=6)
    trials = []

    def r(x):
        trials.append(np.array(x))
        return A @ x - b if np.linalg.norm(x) <= 0.3 else np.full(6, 1e3)

    x0 = np.zeros(3)
    res = tune.levenberg_marquardt(r, lambda x: (A @ x - b, A), x0, budget=4, jacobian_cost=1.0,
                                   delta0=1e6)
    first = np.linalg.lstsq(A, b, rcond=None)[0]
    assert np.linalg.norm(first) > 0.3  # the wall is inside the first step
    np.testing.assert_allclose(trials[0], first, rtol=1e-10)
    np.testing.assert_allclose(trials[1], tune.lm.trust_region_step(-b, A, np.linalg.norm(first) / 4),
                               rtol=1e-10)
    assert not res.history[1]["accepted"]
    p = np.array([0.1, -0.2, 0.05])
    assert tune.lm.secant_fits(A, p, A @ p * 1.5, False)           # curvature: used
    assert not tune.lm.secant_fits(A, p, np.full(6, 1e3), True)     # a jump: not used


def test_rejections_where_the_jacobian_was_taken_put_it_back_instead_of_recomputing_it():
    """A linear residual with a curved wall beyond |x| = w, w well inside the
    Gauss-Newton step: the first trials overshoot and are rejected, and each
    shrinks the region to a quarter. After ``refresh_rejections`` of them x
    has not moved, so the exact Jacobian there is known: the run puts it back
    (no second Jacobian is bought) and, with a stall rule, does not read the
    overshoot as a stall. The accepted trial is the exact model's step."""
    rng = np.random.default_rng(2)
    A, b = rng.normal(size=(6, 3)), rng.normal(size=6)
    first = np.linalg.lstsq(A, b, rcond=None)[0]
    w = np.linalg.norm(first) / 200.0
    jacobians, trials = [], []

    def r(x):
        trials.append(np.array(x))
        over = max(np.linalg.norm(x) - w, 0.0)
        return np.concatenate([A @ x - b, [30.0 * over * (1.0 + over)]])

    def jac(x):
        jacobians.append(np.array(x))
        return r(x), np.vstack([A, np.zeros(3)])

    res = tune.levenberg_marquardt(r, jac, np.zeros(3), budget=12, jacobian_cost=3.0, delta0=1e6,
                                   stall_ratio=0.2)
    trials = trials[1:]  # the first call came from the Jacobian
    kinds = [h["kind"] for h in res.history]
    accepted = [h["accepted"] for h in res.history if h["kind"] == "trial"]
    assert accepted[:3] == [False, False, False] and True in accepted  # it overshot, then moved
    assert kinds.count("jacobian") == 1 and len(jacobians) == 1  # put back, not recomputed
    k = accepted.index(True)
    radius = np.linalg.norm(trials[k - 1]) / 4
    np.testing.assert_allclose(trials[k], tune.lm.trust_region_step(-b, A, radius), rtol=1e-10)
    assert res.stopped == "budget" and res.cost == 3.0 + len(trials)


def test_levenberg_marquardt_asks_its_check_before_each_new_jacobian_and_pays_for_it():
    """Rosenbrock with a Jacobian refreshed after every 2 accepted steps: the
    check sees the point and loss of each refresh, its cost counts against the
    budget, and a check that says stop ends the run there ("checked")."""
    r = lambda x: np.array([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])
    jac = lambda x: (r(x), np.array([[-20.0 * x[0], 10.0], [-1.0, 0.0]]))
    seen = []

    def check(x, f):
        seen.append((np.array(x), f))
        return len(seen) < 3

    res = tune.levenberg_marquardt(r, jac, np.array([-1.2, 1.0]), budget=1000, jacobian_cost=1.0,
                                   refresh_after=2, check=check, check_cost=5.0)
    assert res.stopped == "checked" and len(seen) == 3
    for x, f in seen:
        assert f == pytest.approx(float(r(x) @ r(x)), rel=1e-12)
    np.testing.assert_array_equal(res.x, seen[-1][0])  # it stopped where it was checked
    jacobians = sum(h["kind"] == "jacobian" for h in res.history)
    trials = sum(h["kind"] == "trial" for h in res.history)
    assert jacobians == 3 and res.cost == jacobians + trials + 5.0 * len(seen)
    free = tune.levenberg_marquardt(r, jac, np.array([-1.2, 1.0]), budget=1000, jacobian_cost=1.0,
                                    refresh_after=2)
    assert free.stopped == "converged" and free.f < res.f  # the check stopped it early


def _mock_evaluator(budget, jacobian_cost=7.0):
    """An Evaluator on a 3-parameter residual problem whose minimum (0.3, 0.6,
    0.45) lies inside the unit box; the tracker counts its costs as jdvs tune's."""
    target = np.array([0.3, 0.6, 0.45])
    res = lambda x: np.concatenate([np.asarray(x) - target, [3.0 * (x[0] - target[0]) * (x[1] - 0.6)]])
    jac = lambda x: np.vstack([np.eye(3), [3.0 * (x[1] - 0.6), 3.0 * (x[0] - target[0]), 0.0]])
    tracker = tune.job.Tracker(budget)

    def score(xs):
        fs = [float(res(x) @ res(x)) for x in xs]
        tracker.spend(len(xs), fs, xs)
        return np.asarray(fs)

    def jacobian(x):
        r = res(x)
        tracker.spend(jacobian_cost, [float(r @ r)], [x])
        return r, jac(x)

    def residual(x):
        r = res(x)
        tracker.spend(1, [float(r @ r)], [x])
        return r

    ev = tune.job.Evaluator(score, residual, jacobian, jacobian_cost, None, jacobian_cost,
                            lambda: tracker.cost)
    return ev, tracker


@pytest.mark.parametrize("method", ["random_search", "cmaes", "tuner"])
def test_every_method_stays_within_its_budget_and_a_seed_repeats(method):
    t = cfgmod.replace(cfgmod.Config(), "tune", budget=200, search_fraction=0.3, refine_starts=2).tune
    x0 = np.array([0.9, 0.1, 0.2])
    runs = []
    for _ in range(2):
        ev, tracker = _mock_evaluator(t.budget)
        info = tune.job.search_and_refine(method, ev, x0, t, rng_seed=5, per_call=8)
        runs.append((tracker.finish(), info))
        assert tracker.cost <= t.budget
    assert runs[0] == runs[1]  # the same seed, the same result
    if method == "tuner":  # the refinement reaches the minimum that the search only nears
        assert runs[0][0]["train_loss"] < 1e-12
        assert 0 < runs[0][1]["search_rollouts"] <= 60
    if method != "tuner":  # another seed, another search (the tuner's LM reaches the same minimum)
        ev, tracker = _mock_evaluator(t.budget)
        tune.job.search_and_refine(method, ev, x0, t, rng_seed=6, per_call=8)
        assert tracker.finish()["x"] != runs[0][0]["x"]


def _recording_validator(tracker, loss):
    """A validation scorer of ``loss(x)`` that pays 2 rollouts a point and
    records (cost before, points) per call and every point's score."""
    calls, scored = [], {}

    def validate(xs):
        calls.append((tracker.cost, len(xs)))
        tracker.spend(validate.cost * len(xs), [np.inf] * len(xs), xs)
        vs = [float(loss(np.asarray(x))) for x in xs]
        scored.update({tuple(np.asarray(x).tolist()): v for x, v in zip(xs, vs)})
        return np.asarray(vs)
    validate.cost = 2.0
    return validate, calls, scored


def test_the_start_gains_are_a_candidate_of_the_tuners_global_stage():
    """CMA-ES never samples its mean: when the start point is the best there
    is (here the minimum itself), the tuner's global stage still ranks it
    first, scored once before the CMA-ES generations."""
    t = cfgmod.replace(cfgmod.Config(), "tune", budget=200, search_fraction=0.3, refine_starts=2).tune
    ev, tracker = _mock_evaluator(t.budget)
    x0 = np.array([0.3, 0.6, 0.45])  # the mock's minimum
    starts, state = tune.job.search_stage(ev, x0, t, rng_seed=5, per_call=8)
    assert starts[0][0] == 0.0 and np.array_equal(starts[0][1], x0) and state is not None
    assert tracker.curve[0]["cost"] == 1 and tracker.curve[0]["best_f"] == 0.0
    assert tracker.cost <= int(t.search_fraction * t.budget)


def test_the_validation_set_screens_the_starts_and_a_refinement_that_fails_it_resumes_the_search():
    """With a validation scorer the tuner refines the global stage's points in
    the order the validation set ranks them. A refinement whose end point
    validates worse than its start hands the rest of the budget back to the
    CMA-ES run, and the result is the point that validates best among the end
    point, the screened points and the resumed search's best, not the lowest
    training loss; every validation is paid from the budget."""
    t = cfgmod.replace(cfgmod.Config(), "tune", budget=200, search_fraction=0.3, refine_starts=2).tune
    ev, tracker = _mock_evaluator(t.budget)
    far = np.array([0.9, 0.9, 0.9])  # validation prefers a point the training loss does not
    validate, calls, scored = _recording_validator(tracker, lambda x: np.sum((x - far) ** 2))
    first_points = []  # where each refinement takes its first Jacobian: its start

    def jacobian(x):
        if not first_points or tracker.cost > first_points[-1][1]:
            first_points.append((np.asarray(x).tolist(), tracker.cost))
        return ev.jacobian(x)
    ev_rec = ev._replace(jacobian=jacobian)

    info = tune.job.search_and_refine("tuner", ev_rec, np.array([0.9, 0.1, 0.2]), t, rng_seed=5,
                                      per_call=8, validate=validate)
    runs, screened, resumed = info["refinements"], info["screened"], info["resumed"]
    # the one refinement ran toward the training minimum, away from `far`: it failed
    # validation, and the search resumed instead of a second refinement
    assert len(runs) == 1 and runs[0]["loss"] < 1e-6
    assert [n for _, n in calls] == [2 * t.refine_starts, 1, len(resumed["points"])]
    assert 1 <= len(resumed["points"]) <= t.refine_starts and resumed["rollouts"] > 0
    best_screened = min(screened, key=lambda p: p["validation_loss"])
    assert scored[tuple(first_points[0][0])] == best_screened["validation_loss"]
    assert runs[0]["validation_loss"] > best_screened["validation_loss"]
    assert [p["train_loss"] for p in screened] == sorted(p["train_loss"] for p in screened)
    every = ([r["validation_loss"] for r in runs] + [p["validation_loss"] for p in screened]
             + [p["validation_loss"] for p in resumed["points"]])
    assert scored[tuple(info["chosen_x"])] == min(every) == min(scored.values())
    assert "search" in info["chosen"] and info["chosen_train_loss"] > runs[0]["loss"]
    popsize = 4 + int(3 * np.log(3))  # CMA-ES's default population in 3 dimensions
    assert t.budget - popsize - validate.cost * t.refine_starts < tracker.cost <= t.budget


def test_refinements_that_pass_validation_use_the_budget_and_the_search_does_not_resume():
    """When validation agrees with training, each refinement's end point
    validates better than its start: the refinements spend the budget, and
    the result is the best-validating end point."""
    t = cfgmod.replace(cfgmod.Config(), "tune", budget=200, search_fraction=0.3, refine_starts=2).tune
    ev, tracker = _mock_evaluator(t.budget)
    # the mock's residual calls spend from the tracker: validate on a copy that does not
    res = _mock_evaluator(10 ** 9)[0].residual
    validate, calls, scored = _recording_validator(tracker, lambda x: float(res(x) @ res(x)))
    info = tune.job.search_and_refine("tuner", ev, np.array([0.9, 0.1, 0.2]), t, rng_seed=5,
                                      per_call=8, validate=validate)
    assert "resumed" not in info and info["refinements"]
    assert [n for _, n in calls] == [2 * t.refine_starts] + [1] * len(info["refinements"])
    assert info["chosen"].startswith("refinement") and info["chosen_train_loss"] < 1e-12
    assert tracker.cost <= t.budget


def test_a_jacobian_that_does_not_fit_hands_the_global_stage_the_whole_budget():
    """When the budget left after the global stage cannot pay for one Jacobian,
    the global stage takes the whole budget (less the validation) instead of
    leaving the refinement's share unspent, and the result is the screened
    point that validates best."""
    t = cfgmod.replace(cfgmod.Config(), "tune", budget=200, search_fraction=0.3, refine_starts=2).tune
    for jacobian_cost, whole in ((150.0, True), (20.0, False)):
        ev, tracker = _mock_evaluator(t.budget, jacobian_cost=jacobian_cost)

        def validate(xs):
            tracker.spend(validate.cost * len(xs), [np.inf] * len(xs), xs)
            return np.asarray([float(np.sum(np.asarray(x) ** 2)) for x in xs])
        validate.cost = 2.0

        info = tune.job.search_and_refine("tuner", ev, np.array([0.9, 0.1, 0.2]), t, rng_seed=5,
                                          per_call=8, validate=validate)
        stage = tune.job.global_budget(t, ev, validate)
        screening = 2 * t.refine_starts * validate.cost  # in search_rollouts, after the stage
        assert tracker.cost <= t.budget
        if whole:
            assert stage == t.budget - screening
            assert info["refinements"] == [] and info["chosen"].startswith("search")
            # CMA-ES generations of 7 up to the stage's budget
            assert stage - 7 < info["search_rollouts"] - screening <= stage
        else:
            assert stage == 60 and info["search_rollouts"] - screening <= 60 and info["refinements"]


def test_the_tracker_refuses_to_exceed_the_budget():
    tracker = tune.job.Tracker(10)
    tracker.spend(10, [1.0], [np.zeros(1)])
    with pytest.raises(RuntimeError, match="budget exceeded"):
        tracker.spend(1, [0.5], [np.zeros(1)])


# ---------------------------------------------------------------------------
# The operating range.

SHIPPED = ["tune", "puma560", "panda", "urdf_example"]


@pytest.mark.parametrize("name", SHIPPED)
def test_heldout_members_lie_in_the_range_and_are_never_trained_on(name):
    c = cfgmod.load(os.path.join(os.path.dirname(__file__), "..", "configs", f"{name}.toml"))
    t = c.tune
    held = tune.heldout_cases(c)
    lo, hi = t.omega_range
    assert len(held) >= 8
    assert {lo, hi} <= {h.omega for h in held}
    assert all(lo <= h.omega <= hi and h.trajectory in t.trajectories for h in held)
    held_speeds = {h.omega for h in held}
    held_seeds = {h.seed for h in held}
    for k in range(max(t.tuner_seeds, t.baseline_seeds)):
        for validation in (False, True):
            for case in tune.train_cases(c, k, validation):
                assert lo <= case.omega <= hi and case.trajectory in t.trajectories
                assert case.omega not in held_speeds and case.seed not in held_seeds
                assert math.hypot(*case.offset_px) == pytest.approx(t.train_offset_px)


def test_members_outside_the_range_are_refused_naming_the_key():
    base = {"tune": {"omega_range": [0.5, 2.0], "trajectories": ["circle"]}}
    for key, value, match in (("heldout_omegas", [1.0, 3.0], r"\[tune\] heldout_omegas: 3\.0"),
                              ("train_omegas", [0.2], r"\[tune\] train_omegas: 0\.2"),
                              ("heldout_trajectories", ["rounded_square"], "heldout_trajectories"),
                              ("train_omegas", [1.0], "are held-out speeds")):
        c = cfgmod.from_dict({"tune": {**base["tune"], key: value,
                                       **({"heldout_omegas": [0.5, 1.0, 2.0]}
                                          if key == "train_omegas" else {})}})
        with pytest.raises(cfgmod.ConfigError, match=match):
            tune.check_tune_config(c)
    with pytest.raises(cfgmod.ConfigError, match="omega_range"):
        tune.check_tune_config(cfgmod.from_dict({"tune": {"omega_range": [2.0, 1.0]}}))
