"""The analysis API (jdvs.simulate, SweepResult tables, config <-> TOML) and
the CLI's shared flags and error handling (jdvs run, jdvs config)."""

import dataclasses
import glob
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import jdvs
from jdvs import config as cfgmod
from jdvs import sweep
from jdvs.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# semi-implicit Euler and 0.5 s: what is tested is the plumbing, not the integrator;
# every plant step recorded, so that the plant and the metrics (which are over plant
# steps) can be recomputed from the trace
SMALL = cfgmod.replace(cfgmod.load(os.path.join(ROOT, "configs/paper_no_dfc.toml")), "run", duration=0.5,
                       integrator="semi_implicit_euler", controllers=["M^-2", "DM^-2"], omegas=[1.0, 2.0],
                       trajectories=["circle"], seeds=2, periods_for_residual=1, record_dt=0.001)


@pytest.fixture(scope="module")
def small_sweep():
    return sweep.run_config(SMALL)


@pytest.fixture(scope="module")
def simulated():
    return jdvs.simulate(SMALL, controller="DM^-2", omega=2.0, seed=1)


def test_simulate_is_the_same_member_of_the_sweep(small_sweep, simulated):
    """What the two sides share: the member's inputs (batch.build: plant and
    model, controller parameters, scenario, noise key), the loop (sim.rollout),
    the metrics (metrics.compute_metrics), the tables (tables.member_rows) and
    runner.run. What differs: run.one_member's narrowing of the config, and the
    member's batch (1 member against its row among 8). So this test sees a
    member picked wrongly or one that depends on its batch; the plant, the
    path and the metrics are checked apart from that code by the next test."""
    i = small_sweep.index(controller="DM^-2", omega=2.0, seed=1)
    assert len(i) == 1
    r = simulated
    assert r.member == small_sweep.members[i[0]]
    ref = small_sweep.member_trace(i[0])
    # a batch of 8 and a batch of 1 vectorise differently (last-bit rounding)
    for name in jdvs.sim.Trace._fields:
        np.testing.assert_allclose(getattr(r.trace, name), ref[name], rtol=1e-12, atol=1e-12,
                                   err_msg=name)
    row = small_sweep.table().rows[i[0]]
    assert r.metrics.keys() == row.keys() and r.metrics["status"] == row["status"] == "ok"
    for k in ("mean_px_error", "max_px_error", "rms_torque_1", "peak_torque_3"):
        assert r.metrics[k] == pytest.approx(row[k], rel=1e-12), k
    # the second run of the same static settings compiles nothing; other static settings compile
    again = sweep.run_config(SMALL)
    assert again.compilations == 0
    # the runner's count against chex's own trace counter (it raises on a second trace of
    # the rollout): the sweep's chunks share one program
    import chex
    rk4 = cfgmod.replace(SMALL, "run", integrator="rk4", chunk_size=3)  # 8 members: 3 chunks
    with pytest.MonkeyPatch.context() as mp:
        # traced here, not loaded from an exported program an earlier test left in the cache
        mp.setenv("JDVS_EXPORTED_PROGRAMS", "0")
        mp.setattr(jdvs.runner.sim, "rollout", chex.assert_max_traces(jdvs.sim.rollout, n=1))
        assert sweep.run_config(rk4).compilations == 1


