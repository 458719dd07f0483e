"""jdvs: differentiable, batched JAX simulator of direct visual servoing.

Importing jdvs turns on float64 (``jax_enable_x64``): the physics checks are
made to 1e-10 and need it. float32 is an opt-in speed mode of the simulator.

It also adds two XLA CPU flags to ``XLA_FLAGS`` (each unless it is already
set), which take effect when JAX's CPU backend has not started yet:

* ``--xla_cpu_multi_thread_eigen=false``: jdvs's matrix products are 3x3 to
  6x6, batched; handing each to Eigen's thread pool costs more than it
  computes (1.7-1.9x slower at batch 1024 on 2 cores, benchmarks/README.md).
  Parallelism comes from sharding the batch over host devices instead
  (``jdvs.sweep``).
* ``--xla_cpu_use_fusion_emitters=false``: XLA's older (elemental) fusion
  emitters. jdvs's programs are many small kernels (~1 100 in a reverse-mode
  gradient), and with the newer MLIR-based emitters they compile and run slower:
  XLA compile of a reverse-mode gradient 30 -> 20 s, batch 1 ~29 -> 14-19 us
  per step, batch 1024 unchanged (benchmarks/README.md, "Fourth pass").
  Results agree to rounding (1e-14 relative).
"""

import os

_XLA_DEFAULTS = (("xla_cpu_multi_thread_eigen", "false"), ("xla_cpu_use_fusion_emitters", "false"))
for _flag, _value in _XLA_DEFAULTS:
    if _flag not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --{_flag}={_value}").strip()
del _flag, _value

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from jdvs.robot import Robot  # noqa: E402
from jdvs import transforms, robot, dynamics, robots, integrators, camera, control  # noqa: E402,F401
from jdvs import config, sim, sweep  # noqa: E402,F401
from jdvs.config import Config, load as load_config  # noqa: E402
from jdvs.run import RunResult, simulate  # noqa: E402

# The analysis API (notebooks): jdvs.load_config / jdvs.config.loads / .dumps / .save (TOML <->
# Config), jdvs.simulate (one member -> named trace), jdvs.sweep.run_config (a sweep ->
# SweepResult.table(), .member_trace()), jdvs.plots (functions returning matplotlib Figures;
# imported on use, it loads matplotlib).
__all__ = ["Robot", "Config", "RunResult", "load_config", "simulate", "transforms", "robot",
           "dynamics", "robots", "integrators", "camera", "control", "config", "sim", "sweep"]
__version__ = "0.1.0"
