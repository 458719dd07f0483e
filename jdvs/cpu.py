"""XLA's CPU settings for jdvs's programs, applied on request, never on import.

``configure_cpu()`` is what the ``jdvs`` command runs first; call it at the
top of a notebook or script (before JAX runs anything) to get the same
compiled programs and timings. It adds two flags to ``XLA_FLAGS``, each
unless the variable already sets it:

* ``--xla_cpu_multi_thread_eigen=false``: jdvs's matrix products are 3x3 to
  6x6, batched; handing each to Eigen's thread pool costs more than it
  computes (1.7-1.9x slower at batch 1024 on 2 cores, benchmarks/HISTORY.md).
  Parallelism comes from sharding the batch over host devices instead
  (``devices``, :mod:`jdvs.runner`).
* ``--xla_cpu_use_fusion_emitters=false``: XLA's elemental fusion emitters.
  jdvs's programs are many small kernels (~1 100 in a reverse-mode gradient),
  which the MLIR-based emitters compile and run slower (benchmarks/HISTORY.md,
  "Fourth pass"). Results agree to rounding (1e-14 relative).

XLA reads ``XLA_FLAGS`` when JAX's CPU backend starts, so they have no effect
in a process that has already run JAX; ``configure_cpu`` then says so.

It also switches on JAX's persistent compilation cache (:func:`compilation_cache`),
so that a new process (a notebook kernel, a CLI call) loads the programs an
earlier one compiled instead of compiling them again: a folder under the
user's cache directory, ``$XDG_CACHE_HOME/jdvs/xla/jaxlib-<version>-<flags>``
(default ``~/.cache``), one per jaxlib version and ``XLA_FLAGS`` value, or
``$JDVS_COMPILATION_CACHE_DIR``. ``JDVS_COMPILATION_CACHE=0`` switches it off;
a cache directory already given to JAX (``JAX_COMPILATION_CACHE_DIR`` or
``jax_compilation_cache_dir``) is kept. Every program is stored, the eager
operations of a batch's build included (JAX's
``jax_persistent_cache_min_compile_time_secs`` set to 0 unless
``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`` is set).

A program with two or more LAPACK calls (``lapack_*`` custom calls: eigh,
Cholesky, LU, QR, SVD) can deadlock in jaxlib's CPU runtime under XLA's
concurrency-optimised scheduler (two batched LAPACK calls in one program
hung); with the scheduler off they did not, at some cost in compile time, so
it is not switched off everywhere. :func:`guarded_jit` (every batched program of
:mod:`jdvs.runner`) switches it off for exactly those programs; the shipped
configs' programs have none or one.
"""

from __future__ import annotations

import hashlib
import os
import re
import warnings
from typing import Callable, Optional

from jdvs.errors import InputError

def user_cache_dir(*parts: str) -> str:
    """A folder of jdvs's under the user's cache directory: $XDG_CACHE_HOME/jdvs/<parts>
    (default ``~/.cache``): compiled XLA programs, the C++ reference, generated kernels."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jdvs", *parts)


XLA_CPU_FLAGS = (("xla_cpu_multi_thread_eigen", "false"), ("xla_cpu_use_fusion_emitters", "false"))


def backend_started() -> bool:
    """Whether JAX's backends have started (XLA_FLAGS and the device count are then fixed)."""
    from jax._src import xla_bridge

    return xla_bridge.backends_are_initialized()


