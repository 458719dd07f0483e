"""Large sweeps that stream to disk and resume: a plan's members in chunks,
each chunk's rows in its own CSV file the moment it is done, and a manifest.

``DIR/manifest.json`` records what the chunks are and which are done:

* ``config_sha256``: the hash of the config echo (every key, defaults filled
  in, a URDF by the hash of its bytes, not its path) and the trajectories;
  ``code_version``: jdvs's version and a hash of its source and data files.
  ``--resume`` refuses a manifest that differs in either, so a resume from
  another working directory works and one after an edit of the URDF or of
  jdvs is refused;
* ``members``, ``chunk_size``: chunk k holds members ``k * chunk_size`` ..
  ``min(members, (k + 1) * chunk_size) - 1`` in the plan's order, whatever
  the process or device count; its rows are in ``chunks/{k:06d}.csv``;
* ``done``: the finished chunks.

A chunk file is written (atomically) before the manifest names it done, so
a run killed at any moment loses at most the chunks in flight, and a resumed
run redoes those and skips the rest. Nothing grows with the member count but
the member list: the trace is kept only for the members drawn in the
figures, and the merged ``sweep.csv`` is written chunk by chunk.

CSV, not Parquet: the rows are ~20 scalars each, written once and read once
at the merge; CSV through :mod:`jdvs.files` round-trips floats exactly (repr)
and needs no new dependency (pyarrow is a ~40 MB wheel).
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import time
from typing import Callable, Iterator, Optional

import numpy as np

from jdvs import config as cfgmod
from jdvs import distributed, files, runner, tables
from jdvs.batch import Plan, build_members
from jdvs.errors import InputError
from jdvs.provenance import code_version  # noqa: F401  (the manifests' code hash)

MANIFEST = "manifest.json"
FORMAT = 1


def chunk_path(out_dir: str, k: int) -> str:
    return os.path.join(out_dir, "chunks", f"{k:06d}.csv")


def config_hash(c: cfgmod.Config, trajectories=()) -> str:
    """sha256 of the config's content (:func:`jdvs.config.content_echo`: every
    key, a URDF by its bytes) and the trajectories run."""
    echo = json.dumps(dict(config=cfgmod.content_echo(c), trajectories=list(trajectories)),
                      sort_keys=True, default=str)
    return hashlib.sha256(echo.encode()).hexdigest()


def read_json(path: str, what: str) -> dict:
    """A resume file (a manifest, a checkpoint) as a JSON object; InputError
    naming ``path`` when it cannot be read or is not one."""
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except OSError as exc:
        raise InputError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: the {what} is not valid JSON ({exc}); it was cut short or "
                         "edited: remove it, or rerun without --resume") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: the {what} is not a JSON object; remove it, or rerun without "
                         "--resume")
    return data


def check_fields(path: str, what: str, data: dict, schema: dict) -> None:
    """``data[key]`` is of ``schema[key]`` (a type or tuple of types) for every key;
    else one line naming the file and the key."""
    for key, kind in schema.items():
        if key not in data:
            raise InputError(f"{path}: the {what} has no {key!r}; it is not one that jdvs wrote: "
                             "remove it, or rerun without --resume")
        value = data[key]
        if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
            raise InputError(f"{path}: the {what}'s {key!r} is {type(value).__name__}, not "
                             f"{getattr(kind, '__name__', kind)}; remove the file, or rerun "
                             "without --resume")


_MANIFEST_FIELDS = dict(format=int, config_sha256=str, code_version=str, members=int,
                        chunk_size=int, chunks=int, done=list)


def new_manifest(p: Plan, chunk_size: int) -> dict:
    n = len(p.members)
    return dict(format=FORMAT, config_sha256=config_hash(p.config, _trajectories(p)),
                code_version=code_version(), members=n, chunk_size=chunk_size,
                chunks=-(-n // chunk_size),
                member_order="trajectory, omega, controller, seed (the seed varies fastest)",
                files="chunks/{k:06d}.csv", done=[])


def _trajectories(p: Plan) -> list:
    return list(dict.fromkeys(m.trajectory for m in p.members))


def resume_manifest(out_dir: str, fresh: dict) -> dict:
    """The manifest in ``out_dir`` if it matches ``fresh`` (config, code,
    members, chunk size), with ``done`` limited to chunks whose file holds
    its members; else a one-line ValueError that says what differs."""
    path = os.path.join(out_dir, MANIFEST)
    if not os.path.exists(path):
        return fresh  # nothing to resume: start
    old = read_json(path, "manifest")
    check_fields(path, "manifest", old, _MANIFEST_FIELDS)
    for key, what in (("format", "manifest format"), ("config_sha256", "config"),
                      ("code_version", "jdvs code version"), ("members", "member count"),
                      ("chunk_size", "[run] chunk_size")):
        if old.get(key) != fresh[key]:
            raise InputError(f"--resume: {path} was written for another {what} ({old.get(key)!r}, "
                             f"now {fresh[key]!r}); rerun without --resume to start over, or resume "
                             "with the config and code that started it")
    if not all(isinstance(k, int) and 0 <= k < fresh["chunks"] for k in old["done"]):
        raise InputError(f"{path}: the manifest's 'done' holds entries that are not chunk numbers "
                         f"0 .. {fresh['chunks'] - 1}; remove it, or rerun without --resume")
    done = [k for k in sorted(set(old["done"])) if _chunk_complete(out_dir, k, fresh)]
    return dict(fresh, done=done)


def _chunk_complete(out_dir: str, k: int, manifest: dict) -> bool:
    path = chunk_path(out_dir, k)
    if not os.path.exists(path):
        return False
    lo = k * manifest["chunk_size"]
    hi = min(manifest["members"], lo + manifest["chunk_size"])
    with open(path, "rb") as fh:
        return sum(1 for _ in fh) == hi - lo + 1  # header + one row per member


def chunk_rows(p: Plan, part: runner.Chunk) -> list[dict]:
    """A chunk's tidy rows (:func:`jdvs.tables.member_rows`), each led by its member id."""
    members = [p.members[i] for i in part.ids]
    result = runner.SweepResult(members=members, metrics=part.metrics, trace=None, compile_s=0.0,
                                run_s=0.0, compilations=0)
    return [dict(member=i, **row) for i, row in zip(part.ids, tables.member_rows(result))]


