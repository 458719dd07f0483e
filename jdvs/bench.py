"""``jdvs bench``: throughput, gradient cost, compile time and FLOPs of the
closed loop of ``configs/paper.toml``, against two hand-written baselines run
in the same process: the NumPy + Pinocchio loop (:mod:`jdvs.reference`) and
the compiled C++ loop (:mod:`jdvs.reference_cpp`, ``compiled_reference``:
configs/paper_no_dfc.toml's M^-2 members without noise, timed on 1 and on 2
threads beside jdvs on the same members, and checked against jdvs's
trajectory).

A step is one plant step (1 ms) of one member. Members are the paper sweep's
(7 controllers x 3 omegas x 2 paths, noise and torque limits on), repeated to
fill the batch. Times are the best of several calls (5 for batches up to 256,
3 up to 1024, 1 above; 2 for each gradient mode) after the compiling one and
one untimed warm-up call; ``compile_s`` is the first call minus one run.
``paired_ratios`` times the NumPy loop and jdvs in alternation
(:func:`paired_ratios`), and ``gradient.paired_over_forward`` the gradient
modes and the forward pass, so that a drift of the machine's speed between
two measurements does not enter the ratio. Writes ``bench.json`` (interfaces.md)
atomically. ``quick`` (<= 2 min): batches 1 and 1024, 100 steps, no RK4 rows,
gradient at batch 16 without forward mode.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import os
import platform
import tempfile
import time
from typing import Optional, Sequence
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np

from jdvs import config as cfgmod
from jdvs import metrics as met
from jdvs import batch as bt
from jdvs import kernel, reference, reference_cpp, runner, sim
from jdvs.files import write_json

FULL_BATCHES = (1, 16, 256, 1024, 4096, 16384)
QUICK_BATCHES = (1, 1024)


def _paper_batch(config: "str | cfgmod.Config", integrator: str, steps: int, dtype=jnp.float64):
    # the rows label their own dtype: the config's [run] dtype and seed do not apply
    c = cfgmod.replace(cfgmod.as_config(config), "run", dtype="float64", seed=0)
    b = bt.build(c)
    # record every gcd(record_every, steps) steps: the rollout needs a divisor of its steps
    st = dataclasses.replace(b.settings, duration=steps * b.settings.dt, integrator=integrator,
                             record_every=math.gcd(b.settings.record_every, steps))
    if dtype != jnp.float64:
        b = bt.cast(b, jnp.dtype(dtype).name)
        st = dataclasses.replace(st, sigma_ratio_min=bt.FLOAT32_SIGMA_RATIO_MIN)
    return b, runner.rollout_settings(b._replace(settings=st)).validate()


def _members(b, batch: int):
    idx = np.arange(batch) % len(b.members)
    return jax.tree.map(lambda x: x[idx], (b.plant, b.params, b.scenario, b.realism))


def _timed(fn, repeats: int, warmup: int = 1) -> tuple[float, float]:
    """(first call s, best of ``repeats`` calls s after ``warmup`` untimed ones).

    The calls right after the compiling one ran slower than later ones in the
    same process (batch 1024, a harness not kept: 1.18, 1.22, then 0.94-0.95 us per
    member-step; in one ``--quick`` run the best of 3 right after compiling
    was half the rate that the same program reached minutes later), so the
    timed calls start after a warm-up call.
    """
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    for _ in range(warmup):
        jax.block_until_ready(fn())
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return first, best


def _repeats(batch: int) -> int:
    """Timed calls per row (best of): more for small batches, whose short calls scatter most."""
    return 5 if batch <= 256 else 3 if batch <= 1024 else 1


def throughput(config: "str | cfgmod.Config", batches: Sequence[int], integrator: str, steps: int,
               devices: int, dtype=jnp.float64, repeats: Optional[int] = None,
               progress=None) -> list[dict]:
    """steps/s of the batched closed loop (metrics included) per batch size;
    best of ``repeats`` calls (default: 5 up to batch 256, 3 up to 1024, then 1)."""
    b, st = _paper_batch(config, integrator, steps, dtype)
    rows = []
    for batch in batches:
        n_dev = max(d for d in range(1, devices + 1) if batch % d == 0)
        fn, _ = runner.batched_rollout(st, 1, n_dev)
        p, par, sc, rl = _members(b, batch)
        # small batches are short calls whose single timings scatter most: more repeats
        reps = repeats if repeats is not None else _repeats(batch)
        first, best = _timed(lambda: fn(p, b.model, b.camera, par, sc, rl)[1], reps)
        rows.append(dict(batch=batch, steps_per_s=batch * steps / best, compile_s=first - best,
                         dtype=jnp.dtype(dtype).name, devices=n_dev, integrator=integrator,
                         us_per_member_step=best / (batch * steps) * 1e6))
        if progress:
            r = rows[-1]
            progress(f"{integrator} {r['dtype']} batch {batch}: {r['steps_per_s']:.3g} steps/s "
                     f"({r['us_per_member_step']:.2f} us/member-step, {n_dev} device(s), "
                     f"compile {r['compile_s']:.1f} s)")
    return rows


def _reference_loop(config: str, backend: str, steps: int):
    """The NumPy loop for one member (M^-1 at omega 0.5 on the circle), as a call."""
    b, st = _paper_batch(config, "semi_implicit_euler", steps)
    i = next(k for k, m in enumerate(b.members) if m.controller == "M^-1")
    one = lambda x: jax.tree.map(lambda y: y[i], x)
    rl = one(b.realism)
    return reference.make_loop(b.model, b.camera, one(b.params), one(b.scenario), st,
                               tau_max=rl.tau_max, depth_scale=float(rl.depth_scale),
                               backend=backend)


def reference_rate(config: str, backend: str, steps: int) -> dict:
    """steps/s of the NumPy loop for one member (M^-1 at omega 0.5 on the circle)."""
    run = _reference_loop(config, backend, steps)
    best = np.inf
    for _ in range(7):  # best of 7: a Python loop on a shared machine is noisy (2.6e3-3.6e3 steps/s
                        # between best-of-3 runs), and the ratios divide by its best
        t0 = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - t0)
    return dict(backend=backend, steps_per_s=steps / best, steps=steps)


def paired_ratios(config: str, batches: Sequence[int], steps: int, devices: int,
                  backend: str = "pinocchio", rounds: int = 5) -> dict:
    """jdvs's steps/s over the NumPy loop's, measured in alternation.

    The ratios of :func:`run_bench` divide two bests taken minutes apart; on a
    shared machine whose speed drifts (up to 2x within an hour here) that
    ratio moves with the drift. Here each round times the NumPy loop and then
    each batch's rollout (best of 3 timed calls each, after one untimed call;
    the rollouts are compiled, and cached, by :func:`throughput`), so that
    both see the same machine state. Returns the median, min and max of the
    per-round ratios, per batch.
    """
    run = _reference_loop(config, backend, steps)
    b, st = _paper_batch(config, "semi_implicit_euler", steps)
    calls = {}
    for batch in batches:
        n_dev = max(d for d in range(1, devices + 1) if batch % d == 0)
        fn, _ = runner.batched_rollout(st, 1, n_dev)
        p, par, sc, rl = _members(b, batch)
        calls[batch] = lambda fn=fn, a=(p, b.model, b.camera, par, sc, rl): fn(*a)[1]
        jax.block_until_ready(calls[batch]())  # compiled (cached) before the rounds
    # best of 3 on both sides (like with like)
    times = _alternated({"reference": run, **calls}, rounds, 3)
    return dict(backend=backend, rounds=rounds, steps=steps,
                # (batch * steps / t) / (steps / t_ref) per round
                ratios={str(batch): _spread([batch * t_ref / t for t, t_ref in zip(
                    times[batch], times["reference"])]) for batch in batches})


def _alternated(calls: dict, rounds: int, repeats: int) -> dict:
    """{name: [best-of-``repeats`` time (s) per round]}: in each of ``rounds``
    rounds every call is timed in turn (``_timed``, whose first call warms
    up), so that the two sides of a ratio see the same machine state."""
    times = {name: [] for name in calls}
    for _ in range(rounds):
        for name, call in calls.items():
            times[name].append(_timed(call, repeats, warmup=0)[1])
    return times


def _spread(ratios) -> dict:
    return dict(median=float(np.median(ratios)), min=float(np.min(ratios)),
                max=float(np.max(ratios)))


def gradient_programs(config: "str | cfgmod.Config", batch: int, steps: int):
    """The bench's gradient objective, the mean pixel error of ``batch`` members
    over ``steps`` steps as a function of gains (K_P, K_D) scaled by g (2,), as
    three jitted programs of g: (settings, forward, reverse, forward_mode).

    Reverse mode (``jax.value_and_grad``) checkpoints as jdvs tune does: each
    step's carry, or with the DFC ring buffer in the carry the record blocks'
    carries, nested (``Checkpoint.nested(3)``, benchmarks/tune_memory.py).
    Forward mode is one jvp per gain, vmapped."""
    b, st = _paper_batch(config, "semi_implicit_euler", steps)
    p, par, sc, rl = _members(b, batch)
    dfc = bool(np.any(np.asarray(par.dfc_gain) > 0)) and st.dfc_max_delay > 0
    st_ck = dataclasses.replace(st, checkpoint=sim.Checkpoint.nested(3) if dfc else
                                sim.Checkpoint.per_step())

    def objective(gains, settings):
        params = par.replace(K_P=par.K_P * gains[0], K_D=par.K_D * gains[1])
        def one(plant, prm, scen, real):
            out = sim.rollout(plant, b.model, b.camera, prm, scen, settings, real)
            return met.compute_metrics(out, scen.path.period, 1).mean_px_error
        return jnp.mean(jax.vmap(one)(p, params, sc, rl))

    fwd = jax.jit(lambda g: objective(g, st))
    rev = jax.jit(jax.value_and_grad(lambda g: objective(g, st_ck)))
    jvp = jax.jit(lambda g: jax.vmap(lambda v: jax.jvp(lambda x: objective(x, st), (g,), (v,))[1])(
        jnp.eye(2)))
    return st, fwd, rev, jvp


def kernel_gradient_programs(config: "str | cfgmod.Config", batch: int, steps: int, threads: int):
    """:func:`gradient_programs`' objective through the generated C kernels:
    (seconds to build each, forward, reverse), the programs jitted functions
    of g, or (reason, None, None) where a kernel cannot be built. The forward
    pass is the sweeps' kernel (:mod:`jdvs.kernel`, the default engine, which
    writes the batch's zeros into its code); reverse mode the gradient kernel
    (:mod:`jdvs.kernel_vjp`), whose forward pass also keeps the carries."""
    from jdvs import kernel_vjp

    b, st = _paper_batch(config, "semi_implicit_euler", steps)
    p, par, sc, rl = _members(b, batch)
    reason = kernel.unavailable_reason()
    if reason:
        return reason, None, None
    built = {}
    try:
        with _cold_kernel_cache():
            t0 = time.perf_counter()
            sweep_prog = kernel.program(p, b.model, b.camera, par, sc, st, rl)
            built["forward_kernel"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            grad_prog = kernel_vjp.program(p, b.model, b.camera, par, sc, st, rl)
            built["reverse_kernel"] = time.perf_counter() - t0
    except kernel.Unsupported as err:
        return str(err), None, None

    def objective(gains, rollout):
        params = par.replace(K_P=par.K_P * gains[0], K_D=par.K_D * gains[1])
        out = rollout(p, b.model, b.camera, params, sc, st, rl, threads)
        errors = jax.vmap(lambda o, period: met.compute_metrics(o, period, 1).mean_px_error)(
            out, sc.path.period)
        return jnp.mean(errors)

    fwd = jax.jit(lambda g: objective(g, functools.partial(kernel.rollout, sweep_prog)))
    rev = jax.jit(jax.value_and_grad(lambda g: objective(g, functools.partial(kernel_vjp.rollout,
                                                                              grad_prog))))
    return built, fwd, rev


def gradient_cost(config: "str | cfgmod.Config", batch: int, steps: int, devices: int, repeats: int = 1,
                  modes: Sequence[str] = ("forward", "reverse_checkpointed", "forward_mode"),
                  rounds: int = 0) -> dict:
    """Forward time vs d(mean pixel error)/d(K_P, K_D) (:func:`gradient_programs`):
    reverse mode with checkpointing (``SimSettings.checkpoint``) and forward
    mode (jvp per parameter).

    ``rounds`` > 0 adds ``paired_over_forward``: the gradient modes and the
    forward pass timed in alternation (best of 1 per round), the median, min
    and max of the per-round ratios (a forward pass of ~1 s and a reverse
    pass of ~10 s timed minutes apart drift apart on this machine)."""
    st, fwd, rev, jvp = gradient_programs(config, batch, steps)
    g0 = jnp.ones(2)
    fns = dict(forward=fwd, reverse_checkpointed=rev, forward_mode=jvp)
    built = None
    if "reverse_kernel" in modes:
        built, fns["forward_kernel"], fns["reverse_kernel"] = kernel_gradient_programs(
            config, batch, steps, devices)
        if fns["reverse_kernel"] is None:  # no compiler, or the loop holds what it cannot emit
            modes = tuple(m for m in modes if m not in ("forward_kernel", "reverse_kernel"))
        else:
            modes = tuple(modes) + ("forward_kernel",)
    # a rollout shorter than its longest delay carries only the samples it pushes
    out = dict(batch=batch, steps=steps, parameters=2, dfc_buffer_rows=sim.dfc_buffer_rows(st))
    for name, fn in fns.items():
        if name not in modes:
            continue
        first, best = _timed(lambda: fn(g0), repeats)
        out[f"{name}_s"] = best
        out[f"{name}_compile_s"] = first - best
        if name in ("forward_kernel", "reverse_kernel"):
            # what XLA compiles around the kernel is small: the kernel's build is the cost
            out[f"{name}_compile_s"] += built[name]
            out[f"{name}_temp_bytes"] = None
            continue
        mem = fn.lower(g0).compile().memory_analysis()
        out[f"{name}_temp_bytes"] = int(getattr(mem, "temp_size_in_bytes", 0)) if mem else None
    for name, key in (("reverse_checkpointed", "reverse_over_forward"),
                      ("forward_mode", "forward_mode_over_forward")):
        out[key] = out[f"{name}_s"] / out["forward_s"] if name in modes else None
    if "reverse_kernel" in modes:
        out["kernel_build_s"] = built
        out["kernel_threads"] = devices
        # the same engine's forward pass (which also keeps the carries), and XLA's
        out["reverse_kernel_over_forward_kernel"] = out["reverse_kernel_s"] / out["forward_kernel_s"]
        out["reverse_kernel_over_forward"] = out["reverse_kernel_s"] / out["forward_s"]
        out["reverse_kernel_value_gradient_vs_xla"] = _relative_gap(fns["reverse_kernel"](g0),
                                                                    fns["reverse_checkpointed"](g0))
    if rounds > 0:
        times = _alternated({m: (lambda fn=fns[m]: fn(g0)) for m in modes}, rounds, 1)
        base = lambda m: "forward_kernel" if m == "reverse_kernel" else "forward"
        out["paired_over_forward"] = dict(rounds=rounds, **{
            m: _spread([t / t_f for t, t_f in zip(times[m], times[base(m)])])
            for m in modes if m not in ("forward", "forward_kernel")})
        if "reverse_kernel" in modes:
            out["paired_over_forward"]["reverse_kernel_over_forward"] = _spread(
                [t / t_f for t, t_f in zip(times["reverse_kernel"], times["forward"])])
    return out


def _say_gradient(grad: dict, say) -> None:
    """The gradient's ratios (:func:`gradient_cost`) in a line each."""
    paired = grad["paired_over_forward"]
    say(f"gradient: reverse / forward {grad['reverse_over_forward']:.2f} (paired median "
        f"{paired['reverse_checkpointed']['median']:.2f})"
        + (f", forward mode / forward {grad['forward_mode_over_forward']:.2f} (paired median "
           f"{paired['forward_mode']['median']:.2f})" if "forward_mode" in paired else ""))
    if "reverse_kernel_s" in grad:
        say(f"gradient through the kernel: reverse / the kernel's forward "
            f"{grad['reverse_kernel_over_forward_kernel']:.2f} (paired median "
            f"{paired['reverse_kernel']['median']:.2f}), reverse / XLA's forward "
            f"{grad['reverse_kernel_over_forward']:.2f}; value and gradient within "
            f"{_fmt_gap(grad['reverse_kernel_value_gradient_vs_xla'])} of XLA's")


