"""Compile time of a tuning gradient with and without the closed-form
derivative of the law's least-squares solve (the custom JVP of
``optimal._damped_min_norm``; issue 40, item 4).

Arms: configs/panda.toml (7 joints, 3 points: a 6-row task, B^+ of a 6 x 7
B) and configs/tune.toml (the paper's 3R, 1 point: 2 x 3). Objective: the
mean pixel error of one member's DURATION s rollout (the config's ``[tune]
controller``, the circle at OMEGA rad/s, one seed, smooth saturation,
``freeze_on = "divergence"``), as a function of three log-scales of the
gains (K_P, K_D, k_Dr), built from jdvs.batch.build + jdvs.sim.rollout +
jdvs.metrics.compute_metrics and vmapped over the member axis as jdvs tune
does. Modes:

* ``forward``: ``jax.jacfwd`` over the three scales (no checkpoint);
* ``reverse``: ``jax.grad``, checkpointed as jdvs tune does (nested three
  levels when DFC is on, the Panda's case; per step otherwise).

Variants, each compiled in a fresh process:

* ``custom``: the code as it is (the closed-form rule);
* ``plain``: ``optimal._damped_min_norm`` replaced by ``_plain_min_norm``,
  i.e. autodiff through the unrolled Gram-Schmidt (the code before the rule);
* ``cholesky`` (only with ``--variants``): the rule, with ``[run]
  weight_factor = "cholesky"`` (R = M D^-1/2 for DM^-2: no eigh, no
  spd_power): against ``custom`` it is what spd_power's eigh and its
  Daleckii-Krein JVP still cost in the loop.

Kernels (``kernels``, one more process): the same compile of each kernel
alone, vmapped over KERNEL_BATCH members, the derivative (``jacfwd`` and
``grad``) of sum(sin(outputs)) in all inputs: the solve at the Panda's
6 x 7 with a null-space torque, by the rule and by the plain QR (its
reverse mode, 1.5-2.5 min alone, only with ``--kernels all``); and
spd_power at 7 x 7 (LAPACK's eigh) and 3 x 3 (the unrolled Jacobi), in M
and the power p (its custom JVP; item 4 of the issue).

Timed: ``jax.jit(f).trace(...).lower()`` (tracing and AD: ``lower_s``) and
``.compile()`` (XLA: ``compile_s``); counted: the StableHLO operations of
the lowered program (``stablehlo_ops``, its size without timing noise);
then the compiled gradient runs once, and each variant's gradient is
compared with ``custom``'s (relative difference).
JAX's persistent compilation cache is off. Writes OUT (default
results/bench/law_jvp_compile.json) and prints it. About 17 minutes on the
2-core VM, 14 of them the Panda's four cells.

Noise: the machine's 2 cores may be shared; one measurement per cell
(the plain Panda compiles take minutes), so read ratios under ~1.3x as
not resolved; ``stablehlo_ops`` is exact.

Usage: python benchmarks/law_jvp_compile.py [--configs configs/panda.toml configs/tune.toml]
       [--modes forward reverse] [--variants custom plain [cholesky]] [--kernels cheap|all|none]
       [--duration 0.2] [--out ...]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

OMEGA = 1.0       # rad/s: inside both configs' tuning ranges
TRAJECTORY = "circle"
GAINS = ("K_P", "K_D", "k_Dr")
VARIANTS = ("custom", "plain", "cholesky")
TIMEOUT_S = 1200  # per cell; a cell that runs past it is recorded as such
KERNEL_BATCH = 4


def _config(path: str, duration: float, variant: str):
    """The one-member tuning case of ``path`` (module docstring)."""
    from jdvs import config as cfgmod

    c = cfgmod.load(path)
    controller = getattr(c.tune, "controller", "DM^-2")
    c = cfgmod.replace(c, "run", duration=duration, trajectories=(TRAJECTORY,), omegas=(OMEGA,),
                       seeds=1, controllers=(controller,))
    c = cfgmod.replace(c, "realism", saturation="smooth",
                       quantize="smooth" if c.realism.quantize != "off" else "off")
    if variant == "cholesky":
        c = cfgmod.replace(c, "run", weight_factor="cholesky")
    return c


def _gradient(c, mode: str):
    """(jittable f(s, *args) -> per-member derivative of the mean pixel error in s, args)."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from jdvs import batch as bt
    from jdvs import metrics as met
    from jdvs import runner, sim

    batch = bt.build(c)
    ckpt = (sim.Checkpoint.none() if mode == "forward" else
            sim.Checkpoint.nested(3) if c.controller.dfc_gain > 0 else sim.Checkpoint.per_step())
    settings = dataclasses.replace(runner.rollout_settings(batch), checkpoint=ckpt,
                                   freeze_on="divergence")
    n_periods = c.run.periods_for_residual

    def loss(s, plant, model, camera, params, scenario, realism):
        p = params.replace(**{g: getattr(params, g) * jnp.exp(s[i]) for i, g in enumerate(GAINS)})
        out = sim.rollout(plant, model, camera, p, scenario, settings, realism)
        return met.compute_metrics(out, scenario.path.period, n_periods).mean_px_error

    d = jax.jacfwd(loss) if mode == "forward" else jax.grad(loss)
    f = jax.vmap(d, in_axes=(None, 0, None, None, 0, 0, 0))
    args = (jnp.zeros(len(GAINS)), batch.plant, batch.model, batch.camera, batch.params,
            batch.scenario, batch.realism)
    return f, args