def run_streamed(p: Plan, out_dir: str, *, chunk_size: int, periods_for_residual: int,
                 resume: bool = False, progress: bool = True, devices: Optional[int] = None,
                 trace_members=(), engine: str = "xla") -> dict:
    """Run a plan's members chunk by chunk into ``out_dir`` (module
    docstring); ``trace_members``: ids whose traces come back (for figures).

    Returns dict(manifest, traces={id: trace dict}, compilations, compile_s,
    run_s, chunks_run, chunks_skipped)."""
    total = len(p.members)
    n_dev = runner.device_count(devices)
    chunk, calls = runner.chunk_layout(total, chunk_size, n_dev)
    manifest = new_manifest(p, chunk)
    if resume:  # process 0 reads the record, every process goes on from it
        fresh = manifest
        manifest = distributed.broadcast_json(lambda: resume_manifest(out_dir, fresh))
    else:
        for old in glob.glob(os.path.join(out_dir, "chunks", "*.csv")) if distributed.is_writer() else []:
            os.remove(old)
    # every process runs the chunks that process 0 found undone (its files are the record)
    done = set(distributed.broadcast(np.isin(np.arange(manifest["chunks"]), manifest["done"])).nonzero()[0].tolist())
    manifest["done"] = sorted(done)
    files.write_json(os.path.join(out_dir, MANIFEST), manifest)
    todo = [k for k in range(manifest["chunks"]) if k not in done]
    wanted = {int(i) for i in trace_members}
    trace_chunks = {i // chunk for i in wanted}
    model, camera = p.arm.model, p.camera
    # exact_model as decided from member 0: every seed's plant follows one [realism] rule,
    # so it is the model for all members or for none
    settings = runner.rollout_settings(build_members(p, [0]))
    fn, traces = runner.sweep_program(settings, periods_for_residual, n_dev, engine)
    traced_before = len(traces)
    rows = lambda ids: runner.member_inputs(build_members(p, ids))
    kept, compile_s, t0 = {}, None, time.perf_counter()
    with runner.progress_bar(total, progress) as bar:
        bar.update(sum(min(total, (k + 1) * chunk) - k * chunk for k in done))
        bar.set_postfix_str("compiling")
        for part in runner.iter_chunks(fn, rows, model, camera, total, chunk, calls, todo,
                                       lambda k: k in trace_chunks):
            compile_s = part.seconds if compile_s is None else compile_s
            files.write_csv(chunk_path(out_dir, part.index), chunk_rows(p, part))
            manifest["done"] = sorted(set(manifest["done"]) | {part.index})
            files.write_json(os.path.join(out_dir, MANIFEST), manifest)
            if part.trace is not None:
                for j, i in enumerate(part.ids):
                    if i in wanted:
                        kept[i] = {f: np.asarray(v[j]) for f, v in part.trace._asdict().items()}
            bar.set_postfix_str("")
            bar.update(len(part.ids))
    return dict(manifest=manifest, traces=kept, compilations=len(traces) - traced_before,
                compile_s=compile_s or 0.0, run_s=time.perf_counter() - t0, chunks_run=len(todo),
                chunks_skipped=len(done))


def chunk_files(out_dir: str, manifest: dict) -> list[str]:
    """Every chunk's file, in member order (all must be done)."""
    missing = sorted(set(range(manifest["chunks"])) - set(manifest["done"]))
    if missing:
        raise InputError(f"{out_dir}: chunks {missing[:5]}{' ...' if len(missing) > 5 else ''} "
                         "are not done; run again with --resume")
    return [chunk_path(out_dir, k) for k in range(manifest["chunks"])]


def merged_lines(paths: list[str]) -> Iterator[str]:
    """The chunk files as one CSV: the first file's header, then every file's rows."""
    for j, path in enumerate(paths):
        with open(path, encoding="utf-8") as fh:
            header = fh.readline()
            if j == 0:
                yield header
            yield from fh


def seed_means(paths: list[str]) -> list[dict]:
    """:func:`jdvs.tables.aggregate` of all the chunks' rows, one group at a
    time: a group's seeds are consecutive members, so memory holds one chunk."""
    out, group = [], []
    key: Callable[[dict], tuple] = lambda r: (r["controller"], r["omega"], r["trajectory"])
    for path in paths:
        for r in files.read_csv(path):
            r.pop("member")
            if group and key(group[0]) != key(r):
                out += tables.aggregate(group)
                group = []
            group.append(r)
    return out + (tables.aggregate(group) if group else [])