def _fmt_gap(gap: Optional[float]) -> str:
    """A relative gap for a progress line: 0 is 0, None (nothing finite) says so."""
    return "(no finite entries)" if gap is None else f"{gap:.1e}"


def _relative_gap(a, b) -> Optional[float]:
    """max |a - b| / max |b| over the leaves of two (value, gradient) pairs, where
    both are finite; infinite where one is finite and the other not; None when
    neither has a finite entry (a short rollout's window does not open)."""
    x = np.concatenate([np.ravel(np.asarray(v)) for v in jax.tree.leaves(a)])
    y = np.concatenate([np.ravel(np.asarray(v)) for v in jax.tree.leaves(b)])
    if np.any(np.isfinite(x) != np.isfinite(y)):
        return float("inf")
    ok = np.isfinite(y)
    if not np.any(ok):
        return None
    return float(np.max(np.abs(x[ok] - y[ok])) / max(np.max(np.abs(y[ok])), 1e-300))


def flops_per_step(config: str, integrator: str) -> Optional[float]:
    """XLA's cost-analysis FLOPs of one plant step of one member (vmapped step / batch)."""
    b, st = _paper_batch(config, integrator, 10)
    batch = 64
    p, par, sc, rl = _members(b, batch)

    def step(plant, prm, scen, real):
        carry, step_fn = sim.closed_loop(plant, b.model, b.camera, prm, scen, st, real)
        return step_fn(carry, None)[0].q

    cost = jax.jit(jax.vmap(step)).lower(p, par, sc, rl).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    if not cost or "flops" not in cost:
        return None
    # the initial carry (closed_loop's setup) is in the same program: subtract it
    setup = jax.jit(jax.vmap(lambda plant, prm, scen, real: sim.closed_loop(
        plant, b.model, b.camera, prm, scen, st, real)[0].q))
    c0 = setup.lower(p, par, sc, rl).compile().cost_analysis()
    c0 = c0[0] if isinstance(c0, (list, tuple)) else c0
    return (cost["flops"] - (c0 or {}).get("flops", 0.0)) / batch


