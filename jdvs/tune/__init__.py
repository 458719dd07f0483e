"""``jdvs tune``: the controller's numbers tuned through the differentiable
closed loop (noise, latency, model mismatch included), against random search
and CMA-ES at equal budget, on held-out members of a declared operating range.

The package follows the data: :mod:`~jdvs.tune.params` (the tuned numbers'
coordinates and the box) -> :mod:`~jdvs.tune.members` (which members train,
validate and judge) -> :mod:`~jdvs.tune.objective` (the residuals and the
losses, batched and compiled) -> the methods (:mod:`~jdvs.tune.lm`,
:mod:`~jdvs.tune.adam`, :mod:`~jdvs.tune.search`) -> :mod:`~jdvs.tune.job`
(the runs over seeds, the held-out comparison, the files).
"""

from jdvs.tune.adam import optimise, same_config
from jdvs.tune.job import (BASELINES, Setup, check_tune_config, first_update, grad_check,
                           gradient_mode, heldout, measure_costs, peak_rss_mb, run_method, run_tune,
                           setup, training_problem, tuned_section)
from jdvs.tune.lm import levenberg_marquardt, trust_region_step
from jdvs.tune.members import (HELDOUT_SEED0, VALIDATION_SEED0, build_cases, case_config,
                               heldout_cases, problem, train_cases)
from jdvs.tune.objective import (Problem, evaluate, heldout_scores, image_diagonal, layout_of,
                                 residuals, residuals_and_jacobian, scores_per_candidate, slow_rate,
                                 value_and_gradient)
from jdvs.tune.params import (FLOORS, SEARCH_RANGES, as_theta, from_params, natural, theta_from_unit,
                              to_params, to_theta, unit_from_theta, values)

__all__ = [name for name in dir() if not name.startswith("_")]
