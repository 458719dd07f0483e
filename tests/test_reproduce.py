"""`jdvs reproduce` on a tiny config: files, one compilation, exact round
trips, the echoed config, and interrupt safety."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from jdvs import config, sweep
from jdvs.cli import main

# semi-implicit Euler: files, compilations, round trips and interrupts do not
# depend on the integrator, and its program compiles faster than RK4's (still
# > 10 s from start to the first file written: the kill test's 6 s holds)
TINY = """
[run]
duration = 0.4
integrator = "semi_implicit_euler"
record_dt = 0.01
controllers = ["M^-2", "DM^-2", "previous"]
omegas = [1.0, 2.0]
trajectories = ["circle", "rounded_square"]
seeds = 2
chunk_size = 5          # 24 members -> 5 chunks, the last one padded
[realism]
pixel_noise_std = 0.3
depth_scale = 1.02
"""


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("rep")
    cfg = d / "tiny.toml"
    cfg.write_text(TINY)
    out = d / "out"
    assert main(["reproduce", "--config", str(cfg), "--out", str(out), "--quiet"]) == 0
    return cfg, out


def test_reproduce_writes_tables_and_figures_with_one_compilation(tiny_run):
    _, out = tiny_run
    summary = json.loads((out / "reproduce.json").read_text())
    assert summary["compilations"] == 1
    assert summary["members"] == 3 * 2 * 2 * 2
    for name in ("table1.csv", "table1.md", "table1.json", "table2.csv", "table2.md", "table2.json",
                 "fig3_image_paths.png", "fig4_arm.png", "fig5_joint_motion.png",
                 "fig6_image_paths.png", "fig7_torques.png", "fig8_arm.png", "fig9_joint_motion.png"):
        assert (out / name).stat().st_size > 0, name
    md = (out / "table1.md").read_text()
    assert "| M^-2 |" in md and "2.12" in md  # the paper's value beside ours (M^-2 at omega 1)
    rows = sweep.read_csv(str(out / "table1.csv"))
    assert {r["controller"] for r in rows} == {"M^-2", "DM^-2", "previous"}
    assert all(r["seeds"] == 2 for r in rows)
    assert all(np.isfinite(r["mean_px_error"]) and r["mean_px_error_std"] > 0 for r in rows)


def test_seed_flag_shifts_every_draw_and_still_makes_the_figures(tiny_run, tmp_path):
    cfg, out = tiny_run
    shifted = tmp_path / "seed7"
    assert main(["reproduce", "--config", str(cfg), "--out", str(shifted), "--seed", "7", "--quiet"]) == 0
    rows = sweep.read_csv(str(shifted / "table1.csv"))
    base = {(r["controller"], r["omega"]): r for r in sweep.read_csv(str(out / "table1.csv"))}
    assert all(r["seeds"] == 2 for r in rows)
    # other noise draws (seeds 7, 8 instead of 0, 1): other errors, same members
    assert any(r["mean_px_error"] != base[(r["controller"], r["omega"])]["mean_px_error"] for r in rows)
    summary = json.loads((shifted / "reproduce.json").read_text())
    assert summary["config"]["run"]["seed"] == 7 and summary["config_path"] == str(cfg)
    assert (shifted / "fig3_image_paths.png").stat().st_size > 0


def test_csv_and_json_round_trip_exactly(tiny_run):
    _, out = tiny_run
    for table in ("table1", "table2"):
        csv_rows = sweep.read_csv(str(out / f"{table}.csv"))
        js = json.loads((out / f"{table}.json").read_text())
        fix = lambda v: float("inf") if v == "inf" else v
        js_rows = [{k: fix(v) for k, v in r.items()} for r in js["rows"]]
        assert csv_rows == js_rows  # bit-exact floats through repr / json


def test_echoed_config_rebuilds_the_same_run(tiny_run):
    cfg_path, out = tiny_run
    js = json.loads((out / "table1.json").read_text())
    echoed = config.from_echo(js["config"])
    original = config.load(str(cfg_path))
    assert echoed == original
    a, b = sweep.build(echoed), sweep.build(original)
    assert a.members == b.members and a.settings == b.settings
    for x, y in zip(jax.tree.leaves((a.params, a.scenario, a.realism, a.plant)),
                    jax.tree.leaves((b.params, b.scenario, b.realism, b.plant))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_bad_config_exits_2_with_one_line(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text("[controller]\nK_p = 0.1\n")
    assert main(["reproduce", "--config", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "did you mean 'K_P'" in err


_WRITER = """
import sys
from jdvs import sweep
path, tag = sys.argv[1], sys.argv[2]
rows = [dict(controller=tag, omega=float(i), mean_px_error=i * 0.1) for i in range(200000)]
print("ready", flush=True)
while True:
    sweep.write_csv(path, rows)
"""


def test_an_interrupted_write_leaves_the_old_file_or_the_new_one(tmp_path):
    """SIGKILL a process that keeps rewriting a large CSV: whenever it dies the
    file is complete (the old contents or the new), never truncated."""
    path = str(tmp_path / "t.csv")
    rows = [dict(controller="old", omega=float(i), mean_px_error=i * 0.1) for i in range(200000)]
    sweep.write_csv(path, rows)
    old = open(path).read()
    seen_new = False
    for delay in (0.1, 0.5, 1.0, 1.5, 2.0):
        proc = subprocess.Popen([sys.executable, "-c", _WRITER, path, "new"], stdout=subprocess.PIPE)
        # time the kill from the first write, not from the start: importing jdvs
        # (jax) takes from under 1 s to several on a loaded machine
        assert proc.stdout.readline().strip() == b"ready"
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        text = open(path).read()
        lines = text.splitlines()
        assert len(lines) == 200001 and text.endswith("\n")
        assert text == old or lines[1].startswith("new,")
        seen_new |= text != old
        sweep.write_csv(path, rows)
    assert seen_new  # the writer did get through at least once: the test saw both states


def test_killing_reproduce_mid_sweep_leaves_the_old_results(tiny_run, tmp_path):
    cfg, out = tiny_run
    before = {p: (out / p).read_bytes() for p in os.listdir(out)}
    proc = subprocess.Popen([sys.executable, "-m", "jdvs.cli", "reproduce", "--config", str(cfg),
                             "--out", str(out), "--quiet"])
    time.sleep(6.0)  # importing, building or compiling: before any file is replaced
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    after = {p: (out / p).read_bytes() for p in os.listdir(out)}
    assert after == before
