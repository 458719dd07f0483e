"""Where the time of a jdvs step goes: per named stage, in compile and in run,
and instructions per member-step against the compiled C++ reference.

    python benchmarks/step_stages.py [--out results/bench/stages.json] [--callgrind]

For the compiled reference's loop (``jdvs.bench.cpp_loop_config``: paper_no_dfc,
M^-2, semi-implicit Euler, no noise) and the paper loop (configs/paper.toml:
DFC, manipulability term, noise), at batch 1 and 1024:

- ``compile``: trace, lower and XLA-compile seconds of the rollout program, and
  per stage the primitive equations of the traced program (what is lowered
  and compiled; benchmarks/hlo_stages.py);
- ``run``: per stage of the optimised step loop (benchmarks/hlo_stages.py)
  thunks, fusions, LAPACK calls, fused operations and bytes written per step,
  over the batch: bytes per member-step; XLA's cost analysis of the program
  (flops, bytes accessed; a loop body counted once, so about one step and the
  set-up) per member; the measured us per member-step (best of 3).
- ``callgrind`` (with ``--callgrind``; valgrind's instruction counter, which
  repeats on a noisy machine): instructions per member-step of jdvs at batch
  1 and 64 and of the C++ loop on one member. Each count is the difference of two child processes
  that differ by one more call of the same program (the program loaded from a
  persistent compilation cache warmed first, so that neither compiles), over
  the members x steps of that call. Slow: valgrind runs Python, JAX, the
  batch's build and the rollout's trace in each of the four children.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

STEPS = 1000          # plant steps per rollout (1 s at 1 kHz)
BATCHES = (1, 1024)
CALLGRIND_BATCHES = (1, 64)
CALLGRIND_STEPS = 2000


def _program(loop: str, batch: int, steps: int):
    """(jitted rollout, its arguments) of ``loop`` ('reference' or 'paper')."""
    from jdvs import bench, runner

    config = bench.cpp_loop_config() if loop == "reference" else "configs/paper.toml"
    integrator = "semi_implicit_euler" if loop == "reference" else None
    from jdvs import config as cfgmod
    c = cfgmod.as_config(config)
    b, st = bench._paper_batch(c, integrator or c.run.integrator, steps)
    fn, _ = runner.batched_rollout(st, 1, 1)
    p, par, sc, rl = bench._members(b, batch)
    return fn, (p, b.model, b.camera, par, sc, rl)


def analyse(loop: str, batch: int, seconds: dict, steps: int = STEPS) -> dict:
    """One program's compile and run rows; ``seconds``: a jdvs.bench.cache_counter()."""
    import jax
    import hlo_stages

    fn, args = _program(loop, batch, steps)
    before = dict(seconds)
    lowered = fn.lower(*args)
    compiled = lowered.compile()
    spent = {k: seconds.get(k, 0.0) - before.get(k, 0.0) for k in ("trace_s", "lower_s", "compile_s")}
    traced = fn.lower.__self__.trace(*args)  # jit's trace cache: not traced again
    run = hlo_stages.stage_counts(compiled.as_text())
    for row in run["stages"].values():
        row["bytes_out_per_member"] = row["bytes_out"] / batch
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost  # XLA counts a loop body once
    member_steps = batch * steps
    jax.block_until_ready(compiled(*args))
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t)
    return dict(loop=loop, batch=batch, steps=steps,
                compile=dict(spent,
                             jaxpr_equations=hlo_stages.jaxpr_stage_counts(traced.jaxpr)),
                run=dict(step_loop=run["stages"], loops_with_law=run["loops_with_law"],
                         xla_flops_per_member=cost.get("flops", 0.0) / batch,
                         xla_bytes_accessed_per_member=cost.get("bytes accessed", 0.0) / batch,
                         us_per_member_step=best / member_steps * 1e6))


# ---------------------------------------------------------------------------
# callgrind

def _child(loop: str, batch: int, steps: int, calls: int) -> None:
    """Build the program and call it ``calls`` times (the callgrind children)."""
    import jax
    import jdvs

    jdvs.configure_cpu(1)
    fn, args = _program(loop, batch, steps)
    for _ in range(calls):
        jax.block_until_ready(fn(*args))


def _callgrind_ir(cmd: list, env: dict) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "cg.out")
        done = subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}",
                               "--dump-instr=no", "--compress-strings=no"] + cmd,
                              capture_output=True, text=True, env=env, timeout=3600)
        if done.returncode != 0:
            raise RuntimeError(f"callgrind {' '.join(cmd)}: {done.stderr[-2000:]}")
        for line in open(out):
            if line.startswith("totals:") or line.startswith("summary:"):
                return int(line.split()[1])
    raise RuntimeError("callgrind wrote no totals")