def _start_jax():
    """jdvs's XLA CPU flags (as the jdvs command sets them), no persistent cache."""
    from jdvs import configure_cpu
    configure_cpu()

    import jax
    jax.config.update("jax_enable_compilation_cache", False)
    return jax


def _compile(f, args) -> tuple:
    """(compiled, {lower_s, compile_s, total_s, stablehlo_ops}) of jax.jit(f) at args."""
    import jax

    t0 = time.perf_counter()
    lowered = jax.jit(f).trace(*args).lower()
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    ops = lowered.as_text().count("stablehlo.")  # the program's size, free of timing noise
    return compiled, dict(lower_s=t1 - t0, compile_s=t2 - t1, total_s=t2 - t0, stablehlo_ops=ops)


def one(config: str, mode: str, variant: str, duration: float) -> None:
    """One cell in this process: a JSON line after compiling, another after one run."""
    jax = _start_jax()
    import numpy as np

    from jdvs import optimal
    if variant == "plain":  # task_torque looks the solve up at trace time
        optimal._damped_min_norm = optimal._plain_min_norm

    f, args = _gradient(_config(config, duration, variant), mode)
    compiled, times = _compile(f, args)
    print(json.dumps(times), flush=True)
    t0 = time.perf_counter()
    g = np.asarray(jax.block_until_ready(compiled(*args)))
    print(json.dumps(dict(run_s=time.perf_counter() - t0, gradient=g.reshape(-1).tolist())), flush=True)


def kernels(which: str) -> None:
    """The kernels' derivative compiles (module docstring), one JSON line each;
    ``which`` = "cheap" leaves out the plain solve's reverse mode."""
    jax = _start_jax()
    import jax.numpy as jnp
    import numpy as np

    from jdvs import optimal

    rng = np.random.default_rng(0)
    k = KERNEL_BATCH

    def spd(n):
        X = rng.normal(size=(k, n, n))
        return jnp.asarray(X @ X.transpose(0, 2, 1) + n * np.eye(n))

    m, n = 6, 7
    solve_args = (jnp.asarray(rng.normal(size=(k, m, n))), jnp.asarray(rng.normal(size=(k, m))),
                  jnp.asarray(rng.normal(size=(k, n))), jnp.zeros(k))
    cases = [(f"min_norm_{m}x{n}_{impl}", lambda B, c, z, mu, impl=impl: getattr(optimal, impl)(B, c, z, mu),
              solve_args) for impl in ("_damped_min_norm", "_plain_min_norm")]
    cases += [(f"spd_power_{d}x{d}", optimal.spd_power, (spd(d), jnp.full(k, 0.5))) for d in (7, 3)]
    for name, fn, args in cases:
        def loss(*a, fn=fn):
            return sum(jnp.sum(jnp.sin(x)) for x in jax.tree.leaves(fn(*a)))
        argnums = tuple(range(len(args)))
        for mode, d in (("forward", jax.jacfwd), ("reverse", jax.grad)):
            if which == "cheap" and name.endswith("_plain_min_norm") and mode == "reverse":
                continue
            _, times = _compile(jax.vmap(d(loss, argnums=argnums)), args)
            print(json.dumps(dict(kernel=name, mode=mode, **times)), flush=True)


