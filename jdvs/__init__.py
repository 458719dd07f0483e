"""jdvs: differentiable, batched JAX simulator of direct visual servoing.

Importing jdvs turns on float64 (``jax_enable_x64``): the physics checks are
made to 1e-10 and need it. float32 is an opt-in speed mode of the simulator.

Importing jdvs leaves ``XLA_FLAGS`` and JAX's device count alone: call
:func:`jdvs.configure_cpu` first (the ``jdvs`` command does) for the XLA CPU
flags that jdvs's timings and compile times were measured with.
"""

import jax

jax.config.update("jax_enable_x64", True)

from jdvs.robot import Robot
from jdvs import transforms, robot, dynamics, robots, integrators, camera, optimal, law  # noqa: F401
from jdvs import config, sim, sweep  # noqa: F401
from jdvs.config import Config, load as load_config
from jdvs.cpu import configure_cpu
from jdvs.run import RunResult, simulate

# The analysis API (notebooks): jdvs.load_config / jdvs.config.loads / .dumps / .save (TOML <->
# Config), jdvs.simulate (one member -> named trace), jdvs.sweep.run_config (a sweep ->
# SweepResult.table(), .member_trace()), jdvs.plots (functions returning matplotlib Figures;
# imported on use, it loads matplotlib).
__all__ = ["Robot", "Config", "RunResult", "configure_cpu", "load_config", "simulate", "transforms",
           "robot", "dynamics", "robots", "integrators", "camera", "optimal", "law", "config",
           "sim", "sweep"]
__version__ = "0.1.0"


def __getattr__(name: str):
    """``jdvs.control``, the old name of :mod:`jdvs.optimal`, loaded (with its
    DeprecationWarning) only when a script asks for it."""
    if name == "control":
        import importlib

        return importlib.import_module("jdvs.control")
    raise AttributeError(f"module 'jdvs' has no attribute {name!r}")
