"""jdvs chaos on a tiny setting: outputs as in interfaces.md, and the members
are what they claim to be."""

import json
import math
import os

import numpy as np
import pytest

from jdvs import cli
from jdvs import config as cfgmod
from jdvs import chaos_study, sweep

# semi-implicit Euler: what is checked (outputs, the lambda = 0 member against a
# plain run, DFC off for the first period) does not depend on the integrator, and
# its loop, Lyapunov tangent and plain-run programs compile in ~60 % of RK4's time
TINY = """
[run]
dt = 0.002
integrator = "semi_implicit_euler"
control_rate_hz = 500.0
record_dt = 0.01
controllers = ["M^-1"]
omegas = [2.0]
trajectories = ["circle"]
[robot]
home = [-0.5, 2.0, 1.0]
[camera]
rate_hz = 100.0
[controller]
k_Dr = 1.0
[chaos]
periods = 2
measure_periods = 1
dfc_lambdas = [1.0, 3.0]
dfc_position_gains = [1.0]
lyapunov_renorm_steps = 50
"""


@pytest.fixture(scope="module")
def dynamic_study(tmp_path_factory):
    path = tmp_path_factory.mktemp("chaos") / "tiny.toml"
    path.write_text(TINY)
    return str(path), chaos_study.run_study(cfgmod.load(str(path)), progress=False, lyapunov=True)


def test_member_without_dfc_equals_a_plain_run(dynamic_study):
    """The lambda = 0 member is the loop with DFC off (no leak from the batch),
    and DFC is off before one period has passed (the traces agree there)."""
    path, js = dynamic_study
    c = chaos_study.study_config(cfgmod.load(path))
    plain = cfgmod.replace(c, "controller", dfc_gain=0.0, dfc_position_gain=0.0)
    res = sweep.run(sweep.build(plain), periods_for_residual=c.chaos.measure_periods, progress=False)
    assert js["without_dfc"]["periodicity_residual"] == pytest.approx(
        float(res.metrics.periodicity_residual[0]), rel=1e-12)
    assert js["without_dfc"]["mean_px_error"] == pytest.approx(float(res.metrics.mean_px_error[0]), rel=1e-12)
    a = js["_arrays"]
    first = a["t"][0] < a["period"] - 0.01
    np.testing.assert_allclose(a["q"][1][first], a["q"][0][first], rtol=0, atol=1e-12)
    later = a["t"][0] > a["period"] + 0.5
    assert np.abs(a["q"][1][later] - a["q"][0][later]).max() > 1e-6  # and on after it
    for key in ("without_dfc", "with_dfc"):
        assert math.isfinite(js[key]["lyapunov_exponent"])
    assert [(r["lambda"], r["lambda_q"]) for r in js["lambda_sweep"]] == [(1.0, 1.0), (3.0, 1.0)]


def test_unknown_chaos_key_is_named(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[chaos]\nperiod = 3\n")
    with pytest.raises(cfgmod.ConfigError, match="did you mean 'periods'"):
        cfgmod.load(str(bad))


TINY_IBVS = """
[run]
dt = 0.005
control_rate_hz = 200.0
controllers = ["ibvs"]
omegas = [2.0]
trajectories = ["circle"]
[robot]
home = [-0.5, 2.0, 1.0]
[chaos]
periods = 3
measure_periods = 1
dfc_lambdas = [2.0, 5.0]
lyapunov_renorm_steps = 20
"""


def test_jdvs_chaos_writes_the_documented_json_and_figures(tmp_path):
    path = tmp_path / "ibvs.toml"
    path.write_text(TINY_IBVS)
    out = tmp_path / "out"
    assert cli.main(["chaos", "--config", str(path), "--out", str(out), "--quiet"]) == 0
    with open(out / "chaos.json") as fh:
        js = json.load(fh)
    for key in ("without_dfc", "with_dfc"):
        for field in ("periodicity_residual", "lyapunov_exponent", "mean_px_error", "poincare_spread"):
            assert math.isfinite(js[key][field]), (key, field)
    assert [r["lambda"] for r in js["lambda_sweep"]] == [2.0, 5.0]
    # The kinematic law tracks the image exactly (< 1e-5 px) with and without DFC,
    # so every member keeps the image, and on this setting the periodicity residual
    # falls with lambda: 0.547 rad (off), 0.169 (lambda 2), 0.125 (lambda 5). "With
    # DFC" is the most periodic member that keeps the image: lambda = 5.
    residuals = [js["without_dfc"]["periodicity_residual"]] + [
        r["periodicity_residual"] for r in js["lambda_sweep"]]
    np.testing.assert_allclose(residuals, [0.547, 0.169, 0.125], rtol=3e-3)
    assert all(r["mean_px_error"] < 1e-5 and r["status"] == "ok"
               for r in [js["without_dfc"]] + js["lambda_sweep"])
    assert js["with_dfc"]["lambda"] == 5.0
    assert js["with_dfc"]["periodicity_residual"] == js["lambda_sweep"][1]["periodicity_residual"]
    for name in ("chaos_joints.png", "chaos_poincare.png", "chaos_lambda.png", "chaos_lyapunov.png"):
        assert os.path.getsize(out / name) > 10_000


def test_ibvs_study_tracks_exactly_and_matches_a_direct_rollout(tmp_path):
    """The kinematic law tracks the image exactly, DFC included (it is projected
    into the null space); the lambda = 0 member equals ibvs.rollout run alone."""
    import jax.numpy as jnp

    from jdvs import ibvs, robots, sim, trajectories as tr
    from jdvs.camera import Camera

    path = tmp_path / "ibvs.toml"
    path.write_text(TINY_IBVS)
    out = chaos_study.run_study(cfgmod.load(str(path)), progress=False, lyapunov=False)
    for row in [out["without_dfc"]] + out["lambda_sweep"]:
        assert row["mean_px_error"] < 1e-4 and row["status"] == "ok"

    robot, cam = robots.paper_3r(), Camera()
    scen = sim.initial_scenario(robot, cam, tr.circle(2.0, harmonics=sweep.HARMONICS),
                                jnp.asarray([-0.5, 2.0, 1.0]))
    period = math.pi
    steps = int(round(out["setting"]["duration_s"] / 0.005))
    alone = ibvs.rollout(robot, cam, ibvs.make_ibvs(1.0, 0.0, period), scen, 0.005, steps, 2, period)
    np.testing.assert_allclose(out["_arrays"]["q"][0], np.asarray(alone.q), rtol=0, atol=1e-12)


def test_lambda_slope_by_forward_mode_matches_central_differences(tmp_path):
    path = tmp_path / "ibvs.toml"
    path.write_text(TINY_IBVS)
    f = chaos_study.ibvs_residual_and_slope(cfgmod.load(str(path)))
    x = math.log(2.0)
    value, slope = f(x)
    assert value > 0 and slope != 0
    errs = []
    for h in (1e-3, 1e-4, 1e-5):  # the step is swept: truncation vs round-off
        fd = (f(x + h)[0] - f(x - h)[0]) / (2 * h)
        errs.append(abs(fd - slope) / abs(slope))
    assert min(errs) < 1e-5, errs
