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


FILES_PY = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "jdvs", "files.py")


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
                 "fig3_image_paths.png", "fig4_arm.png", "joint_motion_exp1.png",
                 "fig6_image_paths.png", "fig7_torques.png", "fig8_arm.png", "joint_motion_exp2.png",
                 "claims.md", "claims.json"):
        assert (out / name).stat().st_size > 0, name
    # no chaos compensation in this config: no ablation run, no Figs. 5 and 9
    assert summary["ablation_members"] == 0 and not (out / "fig5_arm_no_chaos_control.png").exists()
    claims = json.loads((out / "claims.json").read_text())
    assert [c["claim"][:3] for c in claims] == ["(a)", "(b)", "(c)", "(d)", "(e)", "(f)"]
    assert all(c["verdict"] in ("holds", "partly", "does not hold") for c in claims)
    rows = sweep.read_csv(str(out / "table1.csv"))
    # table1.md shows the CSV's numbers: ours (mean +- spread over seeds, status if
    # not ok) beside the paper's value of the same controller and omega
    md = (out / "table1.md").read_text().split("\n\n")[1].splitlines()[2:]
    shown = {line.split(" | ")[0].strip("| "): line.strip("| ").split(" | ")[1:] for line in md}
    by = {(r["controller"], r["omega"]): r for r in rows}
    for name, cells in shown.items():
        for j, omega in enumerate((1.0, 2.0)):
            r = by[(name, omega)]
            ours = f"{r['mean_px_error']:.2f} +- {r['mean_px_error_std']:.2f}"
            assert cells[2 * j].startswith(ours), (name, omega, cells)
            assert (r["status"] == "ok") == ("(" not in cells[2 * j])
            assert cells[2 * j + 1] == f"{r['paper_mean_px_error']:.2f}"
    assert set(shown) == {"M^-2", "DM^-2", "previous"}
    assert {r["controller"] for r in rows} == {"M^-2", "DM^-2", "previous"}
    assert all(r["seeds"] == 2 for r in rows)
    assert all(np.isfinite(r["mean_px_error"]) and r["mean_px_error_std"] > 0 for r in rows)


def test_markdown_table_cells_from_hand_made_rows():
    """Each 'ours' cell of a table's md is the row's mean image error (+- its
    spread over seeds, with the status and failure time if not ok), beside the
    paper's value; the torque table shows the RMS torques and the residual.
    Hand-made rows: every error measure differs, so a cell showing another
    one is seen."""
    from jdvs import reproduce as rp

    def row(controller, omega, mean, status="ok", failure_time=None):
        return dict(controller=controller, omega=omega, seeds=2, mean_px_error=mean,
                    mean_px_error_std=mean / 10, rms_px_error=mean + 1.5, max_px_error=mean + 7.0,
                    status=status, failure_time=failure_time, rms_torque_1=10 * mean,
                    rms_torque_minus_gravity_1=mean, periodicity_residual=mean / 100)

    rows = [row("M^-2", 1.0, 2.26), row("M^-2", 2.0, 3.5), row("previous", 1.0, 4.13),
            row("previous", 2.0, 12.0, "diverged", 3.31)]
    text = rp._markdown("table1", rows, [1.0, 2.0], "Experiment 1")
    errors, torques = [[line.strip("| ").split(" | ") for line in part.splitlines()[2:]]
                       for part in text.split("\n\n")[1:4:2]]
    paper = [f"{rp.paper_value('table1', c, w):.2f}" for c in ("M^-2", "previous") for w in (1.0, 2.0)]
    assert errors == [["M^-2", "2.26 +- 0.23", paper[0], "3.50 +- 0.35", paper[1]],
                      ["previous", "4.13 +- 0.41", paper[2], "12.00 +- 1.20 (diverged at 3.3 s)", paper[3]]]
    assert torques == [["M^-2", "22.600 [2.260]", "0.0226", "35.000 [3.500]", "0.035"],
                       ["previous", "41.300 [4.130]", "0.0413", "120.000 [12.000]", "0.12"]]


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


# 50 000 rows: one write takes ~0.3 s, so the kills below land before, inside and
# after the writer's first few writes
ROWS = 50000

# jdvs/files.py loaded on its own (it needs only the standard library and numpy):
# the writer starts in a fraction of a second instead of importing JAX
_WRITER = """
import importlib.util, sys
spec = importlib.util.spec_from_file_location("files", sys.argv[3])
sweep = importlib.util.module_from_spec(spec)
spec.loader.exec_module(sweep)
path, tag = sys.argv[1], sys.argv[2]
ROWS = int(sys.argv[4])
rows = [dict(controller=tag, omega=float(i), mean_px_error=i * 0.1) for i in range(ROWS)]
print("ready", flush=True)
while True:
    sweep.write_csv(path, rows)
    print("wrote", flush=True)
"""