def usable_cores() -> int:
    """Cores this process may run on (affinity and cgroup-pinned sets respected)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def xla_flags_with_defaults(flags: str) -> str:
    """``flags`` (an XLA_FLAGS value) with each of :data:`XLA_CPU_FLAGS` added unless it is set."""
    for name, value in XLA_CPU_FLAGS:
        if f"--{name}=" not in flags:
            flags = f"{flags} --{name}={value}".strip()
    return flags


def compilation_cache_dir() -> Optional[str]:
    """The persistent cache folder :func:`configure_cpu` uses (module docstring), or None when off."""
    if os.environ.get("JDVS_COMPILATION_CACHE", "1").strip().lower() in ("0", "off", "false", "no"):
        return None
    if os.environ.get("JDVS_COMPILATION_CACHE_DIR"):
        return os.environ["JDVS_COMPILATION_CACHE_DIR"]
    import jaxlib

    flags = hashlib.sha256(os.environ.get("XLA_FLAGS", "").encode()).hexdigest()[:12]
    return user_cache_dir("xla", f"jaxlib-{jaxlib.__version__}-{flags}")


def compilation_cache() -> Optional[str]:
    """Point JAX's persistent compilation cache at :func:`compilation_cache_dir`
    (unless JAX was already given a folder, which is kept); the folder in use or None."""
    import jax

    given = jax.config.jax_compilation_cache_dir or os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if given:
        return given
    where = compilation_cache_dir()
    if where is None:
        return None
    try:
        os.makedirs(where, exist_ok=True)
    except OSError as err:  # a read-only home: compile as before, and say why
        warnings.warn(f"jdvs: compilation cache off, cannot create {where}: {err}", stacklevel=2)
        return None
    jax.config.update("jax_compilation_cache_dir", where)
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        # every program, not only those of >= 1 s (JAX's default): building a batch
        # runs ~280 eager operations, whose compiles were most of a warm new process's
        # XLA time (7.2 s of 7.2; all cached: 1.6 s, configs/paper.toml at batch 64)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return where


def configure_cpu(devices: Optional[int] = None) -> bool:
    """Set jdvs's XLA CPU flags and the persistent compilation cache (module
    docstring) and, if ``devices`` is given, that many host devices
    (``jax_num_cpu_devices``; 0: one per usable core).

    Returns True when the settings will take effect, False (with a warning)
    when JAX's backend had already started in this process.
    """
    import jax

    if backend_started():
        warnings.warn("jdvs.configure_cpu: JAX has already started in this process, so the XLA "
                      "CPU flags and device count stay as they are; call it before running JAX",
                      stacklevel=2)
        return False
    os.environ["XLA_FLAGS"] = xla_flags_with_defaults(os.environ.get("XLA_FLAGS", ""))
    compilation_cache()  # after XLA_FLAGS: the folder is keyed on them
    if devices is not None:
        if devices < 0:
            raise InputError(f"devices = {devices}: must be >= 1 (or 0: one per core)")
        jax.config.update("jax_num_cpu_devices", devices or usable_cores())
    return True


SCHEDULER_FLAG = "xla_cpu_enable_concurrency_optimized_scheduler"
_LAPACK_CALL = re.compile(r"custom_call\s*@lapack_\w+|custom_call_target\s*=\s*\"lapack_\w+")


def lapack_calls(program_text: str) -> int:
    """The LAPACK custom calls in a lowered program's text (StableHLO or HLO)."""
    return len(_LAPACK_CALL.findall(program_text))


def needs_scheduler_off(lowered) -> bool:
    """Whether a lowered program compiles with the concurrency-optimised
    scheduler off: on CPU, with more than one LAPACK call (module docstring)."""
    import jax

    return jax.default_backend() == "cpu" and lapack_calls(lowered.as_text()) > 1


def _signature(args) -> tuple:
    """What a compiled program is specific to: the pytree, each leaf's shape,
    dtype, weak type and placement."""
    import jax
    import numpy as np

    leaves, tree = jax.tree.flatten(args)
    return tree, tuple((np.shape(x), str(getattr(x, "dtype", type(x))),
                        bool(getattr(x, "weak_type", False)), getattr(x, "sharding", None))
                       for x in leaves)