# The loop the compiled reference runs: configs/paper_no_dfc.toml's (no DFC, no
# manipulability term, no joint limits), its M^-2 members, no pixel noise, Euler.
CPP_LOOP = dict(config="paper_no_dfc", controller="M^-2")
CPP_CHECK_STEPS = 4000


def cpp_loop_config(config: str = CPP_LOOP["config"]) -> cfgmod.Config:
    """The config whose members are the compiled reference's loop: one member
    (the config's first path and speed), which the C++ loop copies per member
    and jdvs's batches repeat, so that both sides run the same work."""
    c = cfgmod.load(cfgmod.locate(config))
    c = cfgmod.replace(c, "run", controllers=(CPP_LOOP["controller"],),
                       integrator="semi_implicit_euler", omegas=c.run.omegas[:1],
                       trajectories=c.run.trajectories[:1], seeds=1)
    return cfgmod.replace(c, "realism", pixel_noise_std=0.0)


def _cpp_input(b, st, i: int, path: str) -> None:
    one = lambda x: jax.tree.map(lambda y: y[i], x)
    rl = one(b.realism)
    reference_cpp.write_input(path, b.model, b.camera, one(b.params), one(b.scenario), st,
                              tau_max=rl.tau_max, depth_scale=float(rl.depth_scale))


