"""Several processes on one machine (CPU, one device each, a localhost
coordinator) against one process: the same sweep, the same tuning step, a
killed and resumed large sweep, memory against member count, throughput, and
a process that cannot reach its coordinator.

    python benchmarks/distributed.py [--processes 2] [--out results/bench] [--quick]

writes ``OUT/distributed.json``. Every run is a ``jdvs`` command in its own
process, started as a user would (``JDVS_COORDINATOR``, ``JDVS_NUM_PROCESSES``,
``JDVS_PROCESS_ID``; ``--distributed``). ``--worker tune`` is the one step of
``jdvs tune`` that each process runs for the tuning comparison
(:func:`jdvs.tune.first_update`).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "tests", "data")
SWEEP_CONFIG = os.path.join(DATA, "distributed_sweep.toml")   # 32 members, some diverge
TUNE_CONFIG = os.path.join(DATA, "distributed_tune.toml")     # 2 training members
METRICS = ("mean_px_error", "rms_px_error", "max_px_error", "periodicity_residual")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(argv: list, processes: int, *, log_dir: str, timeout_s: float = 600.0,
           env: dict | None = None) -> dict:
    """``argv`` (after ``python``) in ``processes`` processes joined by a
    localhost coordinator (one process: plain, without --distributed).
    Returns the exit codes, wall time (s) and the logs' paths."""
    port = free_port()
    procs, logs = [], []
    t0 = time.perf_counter()
    for i in range(processes):
        e = dict(os.environ, **(env or {}))
        cmd = [sys.executable] + argv
        if processes > 1:
            e.update(JDVS_COORDINATOR=f"127.0.0.1:{port}", JDVS_NUM_PROCESSES=str(processes),
                     JDVS_PROCESS_ID=str(i))
            cmd.append("--distributed")
        logs.append(os.path.join(log_dir, f"process{i}.log"))
        with open(logs[-1], "w") as fh:
            procs.append(subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=e, cwd=ROOT))
    rcs = []
    for p in procs:
        try:
            rcs.append(p.wait(timeout=max(1.0, timeout_s - (time.perf_counter() - t0))))
        except subprocess.TimeoutExpired:
            p.kill()
            rcs.append("timeout")
    return dict(rcs=rcs, wall_s=time.perf_counter() - t0, logs=logs)


def sweep_argv(config: str, out: str, devices: int) -> list:
    return ["-m", "jdvs.cli", "sweep", "--config", config, "--out", out, "--devices", str(devices),
            "--quiet"]


def read_rows(path: str) -> list:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def compare_rows(a: list, b: list) -> dict:
    """Same members, statuses and failure times; the largest metric difference."""
    same_members = [(r["member"], r["controller"], r["omega"], r["trajectory"], r["seed"]) for r in a] == \
                   [(r["member"], r["controller"], r["omega"], r["trajectory"], r["seed"]) for r in b]
    same_status = all(x["status"] == y["status"] and x["failure_time"] == y["failure_time"]
                      for x, y in zip(a, b))
    worst = 0.0
    for x, y in zip(a, b):
        if x["status"] != "ok":
            continue
        for k in [*METRICS, *(c for c in x if c.startswith(("rms_torque_", "peak_torque_")))]:
            if x[k] != y[k]:
                worst = max(worst, abs(float(x[k]) - float(y[k])) / max(1.0, abs(float(x[k]))))
    return dict(members=len(a), same_members=same_members and len(a) == len(b),
                same_status_and_failure_time=same_status,
                failed_members=sum(r["status"] != "ok" for r in a), max_metric_diff=worst)


def three_ways(work: str, name: str, config: str, processes: int) -> dict:
    """The sweep of ``config`` as 1 process x 1 device, 1 x N and N x 1: per
    layout, the exit codes, wall time (s), ``sweep.json`` and folder."""
    runs = {}
    for layout, procs, devs in (("1x1", 1, 1), (f"1x{processes}", 1, processes),
                                (f"{processes}x1", processes, 1)):
        out = os.path.join(work, f"{name}_{layout}")
        os.makedirs(out, exist_ok=True)
        r = launch(sweep_argv(config, out, devs), procs, log_dir=out)
        with open(os.path.join(out, "sweep.json")) as fh:
            runs[layout] = dict(rcs=r["rcs"], wall_s=r["wall_s"], summary=json.load(fh), out=out)
    return runs


def sweep_comparison(work: str, processes: int) -> dict:
    """The same sweep in the three layouts, each against one process x 1 device."""
    runs = three_ways(work, "sweep", SWEEP_CONFIG, processes)
    base = read_rows(os.path.join(runs["1x1"]["out"], "sweep.csv"))
    return {layout: dict(rcs=v["rcs"], wall_s=v["wall_s"], run_s=v["summary"]["run_s"],
                         **compare_rows(base, read_rows(os.path.join(v["out"], "sweep.csv"))))
            for layout, v in runs.items()}


