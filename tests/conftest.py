"""Test session set-up: jdvs's XLA CPU flags (and LLVM optimisation off, see
below), and JAX's persistent compilation cache so that a second run of the
suite reuses the first one's programs.

The cache lives outside the checkout, in ``$JDVS_TEST_CACHE_DIR`` (default
``~/.cache/jdvs/tests``), in a folder named after the jax / jaxlib versions and
a hash of XLA_FLAGS, so that programs compiled under other flags or another
XLA are never mixed in. ``JDVS_TEST_CACHE=0`` turns it off (a cold run). The
summary reports the cache's hits and misses, summed over the xdist workers:
some jaxlib releases reject CPU entries on reload, and a hit count of zero on
a warm cache shows it.

Subprocesses that the tests start (``python -m jdvs.cli ...``, scripts) get
the same flags and cache through the environment.
"""

import hashlib
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402
import jaxlib  # noqa: E402

import jdvs  # noqa: E402

# The tests check numbers, not speed: LLVM's optimisations off (XLA's own passes
# still run) cut a program's compile time by ~40 % and its run time grows ~30 %;
# most of the suite's time is compilation. Set in XLA_FLAGS to override.
if "--xla_backend_optimization_level=" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_backend_optimization_level=0").strip()
# the user's cache (jdvs.cpu.compilation_cache) is never read by the tests, nor by the
# subprocesses they start: a cold run is cold, and the tests' own cache is the one below
os.environ["JDVS_COMPILATION_CACHE"] = "0"
jdvs.configure_cpu()

# JAX's own events: a request is a compilation that consults the cache, a hit
# one served from it, a write one compiled and stored (JAX calls it cache_misses)
_EVENTS = {"/jax/compilation_cache/compile_requests_use_cache": "requests",
           "/jax/compilation_cache/cache_hits": "hits",
           "/jax/compilation_cache/cache_misses": "writes"}
_COUNTS = {"requests": 0, "hits": 0, "writes": 0, "saved_s": 0.0}


def _cache_dir():
    if os.environ.get("JDVS_TEST_CACHE", "1").lower() in ("0", "off", "false", "no"):
        return None
    root = os.environ.get("JDVS_TEST_CACHE_DIR",
                          os.path.join(os.path.expanduser("~"), ".cache", "jdvs", "tests"))
    key = hashlib.sha256(os.environ.get("XLA_FLAGS", "").encode()).hexdigest()[:12]
    return os.path.join(root, f"jax-{jax.__version__}-jaxlib-{jaxlib.__version__}-flags-{key}")


CACHE_DIR = _cache_dir()
# the generated C kernels ([run] engine = "auto") too: beside the tests' XLA programs, or,
# with the cache off, in a folder of this run only (subprocesses inherit it)
os.environ["JDVS_KERNEL_CACHE_DIR"] = (os.path.join(CACHE_DIR, "kernels") if CACHE_DIR is not None
                                       else tempfile.mkdtemp(prefix="jdvs-test-kernels-"))
if CACHE_DIR is not None:
    os.makedirs(CACHE_DIR, exist_ok=True)
    # through the environment, so that subprocesses use it too (JAX reads JAX_* at import)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = CACHE_DIR
    # Every program, the ~3 600 eager operations of a few ms each included: a
    # `jdvs sweep` subprocess on a warm cache takes 11 s with them, 14 s with only the
    # programs of >= 0.1 s compile time, and writing them costs no measurable time cold
    # (the 32-member config of tests/data/distributed_sweep.toml).
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    jax.config.update("jax_compilation_cache_dir", CACHE_DIR)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def _count(event, **_):
    if event in _EVENTS:
        _COUNTS[_EVENTS[event]] += 1


# JAX's compile stages, in seconds per test file: where a cold or warm suite spends
# its time (the summary's last line; JDVS_TEST_PROFILE=path writes them per test as JSON,
# with each test's worker, wall-clock start and end, CPU seconds, and the programs of >= 0.2 s per
# stage by name)
_STAGES = {"/jax/core/compile/jaxpr_trace_duration": "trace",
           "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
           "/jax/core/compile/backend_compile_duration": "compile"}
_STAGE_S = {}      # test node id -> {stage: seconds}
_CURRENT = [None]  # the running test's node id
_CPU_AT_START = {}  # test node id -> _cpu_seconds() when it started