def reference_check(b, binary: str, steps: int) -> dict:
    """Member 0 of batch ``b`` over ``steps`` steps, every step recorded, in
    jdvs and in the C++ loop ``binary``: max |q_cpp - q_jdvs| (rad), the
    joints' travel and jdvs's status."""
    st = runner.rollout_settings(b._replace(settings=dataclasses.replace(
        b.settings, duration=steps * b.settings.dt, record_every=1))).validate()
    fn, _ = runner.batched_rollout(st, 1)
    first = lambda x: jax.tree.map(lambda y: y[:1], x)
    rollout, m = fn(first(b.plant), b.model, b.camera, first(b.params), first(b.scenario),
                    first(b.realism))
    q_jdvs = np.asarray(rollout.trace.q)[0]
    with tempfile.TemporaryDirectory() as tmp:
        inp = os.path.join(tmp, "input.txt")
        _cpp_input(b, st, 0, inp)
        q_cpp = reference_cpp.trajectory(binary, inp, b.model.n)[1:]
    return dict(member=b.members[0]._asdict(), steps=steps,
                status=met.status_name(np.asarray(m.status)[0]),
                max_abs_q_error_rad=float(np.abs(q_cpp - q_jdvs).max()),
                q_travel_rad=float(np.abs(q_jdvs - q_jdvs[0]).max()))


def compiled_reference(batches: Sequence[int], steps: int, devices: int,
                       progress=None, rounds: int = 5) -> dict:
    """The C++ loop (:mod:`jdvs.reference_cpp`) against jdvs on the same loop,
    in this process: its build, its check against jdvs's trajectory (member 0,
    CPP_CHECK_STEPS steps, max |q_cpp - q_jdvs| in rad), its steps/s on 1 thread
    (members = the largest batch up to 64) and on ``devices`` threads (the largest
    batch), jdvs's steps/s per batch on the same members, and the ratios; the
    kernel's ratios again from ``rounds`` rounds timed in alternation with the
    C++ loop (:func:`paired_kernel_cpp`)."""
    say = progress or (lambda msg: None)
    c = cpp_loop_config()
    b = bt.build(c)
    try:
        info = reference_cpp.build(b.model.n, int(np.asarray(b.scenario.targets).shape[1]))
    except reference_cpp.Unavailable as err:
        say(f"compiled reference: skipped ({err})")
        return dict(available=False, reason=str(err))
    say(f"compiled reference: {info['command']} ({info['compile_s']:.1f} s)")
    check = reference_check(b, info["binary"], CPP_CHECK_STEPS)
    say(f"compiled reference vs jdvs over {CPP_CHECK_STEPS} steps: "
        f"max |dq| {check['max_abs_q_error_rad']:.1e} rad")
    # the timings: the same member, `steps` steps per member
    jd = throughput(c, batches, "semi_implicit_euler", steps, devices, progress=say)
    _, st = _paper_batch(c, "semi_implicit_euler", steps)
    timed = {}
    with tempfile.TemporaryDirectory() as tmp:
        inp = os.path.join(tmp, "input.txt")
        _cpp_input(b, st, 0, inp)
        for threads in sorted({1, devices}):
            members = min(max(batches), 64) if threads == 1 else max(batches)
            timed[str(threads)] = reference_cpp.run(info["binary"], inp, members=members,
                                                    threads=threads, repeats=5)
            say(f"compiled reference, {threads} thread(s), {members} members: "
                f"{timed[str(threads)]['steps_per_s']:.3g} steps/s")
    best = max(jd, key=lambda r: r["steps_per_s"])
    one_row = next(r for r in jd if r["batch"] == 1)
    cpp1, cppn = timed["1"]["steps_per_s"], timed[str(devices)]["steps_per_s"]
    kernel_batches = sorted(set(batches) | {64})
    generated = kernel_rows(c, kernel_batches, steps, devices, progress=say)
    # the same law with R = M D^-1/2 formed directly for M^-2 (weight_factor = "cholesky",
    # the same torque), as the C++ loop forms it, instead of through M's eigendecomposition
    direct = kernel_rows(cfgmod.replace(c, "run", weight_factor="cholesky"), kernel_batches, steps,
                         devices, progress=say)
    paired = None
    if generated.get("available") and direct.get("available"):
        best_of = lambda k: max(k["rows"], key=lambda r: r["steps_per_s"])["batch"]
        with tempfile.TemporaryDirectory() as tmp:
            inp = os.path.join(tmp, "input.txt")
            _cpp_input(b, st, 0, inp)
            paired = paired_kernel_cpp(c, info["binary"], inp, dict(eigh=best_of(generated),
                                       cholesky=best_of(direct)), steps, devices, rounds)
        for factor in ("eigh", "cholesky"):
            r = paired[factor]
            say(f"kernel ({factor}) paired with the C++ loop, {rounds} rounds: batch 1 "
                f"{r['batch1_over_cpp_1thread']['median']:.2f}x, batch {r['best_batch']} "
                f"{r['best_over_cpp']['median']:.2f}x (medians)")
    return dict(available=True, loop=dict(CPP_LOOP, pixel_noise_std=0.0,
                                          integrator="semi_implicit_euler",
                                          trajectory=c.run.trajectories[0], omega=c.run.omegas[0]),
                build={k: v for k, v in info.items() if k != "binary"}, check=check,
                cpp=timed, jdvs=jd, kernel=generated, kernel_cholesky=direct, paired=paired,
                ratios=dict(best_batch=best["batch"], threads=devices,
                            best_over_cpp=best["steps_per_s"] / cppn,
                            batch1_over_cpp_1thread=one_row["steps_per_s"] / cpp1,
                            **_kernel_ratios(generated, cpp1, cppn, "kernel"),
                            **_kernel_ratios(direct, cpp1, cppn, "kernel_cholesky")))


