"""What the DFC ring buffer costs reverse mode: the paper loop's gradient with
the buffer that a short rollout carries and with one that spans the whole delay.

``jdvs bench``'s gradient (configs/paper.toml, 500 steps) differentiates
rollouts that push 100 DFC samples: ``sim.dfc_buffer_rows`` gives their
buffer 100 rows. A rollout longer than its longest delay (one path period at
0.5 rad/s, 12.6 s) carries all 2516. This script times, at ``--batch``
members and ``--steps`` steps, the forward pass and the reverse-mode gradient
of the mean pixel error over (K_P, K_D) with nested checkpointing
(``bench.gradient_programs``, as ``jdvs tune`` and ``jdvs bench`` use with
DFC), once with the buffer jdvs builds and once with the whole-delay buffer (``sim.dfc_buffer_rows`` replaced
by ``dfc.capacity_for`` here: the same reads, as tests/test_sim.py checks),
and counts the copies of the buffer's cotangent that XLA puts into the
compiled reverse program (``copy`` instructions of the buffer's shape).

Writes results/bench/dfc_reverse.json (atomically) and prints it. Usage:
    python benchmarks/dfc_reverse.py [--batch 128] [--steps 500] [--reps 3] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time

from jdvs.cpu import configure_cpu

configure_cpu()

import jax.numpy as jnp  # noqa: E402

from jdvs import bench, dfc, sim  # noqa: E402
from jdvs.files import write_json  # noqa: E402


def whole_delay_rows(settings) -> int:
    """The buffer of a run that spans its longest delay (no trim to the pushes)."""
    return max(dfc.capacity_for(settings.dfc_max_delay, settings.dfc_every * settings.dt), 2)


def row(batch: int, steps: int, reps: int, whole_delay: bool) -> dict:
    trimmed = sim.dfc_buffer_rows
    if whole_delay:
        sim.dfc_buffer_rows = whole_delay_rows
    try:
        st, fwd, rev, _ = bench.gradient_programs("configs/paper.toml", batch, steps)
        rows = sim.dfc_buffer_rows(st)
        g0 = jnp.ones(2)
        t0 = time.perf_counter()
        compiled = rev.lower(g0).compile()
        compile_s = time.perf_counter() - t0
        forward_s = bench._timed(lambda: fwd(g0), reps)[1]
        reverse_s = bench._timed(lambda: compiled(g0), reps)[1]
    finally:
        sim.dfc_buffer_rows = trimmed
    # the buffer's shape: (members, rows, 2 n) for q and qd
    copies = len(re.findall(rf"f64\[{batch},{rows},\d+\]\{{[^}}]*\}} copy\(", compiled.as_text()))
    return dict(buffer="whole delay" if whole_delay else "as built", buffer_rows=rows,
                forward_s=forward_s, reverse_s=reverse_s, reverse_over_forward=reverse_s / forward_s,
                reverse_compile_s=compile_s, buffer_copies_in_program=copies)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--out", default="results/bench/dfc_reverse.json")
    a = ap.parse_args()
    rows = [row(a.batch, a.steps, a.reps, whole) for whole in (False, True)]
    out = dict(config="configs/paper.toml", batch=a.batch, steps=a.steps, checkpoint="nested(3)",
               rows=rows, whole_over_built_reverse_s=rows[1]["reverse_s"] / rows[0]["reverse_s"])
    write_json(a.out, out)
    json.dump(out, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