def guarded_jit(fn, key: Optional[str] = None, on_load: Optional[Callable[[], None]] = None):
    """``jax.jit(fn)``, except that on CPU a program with more than one LAPACK
    call is compiled with the concurrency-optimised scheduler off (module
    docstring). Decided once per argument signature, from the lowered program
    (jit's trace is shared: ``fn`` is traced once). ``.lower`` is jit's;
    ``.guarded`` lists the signatures compiled with the scheduler off.

    With ``key`` (a string that names everything static that ``fn`` closes
    over) and the persistent compilation cache on, the program is exported
    (``jax.export``) into the cache folder the first time, per key, argument
    signature, code version, jax and XLA flags, and a later process loads it
    instead of tracing and lowering ``fn`` again (:func:`exported_program`);
    ``on_load`` is then called, once per program loaded without a trace."""
    import jax

    plain = jax.jit(fn)
    programs = {}

    def call(*args):
        sig = _signature(args)
        run = programs.get(sig)
        if run is None:
            path = None if key is None else exported_path(key, sig)
            run = None
            if path is not None:
                try:
                    run, guarded, traced = exported_program(fn, path, args)
                except InputError:  # the caller's own mistake, raised while tracing fn
                    raise
                except (OSError, NotImplementedError, ValueError) as err:
                    # a folder it cannot write, or a program jax.export cannot serialise
                    # (a user's law with a callback): the plain path runs it instead
                    warnings.warn(f"jdvs: program not exported ({type(err).__name__}: {err}); "
                                  "compiling it in this process only", stacklevel=2)
                else:
                    if not traced and on_load is not None:
                        on_load()
            if run is None:
                lowered = plain.lower(*args)
                guarded = needs_scheduler_off(lowered)
                run = lowered.compile({SCHEDULER_FLAG: False}) if guarded else plain
            if guarded:
                call.guarded.append(sig)
            programs[sig] = run
        return run(*args)

    call.lower = plain.lower
    call.guarded = []
    return call


def exported_path(key: str, signature: tuple) -> Optional[str]:
    """Where the exported program of ``key`` at ``signature`` (:func:`_signature`)
    is kept: ``<compilation cache folder>/exported/<hash>.pkl``, the hash over
    the key, the signature, jdvs's code version, jax's and jaxlib's versions,
    ``XLA_FLAGS`` and the devices; None when the cache is off, with several
    processes, or with ``JDVS_EXPORTED_PROGRAMS=0``."""
    import jax
    import jaxlib

    from jdvs.provenance import code_version

    where = jax.config.jax_compilation_cache_dir
    off = os.environ.get("JDVS_EXPORTED_PROGRAMS", "1").strip().lower() in ("0", "off", "false", "no")
    if not where or off or jax.process_count() > 1:
        return None
    what = repr((key, signature, code_version(), jax.__version__, jaxlib.__version__,
                 os.environ.get("XLA_FLAGS", ""), jax.default_backend(), jax.device_count()))
    return os.path.join(where, "exported", hashlib.sha256(what.encode()).hexdigest()[:32] + ".pkl")


def exported_program(fn, path: str, args) -> tuple:
    """(a callable of ``args``' structure running ``fn``'s program, whether it
    was compiled with the scheduler off, whether ``fn`` was traced), from the
    exported program at ``path``, exported there first if there is none (or
    it does not load).

    The program runs as the exported module in every process, the exporting
    one included, so that its results never depend on whether the file was
    there (they equal plain jit's bitwise: tests/test_compilation_cache.py);
    its executable then comes from the persistent compilation cache. A loaded
    program is neither traced nor lowered from Python: ``fn``'s side effects at
    trace time do not happen (jdvs.runner counts the program through
    ``guarded_jit``'s ``on_load``)."""
    import pickle

    import jax

    leaves, in_tree = jax.tree.flatten(args)
    exp = out_tree = None
    traced = False
    if os.path.exists(path):
        try:
            with open(path, "rb") as fh:
                blob, out_tree = pickle.load(fh)
            exp = jax.export.deserialize(bytearray(blob))
        except Exception:  # an unreadable or stale file: export again
            exp = None
    if exp is None:
        box = {}

        def flat(*xs):
            out, box["tree"] = jax.tree.flatten(fn(*jax.tree.unflatten(in_tree, xs)))
            return out

        exp = jax.export.export(jax.jit(flat))(*leaves)
        out_tree, traced = box["tree"], True
        os.makedirs(os.path.dirname(path), exist_ok=True)
        tmp = f"{path}.tmp-{os.getpid()}"
        with open(tmp, "wb") as fh:
            pickle.dump((exp.serialize(), out_tree), fh)
        os.replace(tmp, path)  # another process sees the whole file or none
    lowered = jax.jit(exp.call).lower(*leaves)
    guarded = needs_scheduler_off(lowered)
    compiled = lowered.compile({SCHEDULER_FLAG: False} if guarded else None)
    return (lambda *a: jax.tree.unflatten(out_tree, compiled(*jax.tree.leaves(a)))), guarded, traced