def _kernel_ratios(generated: dict, cpp1: float, cppn: float, name: str) -> dict:
    if not generated.get("available"):
        return {}
    best = max(generated["rows"], key=lambda r: r["steps_per_s"])
    one = next(r for r in generated["rows"] if r["batch"] == 1)
    return {f"{name}_best_batch": best["batch"], f"{name}_best_over_cpp": best["steps_per_s"] / cppn,
            f"{name}_batch1_over_cpp_1thread": one["steps_per_s"] / cpp1}


def _compile_times(euler: list, best: dict, batch1: dict, grad: dict, compiled: dict,
                   full_kernel: dict, others: dict) -> dict:
    """bench.json's ``compile_s``: seconds per program, cold."""
    out = dict(sweep_paper=next(r["compile_s"] for r in euler if r["batch"] == best["batch"]),
               sweep_paper_batch1=batch1["compile_s"],
               grad_reverse_paper=grad["reverse_checkpointed_compile_s"], **others)
    if "forward_mode_compile_s" in grad:
        out["grad_forward_mode_paper"] = grad["forward_mode_compile_s"]
    if "reverse_kernel_compile_s" in grad:
        out["grad_reverse_kernel_paper"] = grad["reverse_kernel_compile_s"]
    if compiled.get("available"):
        out["cpp_reference"] = compiled["build"]["compile_s"]
    if full_kernel["semi_implicit_euler"].get("available"):
        # the full paper loop's kernel: its slowest cold build over the batches
        out["kernel_paper"] = max(r["build_s"] for r in full_kernel["semi_implicit_euler"]["rows"])
    return out


def other_compile_times(config: "str | cfgmod.Config", devices: int, say=None) -> dict:
    """Cold compile seconds (first call minus one run, tracing included) of the
    programs beyond the paper loop's that the speed goals name:

    * ``sweep_panda``: configs/panda.toml's rollout program at a chunk of 64 members;
    * ``grad_reverse_panda``: the gradient of its mean pixel error over (K_P, K_D)
      in reverse mode, checkpointed as :func:`gradient_cost` does (8 members);
    * ``ideal_paper``: ``jdvs sweep --ideal``'s program for ``config`` (the bench's,
      configs/paper.toml by default; :func:`jdvs.sweep.ideal_check_config`, 64 members);
    * ``grad_reverse_kernel_panda``: the build of ``grad_reverse_panda``'s
      gradient kernel (:mod:`jdvs.kernel_vjp`), where a compiler builds it.

    Each on a 500-step rollout: the scan's length does not change the program
    (its steps are one loop body), so a full-length run compiles the same."""
    from jdvs import sweep

    panda = cfgmod.as_config(cfgmod.locate("panda"))  # the shipped config, from any folder
    ideal = sweep.ideal_check_config(cfgmod.as_config(config))
    out = dict(
        sweep_panda=throughput(panda, [64], panda.run.integrator, 500, devices, repeats=1)[0]["compile_s"],
        grad_reverse_panda=gradient_cost(panda, 8, 500, devices, repeats=1,
                                         modes=("forward", "reverse_checkpointed"))
        ["reverse_checkpointed_compile_s"],
        ideal_paper=throughput(ideal, [64], ideal.run.integrator, 500, devices, repeats=1)[0]["compile_s"])
    built, _, rev = kernel_gradient_programs(panda, 8, 500, devices)
    if rev is not None:
        out["grad_reverse_kernel_panda"] = built["reverse_kernel"]
    if say:
        say("compile, cold: " + ", ".join(f"{k} {v:.1f} s" for k, v in out.items()))
    return out


def full_loop_kernel(config: str, rows: list, steps: int, devices: int, quick: bool, say) -> dict:
    """The full paper loop (7 controllers, DFC, noise, limits) through the
    generated kernel, per integrator, on the members and batches of the XLA
    float64 ``rows`` (:func:`kernel_rows`; its 4000-step check not in --quick)."""
    out = {}
    for integ in sorted({r["integrator"] for r in rows}, reverse=True):  # semi_implicit_euler first
        c = cfgmod.replace(cfgmod.as_config(config), "run", dtype="float64", seed=0, integrator=integ)
        batches = sorted({r["batch"] for r in rows if r["integrator"] == integ and r["dtype"] == "float64"})
        out[integ] = kernel_rows(c, batches, steps, devices, progress=say, check=not quick)
    return out


