"""What moved in committed results between two commits of the code.

    python benchmarks/results_moved.py --base REV [--why TEXT] [--out FILE] PATH [PATH ...]

For each result file under the PATHs (JSON; CSV member tables), the version
at git revision ``REV`` is compared with the one in the working tree, number
by number: every leaf of the JSON tree (a CSV is a list of rows) except the
run's bookkeeping (``provenance``, ``config``, ``files``, wall and compile
times: keys ending in ``_s``, compilation counts). A number moved if
``|new - old| > 1e-9 max(|new|, |old|) + 1e-9`` (the absolute floor, 1e-9
in the number's unit, px, N m or rad: the ideal loop's image errors of
1e-11 px are rounding themselves and have no relative digits to keep); a
string (a status) or a None moved if it differs. Per file: the
numbers compared, how many moved, the largest relative change, the statuses
that changed and the paths of the largest moves. It is the table that a change
which regenerates results commits beside them (``--why`` says why they moved).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from jdvs.files import write_json  # noqa: E402

REL, ABS = 1e-9, 1e-9
SKIP = ("provenance", "config", "files", "compilations", "resumed_programs", "config_path")


def _parse(name: str, text: str):
    if name.endswith(".csv"):
        rows = list(csv.DictReader(io.StringIO(text)))
        return [{k: _number(v) for k, v in r.items()} for r in rows]
    return json.loads(text)


def _number(v: str):
    try:
        return float(v) if v != "" else None
    except ValueError:
        return v


def _leaves(tree, path=""):
    """(path, value) for every leaf of a JSON tree, bookkeeping keys skipped."""
    if isinstance(tree, dict):
        for k, v in tree.items():
            if k in SKIP or k.endswith("_s"):
                continue
            yield from _leaves(v, f"{path}.{k}" if path else str(k))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            yield from _leaves(v, f"{path}.{i}")
    else:
        yield path, tree


def compare(old, new) -> dict:
    """Leaf by leaf (module docstring): counts, the largest relative move,
    status changes and the five largest moves by path."""
    a, b = dict(_leaves(old)), dict(_leaves(new))
    numbers, moved, worst, statuses, moves = 0, 0, 0.0, [], []
    for path in sorted(set(a) | set(b)):
        x, y = a.get(path, "<missing>"), b.get(path, "<missing>")
        if isinstance(x, bool) or isinstance(y, bool) or not (
                isinstance(x, (int, float)) and isinstance(y, (int, float))):
            if x != y and not (_nan(x) and _nan(y)):
                moved += 1
                statuses.append(dict(path=path, old=x, new=y))
            continue
        numbers += 1
        if x == y or (math.isnan(x) and math.isnan(y)):
            continue
        scale = max(abs(x), abs(y))
        rel = abs(y - x) / scale if scale > 0 and math.isfinite(scale) else math.inf
        if abs(y - x) > REL * scale + ABS or not math.isfinite(abs(y - x)):
            moved += 1
            worst = max(worst, rel)
            moves.append((rel, path, x, y))
    moves.sort(key=lambda m: -m[0])
    return dict(numbers=numbers, moved=moved, max_rel_moved=worst, changed_values=statuses[:10],
                changed_value_count=len(statuses),
                largest=[dict(path=p, old=x, new=y, rel=r) for r, p, x, y in moves[:5]])


def _nan(v) -> bool:
    return isinstance(v, float) and math.isnan(v)


def _files(paths):
    for p in paths:
        if os.path.isdir(p):
            for root, _, names in os.walk(p):
                for n in sorted(names):
                    if n.endswith((".json", ".csv")) and n not in ("checkpoint.json", "manifest.json"):
                        yield os.path.join(root, n)
        else:
            yield p


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--base", required=True, help="git revision of the old results")
    parser.add_argument("--why", default="", help="why they moved (written into the output)")
    parser.add_argument("--out", default="results/bench/results_moved.json")
    parser.add_argument("paths", nargs="+")
    args = parser.parse_args(argv)
    base = subprocess.run(["git", "rev-parse", args.base], capture_output=True, text=True,
                          check=True).stdout.strip()
    rows = []
    for f in sorted(set(_files(args.paths))):
        old = subprocess.run(["git", "show", f"{base}:{f}"], capture_output=True, text=True)
        if old.returncode != 0:
            rows.append(dict(file=f, new_file=True))
            continue
        with open(f) as fh:
            row = dict(file=f, **compare(_parse(f, old.stdout), _parse(f, fh.read())))
        rows.append(row)
        print(f"{f}: {row['moved']} of {row['numbers']} numbers moved (max rel "
              f"{row['max_rel_moved']:.1e}), {row['changed_value_count']} values changed", flush=True)
    moved = [r for r in rows if r.get("moved") or r.get("new_file")]
    write_json(args.out, dict(base=base, why=args.why, rel=REL, abs=ABS, rows=rows, moved=moved,
                              files_compared=len(rows), files_moved=len(moved),
                              numbers_compared=sum(r.get("numbers", 0) for r in rows),
                              numbers_moved=sum(r.get("moved", 0) for r in rows)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
