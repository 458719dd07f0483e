"""The Python examples of README.md and docs/*.md run as written and give
what their comments promise (shapes, statuses, member counts, round trips)."""

import os
import re

import jax
import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _blocks():
    from jdvs.docs import pages

    out = []
    for page in pages(ROOT):
        with open(os.path.join(ROOT, page)) as f:
            out += re.findall(r"```python\n(.*?)```", f.read(), flags=re.S)
    return out


def _quickstart(ns):
    run, result, table, cfg = ns["run"], ns["result"], ns["table"], ns["sweep_cfg"]
    assert run.metrics["status"] == "ok" and run.trace.q.shape == (100, 3)  # 'ok', (100, 3) rad
    assert 0 < run.metrics["mean_px_error"] < 50
    assert len(result.members) == 4 and result.compilations <= 1  # 4 members, one compiled batch
    pivot = table.pivot("mean_px_error")
    assert [r["controller"] for r in pivot.rows] == ["M^-2", "DM^-2"]  # controllers x omegas
    assert len(pivot.columns) == 3
    jdvs = ns["jdvs"]
    assert jdvs.config.loads(jdvs.config.dumps(cfg, only_changed=True)) == cfg  # the same sweep


def _dynamics(ns):
    robot, q, M, G = ns["robot"], ns["q"], np.asarray(ns["M"]), np.asarray(ns["G"])
    assert M.shape == (2, 2) and np.allclose(M, M.T) and np.all(np.linalg.eigvalsh(M) > 0)
    # G = dV/dq, an independent computation of the same quantity
    dV = jax.grad(lambda x: ns["dynamics"].potential_energy(robot, x))(q)
    np.testing.assert_allclose(G, dV, rtol=1e-12, atol=1e-12)


def _camera(ns):
    uv, Z, valid, L_J = ns["uv"], ns["Z"], ns["valid"], ns["L_J"]
    np.testing.assert_allclose(uv, [[320.0, 265.0]], atol=1e-9)  # back_project -> project
    np.testing.assert_allclose(Z, [1.0], atol=1e-12)
    assert bool(valid[0]) and L_J.shape == (2, 6)


def _puma_loop(ns):
    out = ns["out"]
    assert out.trace.q.shape == (50, 6)  # (50, 6) rad
    assert np.isfinite(float(out.totals.err_max)) and int(out.totals.failure) == 0


def _custom_law(ns):
    out = ns["out"]
    assert int(out.totals.failure) == 0 and int(out.totals.count) == 1000
    assert float(out.totals.err_sum / out.totals.count) < 50  # tracks: a few px
    assert np.all(np.isfinite(np.asarray(out.totals.tau_abs_max)))


# Each README block, recognised by a line of it, and the check of its outputs.
CHECKS = {"jdvs.simulate(cfg": _quickstart, "dynamics.mass_matrix(robot, q)": _dynamics,
          "camera.back_project(": _camera, "jdvs.robots.puma560()": _puma_loop,
          "def limit_weighted_torque(": _custom_law}


def test_every_block_has_a_check():
    for i, block in enumerate(_blocks()):
        assert sum(key in block for key in CHECKS) == 1, f"README block {i} has no (or two) checks"


def _block_id(block):
    """A block's test id: the name of its check (quickstart, camera, ...), so that
    ``-k "promises and camera"`` picks a block wherever it is."""
    return next((f.__name__.strip("_") for key, f in CHECKS.items() if key in block), "unchecked")


@pytest.mark.parametrize("index", range(len(_blocks())), ids=[_block_id(b) for b in _blocks()])
def test_readme_example_runs_and_gives_what_it_promises(index, monkeypatch):
    monkeypatch.chdir(ROOT)
    block = _blocks()[index]
    ns = {}
    exec(compile(block, f"README block {index}", "exec"), ns)
    check = next(f for key, f in CHECKS.items() if key in block)
    check(ns)