def _full_kernel_ratios(full_kernel: dict, rows: list) -> dict:
    """Per integrator: the kernel's steps/s over the XLA program's on the full
    paper loop, at batch 1 and best over best (float64, metrics included on both sides)."""
    out = {}
    for integ, k in full_kernel.items():
        if not k.get("available"):
            continue
        xla = [r for r in rows if r["integrator"] == integ and r["dtype"] == "float64"]
        best_x = max(xla, key=lambda r: r["steps_per_s"])
        best_k = max(k["rows"], key=lambda r: r["with_metrics_steps_per_s"])
        one_x = next(r for r in xla if r["batch"] == 1)
        one_k = next(r for r in k["rows"] if r["batch"] == 1)
        out[integ] = dict(best_batch=best_k["batch"], xla_best_batch=best_x["batch"],
                          best_over_xla_best=best_k["with_metrics_steps_per_s"] / best_x["steps_per_s"],
                          batch1_over_xla_batch1=one_k["with_metrics_steps_per_s"] / one_x["steps_per_s"])
    return out


def kernel_rows(c, batches: Sequence[int], steps: int, devices: int, progress=None,
                check: bool = True) -> dict:
    """The generated C kernel (:mod:`jdvs.kernel`) on the compiled reference's
    loop: its check against the XLA program (member 0, CPP_CHECK_STEPS steps,
    max |q_kernel - q_xla| in rad) and its steps/s per batch (metrics included,
    as jdvs's rows; ``devices`` threads, 1 at batch 1), with each program's
    cold build (trace, C emission and the C compiler, in a fresh cache folder)."""
    say = progress or (lambda msg: None)
    reason = kernel.unavailable_reason()
    if reason:
        say(f"generated kernel: skipped ({reason})")
        return dict(available=False, reason=reason)
    b = bt.build(c)
    with _cold_kernel_cache():
        check = _kernel_check(b) if check else None
        rows = [_kernel_rate(b, batch, steps, devices) for batch in batches]
    label = f"generated kernel ({c.run.weight_factor}, {c.run.integrator})"
    if check:
        say(f"{label} vs the XLA program over {CPP_CHECK_STEPS} steps: max |dq| "
            f"{check['max_abs_q_error_rad']:.1e} rad")
    for r in rows:
        say(f"{label}, batch {r['batch']} ({r['lanes']} lanes, {r['threads']} thread(s)): "
            f"{r['steps_per_s']:.3g} steps/s ({r['with_metrics_steps_per_s']:.3g} with metrics), "
            f"build {r['build_s']:.1f} s")
    return dict(available=True, weight_factor=c.run.weight_factor, compiler=kernel.compiler(),
                flags=list(kernel.CFLAGS), check=check, rows=rows)


@contextlib.contextmanager
def _cold_kernel_cache():
    """Cold builds: kernels built in a cache folder with nothing from an earlier run."""
    with tempfile.TemporaryDirectory() as tmp, mock.patch.dict(
            os.environ, XDG_CACHE_HOME=tmp, JDVS_KERNEL_CACHE_DIR=os.path.join(tmp, "kernels")):
        yield


def _kernel_check(b) -> dict:
    st = runner.rollout_settings(b._replace(settings=dataclasses.replace(
        b.settings, duration=CPP_CHECK_STEPS * b.settings.dt, record_every=1))).validate()
    args = jax.tree.map(lambda y: y[:1], (b.plant, b.params, b.scenario, b.realism))
    pl, par, sc, rl = args
    ref, m_ref = runner.batched_rollout(st, 1)[0](pl, b.model, b.camera, par, sc, rl)
    prog = kernel.program(pl, b.model, b.camera, par, sc, st, rl)
    out = jax.jit(lambda pl, par, sc, rl: kernel.rollout(prog, pl, b.model, b.camera, par, sc, st,
                                                         rl))(pl, par, sc, rl)
    return dict(steps=CPP_CHECK_STEPS, lanes=prog.lanes, status=met.status_name(int(m_ref.status[0])),
                max_abs_q_error_rad=float(np.max(np.abs(np.asarray(out.trace.q)
                                                        - np.asarray(ref.trace.q)))))


def _kernel_calls(b, batch: int, steps: int, devices: int):
    """(program, threads, rollout call, rollout-with-metrics call) of the kernel
    for ``batch`` members of ``b`` over ``steps`` steps (1 thread at batch 1)."""
    st = dataclasses.replace(b.settings, duration=steps * b.settings.dt,
                             record_every=math.gcd(b.settings.record_every, steps))
    st = runner.rollout_settings(b._replace(settings=st)).validate()
    p, par, sc, rl = _members(b, batch)
    threads = 1 if batch == 1 else devices
    prog = kernel.program(p, b.model, b.camera, par, sc, st, rl)
    # the rollout alone on its packed member data, as the C++ loop is timed after
    # reading its input; the rollout with metrics from the members, as jdvs's rows
    flat_in = jax.block_until_ready(jax.jit(lambda p, par, sc, rl: kernel.member_data(
        prog, p, b.model, b.camera, par, sc, rl))(p, par, sc, rl))
    bare = jax.jit(lambda x: kernel.rollout_of(prog, x, threads=threads))
    full = jax.jit(lambda p, par, sc, rl: kernel.rollout_and_metrics(
        prog, p, b.model, b.camera, par, sc, st, rl, 1, threads=threads)[1])
    return prog, threads, lambda: bare(flat_in), lambda: full(p, par, sc, rl)


def paired_kernel_cpp(c, binary: str, input_path: str, batches: dict, steps: int, devices: int,
                      rounds: int) -> dict:
    """The kernel's rollout against the C++ loop timed in alternation, in
    ``rounds`` rounds (each side best of 5 calls per round): per weight factor,
    the median, min and max over rounds of the kernel's steps/s at batch 1
    over the C++ loop's on 1 thread (64 members, as in the rows), and at each
    factor's best batch (``batches``: {factor: batch}) over the C++ loop's on
    ``devices`` threads at the largest of those batches (a batch where its
    threads are busy: the stronger baseline). The two sides see the same
    machine state, which the rows, timed minutes apart, do not."""
    calls, cpp = {}, {}
    for factor, best in batches.items():
        b = bt.build(cfgmod.replace(c, "run", weight_factor=factor))
        for batch in sorted({1, best}):
            calls[(factor, batch)] = _kernel_calls(b, batch, steps, devices)[2]
            jax.block_until_ready(calls[(factor, batch)]())  # built before the rounds
    for side, batch, threads in (("one", 64, 1), ("all", max(batches.values()), devices)):
        cpp[side] = lambda batch=batch, threads=threads: reference_cpp.run(
            binary, input_path, members=batch, threads=threads, repeats=5)["steps_per_s"]
    rates = {k: [] for k in list(calls) + list(cpp)}
    for _ in range(rounds):
        for key, call in calls.items():
            rates[key].append(key[1] * steps / _timed(call, 5, warmup=0)[1])
        for side, run in cpp.items():
            rates[side].append(run())
    out = dict(rounds=rounds, steps=steps, threads=devices)
    for factor, best in batches.items():
        out[factor] = dict(
            best_batch=best,
            batch1_over_cpp_1thread=_spread([k / r for k, r in zip(rates[(factor, 1)], rates["one"])]),
            best_over_cpp=_spread([k / r for k, r in zip(rates[(factor, best)], rates["all"])]))
    return out


