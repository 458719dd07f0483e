"""Result files, written atomically: text and bytes, CSV rows and JSON.

Every writer goes through :func:`atomic_write` (a temporary file in the same
folder, fsync, ``os.replace``): a reader, a crash or a kill sees the old file
or the new one, never part of one.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os

import numpy as np

from jdvs import distributed


def atomic_write(path: str, data) -> None:
    """Write text (str, UTF-8), bytes, or text in parts (an iterable of str,
    written as it comes) to ``path`` through a temporary file in the same
    folder and ``os.replace``: a reader or an interrupt sees the old file or
    the new one, never part of one. Folders are made. With several
    processes only process 0 writes (:func:`jdvs.distributed.is_writer`)."""
    if not distributed.is_writer():
        return
    os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    binary = isinstance(data, bytes)
    with open(tmp, "wb" if binary else "w", **({} if binary else dict(encoding="utf-8", newline=""))) as fh:
        if isinstance(data, (str, bytes)):
            fh.write(data)
        else:
            fh.writelines(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def write_csv(path: str, rows: list[dict]) -> None:
    """Rows as CSV, atomically: floats by repr (exact round trip with read_csv), booleans 0 / 1, None empty."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0].keys()), lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: ("" if v is None else int(v) if isinstance(v, (bool, np.bool_))
                             else repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    atomic_write(path, buf.getvalue())


def read_csv(path: str) -> list[dict]:
    """Rows back with numbers as floats (the writer uses repr: exact round trip;
    an empty cell is None)."""
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    text = ("controller", "trajectory", "status")
    def value(k, v):
        if k in text:
            return v
        if v == "":
            return None
        return int(v) if k in ("member", "seed", "seeds") else float(v)
    return [{k: value(k, v) for k, v in r.items()} for r in rows]


def write_json(path: str, obj) -> None:
    """Standard JSON: +-inf (a member that never diverged, a torque without
    limit) become the strings "inf" / "-inf"; NaN is refused. An object gets
    ``"provenance"`` (:func:`jdvs.provenance.provenance`: the code and commit
    that wrote it) unless it has one."""
    if isinstance(obj, dict) and "provenance" not in obj:
        from jdvs.provenance import provenance

        obj = dict(obj, provenance=provenance())
    atomic_write(path, json.dumps(_inf_as_text(obj), indent=2, allow_nan=False,
                                  default=_json_default) + "\n")


def _inf_as_text(obj):
    if isinstance(obj, dict):
        return {k: _inf_as_text(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_inf_as_text(v) for v in obj]
    if isinstance(obj, (float, np.floating)) and math.isinf(obj):
        return "inf" if obj > 0 else "-inf"
    return obj


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
