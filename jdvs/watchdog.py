"""A stall report for long jobs: a program that neither finishes nor fails
(a deadlocked XLA CPU runtime, a hung collective between processes) is named
on stderr, with every thread's Python stack, instead of hanging in silence.

The job goes on waiting - a slow step is not a failed one - but the user
learns which step it is and what to do: kill it and resume (sweeps and tune
jobs keep what they finished). ``JDVS_STALL_S`` sets the wait before the
report (default :data:`DEFAULT_STALL_S`; 0 turns it off).
"""

from __future__ import annotations

import contextlib
import faulthandler
import os
import sys
import threading
import time
from typing import Iterator, Optional

from jdvs.errors import InputError

DEFAULT_STALL_S = 3600.0  # an hour: far beyond any one chunk or compile jdvs has measured


def stall_seconds() -> float:
    """The wait before a stall report: ``JDVS_STALL_S`` or the default; 0: never."""
    text = os.environ.get("JDVS_STALL_S", "")
    if not text:
        return DEFAULT_STALL_S
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not value >= 0.0 or value == float("inf"):
        raise InputError(f"JDVS_STALL_S = {text!r}: give seconds >= 0 (0: no stall report)")
    return value


@contextlib.contextmanager
def stall_report(what: str, after_s: Optional[float] = None, stream=None) -> Iterator[None]:
    """Report on ``stream`` (stderr) if the block is still running ``after_s``
    seconds after it started (default :func:`stall_seconds`), then every
    ``after_s`` again, until it ends."""
    after_s = stall_seconds() if after_s is None else after_s
    if after_s <= 0:
        yield
        return
    out = stream or sys.stderr
    done, t0 = threading.Event(), time.perf_counter()

    def watch():
        while not done.wait(after_s):
            print(f"jdvs: {what} has run {time.perf_counter() - t0:.0f} s without finishing. If it "
                  "never does (e.g. a deadlocked XLA program), kill the job and rerun it with "
                  "--resume: finished parts are kept. JDVS_STALL_S sets this wait. Stacks:",
                  file=out, flush=True)
            try:
                faulthandler.dump_traceback(file=out, all_threads=True)
            except (AttributeError, ValueError, OSError):  # a stream without a file descriptor
                pass

    thread = threading.Thread(target=watch, name="jdvs-stall-report", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()
