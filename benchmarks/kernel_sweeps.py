"""Shipped sweep configs through the generated kernel against the XLA program.

    python benchmarks/kernel_sweeps.py [--configs paper puma560 panda urdf_example]
                                       [--out results/bench/kernel_sweeps.json]

Each config's whole sweep (``runner.run_config``: its members, chunks and
metrics) runs twice in this process, ``[run] engine = "xla"`` and then
``"kernel"``, both cold (the XLA program compiled, the kernel built in an
empty cache folder). Per config: the wall time of each (build or compile
included), of its first chunk (the compile or build and one chunk's run),
whether the statuses are equal, and for the members ok in both
the largest relative difference of each metric and how many members differ
by more than 1e-9. It is the measurement behind ``[run] engine``'s choice:
where the kernel and the XLA program part, and by how much. A third run, the
XLA program with the camera's focal length ``fu`` moved by 1e-15 relative (a
few units in the last place), measures what rounding alone does to each
config (``rounding``, in the same form): where the kernel parts from the XLA
program by no more than that, the difference is the loop's sensitivity, not
the kernel's.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from unittest import mock

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jdvs  # noqa: E402

os.environ["JDVS_COMPILATION_CACHE"] = "0"  # both engines cold: no XLA program from an earlier run
jdvs.configure_cpu()

from jdvs import config as cfgmod  # noqa: E402
from jdvs import metrics as met  # noqa: E402
from jdvs import runner  # noqa: E402
from jdvs.files import write_json  # noqa: E402

CONFIGS = ("paper", "paper_no_dfc", "paper_geared", "paper_horizontal", "puma560", "panda",
           "urdf_example")
FIELDS = ("mean_px_error", "rms_px_error", "max_px_error", "rms_torque", "peak_torque",
          "periodicity_residual")


def _differences(m_a, m_b) -> tuple:
    """(statuses equal, members ok in both, {field: max_rel, members_over_1e_9})."""
    s_a, s_b = np.asarray(m_a.status), np.asarray(m_b.status)
    ok = (s_b == met.STATUSES.index("ok")) & (s_a == s_b)
    fields = {}
    for field in FIELDS:
        a, b = (np.asarray(getattr(m, field), float)[ok] for m in (m_a, m_b))
        a, b = a.reshape(len(a), -1), b.reshape(len(b), -1)
        with np.errstate(invalid="ignore"):
            d = np.abs(a - b) / np.maximum(np.abs(b), 1e-300)
        # a metric that is NaN on both sides (no periodicity residual in a short run) agrees;
        # NaN on one side only is a difference without bound
        d = np.where(np.isnan(a) & np.isnan(b), 0.0, np.where(np.isnan(a) | np.isnan(b), np.inf, d))
        d = np.where(a == b, 0.0, d)  # equal infinities
        rel = np.max(d, axis=1) if a.size else np.zeros(0)
        fields[field] = dict(max_rel=float(np.max(rel, initial=0.0)),
                             members_over_1e_9=int(np.sum(rel > 1e-9)))
    return bool(np.array_equal(s_a, s_b)), int(np.sum(ok)), fields


def compare(name: str) -> dict:
    """The config's sweep by both engines, and by the XLA program with a
    rounding-sized change: wall times, statuses, metric differences."""
    c = cfgmod.load(cfgmod.locate(name))
    nudged = cfgmod.replace(c, "camera", fu=c.camera.fu * (1.0 + 1e-15))
    runs = {}
    for label, cfg, engine in (("xla", c, "xla"), ("kernel", c, "kernel"), ("rounding", nudged, "xla")):
        with tempfile.TemporaryDirectory() as tmp, mock.patch.dict(
                os.environ, XDG_CACHE_HOME=tmp, JDVS_KERNEL_CACHE_DIR=os.path.join(tmp, "kernels")):
            t0 = time.perf_counter()
            res = runner.run_config(cfgmod.replace(cfg, "run", engine=engine), keep_trace=False)
            runs[label] = (time.perf_counter() - t0, res.metrics, res.compile_s)
    (t_x, m_x, c_x), (t_k, m_k, c_k), (_, m_r, _) = runs["xla"], runs["kernel"], runs["rounding"]
    equal, ok, fields = _differences(m_k, m_x)
    r_equal, r_ok, r_fields = _differences(m_r, m_x)
    return dict(config=name, members=int(np.asarray(m_x.status).size), ok_members=ok,
                statuses_equal=equal, xla_wall_s=t_x, kernel_wall_s=t_k,
                xla_first_chunk_s=c_x, kernel_first_chunk_s=c_k,
                xla_over_kernel_wall=t_x / t_k, metrics=fields,
                rounding=dict(statuses_equal=r_equal, ok_members=r_ok, metrics=r_fields))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS))
    parser.add_argument("--out", default="results/bench/kernel_sweeps.json")
    args = parser.parse_args(argv)
    rows = []
    for name in args.configs:
        rows.append(compare(name))
        r = rows[-1]
        worst = max(r["metrics"].values(), key=lambda f: f["max_rel"])
        print(f"{name}: xla {r['xla_wall_s']:.1f} s, kernel {r['kernel_wall_s']:.1f} s; statuses "
              f"equal {r['statuses_equal']}; largest metric difference {worst['max_rel']:.1e}",
              flush=True)
    write_json(args.out, dict(rows=rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
