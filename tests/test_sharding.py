"""A sweep sharded over two host devices equals the unsharded one, a member
that fails (and freezes) included."""

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = r"""
import jax
jax.config.update("jax_num_cpu_devices", 2)
import numpy as np
from jdvs import config, metrics, sweep
assert jax.device_count() == 2, jax.devices()
c = config.load("configs/paper_no_dfc.toml")
# 5 members on 2 devices: the chunk is padded to 6 and the pad dropped.
# Semi-implicit Euler: sharding is what is tested, not the integrator, and its
# two programs (one device, two) compile faster than RK4's
c = config.replace(c, "run", duration=1.0, omegas=[2.0], trajectories=["circle"],
                   controllers=["M^-2", "M^-1", "I", "D", "previous"],
                   integrator="semi_implicit_euler")
b = sweep.build(c)
# member 3 fails: a joint-2 limit just above its start (joint_limit, frozen from then on)
q_max = b.scenario.q_max.at[3, 1].set(b.scenario.q0[3, 1] + 0.01)
b = b._replace(scenario=b.scenario.replace(q_max=q_max))
one = sweep.run(b, progress=False, devices=1)
two = sweep.run(b, progress=False, devices=2)
assert two.compilations == 1
for name in one.metrics._fields:
    x, y = np.asarray(getattr(one.metrics, name)), np.asarray(getattr(two.metrics, name))
    np.testing.assert_allclose(y, x, rtol=1e-9, atol=0, err_msg=name)
np.testing.assert_allclose(two.trace.q, one.trace.q, rtol=1e-9, atol=1e-12)
status = [metrics.status_name(s) for s in one.metrics.status]
assert status == ["ok", "ok", "ok", "joint_limit", "ok"], status
assert np.isfinite(one.metrics.failure_time[3]) and np.isinf(one.metrics.failure_time[[0, 1, 2, 4]]).all()
print("OK", len(b.members))
"""


def test_two_host_devices_equal_one():
    out = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "OK 5" in out.stdout
