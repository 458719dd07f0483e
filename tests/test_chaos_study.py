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


def _residual(t, q, period, n_periods):
    """RMS of q(t) - q(t - period) over the last n_periods periods, written
    apart from jdvs.metrics: q(t - period) from the two samples around it by
    index arithmetic on the uniform grid (not by interpolating in time)."""
    h = t[1] - t[0]
    np.testing.assert_allclose(np.diff(t), h, rtol=1e-9)  # the formula needs a uniform grid
    k = int(np.floor(period / h))
    f = period / h - k  # q(t_i - period) = (1 - f) q[i - k] + f q[i - k - 1]
    i = np.nonzero(t >= t[-1] - n_periods * period)[0]
    assert i[0] - k - 1 >= 0  # the whole window has its past inside the trace
    d = q[i] - ((1 - f) * q[i - k] + f * q[i - k - 1])
    return float(np.sqrt(np.mean(d * d)))


def _spread_of_two(t, q, period):
    """Poincare spread of the two strobe points q(t_end - period), q(t_end)
    (measure_periods = 1): the RMS distance from their mean is half their distance."""
    past = np.array([np.interp(t[-1] - period, t, col) for col in q.T])
    return float(np.linalg.norm(q[-1] - past) / 2)


@pytest.fixture(scope="module")
def ibvs_chaos(tmp_path_factory):
    """jdvs chaos on TINY_IBVS through the command line: chaos.json, the out
    folder, and the traces run_study returned (the command pops them)."""
    tmp = tmp_path_factory.mktemp("ibvs_chaos")
    path = tmp / "ibvs.toml"
    path.write_text(TINY_IBVS)
    out, seen = tmp / "out", {}

    def run_study(*args, **kw):
        res = study(*args, **kw)
        seen["arrays"] = res["_arrays"]
        return res

    study = chaos_study.run_study
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(chaos_study, "run_study", run_study)
        assert cli.main(["chaos", "--config", str(path), "--out", str(out), "--quiet"]) == 0
    with open(out / "chaos.json") as fh:
        return json.load(fh), out, seen["arrays"]


# one worker runs both tests of the study, which share its run
@pytest.mark.xdist_group("test_chaos_study_ibvs")
def test_jdvs_chaos_writes_the_documented_json_and_figures(ibvs_chaos):
    js, out, a = ibvs_chaos
    for key in ("without_dfc", "with_dfc"):
        for field in ("periodicity_residual", "lyapunov_exponent", "mean_px_error", "poincare_spread"):
            assert math.isfinite(js[key][field]), (key, field)
    assert [r["lambda"] for r in js["lambda_sweep"]] == [2.0, 5.0]
    # the measures recomputed from the traces of the two members kept (0: without DFC, 1: with)
    for j, key in enumerate(("without_dfc", "with_dfc")):
        row, q = js[key], a["q"][j]
        assert row["periodicity_residual"] == pytest.approx(_residual(a["t"][j], q, a["period"], 1),
                                                            rel=1e-9), key
        assert row["poincare_spread"] == pytest.approx(_spread_of_two(a["t"][j], q, a["period"]),
                                                       rel=1e-9), key
        err = np.linalg.norm(a["e"][j].reshape(len(q), -1, 2), axis=-1).mean()
        assert row["mean_px_error"] == pytest.approx(err, rel=1e-9), key
    # The kinematic law tracks the image exactly (< 1e-5 px) with and without DFC,
    # so every member keeps the image.
    rows = [js["without_dfc"]] + js["lambda_sweep"]
    assert all(r["mean_px_error"] < 1e-5 and r["status"] == "ok" for r in rows)
    # "With DFC" is the rule's pick: the most periodic member that keeps the image
    best = min(js["lambda_sweep"], key=lambda r: r["periodicity_residual"])
    assert js["with_dfc"]["qualified"] and js["with_dfc"]["lambda"] == best["lambda"]
    assert js["with_dfc"]["periodicity_residual"] == best["periodicity_residual"]
    # Kept on purpose: this setting is the study's premise, not a computation
    # that can be redone here. Without DFC the joint motion is non-periodic by
    # the study's own criterion (else nothing below is tested) and the best DFC
    # gain makes it more periodic (the effect the study measures). Both hold
    # with wide margins (the residuals are about 0.55 rad off, 0.13 rad with
    # lambda 5), so they guard against a loop that stopped showing the effect,
    # not against rounding.
    assert js["without_dfc"]["periodicity_residual"] > chaos_study.NON_PERIODIC_RAD
    assert best["periodicity_residual"] < js["without_dfc"]["periodicity_residual"]
    for name in ("chaos_joints.png", "chaos_poincare.png", "chaos_lambda.png", "chaos_lyapunov.png"):
        assert os.path.getsize(out / name) > 10_000


@pytest.mark.xdist_group("test_chaos_study_ibvs")
def test_ibvs_study_tracks_exactly_and_matches_a_direct_rollout(ibvs_chaos):
    """The kinematic law tracks the image exactly, DFC included (it is projected
    into the null space); every member equals ibvs.rollout run alone at its
    gain (the kept traces, and the residual of the one not kept)."""
    import jax
    import jax.numpy as jnp

    from jdvs import ibvs, robots, sim, trajectories as tr
    from jdvs.camera import Camera

    js, _, a = ibvs_chaos
    rows = [js["without_dfc"]] + js["lambda_sweep"]
    for row in rows:
        assert row["mean_px_error"] < 1e-4 and row["status"] == "ok"

    robot, cam = robots.paper_3r(), Camera()
    scen = sim.initial_scenario(robot, cam, tr.circle(2.0, harmonics=sweep.HARMONICS),
                                jnp.asarray([-0.5, 2.0, 1.0]))
    period = math.pi
    steps = int(round(js["setting"]["duration_s"] / 0.005))
    rollout = jax.jit(lambda p: ibvs.rollout(robot, cam, p, scen, 0.005, steps, 2, period))
    alone = {r["lambda"]: rollout(ibvs.make_ibvs(1.0, r["lambda"], period)) for r in rows}
    for j, key in enumerate(("without_dfc", "with_dfc")):  # the two traces kept
        np.testing.assert_allclose(a["q"][j], np.asarray(alone[js[key]["lambda"]].q), rtol=0,
                                   atol=1e-12, err_msg=key)
    for r in rows:  # every member's residual, the one whose trace is not kept included
        tr_alone = alone[r["lambda"]]
        assert r["periodicity_residual"] == pytest.approx(
            _residual(np.asarray(tr_alone.t), np.asarray(tr_alone.q), period, 1), rel=1e-9), r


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
