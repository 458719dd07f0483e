"""jdvs tune: parameter transforms, the objective's gradient against central
differences and forward mode, a diverging member, exact resume, tuned.toml."""

import json
import math
import os
import tomllib

import jax
import jax.numpy as jnp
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
    "tune": {"controller": "DM^-1", "params": list(cfgmod.TUNABLE), "train_trajectories": ["circle"],
             "train_omegas": [7.0, 8.0], "train_seeds": 1, "train_duration": 1.0, "iterations": 4,
             "validate_every": 2, "checkpoint_every": 1, "patience": 10, "learning_rate": 0.02},
}
CONFIG = {k: {**PAPER.get(k, {}), **OVERRIDES.get(k, {})} for k in set(PAPER) | set(OVERRIDES)}
DEVICES = 1


@pytest.fixture(scope="module")
def setup():
    c = cfgmod.from_dict(CONFIG)
    t = c.tune
    cc = tune._case_config(c, t.train_trajectories, t.train_omegas, t.train_seeds, t.train_duration, True)
    problem = tune._problem(cc, 0, DEVICES, checkpoint=sim.Checkpoint.none())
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


def test_gradient_matches_central_differences_for_every_parameter(setup):
    """Reverse mode through the 1 s loop against central differences of the
    same objective at one step, 1e-5 (where jdvs tune's own check, which
    sweeps 1e-3 to 1e-5, agrees best or within a few 1e-8:
    results/tune/summary.json, grad_check; 1e-3 is truncation-limited).

    Without checkpointing (jdvs tune with DFC nests it 3 deep): a checkpoint
    changes what is stored, not the gradient (the nested-scan test above),
    and its reverse mode adds a quarter to this file's time cold (125 s
    against 101 s). jdvs tune checks its own checkpointed gradient against
    central differences on every run."""
    c, problem, theta0 = setup
    out = tune.grad_check(problem, theta0, c.tune, DEVICES, 1, "reverse", steps=(1e-5,))
    assert set(out["per_param"]) == {f"{k}[{i}]" for k in theta0 for i in range(np.size(theta0[k]))}
    worst = max(out["per_param"].items(), key=lambda kv: kv[1]["rel_err"])
    assert out["max_rel_err"] <= 1e-5, worst
    # every parameter moves the objective (else the check would be vacuous)
    assert all(abs(v["autodiff"]) > 1e-9 for v in out["per_param"].values()), out["per_param"]


def test_forward_mode_equals_reverse_mode(setup):
    c, problem, theta0 = setup
    fwd = tune.value_and_gradient(problem, theta0, c.tune, DEVICES, 1, "forward")
    rev = tune.value_and_gradient(problem, theta0, c.tune, DEVICES, 1, "reverse")
    assert fwd[0] == pytest.approx(rev[0], rel=1e-12)
    for k in theta0:
        np.testing.assert_allclose(fwd[1][k], rev[1][k], rtol=1e-8, atol=1e-12)


def test_a_diverging_member_scores_the_penalty_and_no_gradient(setup):
    """Member 1 starts at 80 rad/s (beyond divergence_qd): its loss is
    diverged_loss and the step's gradient is member 0's over the batch size."""
    c, problem, theta0 = setup
    b = problem.batch
    scen = b.scenario.replace(qd0=b.scenario.qd0.at[1].set(80.0))
    bad = problem._replace(batch=b._replace(scenario=scen))
    both_good = problem._replace(batch=b._replace(
        scenario=jax.tree.map(lambda x: x.at[1].set(x[0]), b.scenario),
        params=jax.tree.map(lambda x: x.at[1].set(x[0]), b.params),
        realism=jax.tree.map(lambda x: x.at[1].set(x[0]), b.realism),
        plant=jax.tree.map(lambda x: x.at[1].set(x[0]), b.plant)),
        ref_rms=problem.ref_rms.copy())
    both_good.ref_rms[1] = problem.ref_rms[0]
    loss_bad, g_bad, m = tune.value_and_gradient(bad, theta0, c.tune, DEVICES, 1, "reverse")
    loss_good, g_good, _ = tune.value_and_gradient(both_good, theta0, c.tune, DEVICES, 1, "reverse")
    diverged = met.STATUSES.index("diverged")
    assert m.status[1] == diverged and m.status[0] != diverged
    assert loss_bad == pytest.approx(0.5 * (loss_good + c.tune.diverged_loss), rel=1e-12)
    for k in theta0:
        assert np.all(np.isfinite(g_bad[k]))
        np.testing.assert_allclose(g_bad[k], 0.5 * np.asarray(g_good[k]), rtol=1e-10, atol=1e-14)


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
                           "k_Dr": 0.1, "alpha_r": 0.02, "dfc_gain": 0.7})
    d = cfgmod.to_dict(c)
    d["run"]["controllers"] = ["M^-2", "tuned"]
    d["controller"].update(alpha_r=0.0, dfc_gain=0.0)  # the tuned row alone needs grad w and DFC
    d["tuned"] = tune.tuned_section(theta, start)
    path = tmp_path / "tuned.toml"
    path.write_text(cfgmod.to_toml(d))
    loaded = cfgmod.load(str(path))
    assert cfgmod.to_dict(loaded)["tuned"] == cfgmod.to_dict(cfgmod.from_echo(d))["tuned"]
    assert loaded.tuned != cfgmod.TunedConfig()  # the section is really there
    got = sweep.controller_from_config(loaded, "tuned", 1.0, 3)
    want = tune.to_params(theta, start)
    for k in ("K_P", "K_D", "D", "a", "k_Dr", "alpha_r", "dfc_gain"):
        np.testing.assert_allclose(getattr(got, k), getattr(want, k), rtol=1e-12)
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
