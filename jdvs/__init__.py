"""jdvs: differentiable, batched JAX simulator of direct visual servoing.

Importing jdvs turns on float64 (``jax_enable_x64``): the physics checks are
made to 1e-10 and need it. float32 is an opt-in speed mode of the simulator.
"""

import jax

jax.config.update("jax_enable_x64", True)

from jdvs.robot import Robot  # noqa: E402
from jdvs import transforms, robot, dynamics, robots, integrators, camera, control  # noqa: E402,F401

__all__ = ["Robot", "transforms", "robot", "dynamics", "robots", "integrators", "camera", "control"]
__version__ = "0.1.0"