def _kernel_rate(b, batch: int, steps: int, devices: int) -> dict:
    """steps/s of the kernel's rollout (trace and running totals: what the C++
    loop computes; one call on the packed member data, as the C++ loop is timed
    after reading its input) and of the rollout with jdvs's metrics from the
    members (as jdvs's rows)."""
    t0 = time.perf_counter()
    prog, threads, bare, full = _kernel_calls(b, batch, steps, devices)
    emitted = time.perf_counter() - t0
    reps = _repeats(batch)  # as the XLA rows: like with like
    first, best = _timed(bare, reps)
    best_full = _timed(full, reps)[1]
    return dict(batch=batch, lanes=prog.lanes, threads=threads, steps_per_s=batch * steps / best,
                with_metrics_steps_per_s=batch * steps / best_full,
                us_per_member_step=best / (batch * steps) * 1e6, equations=prog.equations,
                c_compile_s=prog.compile_s,
                build_s=emitted + first - best)  # trace, emission, C compile, the wrapper's jit


_CACHE_EVENTS = {"/jax/compilation_cache/compile_requests_use_cache": "requests",
                 "/jax/compilation_cache/cache_hits": "hits"}
_STAGE_EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace_s",
                 "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
                 "/jax/core/compile/backend_compile_duration": "compile_s"}


def cache_counter() -> dict:
    """A dict that JAX's monitoring events keep current: persistent-cache
    requests and hits, and the seconds spent tracing, lowering and compiling."""
    counts = dict(requests=0, hits=0, trace_s=0.0, lower_s=0.0, compile_s=0.0)

    def event(name, **_):
        if name in _CACHE_EVENTS:
            counts[_CACHE_EVENTS[name]] += 1

    def duration(name, secs, **_):
        if name in _STAGE_EVENTS:
            counts[_STAGE_EVENTS[name]] += secs

    jax.monitoring.register_event_listener(event)
    jax.monitoring.register_event_duration_secs_listener(duration)
    return counts


def warm_start(config: str, steps: int, batch: int, devices: int) -> dict:
    """A new process that builds the paper sweep's program at ``batch`` (as
    :func:`throughput` does) against the persistent cache this process filled:
    its wall time to a compiled program, JAX's trace / lower / compile seconds
    (the whole process's, and ``program_*`` those of the program's first call
    alone, without the build's eager operations) and the cache's hits. The cache is the one :func:`jdvs.cpu.compilation_cache`
    chose here (the child inherits it through the environment)."""
    import json
    import subprocess
    import sys

    where = jax.config.jax_compilation_cache_dir
    if not where:
        return dict(available=False, reason="persistent compilation cache off")
    env = dict(os.environ, JDVS_COMPILATION_CACHE_DIR=where)
    env.pop("JDVS_COMPILATION_CACHE", None)

    def child(engine: str, **extra):
        code = ("import json, sys; from jdvs import bench; print(json.dumps(bench._warm_child("
                f"{config!r}, {steps}, {batch}, {devices}, {engine!r})))")
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              env=dict(env, **extra), timeout=600)
        if done.returncode != 0:
            return dict(available=False, reason=done.stderr[-1000:])
        return dict(available=True, **json.loads(done.stdout.strip().splitlines()[-1]))

    out = dict(child("xla"), cache_dir=where)
    reason = kernel.unavailable_reason()
    if reason:
        out["kernel"] = dict(available=False, reason=reason)
        return out
    # the same sweep through the kernel, the engine a sweep runs by default: a first process
    # builds it into an empty kernel folder, a second one finds it there
    with tempfile.TemporaryDirectory() as tmp:
        folder = dict(JDVS_KERNEL_CACHE_DIR=os.path.join(tmp, "kernels"))
        first = child("kernel", **folder)
        out["kernel"] = dict(child("kernel", **folder), first_process=first)
    return out


def _warm_child(config: str, steps: int, batch: int, devices: int, engine: str = "xla") -> dict:
    """What :func:`warm_start`'s new process measures: the paper sweep's
    program at ``batch`` through ``engine`` ("xla", or "kernel": the kernel
    with ``devices`` threads; its first call then includes finding the built
    library, or tracing, emitting and building it)."""
    from jdvs.cpu import configure_cpu

    configure_cpu(devices=devices)
    counts = cache_counter()
    t0 = time.perf_counter()
    b, st = _paper_batch(config, "semi_implicit_euler", steps)
    n_dev = max(d for d in range(1, devices + 1) if batch % d == 0)
    built = []
    fn = (runner.batched_rollout(st, 1, n_dev)[0] if engine == "xla" else
          kernel.batched_rollout(st, 1, devices, built)[0])
    p, par, sc, rl = _members(b, batch)
    t1 = time.perf_counter()
    before = dict(counts)  # the build's eager operations, apart from the program's first call
    jax.block_until_ready(fn(p, b.model, b.camera, par, sc, rl)[1])
    first_call = time.perf_counter() - t1
    program = {f"program_{k}": counts[k] - before[k] for k in ("trace_s", "lower_s", "compile_s")}
    kernel_s = {} if engine == "xla" else dict(kernel_built=len(built),
                                               kernel_compile_s=sum(prog.compile_s for prog in built))
    return dict(program="sweep_paper", engine=engine, batch=batch, build_s=t1 - t0,
                first_call_s=first_call, **counts, **program, **kernel_s,
                program_stages_s=sum(program.values()))


