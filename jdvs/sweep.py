"""Batched sweeps, in one import: controllers x omegas x trajectories x seeds
as one vmapped, once-compiled rollout, with tidy tables and files.

The stages live in their own modules, in the order of the data flow:

* :mod:`jdvs.batch`: ``Config`` -> :func:`build` -> ``Batch`` (stacked pytrees);
* :mod:`jdvs.runner`: :func:`run` (chunks through one jitted ``vmap(rollout)``,
  sharded over devices) -> ``SweepResult``; :func:`run_config` does both;
* :mod:`jdvs.tables`: :func:`member_rows`, :func:`aggregate` (mean over seeds),
  :class:`Table`;
* :mod:`jdvs.files`: :func:`write_csv`, :func:`write_json` (atomic).

This module re-exports their public names, so that notebooks and scripts can
write ``jdvs.sweep.run_config(...)``; the library itself imports the stages.
"""

from jdvs.batch import (HARMONICS, PATHS, Batch, Member, build, camera_from_config, cast,
                        controller_from_config, member, path_from_config, plant_from_config,
                        plant_is_model, realism_from_config, robot_from_config,
                        settings_from_config, stack)
from jdvs.files import atomic_write, read_csv, write_csv, write_json
from jdvs.runner import (SweepResult, batched_rollout, device_count, over_members,
                         rollout_settings, run, run_config)
from jdvs.tables import Table, aggregate, member_rows

__all__ = ["HARMONICS", "PATHS", "Batch", "Member", "build", "camera_from_config", "cast",
           "controller_from_config", "member", "path_from_config", "plant_from_config",
           "plant_is_model", "realism_from_config", "robot_from_config", "settings_from_config",
           "stack", "atomic_write", "read_csv", "write_csv", "write_json", "SweepResult",
           "batched_rollout", "device_count", "over_members", "rollout_settings", "run",
           "run_config", "Table", "aggregate", "member_rows"]