def test_simulated_trace_is_the_plant_under_its_torques_on_the_path_with_its_metrics(simulated):
    """Independent of the loop's code: the configured circle at omega = 2 rad/s
    in closed form; the plant re-integrated step by step (semi-implicit Euler
    of the paper's 3R arm, built here from robots.paper_3r, under the recorded
    torque, from each recorded state: no drift to amplify); the metrics as
    numpy means of the trace. Still shared with the loop: the dynamics
    functions (jdvs.dynamics) and the torque law, whose inputs (the delayed,
    noisy frames) the trace does not hold."""
    import jax
    import jax.numpy as jnp

    from jdvs import dynamics as dyn, robots, trajectories as tr

    r, dt = simulated, SMALL.run.dt
    t, q, qd, tau = r.trace.t, r.trace.q, r.trace.qd, r.trace.tau
    np.testing.assert_allclose(t, dt * np.arange(1, len(t) + 1), rtol=1e-12)  # every step
    theta = 2.0 * t + tr.PAPER_PHASE
    circle = np.asarray(SMALL.run.path_centre) + np.stack(
        [tr.PAPER_RADII[0] * np.cos(theta), tr.PAPER_RADII[1] * np.sin(theta)], axis=1)
    np.testing.assert_allclose(r.trace.s_d, circle, rtol=0, atol=1e-9)
    # sample k: the state at t_k and the torque held over (t_k - dt, t_k]
    robot = robots.paper_3r()
    terms = jax.jit(jax.vmap(lambda x, v: (dyn.mass_matrix(robot, x), dyn.bias_forces(robot, x, v))))
    M, bias = (np.asarray(a) for a in terms(jnp.asarray(q[:-1]), jnp.asarray(qd[:-1])))
    qd_next = qd[:-1] + dt * np.linalg.solve(M, (tau[1:] - bias)[..., None])[..., 0]
    np.testing.assert_allclose(qd[1:], qd_next, rtol=0, atol=1e-10)
    np.testing.assert_allclose(q[1:], q[:-1] + dt * qd_next, rtol=0, atol=1e-12)
    # the metrics: over every plant step, per step the mean over points of |e_i|
    err = np.linalg.norm(r.trace.e.reshape(len(t), -1, 2), axis=-1).mean(axis=1)
    expect = dict(mean_px_error=err.mean(), rms_px_error=np.sqrt(np.mean(err ** 2)),
                  max_px_error=err.max())
    for j in range(q.shape[1]):
        expect[f"rms_torque_{j + 1}"] = np.sqrt(np.mean(tau[:, j] ** 2))
        expect[f"peak_torque_{j + 1}"] = np.abs(tau[:, j]).max()
    for k, v in expect.items():
        assert r.metrics[k] == pytest.approx(v, rel=1e-12), k
    assert r.metrics["status"] == "ok" and r.metrics["periodicity_residual"] is None  # < 1 period


def test_tables_aggregate_pivot_select_and_export(small_sweep, tmp_path):
    members = small_sweep.table()
    assert len(members) == 2 * 2 * 2 and members.columns[:4] == ["controller", "omega", "trajectory", "seed"]
    agg = small_sweep.table(mean_over_seeds=True)
    assert len(agg) == 4 and all(r["seeds"] == 2 for r in agg.rows)
    for r in agg.rows:  # the mean over the two seeds, from the member rows
        own = [m["mean_px_error"] for m in members.rows
               if (m["controller"], m["omega"]) == (r["controller"], r["omega"])]
        assert r["mean_px_error"] == pytest.approx(np.mean(own), rel=1e-15)
    piv = agg.pivot("mean_px_error")
    assert piv.columns == ["controller", "mean_px_error @ omega=1.0", "mean_px_error @ omega=2.0"]
    assert piv.rows[1]["mean_px_error @ omega=2.0"] == agg.rows[3]["mean_px_error"]
    with pytest.raises(ValueError, match="two rows for controller"):
        members.pivot("mean_px_error")  # seeds not aggregated: a cell would repeat
    with pytest.raises(ValueError, match="unknown column"):
        agg.select(["mean_px_eror"])
    md = agg.select(["controller", "omega", "mean_px_error"]).markdown()
    assert md.splitlines()[0].split("|")[1].strip() == "controller" and len(md.splitlines()) == 6
    path = members.to_csv(str(tmp_path / "m.csv"))
    assert sweep.read_csv(path) == members.rows  # exact round trip


def test_run_trace_csv_has_named_columns_and_round_trips(tmp_path):
    r = jdvs.simulate(SMALL, controller="M^-2", omega=1.0, seed=0)
    path = r.to_csv(str(tmp_path / "trace.csv"))
    with open(path) as fh:
        header = fh.readline().strip().split(",")
    assert header[:4] == ["t", "q1", "q2", "q3"] and "tau3" in header and "e_v1" in header
    rows = sweep.read_csv(path)
    assert len(rows) == len(r.trace.t)
    np.testing.assert_array_equal([x["q2"] for x in rows], r.trace.q[:, 1])
    np.testing.assert_array_equal([x["e_u1"] for x in rows], r.trace.e[:, 0])
    np.testing.assert_array_equal([x["u_d1"] for x in rows], r.trace.s_d[:, 0])


def test_every_shipped_config_round_trips_through_toml_text(tmp_path):
    for path in sorted(glob.glob(os.path.join(ROOT, "configs", "*.toml"))):
        c = cfgmod.load(path)
        assert cfgmod.loads(cfgmod.dumps(c)) == c, path
        assert cfgmod.loads(cfgmod.dumps(c, only_changed=True)) == c, path
        assert cfgmod.as_config(cfgmod.save(c, str(tmp_path / "c.toml"))) == c
        assert cfgmod.as_config(tmp_path / "c.toml") == c  # a pathlib path
        assert cfgmod.as_config(cfgmod.to_dict(c)) == c
    assert cfgmod.as_config({"run": {"omegas": (0.5, 1.0)}}).run.omegas == (0.5, 1.0)
    with pytest.raises(cfgmod.ConfigError, match="expected a Config"):
        cfgmod.as_config(3)


