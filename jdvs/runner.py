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
import sys
import time
from typing import NamedTuple, Optional, Sequence

import jax
import numpy as np

from jdvs import config as cfgmod
from jdvs import metrics as met
from jdvs import sim, tables
from jdvs.batch import Batch, Member, build, plant_is_model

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

    return over_members(one, (True, False, False, True, True, True), devices)


def over_members(fn, batched: Sequence[bool], devices: int = 1):
    """``fn`` mapped over the members (leading axis of the arguments flagged in
    ``batched``; the others are shared), jitted; and a list that grows by one
    per trace.

    ``devices`` > 1 splits the member axis over that many JAX devices with
    ``shard_map`` (every device runs the same vmapped program on its share; no
    communication): on CPU, host devices from ``jax_num_cpu_devices`` (one
    per core); on GPUs, the GPUs. One process only (the members are placed from
    host arrays). The batch must then be a multiple of ``devices``.
    """
    traces = []
    axes = tuple(0 if b else None for b in batched)

    def vmapped(*args):
        return jax.vmap(fn, in_axes=axes)(*args)

    def batched_fn(*args):
        traces.append(1)  # Python side effect: runs at trace time only
        return vmapped(*args)

    if devices == 1:
        return jax.jit(batched_fn), traces

    from jax.sharding import NamedSharding, PartitionSpec as P

    mesh = jax.make_mesh((devices,), ("members",), devices=jax.devices()[:devices])
    specs = tuple(P("members") if b else P() for b in batched)
    # check_vma=False: the rollout's scans start from constants that are not marked as
    # varying over devices; each device's program is independent, so the check adds nothing
    vmapped = jax.shard_map(vmapped, mesh=mesh, in_specs=specs, out_specs=P("members"),
                            check_vma=False)
    compiled = jax.jit(batched_fn)

    def sharded(*args):
        placed = [jax.device_put(a, NamedSharding(mesh, spec)) for a, spec in zip(args, specs)]
        return compiled(*placed)

    return sharded, traces


def device_count(requested: Optional[int] = None) -> int:
    """Devices a sweep uses: ``requested`` (checked), else all of them."""
    available = jax.device_count()
    if requested is None:
        return available
    if requested < 1 or requested > available:
        raise ValueError(f"devices = {requested}: this process has {available} JAX device(s); "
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
            raise ValueError("member_trace: this sweep ran with keep_trace=False; run it with "
                             "keep_trace=True")
        return {k: np.asarray(v[i]) for k, v in self.trace._asdict().items()}

    def index(self, **match) -> list[int]:
        """Members whose fields (controller, omega, trajectory, seed) equal ``match``."""
        bad = set(match) - set(Member._fields)
        if bad:
            raise ValueError(f"index: unknown field(s) {sorted(bad)}; use {list(Member._fields)}")
        return [i for i, m in enumerate(self.members)
                if all(getattr(m, k) == v for k, v in match.items())]


def run(batch: Batch, *, chunk_size: int = 64, periods_for_residual: int = 3,
        keep_trace: bool = True, progress: bool = True, devices: Optional[int] = None) -> SweepResult:
    """Run every member; chunks share one compiled program (padded to chunk_size,
    rounded up to a multiple of the device count). ``devices``: how many JAX
    devices share each chunk (default: all)."""
    total = len(batch.members)
    n_dev = min(device_count(devices), total)  # never pad a small batch up to many devices
    chunk = max(1, min(chunk_size, total))
    chunk = -(-chunk // n_dev) * n_dev
    fn, traces = batched_rollout(rollout_settings(batch), periods_for_residual, n_dev)
    traced_before = len(traces)
    stacked = (batch.plant, batch.params, batch.scenario, batch.realism)
    outs, mets = [], []
    t_start = time.perf_counter()
    compile_s = 0.0
    n_chunks = -(-total // chunk)
    for k in range(n_chunks):
        lo, hi = k * chunk, min(total, (k + 1) * chunk)
        idx = np.concatenate([np.arange(lo, hi), np.full(chunk - (hi - lo), hi - 1)])
        args = jax.tree.map(lambda x: x[idx], stacked)
        if progress:  # a chunk is one long call: say what it is doing before it starts
            what = "compiling and running" if k == 0 else "running"
            print(f"\r  sweep: {what} chunk {k + 1}/{n_chunks} ({hi - lo} members) ...",
                  end="", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        out, m = fn(args[0], batch.model, batch.camera, args[1], args[2], args[3])
        jax.block_until_ready(m)
        if k == 0:
            compile_s = time.perf_counter() - t0  # includes the first chunk's run
        keep = hi - lo
        mets.append(jax.tree.map(lambda x: np.asarray(x)[:keep], m))
        if keep_trace:
            outs.append(jax.tree.map(lambda x: np.asarray(x)[:keep], out.trace))
        if progress:
            done = hi
            el = time.perf_counter() - t_start
            print(f"\r  sweep: chunk {k + 1}/{n_chunks}, {done}/{total} members, {el:.0f} s" + " " * 12,
                  end="" if k + 1 < n_chunks else "\n", file=sys.stderr, flush=True)
    cat = lambda parts: jax.tree.map(lambda *x: np.concatenate(x), *parts)
    return SweepResult(members=batch.members, metrics=cat(mets),
                       trace=cat(outs) if keep_trace else None, compile_s=compile_s,
                       run_s=time.perf_counter() - t_start,
                       compilations=len(traces) - traced_before)



def run_config(config, *, trajectories: Optional[Sequence[str]] = None, keep_trace: bool = True,
               progress: bool = False, devices: Optional[int] = None) -> SweepResult:
    """Build and run the sweep of a config (a :class:`jdvs.config.Config`, a
    TOML path or a dict), with its [run] chunk_size and periods_for_residual."""
    c = cfgmod.as_config(config)
    return run(build(c, trajectories), chunk_size=c.run.chunk_size,
               periods_for_residual=c.run.periods_for_residual, keep_trace=keep_trace,
               progress=progress, devices=devices)