def _saved(event, duration, fun_name=None, **_):
    if event == "/jax/compilation_cache/compile_time_saved_sec":
        _COUNTS["saved_s"] += duration
    elif event in _STAGES and _CURRENT[0] is not None:
        per = _STAGE_S.setdefault(_CURRENT[0], {})
        per[_STAGES[event]] = per.get(_STAGES[event], 0.0) + duration
        if duration >= 0.2 and fun_name:  # the programs that take the time, by name
            programs = per.setdefault("programs", {}).setdefault(str(fun_name), {})
            programs[_STAGES[event]] = programs.get(_STAGES[event], 0.0) + duration


jax.monitoring.register_event_listener(_count)
jax.monitoring.register_event_duration_secs_listener(_saved)


# The groups are handed to the two workers in this order, the longest first (cold
# seconds on a 2-core machine, summed over a file's tests, in brackets), so that the
# workers finish together; the files not named follow in collection order. With
# --no-loadscope-reorder (pyproject.toml) xdist keeps this order; without it xdist
# sorts groups by their number of tests, and the few long multi-process, tuning and
# notebook tests came last (one worker idle for the final ~100 s).
SLOW_FIRST = ("test_distributed",  # 217: 2 groups (the tuning step alone is one)
              "test_sim",          # 196
              "test_dynamics",     # 136
              "test_tune",         # 110
              "test_notebooks",    # 93
              "test_optimal",      # 76
              "test_any_arm", "test_chaos_study", "test_realism",  # 57-65
              "test_reproduce", "test_api", "test_readme_commands", "test_readme",  # 38-49
              "test_law", "test_urdf", "test_animation", "test_smallmat", "test_image_jacobian")


def pytest_collection_modifyitems(items):
    """Every test without an xdist_group joins its file's group: with
    --dist loadgroup a file then runs on one worker (its module fixtures are
    built once), and files that share programs can name one group. The slow
    files go first (the tests keep their order within a file)."""
    import pytest

    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.module.__name__, len(SLOW_FIRST)))


def pytest_runtest_protocol(item):
    _CURRENT[0] = item.nodeid  # setup, call and teardown count to the test
    per = _STAGE_S.setdefault(item.nodeid, {})
    per["start"] = time.time()  # wall clock, to see how the workers' loads balance
    per["worker"] = os.environ.get("PYTEST_XDIST_WORKER", "main")
    _CPU_AT_START[item.nodeid] = _cpu_seconds()


def _cpu_seconds():
    """(this process's, its waited-for subprocesses') CPU seconds so far."""
    t = os.times()
    return t.user + t.system, t.children_user + t.children_system


def pytest_runtest_logfinish(nodeid):
    per = _STAGE_S.setdefault(nodeid, {})
    per["end"] = time.time()
    # CPU seconds the test used, its subprocesses apart
    (cpu0, children0), (cpu, children) = _CPU_AT_START.pop(nodeid, _cpu_seconds()), _cpu_seconds()
    per["cpu"], per["children_cpu"] = cpu - cpu0, children - children0


def pytest_sessionfinish(session):
    workeroutput = getattr(session.config, "workeroutput", None)
    if workeroutput is not None:  # an xdist worker: hand the counts to the controller
        workeroutput["jax_cache"] = dict(_COUNTS)
        workeroutput["jax_stages"] = _STAGE_S


def pytest_testnodedown(node, error):
    out = getattr(node, "workeroutput", {})
    for k in _COUNTS:
        _COUNTS[k] += out.get("jax_cache", {}).get(k, 0)
    _STAGE_S.update(out.get("jax_stages", {}))


def pytest_terminal_summary(terminalreporter):
    where = CACHE_DIR or "off (JDVS_TEST_CACHE=0)"
    c = _COUNTS
    terminalreporter.write_line(
        f"JAX persistent compilation cache: {c['hits']} hits of {c['requests']} compilations "
        f"({c['saved_s']:.0f} s of compile time saved), {c['writes']} written; test processes "
        f"only, not their subprocesses; {where}")
    total = {k: sum(per.get(k, 0.0) for per in _STAGE_S.values()) for k in _STAGES.values()}
    by_file = {}
    for node, per in _STAGE_S.items():
        by_file[node.split("::")[0]] = (by_file.get(node.split("::")[0], 0.0)
                                        + sum(per.get(k, 0.0) for k in _STAGES.values()))
    top = sorted(by_file.items(), key=lambda kv: -kv[1])[:5]
    terminalreporter.write_line(
        "JAX compile stages (test processes): " + ", ".join(f"{k} {v:.0f} s" for k, v in total.items())
        + "; most in " + ", ".join(f"{os.path.basename(f)} {v:.0f} s" for f, v in top))
    if os.environ.get("JDVS_TEST_PROFILE"):
        from jdvs.files import write_json

        write_json(os.environ["JDVS_TEST_PROFILE"], _STAGE_S)
