"""Several processes (jdvs.distributed) against one, and sweeps that stream to
disk and resume (jdvs.stream): every run is a jdvs command in its own
process, started with a localhost coordinator as benchmarks/distributed.py
does (the larger runs of the acceptance are there)."""

import csv
import importlib.util
import json
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from jdvs import batch as bt
from jdvs import config as cfgmod
from jdvs import distributed, runner, sweep, tune

ROOT = os.path.join(os.path.dirname(__file__), "..")
_spec = importlib.util.spec_from_file_location("bench_distributed",
                                               os.path.join(ROOT, "benchmarks", "distributed.py"))
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _sweep(config, out, processes, *extra):
    os.makedirs(out, exist_ok=True)
    r = bench.launch(bench.sweep_argv(config, out, 1) + list(extra), processes, log_dir=out,
                     timeout_s=300)
    assert r["rcs"] == [0] * processes, open(r["logs"][-1]).read()[-2000:]
    return r


def test_two_processes_give_the_one_process_sweep(tmp_path):
    """Same members, statuses and failure times (some members diverge), and
    metrics equal to 1e-9; only process 0 writes. The one-process run is
    this test's own (the same program as ``jdvs sweep --devices 1``)."""
    sweep.run_sweep(bench.SWEEP_CONFIG, str(tmp_path / "one"), progress=False, devices=1)
    _sweep(bench.SWEEP_CONFIG, str(tmp_path / "two"), 2)
    a, b = _rows(tmp_path / "one" / "sweep.csv"), _rows(tmp_path / "two" / "sweep.csv")
    assert len(a) == len(b) == 32
    key = lambda r: (r["member"], r["controller"], r["omega"], r["trajectory"], r["seed"],
                     r["status"], r["failure_time"])
    assert [key(r) for r in a] == [key(r) for r in b]
    failed = [r for r in a if r["status"] != "ok"]
    assert failed and all(r["failure_time"] for r in failed)  # the comparison covers failures
    numbers = [k for k in a[0] if k.startswith(("mean_", "rms_", "max_", "peak_"))]
    for x, y in zip(a, b):
        if x["status"] == "ok":
            np.testing.assert_allclose([float(x[k]) for k in numbers], [float(y[k]) for k in numbers],
                                       rtol=1e-9, atol=0)
    with open(tmp_path / "two" / "sweep.json") as fh:
        s = json.load(fh)
    assert s["processes"] == 2 and s["devices"] == 2
    assert not [f for f in os.listdir(tmp_path / "two") if ".tmp-" in f]


# its own group: the longest test here runs beside the file's other tests, on the other worker
@pytest.mark.xdist_group("test_distributed_tune")
def test_a_tuning_step_on_two_processes_equals_one_process(tmp_path):
    """jdvs.tune.first_update: J, the masked mean gradient and theta after one
    Adam step, 2 processes x 1 device against 1 process (this one), to 1e-9."""
    path = str(tmp_path / "tune2.json")
    r = bench.launch([os.path.join(ROOT, "benchmarks", "distributed.py"), "--worker", "tune",
                      "--config", bench.TUNE_CONFIG, "--out", path], 2,
                     log_dir=str(tmp_path), timeout_s=300)
    assert r["rcs"] == [0, 0], open(r["logs"][-1]).read()[-2000:]
    with open(path) as fh:
        out = {1: tune.first_update(bench.TUNE_CONFIG, devices=1), 2: json.load(fh)}
    assert out[2]["processes"] == 2 and out[2]["devices"] == 2 and out[2]["members"] == 2
    flat = lambda d: np.concatenate([np.ravel(d[k]) for k in sorted(d)])
    for field in ("theta", "gradient"):
        np.testing.assert_allclose(flat(out[2][field]), flat(out[1][field]), rtol=1e-9, atol=1e-12)
    assert abs(out[2]["loss"] - out[1]["loss"]) <= 1e-9 * abs(out[1]["loss"])
    # the step moved theta (a zero gradient would make the comparison empty)
    assert np.all(np.abs(flat(out[1]["theta"]) - flat(out[1]["start"])) > 1e-6)


def _first_done_chunks(p, manifest, timeout_s, poll_s=0.01):
    """(done, chunks) from the streamed sweep's manifest once a chunk is done
    or the process has ended ([], None if it never wrote one). Polls every
    ``poll_s`` s; past ``timeout_s`` s the process is killed and the test fails."""
    deadline = time.monotonic() + timeout_s
    while p.poll() is None:
        try:
            with open(manifest) as fh:
                m = json.load(fh)
            if m["done"]:
                return m["done"], m["chunks"]
        except (OSError, ValueError):  # not written yet, or caught mid-replace
            pass
        if time.monotonic() > deadline:
            p.kill()
            p.wait()
            pytest.fail(f"no chunk done in {manifest} after {timeout_s} s: the sweep was killed")
        time.sleep(poll_s)
    return [], None


