"""Batch -> results: every member of a :class:`jdvs.batch.Batch` through one
jitted ``vmap(rollout + metrics)``, in chunks that share one compiled program,
optionally sharded over JAX devices.

The last chunk is padded (with copies of its last member) so every chunk has
the same shape and a sweep compiles once; the padding is dropped from the
results. ``SweepResult.table()`` gives the tidy rows (:mod:`jdvs.tables`).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import sys
import time
from typing import Callable, Iterable, Iterator, NamedTuple, Optional, Sequence

import jax
import numpy as np

from jdvs import config as cfgmod
from jdvs import distributed
from jdvs.cpu import guarded_jit
from jdvs import metrics as met
from jdvs import sim, tables
from jdvs.batch import Batch, Member, build, plant_is_model
from jdvs.errors import InputError
from jdvs.watchdog import stall_report

def rollout_settings(batch: Batch) -> sim.SimSettings:
    """The batch's settings with ``exact_model`` read from its data: set when
    the plants are the model (the loop then computes the dynamics once per
    step for both), cleared otherwise. Decided where the batch is run, so a
    batch whose plants were edited after :func:`build` is simulated as edited."""
    return dataclasses.replace(batch.settings, exact_model=plant_is_model(batch))


@functools.lru_cache(maxsize=32)
def batched_rollout(settings: sim.SimSettings, periods_for_residual: int, devices: int = 1):
    """jit(vmap(rollout + metrics)) over (plant, model, camera, params,
    scenario, realism), members on the leading axis of all but model and
    camera, and a list that grows by one per trace (each trace is one
    compilation: that is how ``run`` counts them). ``devices``: see
    :func:`over_members`. Cached: runs with the same static settings (a
    notebook calling ``jdvs.simulate`` again with other gains) reuse the
    compiled program."""
    def one(plant, model, camera, params, scenario, realism):
        out = sim.rollout(plant, model, camera, params, scenario, settings, realism)
        return out, met.compute_metrics(out, scenario.path.period, periods_for_residual)

    # everything static `one` reads, for the program kept across processes
    key = f"batched_rollout:{settings!r}:{periods_for_residual}"
    return over_members(one, (True, False, False, True, True, True), devices, key=key)


def sweep_program(settings: sim.SimSettings, periods_for_residual: int, devices: int = 1,
                  engine: str = "xla", batch: Optional[Batch] = None):
    """What runs a sweep's chunks: (fn, list that grows by one per program),
    as :func:`batched_rollout`. ``engine`` ([run] engine): "xla" that
    program; "kernel" the generated C kernel (:func:`jdvs.kernel.batched_rollout`,
    members split over every core; an InputError naming the reason where it
    cannot be built); "auto" the kernel where it can be built, else the XLA
    program. The kernel serves one process only, with this process's cores.
    ``batch`` (the whole sweep, when it is built at once): the kernel is built
    for what all its members share, once, instead of once per chunk."""
    from jdvs import kernel

    xla_fn, traces = batched_rollout(settings, periods_for_residual, devices)
    reason = kernel.unavailable_reason() or (
        f"{jax.process_count()} processes (the kernel runs in one)" if jax.process_count() > 1 else None)
    if engine == "xla" or (engine == "auto" and reason):
        return xla_fn, traces
    if reason:
        raise InputError(f"[run] engine = {engine!r}: {reason}; use engine = 'xla' or 'auto'")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    shared = None if batch is None else kernel.shared_values(
        batch.plant, batch.model, batch.camera, batch.params, batch.scenario, batch.realism)
    kernel_fn, _ = kernel.batched_rollout(settings, periods_for_residual, cores or 1, built=traces,
                                          shared=shared)
    use_kernel = True

    def fn(*args):
        nonlocal use_kernel
        if use_kernel:
            try:
                return kernel_fn(*args)
            except kernel.Unsupported as err:
                if engine == "kernel":
                    raise InputError(f"[run] engine = 'kernel': {err}; use engine = 'xla' or 'auto'") from None
                use_kernel = False  # auto: the XLA program for the rest of this sweep
        return xla_fn(*args)

    return fn, traces


def over_members(fn, batched: Sequence[bool], devices: int = 1, key: Optional[str] = None):
    """``fn`` mapped over the members (leading axis of the arguments flagged in
    ``batched``; the others are shared), jitted; and a list that grows by one
    per trace.

    ``devices`` > 1 splits the member axis over that many JAX devices with
    ``shard_map`` (every device runs the same vmapped program on its share; no
    communication): on CPU, host devices from ``jax_num_cpu_devices`` (one
    per core); on GPUs, the GPUs. The member axis must then be a multiple of
    ``devices``. With several processes (:mod:`jdvs.distributed`) the devices
    are those of every process, each process passes only its own rows of the
    batched arguments (:func:`jdvs.distributed.process_rows`) and gets global
    arrays back (:func:`jdvs.distributed.gather`).

    ``key`` names what ``fn`` closes over (:func:`jdvs.cpu.guarded_jit`): with
    it, a later process loads the exported program instead of tracing ``fn``;
    the list grows by one for a loaded program too, so that the count of
    programs built does not depend on what the cache holds.
    """
    traces = []
    axes = tuple(0 if b else None for b in batched)

    def vmapped(*args):
        return jax.vmap(fn, in_axes=axes)(*args)

    def batched_fn(*args):
        traces.append(1)  # Python side effect: runs at trace time only
        return vmapped(*args)

    mapped = None if key is None else f"{key}:{tuple(batched)}:{devices}"
    if devices == 1 and jax.process_count() == 1:
        return guarded_jit(batched_fn, mapped, lambda: traces.append(1)), traces

    from jax.sharding import NamedSharding, PartitionSpec as P

    mesh = member_mesh(devices)
    specs = tuple(P("members") if b else P() for b in batched)
    # check_vma=False: the rollout's scans start from constants that are not marked as
    # varying over devices; each device's program is independent, so the check adds nothing
    vmapped = jax.shard_map(vmapped, mesh=mesh, in_specs=specs, out_specs=P("members"),
                            check_vma=False)
    compiled = guarded_jit(batched_fn, mapped, lambda: traces.append(1))

    def sharded(*args):
        return compiled(*(place(a, NamedSharding(mesh, spec)) for a, spec in zip(args, specs)))

    return sharded, traces


def member_mesh(devices: int):
    """A 1-D mesh ("members") over the first ``devices`` devices, every
    process's devices in process order (so that process p holds the p-th
    block of rows); with several processes, all the devices."""
    from jax.sharding import Mesh

    everyone = sorted(jax.devices(), key=lambda d: (d.process_index, d.id))
    if jax.process_count() > 1 and devices != len(everyone):
        raise InputError(f"devices = {devices}: with {jax.process_count()} processes a sweep uses "
                         f"every device of every process ({len(everyone)})")
    return Mesh(np.asarray(everyone[:devices]), ("members",))


def place(tree, sharding):
    """A pytree onto ``sharding``: from host arrays in one process; with
    several processes from this process's own rows (a replicated leaf: the
    whole leaf, the same on every process)."""
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), tree)


def device_count(requested: Optional[int] = None) -> int:
    """Devices a sweep uses: ``requested`` (checked), else all of them. With
    several processes, every device of every process (``requested`` was then
    each process's own count, set where the process started)."""
    available = jax.device_count()
    if jax.process_count() > 1:
        return available
    if requested is None:
        return available
    if requested < 1 or requested > available:
        raise InputError(f"devices = {requested}: this process has {available} JAX device(s); "
                         f"on CPU start it with --devices N (jdvs) or set jax_num_cpu_devices first")
    return requested


class SweepResult(NamedTuple):
    """What :func:`run` gives back: the members in order, their metrics and
    traces (numpy, leading axis = member), and timings.

    For analysis: ``result.table()`` (the tidy per-member or seed-averaged
    rows as a :class:`Table`: shown as a table in Jupyter, ``.to_csv(path)``,
    ``.pivot(...)``), ``result.member_trace(i)`` (one member's named traces)
    and ``result.index(controller=..., omega=...)`` (members by value)."""

    members: list
    metrics: met.Metrics        # numpy arrays, leading axis = member
    trace: Optional[sim.Trace]  # numpy, or None when not kept
    compile_s: float            # s, compilation (if any) and the first chunk
    run_s: float                # s, the whole run
    compilations: int           # programs compiled by this call (0: reused from an earlier run)

    def table(self, mean_over_seeds: bool = False, columns: Optional[Sequence[str]] = None) -> tables.Table:
        """Rows of :func:`member_rows` (``mean_over_seeds``: of :func:`aggregate`),
        optionally only ``columns``."""
        rows = tables.member_rows(self)
        return tables.Table(tables.aggregate(rows) if mean_over_seeds else rows).select(columns)

    def member_trace(self, i: int) -> dict:
        """Member i's trace as a dict of numpy arrays (the fields of
        :class:`jdvs.sim.Trace`: t s, q rad, qd rad/s, tau N m, s / s_meas /
        s_d / e px, w, and the per-sample flags)."""
        if self.trace is None:
            raise InputError("member_trace: this sweep ran with keep_trace=False; run it with "
                             "keep_trace=True")
        return {k: np.asarray(v[i]) for k, v in self.trace._asdict().items()}

    def index(self, **match) -> list[int]:
        """Members whose fields (controller, omega, trajectory, seed) equal ``match``."""
        bad = set(match) - set(Member._fields)
        if bad:
            raise InputError(f"index: unknown field(s) {sorted(bad)}; use {list(Member._fields)}")
        return [i for i, m in enumerate(self.members)
                if all(getattr(m, k) == v for k, v in match.items())]


class Chunk(NamedTuple):
    """One chunk's results: its number, its members' ids (``range``), their
    metrics and, when kept, traces (numpy, one row per member), and the
    wall time of its call (s; the first call includes the compilation)."""

    index: int
    ids: range
    metrics: met.Metrics
    trace: Optional[sim.Trace]
    seconds: float


def chunk_layout(total: int, chunk_size: int, devices: int) -> tuple[int, int]:
    """(members per chunk, rows per call): ``chunk_size`` capped at ``total``,
    and the call padded up to a multiple of ``devices``. The chunks, and so
    which member is in which chunk, depend on ``chunk_size`` alone."""
    chunk = max(1, min(chunk_size, total))
    return chunk, -(-chunk // devices) * devices


def member_inputs(batch: Batch) -> tuple:
    """A batch's per-member inputs, in the order the rollout takes them: (plant, params, scenario, realism)."""
    return batch.plant, batch.params, batch.scenario, batch.realism


def batch_rows(batch: Batch) -> Callable[[np.ndarray], tuple]:
    """Member ids -> their rows of a built batch's :func:`member_inputs`."""
    stacked = member_inputs(batch)
    return lambda ids: jax.tree.map(lambda x: x[ids], stacked)


def iter_chunks(fn, rows: Callable[[np.ndarray], tuple], model, camera, total: int, chunk: int,
                calls: int, chunks: Iterable[int], keep_trace: Callable[[int], bool]) -> Iterator[Chunk]:
    """Run ``chunks`` (numbers) of a sweep of ``total`` members through
    ``fn`` (:func:`batched_rollout`): chunk k holds members k * chunk ..,
    padded to ``calls`` rows with copies of its last member. Each process
    builds only its own rows (``rows(ids)``); every process gets every
    member's results."""
    for k in chunks:
        lo, hi = k * chunk, min(total, (k + 1) * chunk)
        ids = np.concatenate([np.arange(lo, hi), np.full(calls - (hi - lo), hi - 1)])
        plant, params, scenario, realism = rows(ids[distributed.process_rows(calls)])
        t0 = time.perf_counter()
        with stall_report(f"chunk {k} (members {lo} .. {hi - 1}, its compile included)"):
            out, m = fn(plant, model, camera, params, scenario, realism)
            m = distributed.gather(m)
            trace = distributed.gather(out.trace) if keep_trace(k) else None
        cut = lambda tree: None if tree is None else jax.tree.map(lambda x: x[:hi - lo], tree)
        yield Chunk(k, range(lo, hi), cut(m), cut(trace), time.perf_counter() - t0)


def progress_bar(total: int, enabled: bool, what: str = "sweep"):
    """A tqdm bar over members (members/s and ETA) on stderr, shown by the
    writing process only."""
    from tqdm import tqdm

    return tqdm(total=total, unit="member", desc=f"  {what}", file=sys.stderr, smoothing=0.1,
                disable=not enabled or not distributed.is_writer(), leave=True)


def run(batch: Batch, *, chunk_size: int = 64, periods_for_residual: int = 3,
        keep_trace: bool = True, progress: bool = True, devices: Optional[int] = None,
        engine: str = "xla") -> SweepResult:
    """Run every member; chunks share one compiled program (padded to chunk_size,
    rounded up to a multiple of the device count). ``devices``: how many JAX
    devices share each chunk (default: all, of every process). ``engine``:
    see :func:`sweep_program`."""
    total = len(batch.members)
    # never pad a small batch up to many devices (several processes: every device takes part)
    n_dev = device_count(devices) if jax.process_count() > 1 else min(device_count(devices), total)
    chunk, calls = chunk_layout(total, chunk_size, n_dev)
    fn, traces = sweep_program(rollout_settings(batch), periods_for_residual, n_dev, engine,
                               batch if engine != "xla" else None)
    traced_before = len(traces)
    t_start = time.perf_counter()
    parts = []
    with progress_bar(total, progress) as bar:
        bar.set_postfix_str("compiling")
        for part in iter_chunks(fn, batch_rows(batch), batch.model, batch.camera, total, chunk, calls,
                                range(-(-total // chunk)), lambda k: keep_trace):
            parts.append(part)
            bar.set_postfix_str("")
            bar.update(len(part.ids))
    cat = lambda trees: jax.tree.map(lambda *x: np.concatenate(x), *trees)
    return SweepResult(members=batch.members, metrics=cat([p.metrics for p in parts]),
                       trace=cat([p.trace for p in parts]) if keep_trace else None,
                       compile_s=parts[0].seconds, run_s=time.perf_counter() - t_start,
                       compilations=len(traces) - traced_before)


def run_config(config, *, trajectories: Optional[Sequence[str]] = None, keep_trace: bool = True,
               progress: bool = False, devices: Optional[int] = None) -> SweepResult:
    """Build and run the sweep of a config (a :class:`jdvs.config.Config`, a
    TOML path or a dict), with its [run] chunk_size and periods_for_residual."""
    c = cfgmod.as_config(config)
    return run(build(c, trajectories), chunk_size=c.run.chunk_size,
               periods_for_residual=c.run.periods_for_residual, keep_trace=keep_trace,
               progress=progress, devices=devices, engine=c.run.engine)