def test_every_config_key_has_a_meaning():
    """Every key's row in the reference (describe) has a meaning; that
    docs/config-reference.md is that reference, verbatim, is
    tests/test_docs.py's check of every generated block."""
    for section in dataclasses.fields(cfgmod.Config):
        for f in dataclasses.fields(getattr(cfgmod, section.type) if isinstance(section.type, str)
                                    else section.type):
            assert len(f.metadata["doc"]) > 10, f"[{section.name}] {f.name}: document the key"


def test_jdvs_run_writes_trace_metrics_and_figures(tmp_path, capsys):
    cfg = tmp_path / "small.toml"
    cfg.write_text(cfgmod.dumps(SMALL, only_changed=True))
    out = tmp_path / "run"
    assert main(["run", "--config", str(cfg), "--controller", "DM^-2", "--omega", "2", "--seed", "5",
                 "--out", str(out), "--quiet"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["member"] == dict(controller="DM^-2", omega=2.0, trajectory="circle", seed=5)
    assert s["config"]["run"]["seed"] == 5 and s["metrics"]["status"] == "ok"
    for name in ("trace.csv", "image_path.png", "image_error.png", "joint_motion.png", "torques.png"):
        assert (out / name).stat().st_size > 1000, name
    rows = sweep.read_csv(str(out / "trace.csv"))
    assert {r["failure"] for r in rows} == {0.0} and {r["out_of_view"] for r in rows} == {0.0}
    assert "jdvs run: DM^-2 on circle at omega = 2 rad/s, seed 5" in capsys.readouterr().out
    # --seed draws other noise: same member, another image
    other = jdvs.simulate(SMALL, controller="DM^-2", omega=2.0, seed=6)
    assert other.metrics["mean_px_error"] != s["metrics"]["mean_px_error"]


def test_float32_mode_runs_in_float32_and_stays_close():
    r64 = jdvs.simulate(SMALL, controller="M^-2", omega=1.0)
    r32 = jdvs.simulate(cfgmod.replace(SMALL, "run", dtype="float32"), controller="M^-2", omega=1.0)
    assert r32.trace.q.dtype == np.float32 and r64.trace.q.dtype == np.float64
    assert r32.metrics["status"] == "ok"
    # 0.5 s of a noisy loop: float32 rounding stays far below the pixel noise (0.2 px)
    assert abs(r32.metrics["mean_px_error"] - r64.metrics["mean_px_error"]) < 0.02
    np.testing.assert_allclose(r32.trace.q, r64.trace.q, atol=1e-3)


@pytest.mark.parametrize("argv, expect", [
    (["run", "--config", "configs/nope.toml"], "no such config file"),
    (["run", "--controller", "DM^-3", "--duration", "0.5"], "use one of"),
    (["run", "--omega", "-1"], "must be > 0"),
    (["reproduce", "--dtype", "float16"], "invalid choice"),
    (["tune", "--sed", "3"], "unrecognized arguments"),
    (["bench", "--dtype", "float32"], "--seed / --dtype"),
    (["config", "--config", "BAD"], "duraton"),
    (["tune", "--dtype", "float32"], "jdvs tune runs in float64 only"),
    (["chaos", "--dtype", "float32"], "jdvs chaos runs in float64 only"),
])
def test_user_mistakes_end_with_one_line_and_exit_2(argv, expect, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    if "BAD" in argv:
        bad = tmp_path / "bad.toml"
        bad.write_text("[run]\nduraton = 3\n")
        argv = [str(bad) if a == "BAD" else a for a in argv]
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(main(argv))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and expect in err, err
    if "duraton" in expect:
        assert "did you mean 'duration'?" in err


def test_every_subcommand_help_has_an_example(capsys):
    from jdvs.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for name, parser in sub.choices.items():
        assert "Example: jdvs " + name in parser.format_help(), name
        for flag in ("--config", "--out", "--seed", "--dtype", "--devices"):
            if name not in ("demo", "config", "score"):  # no simulation: no config
                assert flag in parser.format_help(), (name, flag)


def test_a_custom_law_that_builds_W_itself_equals_the_builtin_weight():
    """SimSettings(law=...) in the loop: Udwadia's torque with W = M^-2 formed
    explicitly (and factored by Cholesky) against the built-in M^-2 controller
    (factor R = M, no W formed): the same rollout."""
    import jax.numpy as jnp

    from jdvs import dynamics, image_jacobian, law, optimal, sim

    def m2_law(robot, camera, params, inp, targets, *, depth_scale=1.0,
               sigma_ratio_min=optimal.SIGMA_RATIO_MIN, **_):
        M = dynamics.mass_matrix(robot, inp.q)
        bias = dynamics.bias_forces(robot, inp.q, inp.qd)
        L, Ldot_qd = image_jacobian.image_jacobian_and_bias(robot, camera, inp.q, inp.qd, targets,
                                                            depth_scale)
        b = inp.sdd_desired + params.K_D * inp.e_dot + params.K_P * inp.e - Ldot_qd
        Minv = jnp.linalg.inv(M)
        R = optimal.factor_from_weight(Minv @ Minv)
        tau, singular = optimal.task_torque(M, -bias, L, b, R, bias - params.k_Dr * inp.qd,
                                            sigma_ratio_min=sigma_ratio_min)
        return law.ControlOutput(tau=tau, singular=singular, w=jnp.zeros((), inp.q.dtype))

    c = jdvs.run.one_member(SMALL, controller="M^-2", omega=1.0)
    b = sweep.build(c)
    args = (sweep.member(b.plant, 0), b.camera, sweep.member(b.params, 0), sweep.member(b.scenario, 0))
    kw = dict(model=b.model, realism=sweep.member(b.realism, 0))
    builtin = sim.compiled_rollout(*args, b.settings, **kw)
    custom = sim.compiled_rollout(*args, dataclasses.replace(b.settings, law=m2_law), **kw)
    assert float(jnp.max(jnp.abs(builtin.trace.tau))) > 1.0  # a real torque, not a trivial run
    np.testing.assert_allclose(custom.trace.tau, builtin.trace.tau, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(custom.trace.s, builtin.trace.s, rtol=0, atol=1e-7)
    with pytest.raises(ValueError, match="law = 3"):
        dataclasses.replace(b.settings, law=3).validate()


def test_import_leaves_xla_flags_alone_and_configure_cpu_adds_the_defaults():
    """``import jdvs`` changes neither XLA_FLAGS nor the device count;
    ``jdvs.configure_cpu()`` adds the two XLA CPU flags unless the user set
    them, and says when it is too late (JAX already started)."""
    script = """
import json, os, warnings
before = os.environ.get("XLA_FLAGS")
import jdvs
after_import = os.environ.get("XLA_FLAGS")
applied = jdvs.configure_cpu(devices=2)
import jax
devices = jax.device_count()
with warnings.catch_warnings(record=True) as w:
    warnings.simplefilter("always")
    late = jdvs.configure_cpu()
print(json.dumps([before, after_import, os.environ["XLA_FLAGS"], applied, devices, late, len(w)]))
"""
    def run(flags):
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
        if flags is not None:
            env["XLA_FLAGS"] = flags
        out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                             env=env, check=True).stdout
        return json.loads(out.strip().splitlines()[-1])
    before, after_import, configured, applied, devices, late, warned = run(None)
    assert before is None and after_import is None  # import changed nothing
    assert sorted(configured.split()) == ["--xla_cpu_multi_thread_eigen=false",
                                          "--xla_cpu_use_fusion_emitters=false"]
    assert applied and devices == 2 and not late and warned == 1
    own = "--xla_cpu_use_fusion_emitters=true --xla_force_host_platform_device_count=2"
    before, after_import, configured, *_ = run(own)
    assert before == after_import == own
    flags = configured.split()
    assert "--xla_cpu_use_fusion_emitters=true" in flags
    assert "--xla_cpu_use_fusion_emitters=false" not in flags
    assert "--xla_cpu_multi_thread_eigen=false" in flags
    assert "--xla_force_host_platform_device_count=2" in flags


def test_the_command_line_checks_its_flags_before_compiling(tmp_path, capsys):
    """A bad flag ends with one line naming the flag, before any member is built."""
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    cases = [(["--omega", "-1"], "--omega -1.0: must be > 0.0 (it sets [run] omegas)"),
             (["--controller", "ibvs"], "--controller ibvs: 'ibvs' is a kinematic law"),
             (["--trajectory", "square"], "--trajectory square: use one of"),
             (["--seed", "-2"], "--seed -2: must be >= 0"),
             (["--out", str(a_file)], "is a file; give a folder"),
             (["--out", str(a_file / "sub")], "is a file, so the folder cannot be made")]
    for flags, message in cases:
        assert main(["run", "--config", os.path.join(ROOT, "configs/paper.toml"), *flags]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and message in err, (flags, err)