def callgrind(progress) -> dict:
    import shutil
    import numpy as np
    from jdvs import bench, reference_cpp
    from jdvs import batch as bt

    if not shutil.which("valgrind"):
        return dict(available=False, reason="no valgrind on this machine")
    out = dict(available=True, steps=CALLGRIND_STEPS, jdvs={}, cpp={})
    with tempfile.TemporaryDirectory() as cache:
        # the children load the program from this cache (the parent compiles cold, with it off)
        env = dict(os.environ, JDVS_COMPILATION_CACHE="1", JDVS_COMPILATION_CACHE_DIR=cache,
                   PYTHONHASHSEED="0",
                   JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                   JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
        for batch in CALLGRIND_BATCHES:
            child = [sys.executable, os.path.abspath(__file__), "--child", "reference", str(batch),
                     str(CALLGRIND_STEPS)]
            subprocess.run(child + ["1"], check=True, env=env, capture_output=True)  # warm the cache
            ir = [_callgrind_ir(child + [str(k)], env) for k in (1, 2)]
            out["jdvs"][str(batch)] = dict(ir_one_call=ir[0], ir_two_calls=ir[1],
                                           ir_per_member_step=(ir[1] - ir[0]) / (batch * CALLGRIND_STEPS))
            progress(f"callgrind jdvs batch {batch}: "
                     f"{out['jdvs'][str(batch)]['ir_per_member_step']:.4g} instructions/member-step")
    c = bench.cpp_loop_config()
    b = bt.build(c)
    try:
        info = reference_cpp.build(b.model.n, int(np.asarray(b.scenario.targets).shape[1]))
    except reference_cpp.Unavailable as err:
        out["cpp"] = dict(available=False, reason=str(err))
        return out
    _, st = bench._paper_batch(c, "semi_implicit_euler", CALLGRIND_STEPS)
    with tempfile.TemporaryDirectory() as tmp:
        inp = os.path.join(tmp, "input.txt")
        bench._cpp_input(b, st, 0, inp)
        base = [info["binary"], inp, "--members", "1", "--threads", "1", "--repeats"]
        ir = [_callgrind_ir(base + [str(k)], dict(os.environ)) for k in (1, 2)]
    out["cpp"] = dict(ir_one_run=ir[0], ir_two_runs=ir[1],
                      ir_per_member_step=(ir[1] - ir[0]) / CALLGRIND_STEPS, flags=info.get("flags"))
    progress(f"callgrind C++: {out['cpp']['ir_per_member_step']:.4g} instructions/member-step")
    out["jdvs_over_cpp"] = {k: v["ir_per_member_step"] / out["cpp"]["ir_per_member_step"]
                            for k, v in out["jdvs"].items()}
    return out


def stage_table(rows: list) -> list:
    """One record per stage: thunks per step of each program, the paper loop's
    fused operations and bytes written per member-step at batch 1, and its
    traced equations (docs/performance.md's table)."""
    label = lambda r: f"{r['loop']}_{r['batch']}"
    by = {label(r): r for r in rows}
    stages = sorted({s for r in rows for s in r["run"]["step_loop"]} - {"total"}) + ["total"]
    out = []
    for st in stages:
        rec = dict(stage=st)
        for key, r in by.items():
            rec[f"{key}_thunks"] = r["run"]["step_loop"].get(st, {}).get("thunks", 0)
        paper = by.get("paper_1")
        if paper is not None:
            row = paper["run"]["step_loop"].get(st, {})
            rec.update(paper_1_fused_ops=row.get("fused_ops", 0),
                       paper_1_bytes=row.get("bytes_out_per_member", 0),
                       paper_equations=paper["compile"]["jaxpr_equations"].get(st, 0))
        out.append(rec)
    return out


def summary(rows: list) -> dict:
    """The figures docs/performance.md quotes: ns per thunk of the reference loop
    at batch 1 (its time per step over its thunks per step), and the paper loop's
    plant thunks at batch 1."""
    by = {(r["loop"], r["batch"]): r for r in rows}
    out = {}
    ref = by.get(("reference", 1))
    if ref is not None:
        out["batch1_ns_per_thunk"] = (1e3 * ref["run"]["us_per_member_step"]
                                      / ref["run"]["step_loop"]["total"]["thunks"])
    paper = by.get(("paper", 1))
    if paper is not None:
        out["paper_plant_thunks"] = sum(v["thunks"] for k, v in paper["run"]["step_loop"].items()
                                        if k.startswith("plant"))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="results/bench/stages.json")
    ap.add_argument("--callgrind", action="store_true", help="add the instruction counts (slow)")
    ap.add_argument("--only", choices=("programs", "callgrind"),
                    help="redo one part, keeping the other from the existing --out file "
                         "(callgrind's counts do not depend on other load; the timings do)")
    ap.add_argument("--child", nargs=4, metavar=("LOOP", "BATCH", "STEPS", "CALLS"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        _child(args.child[0], int(args.child[1]), int(args.child[2]), int(args.child[3]))
        return 0
    os.environ["JDVS_COMPILATION_CACHE"] = "0"  # every program compiles cold here
    import jdvs
    from jdvs import bench
    from jdvs.files import write_json

    jdvs.configure_cpu(1)
    seconds = bench.cache_counter()
    say = lambda msg: print(msg, file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    old = {}
    if args.only:
        with open(args.out) as fh:
            old = json.load(fh)
    rows = old.get("programs", []) if args.only == "callgrind" else []
    for loop in ("reference", "paper") if args.only != "callgrind" else ():
        for batch in BATCHES:
            rows.append(analyse(loop, batch, seconds))
            r = rows[-1]
            say(f"{loop} batch {batch}: {r['run']['step_loop']['total']['thunks']} thunks/step, "
                f"{r['run']['us_per_member_step']:.3g} us/member-step, "
                f"compile {r['compile']['compile_s']:.1f} s")
    if args.only == "programs":
        grind = old["callgrind"]
    else:
        grind = callgrind(say) if args.callgrind or args.only == "callgrind" else dict(available=False, reason="not asked for (--callgrind)")
    result = dict(command="python benchmarks/step_stages.py", devices=1, programs=rows,
                  table=stage_table(rows), callgrind=grind, **summary(rows))
    result["wall_s"] = time.perf_counter() - t0 + (old.get("wall_s", 0.0) if args.only else 0.0)
    write_json(args.out, result)
    say(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