def cpu_peak_flops(cores: int) -> dict:
    """Peak float64 FLOP/s of this CPU from its vector width and clock (an estimate):
    2 FMA units x (8 lanes AVX-512 | 4 AVX2 | 2 SSE) x 2 FLOPs x GHz x cores."""
    flags, mhz = "", 0.0
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("flags") and not flags:
                    flags = line
                if line.startswith("cpu MHz") and not mhz:
                    mhz = float(line.split(":")[1])
    except OSError:
        pass
    lanes = 8 if "avx512f" in flags else 4 if "avx2" in flags else 2
    ghz = mhz / 1000 if mhz else 2.0
    return dict(peak_flops=2 * lanes * 2 * ghz * 1e9 * cores, lanes_f64=lanes, ghz=ghz,
                cores=cores, fma="fma" in flags)


def run_bench(config: str = "configs/paper.toml", out: str = "results/bench", *,
              quick: bool = False, devices: Optional[int] = None, progress: bool = True) -> dict:
    """All measurements; writes ``out/bench.json`` and returns it."""
    devices = runner.device_count(devices)
    say = (lambda msg: print(f"  bench: {msg}", flush=True)) if progress else (lambda msg: None)
    cache = cache_counter()
    steps = 100 if quick else 500
    batches = QUICK_BATCHES if quick else FULL_BATCHES
    t_start = time.perf_counter()
    rows = []
    for integ in ("semi_implicit_euler",) if quick else ("semi_implicit_euler", "rk4"):
        for r in throughput(config, batches if integ == "semi_implicit_euler" else
                            (batches[-1:] if quick else (1, 1024)), integ, steps, devices,
                            progress=say):
            rows.append(r)
    rows.extend(throughput(config, batches[-1:], "semi_implicit_euler", steps, devices,
                           jnp.float32, progress=say))
    refs = []
    for be in reference.BACKENDS:
        try:
            refs.append(reference_rate(config, be, 100 if quick else 500))
        except ImportError:  # Pinocchio is the `test` extra (pip install -e '.[test]')
            say(f"reference loop ({be}): not installed, skipped")
    for r in refs:
        say(f"reference loop ({r['backend']}): {r['steps_per_s']:.3g} steps/s")
    euler = [r for r in rows if r["integrator"] == "semi_implicit_euler" and r["dtype"] == "float64"]
    best = max(euler, key=lambda r: r["steps_per_s"])
    base_row = next((r for r in refs if r["backend"] == "pinocchio"), refs[-1])
    paired = paired_ratios(config, sorted({1, best["batch"]}), steps, devices,
                           backend=base_row["backend"], rounds=3 if quick else 5)
    for batch, r in paired["ratios"].items():
        say(f"paired with the reference loop, batch {batch}: {r['median']:.1f}x "
            f"(rounds {r['min']:.1f}-{r['max']:.1f}x)")
    compiled = compiled_reference(QUICK_BATCHES if quick else (1, 256, 1024, 4096), steps, devices,
                                  progress=say, rounds=3 if quick else 5)
    full_kernel = full_loop_kernel(config, rows, steps, devices, quick, say)
    modes = ("forward", "reverse_checkpointed") + (() if quick else ("forward_mode", "reverse_kernel"))
    # best of 2 for every mode: the ratios compare like with like
    grad = gradient_cost(config, 16 if quick else 1024, 50 if quick else 500, devices, repeats=2,
                         modes=modes, rounds=2 if quick else 3)
    # the Panda's and the ideal sweep's programs: minutes of compiling, left out of --quick
    others = {} if quick else other_compile_times(config, devices, say)
    _say_gradient(grad, say)
    # a second process compiles again from the trace up: left out of --quick's 2 minutes
    warm = (dict(available=False, reason="not measured with --quick") if quick else
            warm_start(config, steps, best["batch"], devices))
    if warm.get("available"):
        say(f"a new process on the warm cache: sweep_paper at batch {warm['batch']} compiled and "
            f"first run in {warm['first_call_s']:.2f} s ({warm['hits']} cache hits; trace "
            f"{warm['trace_s']:.2f} s, lower {warm['lower_s']:.2f} s, compile {warm['compile_s']:.2f} s)")
    if warm.get("kernel", {}).get("available"):
        k = warm["kernel"]
        say(f"a new process through the kernel: first result in {k['first_call_s']:.2f} s with the "
            f"kernel folder warm, {k['first_process']['first_call_s']:.2f} s with it empty")
    flops = flops_per_step(config, "semi_implicit_euler")
    peak = cpu_peak_flops(devices)
    batch1 = next(r for r in euler if r["batch"] == 1)
    base = base_row["steps_per_s"]
    result = dict(
        config=config, quick=quick, steps=steps, devices=devices, jax=jax.__version__,
        # the paper loop's rollouts here: the DFC ring buffer holds what `steps` push
        dfc_buffer_rows=sim.dfc_buffer_rows(_paper_batch(config, "semi_implicit_euler", steps)[1]),
        machine=dict(processor=platform.processor() or platform.machine(), cores=os.cpu_count()),
        throughput=rows, gradient=grad,
        numpy_reference=dict(steps_per_s=base, backend=base_row["backend"], variants=refs),
        flops_per_step=flops,
        peak_fraction=(flops * best["steps_per_s"] / peak["peak_flops"]) if flops else None,
        peak=peak,
        ratios=dict(best_batch=best["batch"], best_over_reference=best["steps_per_s"] / base,
                    batch1_over_reference=batch1["steps_per_s"] / base),
        paired_ratios=paired, compiled_reference=compiled,
        full_loop_kernel=dict(rows=full_kernel, ratios=_full_kernel_ratios(full_kernel, rows)),
        # per program, cold (this process's first call minus one run; tracing included)
        compile_s=_compile_times(euler, best, batch1, grad, compiled, full_kernel, others),
        compilation_cache=dict(dir=jax.config.jax_compilation_cache_dir or None, **cache,
                               warm_new_process=warm),
        wall_s=time.perf_counter() - t_start)
    write_json(os.path.join(out, "bench.json"), result)
    return result