def _subprocess(flags: list) -> tuple[list, str, float]:
    """(the JSON lines of this script run with ``flags`` in a fresh process, status, wall s)."""
    cmd = [sys.executable, os.path.abspath(__file__)] + flags
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT_S)
        stdout, status = p.stdout, ("ok" if p.returncode == 0 else f"exit {p.returncode}")
        if p.returncode != 0:
            print(p.stderr[-3000:], file=sys.stderr)
    except subprocess.TimeoutExpired as e:  # the compile line may be there already
        stdout = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        status = f"timed out after {TIMEOUT_S} s"
    lines = [json.loads(line) for line in stdout.splitlines() if line.startswith("{")]
    return lines, status, time.perf_counter() - t0


def _cell(config: str, mode: str, variant: str, duration: float) -> dict:
    lines, status, wall = _subprocess(["--one", config, mode, variant, "--duration", str(duration)])
    out = dict(config=config, mode=mode, variant=variant, status=status, wall_s=wall)
    for line in lines:
        out.update(line)
    return out


def _rel(a, b) -> float:
    import numpy as np

    a, b = np.asarray(a), np.asarray(b)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--configs", nargs="+", default=["configs/panda.toml", "configs/tune.toml"])
    ap.add_argument("--modes", nargs="+", default=["forward", "reverse"], choices=["forward", "reverse"])
    ap.add_argument("--variants", nargs="+", default=["custom", "plain"], choices=VARIANTS)
    ap.add_argument("--kernels", default="cheap", choices=["cheap", "all", "none"],
                    help="the kernels alone: all but the plain solve's reverse mode, all, none")
    ap.add_argument("--duration", type=float, default=0.2)
    ap.add_argument("--out", default="results/bench/law_jvp_compile.json")
    ap.add_argument("--one", nargs=3, metavar=("CONFIG", "MODE", "VARIANT"), help=argparse.SUPPRESS)
    ap.add_argument("--kernels-only", choices=["cheap", "all"], help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        one(*args.one, args.duration)
        return
    if args.kernels_only:
        kernels(args.kernels_only)
        return

    from jdvs.cpu import xla_flags_with_defaults
    from jdvs.files import write_json

    t_start = time.perf_counter()
    cells, summary = [], []
    for config in args.configs:
        for mode in args.modes:
            row = {}
            for variant in args.variants:
                cell = _cell(config, mode, variant, args.duration)
                cells.append(cell)
                row[variant] = cell
                print(json.dumps({k: v for k, v in cell.items() if k != "gradient"}), flush=True)
            s = dict(config=config, mode=mode)
            base = row.get("custom", {})
            for variant, cell in row.items():
                s[f"{variant}_total_s"] = cell.get("total_s")
                s[f"{variant}_compile_s"] = cell.get("compile_s")
                s[f"{variant}_stablehlo_ops"] = cell.get("stablehlo_ops")
                if variant != "custom" and base.get("total_s") and cell.get("total_s"):
                    s[f"{variant}_over_custom_total"] = cell["total_s"] / base["total_s"]
                    s[f"{variant}_over_custom_compile"] = cell["compile_s"] / base["compile_s"]
                if variant != "custom" and "gradient" in base and "gradient" in cell:
                    s[f"{variant}_gradient_rel_diff"] = _rel(cell["gradient"], base["gradient"])
            summary.append(s)
    kernel_rows, kernel_status = [], "skipped"
    if args.kernels != "none":
        kernel_rows, kernel_status, _ = _subprocess(["--kernels-only", args.kernels])
        for row in kernel_rows:
            print(json.dumps(row), flush=True)
    out = dict(duration_s=args.duration, omega=OMEGA, trajectory=TRAJECTORY, gains=list(GAINS),
               summary=summary, cells=cells, kernel_batch=KERNEL_BATCH, kernels_run=args.kernels,
               kernels=kernel_rows,
               kernels_status=kernel_status,
               xla_flags=xla_flags_with_defaults(os.environ.get("XLA_FLAGS", "")),  # the cells'

               wall_s=time.perf_counter() - t_start)
    write_json(args.out, out)
    print(json.dumps(dict(summary=summary, wall_s=out["wall_s"]), indent=1))


if __name__ == "__main__":
    main()
