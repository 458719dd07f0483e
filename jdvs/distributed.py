"""Several processes (``--distributed``): JAX's multi-controller runtime,
started from the environment, and the few collective steps a sweep needs.

Every process runs the same program (SPMD): the members of a chunk are split
over the devices of all processes (a global mesh, :func:`jdvs.runner.over_members`),
each process builds and places only its own rows of every chunk, and the
results come back to every process (:func:`gather`); process 0 alone writes
files (:func:`is_writer`). jdvs adds no scheduler: a SLURM or Open MPI
allocation is read by ``jax.distributed.initialize`` itself, and elsewhere
the processes name their coordinator (``../shared/reference/interfaces.md``)::

    JDVS_COORDINATOR=host:port JDVS_NUM_PROCESSES=N JDVS_PROCESS_ID=i jdvs sweep --distributed ...

On CPU the processes talk through Gloo (``jax_cpu_collectives_implementation``).
"""

from __future__ import annotations

import json
import os
import sys
import threading
from typing import NamedTuple

import numpy as np

from jdvs.errors import InputError

ENV = ("JDVS_COORDINATOR", "JDVS_NUM_PROCESSES", "JDVS_PROCESS_ID")
# environment variables by which jax.distributed recognises a cluster allocation on its own
CLUSTER_ENV = {"SLURM_JOB_ID": "SLURM", "OMPI_COMM_WORLD_SIZE": "Open MPI"}
CONNECT_TIMEOUT_S = 60.0  # s, how long a process waits for all processes to join

# False in processes 1 .. N-1 once initialize() has run: jdvs.files then writes nothing (is_writer)
_writes_files = True


class Peers(NamedTuple):
    """Where this process stands: its index, the process count and the coordinator (host:port)."""

    process_id: int
    num_processes: int
    coordinator: str


def peers_from_env(env=None) -> Peers | None:
    """The JDVS_* variables as :class:`Peers`, or None when none is set; a
    partial or malformed set is an error naming the variable."""
    env = os.environ if env is None else env
    given = {k: env.get(k) for k in ENV}
    if not any(given.values()):
        return None
    missing = [k for k, v in given.items() if not v]
    if missing:
        raise InputError(f"--distributed: {', '.join(missing)} not set; set all of {', '.join(ENV)} "
                         "(or none, inside a SLURM or Open MPI allocation)")
    try:
        n, i = int(given["JDVS_NUM_PROCESSES"]), int(given["JDVS_PROCESS_ID"])
    except ValueError:
        raise InputError("--distributed: JDVS_NUM_PROCESSES and JDVS_PROCESS_ID must be integers, "
                         f"got {given['JDVS_NUM_PROCESSES']!r} and {given['JDVS_PROCESS_ID']!r}") from None
    if n < 1 or not 0 <= i < n:
        raise InputError(f"--distributed: JDVS_PROCESS_ID = {i} must be in 0 .. "
                         f"JDVS_NUM_PROCESSES - 1 = {n - 1}")
    host, _, port = given["JDVS_COORDINATOR"].rpartition(":")
    if not host or not port.isdigit():
        raise InputError(f"--distributed: JDVS_COORDINATOR = {given['JDVS_COORDINATOR']!r}: "
                         "expected host:port, e.g. 10.0.0.1:12355")
    return Peers(i, n, given["JDVS_COORDINATOR"])


def initialize(timeout_s: float | None = None) -> None:
    """Start ``jax.distributed`` (before JAX runs anything) from the JDVS_*
    variables, else from a SLURM or Open MPI allocation.

    A process that has not joined all the others within ``timeout_s`` ends
    with one line on stderr and exit code 2 (JAX would otherwise abort with
    a stack trace after its own, longer, timeout). Default: ``$JDVS_CONNECT_TIMEOUT_S``,
    else :data:`CONNECT_TIMEOUT_S`.
    """
    import jax

    if timeout_s is None:
        timeout_s = float(os.environ.get("JDVS_CONNECT_TIMEOUT_S", CONNECT_TIMEOUT_S))

    peers = peers_from_env()
    if peers is None and not any(k in os.environ for k in CLUSTER_ENV):
        raise InputError(f"--distributed: no cluster found; set {', '.join(ENV)} (see jdvs sweep "
                         "--help), or run inside a SLURM or Open MPI allocation")
    where = peers.coordinator if peers else next(v for k, v in CLUSTER_ENV.items() if k in os.environ)
    # Gloo: collectives across CPU processes (the gather below); GPUs use NCCL on their own
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    joined = threading.Event()

    def watchdog():
        if not joined.wait(timeout_s):
            print(f"jdvs: error: --distributed: the processes did not all join the coordinator at "
                  f"{where} within {timeout_s:g} s; start every process (process 0 runs the "
                  "coordinator) and check JDVS_COORDINATOR", file=sys.stderr, flush=True)
            os._exit(2)

    threading.Thread(target=watchdog, daemon=True).start()
    kwargs = {} if peers is None else dict(coordinator_address=peers.coordinator,
                                           num_processes=peers.num_processes,
                                           process_id=peers.process_id)
    # JAX's own timeout later than the watchdog's, so that the one-line error comes first
    jax.distributed.initialize(**kwargs, initialization_timeout=int(timeout_s) + 30)
    joined.set()
    global _writes_files
    _writes_files = jax.process_index() == 0


def process_index() -> int:
    import jax

    return jax.process_index()


def process_count() -> int:
    import jax

    return jax.process_count()


def is_writer() -> bool:
    """Whether this process writes result files and prints: True unless
    :func:`initialize` made it one of processes 1 .. N-1 (which compute the
    same results)."""
    return _writes_files


def process_rows(rows: int) -> slice:
    """This process's rows of a member axis of ``rows`` (a multiple of the
    process count): contiguous blocks in process order, which is how the
    global mesh lays out its devices."""
    p, n = process_index(), process_count()
    if rows % n:
        raise InputError(f"process_rows: {rows} rows do not split over {n} processes")
    share = rows // n
    return slice(p * share, (p + 1) * share)


def gather(tree):
    """A pytree of global arrays (members sharded over the processes) as numpy
    on every process; a single process's arrays are copied to the host."""
    import jax

    if process_count() == 1:
        return jax.tree.map(np.asarray, tree)
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))


def broadcast(x) -> np.ndarray:
    """Process 0's value of the array ``x`` on every process."""
    if process_count() == 1:
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.broadcast_one_to_all(np.asarray(x)))


def broadcast_json(read):
    """``read()`` (a JSON value, e.g. a parsed resume file) called on process 0
    only and handed to every process, so that all of them go on from the same
    record. An InputError there is raised on every process (none waits forever)."""
    if process_count() == 1:
        return read()
    data = b""
    if process_index() == 0:
        try:
            data = json.dumps({"value": read()}).encode()
        except InputError as exc:
            data = json.dumps({"error": str(exc)}).encode()
    size = int(broadcast(np.int64(len(data))))
    buf = np.frombuffer(data, np.uint8) if process_index() == 0 else np.zeros(size, np.uint8)
    got = json.loads(bytes(broadcast(buf)).decode())
    if "error" in got:
        raise InputError(got["error"])
    return got["value"]
