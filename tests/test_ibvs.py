"""The kinematic ibvs loop."""

import jax
import jax.numpy as jnp
import numpy as np

from jdvs import ibvs, robots, sim, sweep
from jdvs import trajectories as tr
from jdvs.camera import Camera

ROBOT, CAM = robots.paper_3r(), Camera()
HOME = jnp.asarray([-0.5, 2.0, 1.0])
# runs that differ only in their numbers (the DFC gain) share one compiled program
_ROLLOUT = jax.jit(ibvs.rollout, static_argnames=("dt", "steps", "record_every", "max_delay"))


def _run(omega, dt, steps, lam=0.0):
    scen = sim.initial_scenario(ROBOT, CAM, tr.circle(omega, harmonics=sweep.HARMONICS), HOME)
    period = 2 * np.pi / omega
    return _ROLLOUT(ROBOT, CAM, ibvs.make_ibvs(1.0, lam, period), scen, dt=dt, steps=steps,
                    record_every=1, max_delay=period)


def test_joint_path_is_geometric():
    """On the path (e = 0) resolved-rate control is qd = L^+ s_d'(t): the joint
    path does not depend on the speed. omega = 1 at dt and omega = 2 at dt / 2
    take the same RK4 steps in the path parameter."""
    slow, fast = _run(1.0, 0.01, 800), _run(2.0, 0.005, 800)
    np.testing.assert_allclose(np.asarray(slow.q), np.asarray(fast.q), rtol=0, atol=1e-6)
    assert float(jnp.abs(slow.e).max()) < 1e-4  # px: it tracks


def test_dfc_on_positions_keeps_the_image_exact_and_changes_the_joints():
    T = np.pi
    free, dfc = _run(2.0, 0.005, 1600), _run(2.0, 0.005, 1600, lam=3.0)
    assert float(jnp.abs(dfc.e).max()) < 1e-4  # projected into the null space
    before = np.asarray(free.t) < T - 0.01
    np.testing.assert_allclose(np.asarray(dfc.q)[before], np.asarray(free.q)[before], atol=1e-12)
    assert float(jnp.abs(dfc.q - free.q).max()) > 1e-3  # on after one period