def test_an_interrupted_write_leaves_the_old_file_or_the_new_one(tmp_path):
    """SIGKILL a process that keeps rewriting a large CSV: whenever it dies the
    file is complete (the old contents or the new), never truncated."""
    path = str(tmp_path / "t.csv")
    rows = [dict(controller="old", omega=float(i), mean_px_error=i * 0.1) for i in range(ROWS)]
    sweep.write_csv(path, rows)
    old = open(path).read()
    seen_new = False
    for delay in (0.05, 0.15, 0.3, 0.6, None):
        proc = subprocess.Popen([sys.executable, "-c", _WRITER, path, "new", FILES_PY, str(ROWS)],
                                stdout=subprocess.PIPE)
        # time the kill from the first write, not from the start
        assert proc.stdout.readline().strip() == b"ready"
        if delay is None:  # the last kill lands after a whole write, however slow the machine
            assert proc.stdout.readline().strip() == b"wrote"
            time.sleep(0.05)
        else:
            time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        text = open(path).read()
        lines = text.splitlines()
        assert len(lines) == ROWS + 1 and text.endswith("\n")
        assert text == old or lines[1].startswith("new,")
        seen_new |= text != old
        sweep.write_csv(path, rows)
    assert seen_new  # the writer did get through at least once: the test saw both states


class _Interrupted(Exception):
    """Stands for a kill at the rename (the kill test below does it for real)."""


@pytest.mark.parametrize("new", ["text, ünicode\n", b"\x00bytes\xff", ("parts, ", "in ", "pieces\n")],
                         ids=["str", "bytes", "parts"])
def test_atomic_write_leaves_the_old_file_whole_until_one_rename(tmp_path, monkeypatch, new):
    """Interrupted at its rename, atomic_write has not touched the old file
    (byte for byte) and holds the whole new content in another file of the
    same folder; the rename alone replaces the file, and leaves nothing else."""
    from jdvs import files

    path = str(tmp_path / "out" / "table.csv")
    files.atomic_write(path, b"old, whole\n")
    old = open(path, "rb").read()
    want = new if isinstance(new, bytes) else "".join(new).encode("utf-8")
    seen = []

    def interrupted(src, dst):
        seen.append((src, dst, open(src, "rb").read(), open(dst, "rb").read()))
        raise _Interrupted

    monkeypatch.setattr(os, "replace", interrupted)
    with pytest.raises(_Interrupted):
        files.atomic_write(path, new)
    (src, dst, src_bytes, dst_bytes), = seen
    assert dst == path and dst_bytes == old and open(path, "rb").read() == old
    assert os.path.dirname(src) == os.path.dirname(path) and not os.path.samefile(src, path)
    assert src_bytes == want  # written in full before the rename
    os.remove(src)
    monkeypatch.undo()  # the real rename
    files.atomic_write(path, new)
    assert open(path, "rb").read() == want and os.listdir(os.path.dirname(path)) == ["table.csv"]


# Runs jdvs with os.replace wrapped: at the k-th rename into the output folder the
# process kills itself (SIGKILL), after the new file was written in full to its
# temporary name and before it replaces the old one.
_KILL_AT_RENAME = r"""
import os, signal, sys
folder, k = os.path.realpath(sys.argv[1]), int(sys.argv[2])
rename, renamed = os.replace, []
def replace(src, dst):
    if os.path.dirname(os.path.realpath(dst)) == folder:
        renamed.append(os.path.basename(dst))
        if len(renamed) == k:
            print(renamed[-1], flush=True)
            os.kill(os.getpid(), signal.SIGKILL)
    return rename(src, dst)
os.replace = replace
from jdvs.cli import main
sys.exit(main(sys.argv[3:]))
"""


def test_killing_reproduce_between_a_write_and_its_rename_keeps_every_file_whole(tiny_run,
                                                                                   tmp_path):
    """Kill a rerun with other seeds (other numbers) at its 4th rename: the
    files renamed before are the new run's, whole; the one being renamed and
    those after it are the old ones, byte for byte."""
    import shutil

    cfg, first = tiny_run
    out = tmp_path / "out"
    shutil.copytree(first, out)
    before = {p: (out / p).read_bytes() for p in os.listdir(out)}
    proc = subprocess.run([sys.executable, "-c", _KILL_AT_RENAME, str(out), "4", "reproduce",
                           "--config", str(cfg), "--out", str(out), "--seed", "7", "--quiet"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    killed_at = proc.stdout.strip()
    after = {p: (out / p).read_bytes() for p in os.listdir(out) if ".tmp-" not in p}
    assert set(after) == set(before)
    assert after[killed_at] == before[killed_at]  # its new version never replaced it
    changed = sorted(p for p in after if after[p] != before[p])
    assert len(changed) == 3 and killed_at not in changed, changed  # the 3 renamed before
    for p in changed:  # whole files of the new run (seed 7)
        if p.endswith(".json"):
            assert json.loads(after[p])["config"]["run"]["seed"] == 7
        elif p.endswith(".csv"):
            rows = sweep.read_csv(str(out / p))
            assert len(rows) == 3 * 2 and all(r["seeds"] == 2 for r in rows)
        else:
            assert after[p].decode().startswith("# Experiment")