def tune_comparison(work: str, processes: int) -> dict:
    """One tuning step in one process and in N processes."""
    res = {}
    for procs in (1, processes):
        path = os.path.join(work, f"tune_{procs}.json")
        r = launch([os.path.abspath(__file__), "--worker", "tune", "--config", TUNE_CONFIG,
                    "--out", path], procs, log_dir=work)
        with open(path) as fh:
            res[procs] = dict(rcs=r["rcs"], wall_s=r["wall_s"], **json.load(fh))
    flat = lambda d: [v for k in sorted(d) for v in (d[k] if isinstance(d[k], list) else [d[k]])]
    one, many = res[1], res[processes]
    diff = lambda a, b: max(abs(x - y) for x, y in zip(flat(a), flat(b)))
    return dict(one_process=one, processes=many, max_theta_diff=diff(one["theta"], many["theta"]),
                max_gradient_diff=diff(one["gradient"], many["gradient"]),
                loss_diff=abs(one["loss"] - many["loss"]))


def large_config(path: str, seeds: int, omegas: int, duration: float = 0.01,
                 chunk_size: int = 2000) -> str:
    """A config of 7 controllers x ``omegas`` speeds x 2 paths x ``seeds``
    short members (``duration`` s) at ``path``."""
    text = f"""[run]
duration = {duration}
record_dt = {min(duration, 0.5)}
controllers = ["M^-2", "DM^-2", "M^-1", "DM^-1", "I", "D", "previous"]
omegas = [{", ".join(f"{1.0 + 0.01 * i:.2f}" for i in range(omegas))}]
trajectories = ["circle", "rounded_square"]
seeds = {seeds}
chunk_size = {chunk_size}
"""
    with open(path, "w") as fh:
        fh.write(text)
    return path


def kill_and_resume(work: str, members_target: int = 20_000) -> dict:
    """A sweep of >= ``members_target`` members, SIGKILLed once some chunks are
    done, resumed; against an uninterrupted run. And a resume with another
    config, refused."""
    omegas = 10
    seeds = math.ceil(members_target / (7 * 2 * omegas))
    cfg = large_config(os.path.join(work, "large.toml"), seeds, omegas)
    full, cut = os.path.join(work, "large_full"), os.path.join(work, "large_cut")
    r_full = launch(sweep_argv(cfg, full, 1), 1, log_dir=work)
    os.makedirs(cut, exist_ok=True)
    p = subprocess.Popen([sys.executable] + sweep_argv(cfg, cut, 1), cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    manifest = os.path.join(cut, "manifest.json")
    done_at_kill, chunks = 0, None
    while p.poll() is None:
        try:
            with open(manifest) as fh:
                m = json.load(fh)
            chunks, done_at_kill = m["chunks"], len(m["done"])
        except (OSError, ValueError):
            pass
        if chunks and 0 < done_at_kill:
            p.send_signal(signal.SIGKILL)
            break
        time.sleep(0.02)
    p.wait()
    killed = p.returncode == -signal.SIGKILL
    r_resume = launch(sweep_argv(cfg, cut, 1) + ["--resume"], 1, log_dir=work)
    with open(os.path.join(cut, "sweep.json")) as fh:
        resumed = json.load(fh)
    a, b = read_rows(os.path.join(full, "sweep.csv")), read_rows(os.path.join(cut, "sweep.csv"))
    ids = [int(r["member"]) for r in b]
    with open(os.path.join(full, "sweep.csv")) as fa, open(os.path.join(cut, "sweep.csv")) as fb:
        identical = fa.read() == fb.read()
    # a resume with a changed config: refused with one line
    changed = cfg.replace(".toml", "_changed.toml")
    with open(cfg) as fh, open(changed, "w") as out:
        out.write(fh.read().replace("duration = 0.01", "duration = 0.02", 1))
    refused = subprocess.run([sys.executable] + sweep_argv(changed, cut, 1) + ["--resume"], cwd=ROOT,
                             capture_output=True, text=True)
    return dict(members=len(a), chunks=chunks, killed_by_sigkill=killed,
                chunks_done_at_kill=done_at_kill, chunks_resumed=resumed["chunks_resumed"],
                chunks_run_after_resume=resumed["chunks_run"], uninterrupted_wall_s=r_full["wall_s"],
                resume_wall_s=r_resume["wall_s"], rows=len(b), unique_ids=len(set(ids)),
                ids_are_0_to_n=sorted(ids) == list(range(len(a))), csv_identical=identical,
                changed_config_rc=refused.returncode,
                changed_config_error=refused.stderr.strip().splitlines()[-1:],
                changed_config_error_lines=len(refused.stderr.strip().splitlines()))


def peak_rss(work: str, members: int) -> dict:
    """Peak resident memory (MB) of a ``jdvs sweep`` of ``members`` short members."""
    omegas = 20
    seeds = math.ceil(members / (7 * 2 * omegas))
    cfg = large_config(os.path.join(work, f"rss_{members}.toml"), seeds, omegas, chunk_size=5000)
    out = os.path.join(work, f"rss_{members}")
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable] + sweep_argv(cfg, out, 1), cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, status, usage = os.wait4(p.pid, 0)
    return dict(members=7 * 2 * omegas * seeds, peak_rss_mb=usage.ru_maxrss / 1024,
                rc=os.waitstatus_to_exitcode(status), wall_s=time.perf_counter() - t0)


