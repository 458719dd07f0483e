"""jdvs's batched rollout against the hand-written NumPy loop (jdvs.reference):
two independent implementations of the same sampled loop (camera latency,
finite-difference image velocity, torque limits, depth error) must give the
same joint motion. The NumPy loop's dynamics come from Pinocchio or from its
own NumPy RNEA, and its L_J' qd from a central difference."""

import dataclasses
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jdvs import config as cfgmod, reference, sweep

from helpers import require_pinocchio, has_test_extra


@pytest.fixture(scope="module")
def loop():
    c = cfgmod.load("configs/paper_no_dfc.toml")
    b = sweep.build(c, trajectories=["rounded_square"])
    pick = [k for k, m in enumerate(b.members) if m.omega == 2.0 and m.controller in ("DM^-2", "D")]
    st = dataclasses.replace(b.settings, duration=0.25, integrator="semi_implicit_euler",
                             record_every=1)
    real = b.realism.replace(pixel_noise_std=jnp.zeros_like(b.realism.pixel_noise_std))
    args = jax.tree.map(lambda x: x[np.asarray(pick)], (b.plant, b.params, b.scenario, real))
    fn, _ = sweep.batched_rollout(st, 1)
    q = np.asarray(fn(args[0], b.model, b.camera, args[1], args[2], args[3])[0].trace.q)
    return b, st, args, q


@pytest.mark.parametrize("backend", reference.BACKENDS)
def test_rollout_equals_numpy_loop(loop, backend):
    if backend == "pinocchio":
        require_pinocchio()
    b, st, (plant, params, scen, real), q_jdvs = loop
    for i in range(q_jdvs.shape[0]):
        one = lambda x: jax.tree.map(lambda y: y[i], x)
        run = reference.make_loop(b.model, b.camera, one(params), one(scen), st,
                                  tau_max=one(real).tau_max, depth_scale=float(one(real).depth_scale),
                                  backend=backend)
        q_ref = run()[1:]
        assert np.abs(q_ref[-1] - q_ref[0]).max() > 1e-3  # the arm moved
        np.testing.assert_allclose(q_jdvs[i], q_ref, rtol=0, atol=1e-10)


def test_a_missing_pinocchio_fails_where_the_test_extra_is_installed(monkeypatch):
    """The comparisons with Pinocchio must not turn into silent skips."""
    if not has_test_extra():
        pytest.skip("the test extra is not installed: a missing pinocchio is then a skip")
    monkeypatch.setitem(sys.modules, "pinocchio", None)  # import pinocchio -> ImportError
    with pytest.raises(pytest.fail.Exception, match="jdvs\\[test\\] is installed"):
        require_pinocchio()