def test_a_killed_sweep_resumes_to_the_uninterrupted_table(tmp_path):
    """SIGKILL once some chunks are done, --resume: sweep.csv equals an
    uninterrupted run's byte for byte, every member once; a resume with
    another config is refused in one line."""
    cfg = bench.large_config(str(tmp_path / "large.toml"), seeds=10, omegas=10, chunk_size=125)
    full, cut = str(tmp_path / "full"), str(tmp_path / "cut")
    # the uninterrupted run in this process: its program, in the suite's compilation
    # cache, is the one the jdvs commands below load
    sweep.run_sweep(cfg, full, progress=False, devices=1)
    os.makedirs(cut)
    p = subprocess.Popen([sys.executable] + bench.sweep_argv(cfg, cut, 1), cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    done, chunks = _first_done_chunks(p, os.path.join(cut, "manifest.json"), timeout_s=300)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert p.returncode == -signal.SIGKILL and 0 < len(done) < chunks == 12
    _sweep(cfg, cut, 1, "--resume")
    with open(os.path.join(cut, "sweep.json")) as fh:
        s = json.load(fh)
    assert s["chunks_resumed"] >= len(done) and s["chunks_resumed"] + s["chunks_run"] == chunks
    with open(os.path.join(full, "sweep.csv")) as fa, open(os.path.join(cut, "sweep.csv")) as fb:
        assert fa.read() == fb.read()
    ids = [int(r["member"]) for r in _rows(os.path.join(cut, "sweep.csv"))]
    assert ids == list(range(1400))
    # another config (a longer run) must not be resumed from these chunks
    changed = cfg.replace(".toml", "_changed.toml")
    with open(cfg) as fh, open(changed, "w") as out:
        out.write(fh.read().replace("duration = 0.01", "duration = 0.02", 1))
    r = subprocess.run([sys.executable] + bench.sweep_argv(changed, cut, 1) + ["--resume"], cwd=ROOT,
                       capture_output=True, text=True)
    err = [line for line in r.stderr.splitlines() if line.strip()]
    assert r.returncode == 2 and len(err) == 1, r.stderr
    assert "--resume" in err[0] and "another config" in err[0]


def test_a_process_that_cannot_reach_its_coordinator_stops_in_one_line(tmp_path):
    r = bench.unreachable(str(tmp_path), timeout_s=5)
    assert r["rc"] == 2 and r["stderr_lines"] == 1, r
    assert "did not all join the coordinator" in r["stderr"][0]
    assert 5 <= r["wall_s"] < 5 + 60  # the stated timeout, plus starting Python and JAX


def test_peers_from_the_environment():
    env = dict(JDVS_COORDINATOR="10.0.0.1:1234", JDVS_NUM_PROCESSES="4", JDVS_PROCESS_ID="3")
    assert distributed.peers_from_env(env) == distributed.Peers(3, 4, "10.0.0.1:1234")
    assert distributed.peers_from_env({}) is None
    with pytest.raises(ValueError, match="JDVS_PROCESS_ID not set"):
        distributed.peers_from_env(dict(env, JDVS_PROCESS_ID=""))
    with pytest.raises(ValueError, match="must be in 0 .. JDVS_NUM_PROCESSES - 1 = 3"):
        distributed.peers_from_env(dict(env, JDVS_PROCESS_ID="4"))
    with pytest.raises(ValueError, match="expected host:port"):
        distributed.peers_from_env(dict(env, JDVS_COORDINATOR="10.0.0.1"))


def test_members_built_alone_equal_their_rows_of_the_whole_batch():
    """build_members (one chunk, one process's rows) against build (all of
    them): the same leaves, member for member, with model errors and noise
    drawn per seed."""
    c = cfgmod.load(bench.SWEEP_CONFIG)
    c = cfgmod.replace(c, "realism", mass_rel=0.1)
    whole = bt.build(c)
    ids = [31, 0, 17, 5]
    part = bt.build_members(bt.plan(c), ids)
    assert part.members == [whole.members[i] for i in ids]
    for field in ("plant", "params", "scenario", "realism"):
        for x, y in zip(jax.tree.leaves(getattr(part, field)), jax.tree.leaves(getattr(whole, field))):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y)[ids])
    # which member is in which chunk does not depend on the device count
    assert {runner.chunk_layout(100, 30, d)[0] for d in (1, 2, 3, 7)} == {30}