def memory(work: str, small: int, big: int) -> dict:
    out = dict(small=peak_rss(work, small), large=peak_rss(work, big))
    out["difference_mb"] = out["large"]["peak_rss_mb"] - out["small"]["peak_rss_mb"]
    return out


def throughput(work: str, processes: int, quick: bool) -> dict:
    """Plant steps per second of one sweep in 4 chunks, in the three layouts:
    after the first chunk (which compiles) and over the whole command."""
    omegas, seeds, duration = (4, 4, 1.0) if quick else (8, 8, 2.0)
    members = 7 * 2 * omegas * seeds
    cfg = large_config(os.path.join(work, "throughput.toml"), seeds, omegas, duration=duration,
                       chunk_size=members // 4)
    per_member = round(duration / 0.001)
    out = {}
    for layout, v in three_ways(work, "throughput", cfg, processes).items():
        s = v["summary"]
        steady = (s["members"] - members // 4) * per_member / max(s["run_s"] - s["compile_s"], 1e-9)
        out[layout] = dict(rcs=v["rcs"], members=s["members"], chunks=s["chunks"], wall_s=v["wall_s"],
                           run_s=s["run_s"], first_chunk_s=s["compile_s"],
                           steps_per_s_after_first_chunk=steady,
                           steps_per_s_wall=s["members"] * per_member / v["wall_s"])
    return out


def unreachable(work: str, timeout_s: int = 10) -> dict:
    """A process whose coordinator never answers: exit code, time, stderr lines."""
    port = free_port()
    env = dict(os.environ, JDVS_COORDINATOR=f"127.0.0.1:{port}", JDVS_NUM_PROCESSES="2",
               JDVS_PROCESS_ID="1", JDVS_CONNECT_TIMEOUT_S=str(timeout_s))
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable] + sweep_argv(SWEEP_CONFIG, os.path.join(work, "never"), 1)
                       + ["--distributed"], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=timeout_s + 120)
    lines = [line for line in r.stderr.strip().splitlines() if line.strip()]
    return dict(timeout_s=timeout_s, rc=r.returncode, wall_s=time.perf_counter() - t0,
                stderr_lines=len(lines), stderr=lines[-1:])


def tune_worker(config: str, out: str, distributed: bool) -> None:
    from jdvs.cpu import configure_cpu

    configure_cpu(devices=1)  # the flags of every jdvs command, one device per process
    if distributed:
        from jdvs.cli import _start_distributed

        _start_distributed()
    from jdvs import files, tune

    files.write_json(out, tune.first_update(config))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--out", default=os.path.join(ROOT, "results", "bench"))
    ap.add_argument("--quick", action="store_true", help="smaller throughput and memory runs")
    ap.add_argument("--worker", choices=("tune",), help=argparse.SUPPRESS)
    ap.add_argument("--config", help=argparse.SUPPRESS)
    ap.add_argument("--distributed", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker == "tune":
        tune_worker(args.config, args.out, args.distributed)
        return 0
    import jax

    from jdvs.files import write_json

    n = args.processes
    t0 = time.perf_counter()
    path = os.path.join(args.out, "distributed.json")
    small, big = (2_000, 20_000) if args.quick else (10_000, 100_000)
    stages = (("sweep", lambda w: sweep_comparison(w, n)),
              ("tune_step", lambda w: tune_comparison(w, n)),
              ("unreachable_coordinator", unreachable),
              ("kill_and_resume", kill_and_resume),
              ("memory", lambda w: memory(w, small, big)),
              ("throughput", lambda w: throughput(w, n, args.quick)))
    report = dict(machine=dict(cpu_cores=os.cpu_count(), jax=jax.__version__, backend="cpu",
                               processes=n, devices_per_process=1), complete=False)
    with tempfile.TemporaryDirectory() as work:
        for name, stage in stages:  # the report is written after every stage: a failure keeps the rest
            report[name] = stage(work)
            report["wall_s"] = time.perf_counter() - t0
            write_json(path, report)
    report["complete"] = True
    write_json(path, report)
    print(json.dumps({k: v for k, v in report.items() if k != "machine"}, indent=1, default=str)[:4000])
    return 0


if __name__ == "__main__":
    sys.exit(main())
