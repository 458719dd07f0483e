"""A sweep sharded over two host devices equals the unsharded one."""

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = r"""
import jax
jax.config.update("jax_num_cpu_devices", 2)
import numpy as np
from jdvs import config, sweep
assert jax.device_count() == 2, jax.devices()
c = config.load("configs/paper.toml")
# 5 members on 2 devices: the chunk is padded to 6 and the pad dropped.
# Semi-implicit Euler: sharding is what is tested, not the integrator, and its
# two programs (one device, two) compile faster than RK4's
c = config.replace(c, "run", duration=1.0, omegas=[2.0], trajectories=["circle"],
                   controllers=["M^-2", "M^-1", "I", "D", "previous"],
                   integrator="semi_implicit_euler")
b = sweep.build(c)
one = sweep.run(b, progress=False, devices=1)
two = sweep.run(b, progress=False, devices=2)
assert two.compilations == 1
for name in one.metrics._fields:
    x, y = np.asarray(getattr(one.metrics, name)), np.asarray(getattr(two.metrics, name))
    np.testing.assert_allclose(y, x, rtol=1e-9, atol=0, err_msg=name)
np.testing.assert_allclose(two.trace.q, one.trace.q, rtol=1e-9, atol=1e-12)
print("OK", len(b.members))
"""


def test_two_host_devices_equal_one():
    out = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "OK 5" in out.stdout
