"""Tidy tables of sweep results: one row per member, means over seeds, and a
:class:`Table` that prints as markdown, shows in Jupyter, pivots into the
paper's layout and exports to CSV or pandas.

A row is a dict: controller, omega (rad/s), trajectory, seed, the image
errors (px), RMS and peak torque per joint (N m), the periodicity residual
(rad; None for a run shorter than its periods), status (the first failure,
which froze the member, else ``singular`` or ``ok``) and ``failure_time``
(s; None: the member never failed).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np

from jdvs import files
from jdvs import metrics as met
from jdvs.errors import InputError


def member_rows(result) -> list[dict]:
    """One tidy row per member of a :class:`jdvs.runner.SweepResult` (seeds
    not aggregated)."""
    m = result.metrics
    rows = []
    # NaN: no sample in the metrics window (the member failed before it opened)
    value = lambda v: None if np.isnan(float(v)) else float(v)
    for i, mem in enumerate(result.members):
        row = dict(controller=mem.controller, omega=mem.omega, trajectory=mem.trajectory,
                   seed=mem.seed, mean_px_error=value(m.mean_px_error[i]),
                   rms_px_error=value(m.rms_px_error[i]), max_px_error=value(m.max_px_error[i]))
        for j, v in enumerate(m.rms_torque[i]):
            row[f"rms_torque_{j + 1}"] = value(v)
        for j, v in enumerate(m.peak_torque[i]):
            row[f"peak_torque_{j + 1}"] = value(v)
        res = float(m.periodicity_residual[i])
        row["periodicity_residual"] = None if np.isnan(res) else res  # run shorter than a period
        row["status"] = met.status_name(m.status[i])
        at = float(m.failure_time[i])
        row["failure_time"] = None if math.isinf(at) else at  # None: never failed
        rows.append(row)
    return rows


def aggregate(rows: list[dict]) -> list[dict]:
    """Mean over seeds of every number, with ``mean_px_error_std`` (spread over
    seeds, 0 for one seed) and ``seeds``; the worst status wins (the last in
    STATUSES), and ``failure_time`` is the earliest failure among the seeds
    (None: none failed)."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["controller"], r["omega"], r["trajectory"]), []).append(r)
    out = []
    for (name, omega, traj), rs in groups.items():
        agg = dict(controller=name, omega=omega, trajectory=traj, seeds=len(rs))
        for key in rs[0]:
            if key in ("controller", "omega", "trajectory", "seed", "status"):
                continue
            if key == "failure_time":
                times = [r[key] for r in rs if r[key] is not None]
                agg[key] = min(times) if times else None
                continue
            if any(r[key] is None for r in rs):
                agg[key] = None
                continue
            vals = np.asarray([r[key] for r in rs], dtype=np.float64)
            agg[key] = float(np.mean(vals))
            if key == "mean_px_error":
                agg["mean_px_error_std"] = float(np.std(vals))
        agg["status"] = max((r["status"] for r in rs), key=met.STATUSES.index)
        out.append(agg)
    return out


class Table:
    """Rows of named values (one dict per row) with a table view: printed as
    aligned markdown, shown as a table in Jupyter, exported by :meth:`to_csv`."""

    def __init__(self, rows: list[dict]):
        if not rows:
            raise InputError("Table: no rows (did the sweep have members?)")
        # every key of every row, in first-seen order; a row without a key shows it empty (None)
        self.columns = list(dict.fromkeys(k for r in rows for k in r))
        self.rows = [{c: r.get(c) for c in self.columns} for r in rows]

    def select(self, columns: Optional[Sequence[str]] = None) -> "Table":
        """Only ``columns`` (a name or a list, in that order); None: all."""
        if columns is None:
            return self
        columns = self._known([columns] if isinstance(columns, str) else list(columns))
        return Table([{c: r[c] for c in columns} for r in self.rows])

    def _known(self, columns: list) -> list:
        bad = [c for c in columns if c not in self.columns]
        if bad:
            raise InputError(f"Table: unknown column(s) {bad}; columns are {self.columns}")
        return columns

    def pivot(self, value: str = "mean_px_error", index: str = "controller",
              columns: str = "omega") -> "Table":
        """One row per ``index`` value, one column per ``columns`` value,
        cells ``value`` (the paper's table layout; a repeated cell raises)."""
        self._known([value, index, columns])
        out: dict = {}
        heads: list = []
        for r in self.rows:
            row = out.setdefault(r[index], {index: r[index]})
            head = f"{value} @ {columns}={r[columns]}"
            if head in row:
                raise InputError(f"pivot: two rows for {index} = {r[index]!r}, {columns} = "
                                 f"{r[columns]!r}; use table(mean_over_seeds=True) or select first")
            row[head] = r[value]
            if head not in heads:
                heads.append(head)
        return Table([{index: k, **{h: row.get(h) for h in heads}} for k, row in out.items()])

    def markdown(self, digits: int = 4) -> str:
        """Aligned markdown, floats to ``digits`` significant digits, None empty."""
        cell = lambda v: "" if v is None else f"{v:.{digits}g}" if isinstance(v, float) else str(v)
        body = [[cell(r[c]) for c in self.columns] for r in self.rows]
        width = [max(len(c), *(len(b[j]) for b in body)) for j, c in enumerate(self.columns)]
        line = lambda cells: "| " + " | ".join(x.ljust(w) for x, w in zip(cells, width)) + " |"
        return "\n".join([line(self.columns), line(["-" * w for w in width])] + [line(b) for b in body])

    def to_csv(self, path: str) -> str:
        """Write the rows with :func:`jdvs.files.write_csv` (atomic, exact floats); returns path."""
        files.write_csv(path, self.rows)
        return path

    def to_pandas(self):
        """The rows as a ``pandas.DataFrame`` (None cells as NaN in number
        columns). pandas is not a dependency of jdvs: install it to use this."""
        try:
            import pandas as pd
        except ImportError:
            raise ImportError("Table.to_pandas: pandas is not installed; pip install pandas "
                              "(or use Table.rows / .to_csv)") from None
        return pd.DataFrame(self.rows, columns=self.columns)

    def __len__(self) -> int:
        """Number of rows."""
        return len(self.rows)

    def __str__(self) -> str:
        return self.markdown()

    __repr__ = __str__

    def _repr_markdown_(self) -> str:
        return self.markdown()

