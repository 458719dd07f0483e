"""The persistent compilation cache that jdvs.configure_cpu switches on:
a new process loads what an earlier one compiled, one folder per jaxlib and
XLA_FLAGS, off with JDVS_COMPILATION_CACHE=0; and the exported programs kept
in it, which a new process loads instead of tracing."""

import json
import os
import subprocess
import sys

from jdvs import cpu

_CHILD = """
import json, jax, jdvs
hits = []
jax.monitoring.register_event_listener(
    lambda e, **k: hits.append(e) if e == "/jax/compilation_cache/cache_hits" else None)
jdvs.configure_cpu()
jax.jit(lambda x: (x * 2.0 + 1.0).sum())(jax.numpy.ones(3)).block_until_ready()
print(json.dumps(dict(dir=jax.config.jax_compilation_cache_dir, hits=len(hits))))
"""


def _child(env):
    out = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_second_process_loads_the_first_ones_program(tmp_path):
    env = {k: v for k, v in os.environ.items()
           if k not in ("JDVS_COMPILATION_CACHE", "JAX_COMPILATION_CACHE_DIR", "XLA_FLAGS",
                        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")}
    env.update(XDG_CACHE_HOME=str(tmp_path))
    first, second = _child(env), _child(env)
    assert first["dir"].startswith(os.path.join(str(tmp_path), "jdvs", "xla", "jaxlib-"))
    assert os.listdir(first["dir"])  # the program was written
    # the jit and the eager ones(3), though each compiles in milliseconds (JAX's own
    # default stores only programs of >= 1 s)
    assert first["hits"] == 0 and second["hits"] >= 2
    off = _child(dict(env, JDVS_COMPILATION_CACHE="0"))
    assert off["dir"] in (None, "") and off["hits"] == 0


_SWEEP_CHILD = """
import hashlib, json, os, sys
import numpy as np
import jax, jdvs
jdvs.configure_cpu(int(sys.argv[1]))
from jdvs import config as cfgmod, runner
traced = []
rollout = runner.sim.rollout
runner.sim.rollout = lambda *a, **k: traced.append(1) or rollout(*a, **k)
c = cfgmod.replace(cfgmod.load(os.path.join({root!r}, "configs/paper_no_dfc.toml")), "run",
                   duration=0.3, integrator="semi_implicit_euler", controllers=["M^-2", "DM^-2"],
                   omegas=[1.0, 2.0], trajectories=["circle"], seeds=1, periods_for_residual=1,
                   engine="xla")  # the XLA program is what is exported (the kernel has its own cache)
r = runner.run_config(c, devices=int(sys.argv[1]))
h = hashlib.sha256()
for x in jax.tree.leaves((r.trace, r.metrics)):
    h.update(np.ascontiguousarray(np.asarray(x)).tobytes())
folder = os.path.join(jax.config.jax_compilation_cache_dir or "", "exported")
print(json.dumps(dict(compilations=r.compilations, traced=len(traced), digest=h.hexdigest(),
                      exported=len(os.listdir(folder)) if os.path.isdir(folder) else 0)))
"""


def test_a_second_process_loads_the_exported_sweep_program_with_the_same_bits(tmp_path, devices=2):
    """The sweep's program is exported into the cache folder by the first
    process and loaded by the second, which does not trace the rollout (and
    still counts one program built, as the first); both give the traces and
    metrics of plain jit (the export off) bit for bit.
    Sharded over two devices (shard_map inside the exported program); the
    one-device path is the one every other test of the suite runs through."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    code = _SWEEP_CHILD.replace("{root!r}", repr(root))
    env = {k: v for k, v in os.environ.items()
           if k not in ("JDVS_COMPILATION_CACHE", "JAX_COMPILATION_CACHE_DIR", "XLA_FLAGS",
                        "JDVS_EXPORTED_PROGRAMS")}
    env.update(JDVS_COMPILATION_CACHE_DIR=str(tmp_path / "cache"))

    def child(**extra):
        out = subprocess.run([sys.executable, "-c", code, str(devices)], env=dict(env, **extra),
                             capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, out.stderr[-3000:]
        return json.loads(out.stdout.strip().splitlines()[-1])

    first, second = child(), child()
    plain = child(JDVS_EXPORTED_PROGRAMS="0")
    assert first["traced"] == 1 and first["exported"] == 1
    assert second["traced"] == 0 and second["exported"] == 1
    assert plain["traced"] == 1
    assert first["compilations"] == second["compilations"] == plain["compilations"] == 1
    assert first["digest"] == second["digest"] == plain["digest"]


def test_the_folder_is_keyed_on_the_flags_and_can_be_named(monkeypatch, tmp_path):
    monkeypatch.delenv("JDVS_COMPILATION_CACHE", raising=False)
    monkeypatch.delenv("JDVS_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")
    a = cpu.compilation_cache_dir()
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")
    assert cpu.compilation_cache_dir() != a
    monkeypatch.setenv("JDVS_COMPILATION_CACHE_DIR", str(tmp_path / "mine"))
    assert cpu.compilation_cache_dir() == str(tmp_path / "mine")
    monkeypatch.setenv("JDVS_COMPILATION_CACHE", "off")
    assert cpu.compilation_cache_dir() is None


def test_programs_with_two_lapack_calls_compile_with_the_scheduler_off():
    """The jaxlib CPU deadlock guard: a program with an eigh and a Cholesky
    gets the concurrency-optimised scheduler switched off, one with a single
    eigh keeps XLA's default; both compute what plain jit computes."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    a = jnp.asarray(np.random.default_rng(0).normal(size=(4, 3, 3)))
    spd = lambda x: x @ jnp.swapaxes(x, -1, -2) + 3.0 * jnp.eye(3)
    two = lambda x: jnp.linalg.eigh(spd(x))[0].sum() + jnp.linalg.cholesky(spd(x)).sum()
    one = lambda x: jnp.linalg.eigh(spd(x))[0].sum()
    for fn, lapack, guarded in ((two, 2, 1), (one, 1, 0)):
        call = cpu.guarded_jit(fn)
        assert cpu.lapack_calls(jax.jit(fn).lower(a).as_text()) == lapack
        np.testing.assert_allclose(call(a), jax.jit(fn)(a), rtol=1e-14)
        call(a)  # the same signature: decided once
        assert len(call.guarded) == guarded


def test_a_program_that_cannot_be_exported_runs_on_the_plain_path(monkeypatch, tmp_path):
    """A cache folder it cannot write (or a program jax.export cannot
    serialise) costs a warning, not the run: the plain jit path computes the
    same numbers."""
    import jax
    import jax.numpy as jnp
    import pytest

    def refuse(*_):
        raise OSError("read-only file system")

    monkeypatch.setattr(cpu, "exported_path", lambda key, sig: str(tmp_path / "x.pkl"))
    monkeypatch.setattr(cpu, "exported_program", refuse)
    loads = []
    fn = cpu.guarded_jit(lambda x: jnp.sin(x) * 2.0, "a key", lambda: loads.append(1))
    with pytest.warns(UserWarning, match="not exported .*read-only"):
        out = fn(jnp.arange(3.0))
    assert jnp.array_equal(out, jax.jit(lambda x: jnp.sin(x) * 2.0)(jnp.arange(3.0)))
    assert loads == []
