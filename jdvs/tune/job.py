"""``jdvs tune``: the tuner and its baselines at equal budget, judged on
held-out members of the declared operating range.

Every method gets the same members (training set k for its seed k), the same
box (``SEARCH_RANGES``), the same training loss (:mod:`jdvs.tune.objective`)
and the same budget, counted in forward rollouts of the training batch:

- ``random_search``: the start gains and budget - 1 log-uniform draws;
- ``cmaes``: CMA-ES from the start gains, sigma0 a quarter of the box;
- the tuner (``[tune] method``): ``gauss_newton`` spends ``search_fraction``
  of the budget on its global stage (``[tune] search``: CMA-ES from the
  start gains, or scrambled Sobol candidates), then Levenberg-Marquardt
  (forward-mode Jacobians, Broyden updates between them) from the best
  ``refine_starts`` points inside the box (a refinement that validates
  worse than its start hands the rest back to the CMA-ES run); ``adam``
  descends from the best point (or the start gains) with the gradient.

A Jacobian (or gradient) costs its time over the time of one candidate's
forward rollouts at the batch size the searches use, both measured in this
process (``cost``), or ``[tune] jacobian_cost`` when it is set (the
measurement is still reported, as ``cost.measured_over_forward``). Held-out members are
never trained or validated on; the tuned.toml's numbers are those of the
tuner seed with the lowest validation loss (held-out scores choose nothing).
"""

from __future__ import annotations

import math
import os
import sys
import time
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from jdvs import batch as bt
from jdvs import config as cfgmod
from jdvs import distributed
from jdvs import law as ctl
from jdvs import metrics as met
from jdvs import runner, sim, stream
from jdvs.files import atomic_write, write_json
from jdvs.tune import adam, lm, members, search
from jdvs.tune.objective import (Problem, evaluate, heldout_scores, image_diagonal, layout_of,
                                 loss_terms_at, residuals_and_jacobian, residuals_at,
                                 scores_per_candidate, value_and_gradient)
from jdvs.tune.params import (FLOORS, as_theta, flat, from_params, n_scalars, natural,
                              scalar_names, theta_at, to_params, to_theta, unit_from_theta)
from jdvs.errors import InputError
from jdvs.watchdog import stall_report

BASELINES = ("random_search", "cmaes")
MILESTONES = (0.125, 0.25, 0.5, 0.75, 1.0)  # shares of the budget where held-out is scored
FIRST_RADIUS = 0.25  # box units: a refinement's first trust region (lm's delta0)
START_SPACING = 0.15  # box units between the refinement's starts (distinct basins, not neighbours)
SCREEN_FACTOR = 2     # the global stage's best refine_starts x 2 distinct points, validated
STALL_RATIO = 0.2     # a refinement whose loss fell < 20 % between Jacobians moves to the next start
FORWARD_MODE_MAX_SCALARS = 4  # Adam's 'auto': forward mode up to this many scalars


class Setup(NamedTuple):
    """What a tuning run starts from: the device count, the start gains
    (params and theta), Adam's gradient mode and its checkpointing."""

    config: cfgmod.Config
    devices: int
    start_params: ctl.ControllerParams
    theta0: dict
    mode: str
    checkpoint: sim.Checkpoint


def check_tune_config(c: cfgmod.Config) -> None:
    """ConfigError for a config that jdvs tune cannot tune: float32, a or D
    through a factor method without the weight family's derivatives, members
    outside the declared range."""
    cfgmod.require_float64(c, "jdvs tune")
    if c.run.weight_factor != "eigh" and {"a", "D"} & set(c.tune.params):
        raise cfgmod.ConfigError(f"[run] weight_factor = {c.run.weight_factor!r}: jdvs tune of a "
                                 "or D needs the family's derivatives; set weight_factor = "
                                 "\"eigh\" or drop a and D from [tune] params")
    members.check_range(c)


def gradient_mode(t: cfgmod.TuneConfig, theta: dict) -> str:
    """Adam's gradient: 'forward' for at most FORWARD_MODE_MAX_SCALARS scalars, else 'reverse'."""
    if t.gradient != "auto":
        return t.gradient
    return "forward" if n_scalars(theta) <= FORWARD_MODE_MAX_SCALARS else "reverse"


def _divides(n: int, sizes) -> int:
    """The most devices, at most n, that split every member axis in ``sizes``
    evenly; with several processes n itself (every device takes part)."""
    if jax.process_count() > 1:
        if any(s % n for s in sizes):
            raise InputError(f"--distributed: the tuning batches ({', '.join(map(str, sizes))} "
                             f"members) must split evenly over the {n} devices of all processes; "
                             "change [tune] train_n_omegas / train_seeds or the process count")
        return n
    while n > 1 and any(s % n for s in sizes):
        n -= 1
    return n


def setup(c: cfgmod.Config, devices: Optional[int]) -> Setup:
    """The start of ``jdvs tune`` for config ``c`` (checked)."""
    check_tune_config(c)
    t = c.tune
    sizes = [len(members.train_cases(c, 0)), len(members.train_cases(c, 0, validation=True))]
    n_dev = _divides(runner.device_count(devices), sizes)
    cc = members.case_config(c, t.train_duration, True)
    start_params = bt.member(bt.build(cc).params, 0)
    theta0 = from_params(start_params, t.params)
    mode = gradient_mode(t, theta0)
    # reverse mode (Adam): recompute each step from its stored carry; with the DFC ring
    # buffer in the carry, store record blocks' carries, nested (benchmarks/tune_memory.py)
    ckpt = (sim.Checkpoint.nested(3) if mode == "reverse" and cc.controller.dfc_gain > 0 else
            sim.Checkpoint.per_step() if mode == "reverse" and t.method == "adam" else
            sim.Checkpoint.none())
    return Setup(c, n_dev, start_params, theta0, mode, ckpt)


def training_problem(s: Setup, k: int, validation: bool = False) -> Problem:
    c = s.config
    return members.problem(c, members.train_cases(c, k, validation), c.tune.train_duration,
                           s.devices, s.checkpoint)


# ---------------------------------------------------------------------------
# Counting evaluations.

class Tracker:
    """Every evaluation of one run of one method: its cost in forward rollouts
    of the training batch, and the best point so far (the anytime curve)."""

    def __init__(self, budget: float):
        self.budget = budget
        self.cost, self.best_f, self.best_x = 0.0, math.inf, None
        self.curve = []      # [{"cost", "best_f"}]
        self.milestones = {}  # share of the budget -> best x when it was reached

    def spend(self, cost: float, fs, xs) -> None:
        self.cost += cost
        if self.cost > self.budget * (1 + 1e-9):
            raise RuntimeError(f"budget exceeded: {self.cost} > {self.budget} rollouts")
        for f, x in zip(fs, xs):
            if np.isfinite(f) and f < self.best_f:
                self.best_f, self.best_x = float(f), np.asarray(x, dtype=np.float64)
        self.curve.append(dict(cost=self.cost, best_f=self.best_f))
        for share in MILESTONES:
            if self.cost >= share * self.budget - 1e-9 and share not in self.milestones:
                self.milestones[share] = self.best_x

    def finish(self) -> dict:
        last = self.best_x
        # a share never reached (the run stopped early) holds the final point
        ms = {str(share): (self.milestones.get(share) if self.milestones.get(share) is not None
                           else last) for share in MILESTONES}
        ms = {k: (None if v is None else np.asarray(v).tolist()) for k, v in ms.items()}
        return dict(x=np.asarray(last).tolist(), train_loss=self.best_f, rollouts=self.cost,
                    curve=self.curve, milestones=ms)


class Evaluator(NamedTuple):
    """The training loss of candidates and the residuals' Jacobian on one
    training set, in box coordinates, with their costs."""
    score: Callable            # list of x -> losses (costs one rollout each)
    residual: Callable         # x -> R (one rollout)
    jacobian: Callable         # x -> (R, J)
    jacobian_cost: float
    gradient: Callable         # theta -> (loss, grad) (Adam)
    gradient_cost: float
    spent: Callable            # () -> rollouts spent so far


def _evaluator(problem: Problem, s: Setup, costs: dict, tracker: Tracker, per_call: int) -> Evaluator:
    t, n_periods = s.config.tune, s.config.run.periods_for_residual
    layout = layout_of(s.theta0)
    theta_of = _theta_maker(s)

    def score(xs):
        fs = scores_per_candidate(problem, [theta_of(x) for x in xs], t, s.devices, n_periods, per_call)
        tracker.spend(len(xs), fs, xs)
        return fs

    def residual(x):
        R = residuals_at(problem, theta_of(x), t, s.devices, n_periods)
        tracker.spend(1, [float(R @ R)], [x])
        return R

    def jacobian(x):
        R, J, _ = residuals_and_jacobian(problem, np.asarray(x), layout, t, s.devices, n_periods,
                                         exact=False)
        tracker.spend(costs["jacobian_over_forward"], [float(R @ R)], [x])
        return R, J

    def gradient(theta):
        loss, g, m = value_and_gradient(problem, theta, t, s.devices, n_periods, s.mode)
        x = flat(unit_from_theta(theta))
        tracker.spend(costs["gradient_over_forward"], [loss], [x])
        return loss, g, m

    return Evaluator(score, residual, jacobian, costs["jacobian_over_forward"], gradient,
                     costs["gradient_over_forward"], lambda: tracker.cost)


# ---------------------------------------------------------------------------
# The methods.

def run_method(method: str, seed: int, problem: Problem, s: Setup, costs: dict, per_call: int,
               valid: Optional[Problem] = None, progress: bool = False) -> dict:
    """One run of ``method`` ('random_search', 'cmaes' or 'tuner') with seed
    index ``seed`` on ``problem`` (training set ``seed``), within the budget."""
    t = s.config.tune
    x0 = flat(unit_from_theta(s.theta0))
    tracker = Tracker(t.budget)
    ev = _evaluator(problem, s, costs, tracker, per_call)
    rng_seed = 1000 * (s.config.run.seed + 1) + seed
    if method == "tuner" and t.method == "adam":
        starts, _ = search_stage(ev, x0, t, rng_seed, per_call)
        theta = theta_at(s.theta0, starts[0][1])
        per_step = ev.gradient_cost + (len(valid.batch.members) / len(problem.batch.members)
                                       / t.validate_every)
        state = _adam(problem, valid, theta, s, ev, tracker, int((t.budget - tracker.cost) // per_step),
                      progress)
        info = dict(iterations=len(state["history"]), stopped=state["stopped"])
    else:
        validate = None if valid is None else _validator(valid, problem, s, tracker, per_call)
        info = search_and_refine(method, ev, x0, t, rng_seed, per_call, validate)
        if "chosen" in info:  # the result is the point the validation set chose
            tracker.best_x = np.asarray(info.pop("chosen_x"))
            tracker.best_f = info.pop("chosen_train_loss")
        for run in (info.get("refinements", []) + info.get("screened", [])
                    + info.get("resumed", {}).get("points", [])):
            run.pop("x", None)
            run.get("best_validated", {}).pop("x", None)
    out = tracker.finish()
    out.update(info, method=method, seed=seed)
    return out


def _validator(valid: Problem, problem: Problem, s: Setup, tracker: Tracker, per_call: int):
    """Points -> their losses on the validation set ``valid``, each costing
    (its members / the training members) rollouts on ``tracker``; the cost
    per point is the callable's ``cost``."""
    t, cost = s.config.tune, len(valid.batch.members) / len(problem.batch.members)

    def validate(xs):
        fs = scores_per_candidate(valid, [_theta_maker(s)(x) for x in xs], t, s.devices,
                                  s.config.run.periods_for_residual, per_call)
        tracker.spend(cost * len(xs), [math.inf] * len(xs), xs)  # not training losses
        return fs

    validate.cost = cost
    return validate


def search_stage(ev: Evaluator, x0: np.ndarray, t: cfgmod.TuneConfig, rng_seed: int,
                 per_call: int, count: Optional[int] = None,
                 n_search: Optional[int] = None) -> list:
    """The tuner's global stage: ``search_fraction`` of the budget on the start
    point and CMA-ES from it (the cmaes baseline's first generations, same
    seed) or on the start point and scrambled Sobol candidates; the best ``count``
    (default ``refine_starts``) of them, each at least START_SPACING from those
    before, as (training loss, x), best first (the start point alone when
    search_fraction = 0), and the CMA-ES strategy to resume (else None)."""
    count = t.refine_starts if count is None else count
    n_search = int(math.floor(t.search_fraction * t.budget)) if n_search is None else n_search
    if n_search <= 0:
        return [(math.inf, x0)], None
    if t.search == "cmaes":
        # the start gains are a candidate too: CMA-ES samples around its mean, never at
        # it, and where most of the box fails (the Panda) every sample can be worse
        f0 = float(np.asarray(ev.score([x0]))[0])
        found = search.cmaes(ev.score, x0, n_search - 1, rng_seed)
        ranked = sorted([(f0 if np.isfinite(f0) else math.inf, np.asarray(x0))] + found.ranked,
                        key=lambda e: e[0])
        return distinct_best(ranked, count), found.state
    cands = [x0] + search.sobol_candidates(len(x0), n_search - 1, rng_seed)
    found = search.candidates_search(ev.score, cands, per_call)
    return distinct_best(found.ranked, count), found.state


def distinct_best(ranked: list, count: int) -> list:
    """The best ``count`` of ``ranked`` [(f, x), ...] (best first), each at least
    START_SPACING from those before it."""
    starts = []
    for f, x in ranked:
        if all(np.linalg.norm(x - y) >= START_SPACING for _, y in starts):
            starts.append((f, x))
        if len(starts) == count:
            break
    return starts


def search_and_refine(method: str, ev: Evaluator, x0: np.ndarray, t: cfgmod.TuneConfig,
                      rng_seed: int, per_call: int, validate: Optional[Callable] = None) -> dict:
    """A derivative-free baseline, or the gauss_newton tuner (the global stage,
    then Levenberg-Marquardt inside the box from its best point; when a
    refinement stalls, from the next-best point at least START_SPACING away,
    up to ``refine_starts``), on the evaluator ``ev``, whose tracker counts
    the budget.

    With ``validate`` (points -> validation losses, costing ``validate.cost``
    rollouts each) and ``refine_starts`` > 1, the global stage's best
    SCREEN_FACTOR x refine_starts distinct points are scored on the validation
    set and refined in that order, and the result is the point with the lowest
    validation loss among the refinements' end points and the screened points
    (``chosen``), not the lowest training loss: on the 10 s losses a point can
    fit its training draws and fail new ones (results/tune/summary.json,
    ``tuned.seeds.0.screened``). The end points' validation is held back from
    the refinements' budget. A refinement whose end point validates no better
    than its start has fitted its training draws, not the loop: with a CMA-ES
    global stage the rest of the budget then resumes that CMA-ES run
    (``resumed``), whose best distinct points join the validated pool, so that
    the tuner's worst case is its global stage searching on, not a refinement
    stuck in a basin that new draws fail."""
    if method == "random_search":
        search.random_search(ev.score, x0, t.budget, rng_seed, per_call)
        return {}
    if method == "cmaes":
        search.cmaes(ev.score, x0, t.budget, rng_seed)
        return {}
    if method != "tuner" or t.method != "gauss_newton":
        raise InputError(f"unknown method {method!r} (tuner method {t.method!r})")
    screen = SCREEN_FACTOR * t.refine_starts if validate is not None and t.refine_starts > 1 else None
    found, state = search_stage(ev, x0, t, rng_seed, per_call, screen,
                                global_budget(t, ev, validate))
    screened, start_v = [], [None] * len(found)
    if screen is not None and len(found) > 1:
        # the global stage's best points ranked by the validation set: a point that
        # fits its training draws can fail new ones (train 3.1 px^2, validation 7e6)
        screened = _validated(found, validate)
        vs = [math.inf if p["validation_loss"] is None else p["validation_loss"] for p in screened]
        order = sorted(range(len(found)), key=lambda i: vs[i])  # stable: ties keep training order
        found, start_v = [found[i] for i in order], [vs[i] for i in order]
    starts = [x for _, x in found[:t.refine_starts]]
    spent = ev.spent()
    checked = validate is not None and len(starts) > 1  # each end point validated
    runs, resume = [], False
    for i, xs in enumerate(starts):
        pending = validate.cost * (len(starts) - i) if checked else 0.0
        left = t.budget - pending - ev.spent()
        if left < ev.jacobian_cost + 1:
            break
        # every start may use the rest of the budget; one that stalls leaves it to the next
        run, best_v = _refinement(ev, xs, left, i + 1 == len(starts), validate if checked else None,
                                  start_v[i])
        runs.append(run)
        # a refinement that never validated better than its start fitted the training
        # draws, not the loop: the rest of the budget goes back to the global stage
        if checked and state is not None and start_v[i] is not None and not best_v < start_v[i]:
            resume = True
            break
    out = dict(search_rollouts=spent, refinements=runs)
    if screened:
        out["screened"] = screened
    resumed = []
    if resume:
        more = search.cmaes_continue(state, ev.score,
                                     t.budget - ev.spent() - validate.cost * t.refine_starts)
        points = distinct_best(more.ranked, t.refine_starts)
        resumed = _validated(points, validate) if points else []
        out["resumed"] = dict(rollouts=more.cost, points=resumed)
    out.update(_choice(runs, screened, resumed))
    return out


def _validated(points: list, validate: Callable) -> list:
    """[(training loss, x), ...] -> rows with their validation loss (None if not finite)."""
    vs = validate([x for _, x in points])
    return [dict(train_loss=f, validation_loss=float(v) if np.isfinite(v) else None,
                 x=np.asarray(x).tolist()) for (f, x), v in zip(points, vs)]


def _refinement(ev: Evaluator, x_start, budget: float, last: bool, validate: Optional[Callable],
                start_v: Optional[float]) -> tuple[dict, float]:
    """One Levenberg-Marquardt refinement from ``x_start`` within ``budget``
    (stopping when it stalls unless it is the ``last``), and with ``validate``
    early stopping: before each new Jacobian its point is validated, and it
    goes on while the validation loss falls (from ``start_v``, the start's,
    when it was screened). (its row, its best validation loss (inf without
    ``validate``)); the row's ``best_validated`` is a point before its end
    that validated better than the end."""
    seen = []  # the validated points: (validation loss, training loss, x)

    def go_on(x, f):
        v = float(validate([x])[0])
        v = v if np.isfinite(v) else math.inf
        before = min([e[0] for e in seen], default=math.inf if start_v is None else start_v)
        seen.append((v, f, np.asarray(x).tolist()))
        return v < before

    res = lm.levenberg_marquardt(ev.residual, ev.jacobian, x_start, budget=budget,
                                 jacobian_cost=ev.jacobian_cost, lower=0.0, upper=1.0, delta0=FIRST_RADIUS,
                                 stall_ratio=0.0 if last else STALL_RATIO,
                                 check=go_on if validate is not None else None,
                                 check_cost=validate.cost if validate is not None else 0.0)
    run = dict(loss=res.f, stopped=res.stopped, rollouts=res.cost,
               steps=sum(h["accepted"] and h["kind"] == "trial" for h in res.history),
               trials=sum(h["kind"] == "trial" for h in res.history),
               jacobians=sum(h["kind"] == "jacobian" for h in res.history),
               x=np.asarray(res.x).tolist())
    if validate is None:
        return run, math.inf
    if res.stopped != "checked":  # else its end point is the last one validated
        v = float(validate([run["x"]])[0])
        seen.append((v if np.isfinite(v) else math.inf, res.f, run["x"]))
    finite = lambda v: v if np.isfinite(v) else None
    run["validation_loss"] = finite(seen[-1][0])
    run["checks"] = [finite(e[0]) for e in seen]
    k = min(range(len(seen)), key=lambda j: seen[j][0])
    if k < len(seen) - 1 and np.isfinite(seen[k][0]):
        run["best_validated"] = dict(validation_loss=seen[k][0], train_loss=seen[k][1], x=seen[k][2])
    return run, seen[k][0]


def _choice(runs: list, screened: list, resumed: list) -> dict:
    """The tuner's result: the lowest validation loss among the refinements'
    end points (and their best validated points), the screened points and the
    resumed search's best (a refinement can overfit its training draws);
    {} when nothing was validated."""
    pool = ([(f"refinement {i}", r.get("validation_loss"), r["loss"], r["x"])
             for i, r in enumerate(runs)]
            + [(f"refinement {i} before its end", r["best_validated"]["validation_loss"],
                r["best_validated"]["train_loss"], r["best_validated"]["x"])
               for i, r in enumerate(runs) if "best_validated" in r]
            + [(f"search {i}", p["validation_loss"], p["train_loss"], p["x"])
               for i, p in enumerate(screened)]
            + [(f"resumed search {i}", p["validation_loss"], p["train_loss"], p["x"])
               for i, p in enumerate(resumed)])
    pool = [e for e in pool if e[1] is not None]
    if not pool:
        return {}
    label, _, f, x = min(pool, key=lambda e: e[1])
    return dict(chosen=label, chosen_train_loss=f, chosen_x=x)


def global_budget(t: cfgmod.TuneConfig, ev: Evaluator, validate: Optional[Callable]) -> int:
    """Rollouts of the tuner's global stage: ``search_fraction`` of the budget,
    or, when what would be left after it (less the validation rollouts) cannot
    pay for one Jacobian and one trial point, the whole budget less the
    validation: a refinement that cannot start would leave its share unspent
    (a Jacobian of a small training batch can cost most of a small budget:
    ``cost.jacobian_over_forward`` in a tune summary)."""
    n = int(math.floor(t.search_fraction * t.budget))
    screening = validate is not None and t.refine_starts > 1
    screen_cost = validate.cost * SCREEN_FACTOR * t.refine_starts if screening else 0.0
    reserve = validate.cost * t.refine_starts if screening else 0.0
    if n > 0 and t.budget - n - screen_cost - reserve < ev.jacobian_cost + 1:
        return int(math.floor(t.budget - screen_cost))
    return n


def _adam(problem, valid, theta, s: Setup, ev: Evaluator, tracker: Tracker, steps: int, progress):
    """Adam's loop with every gradient and validation counted by ``tracker``."""
    t, n_periods = s.config.tune, s.config.run.periods_for_residual
    B_ratio = len(valid.batch.members) / len(problem.batch.members)

    state = adam.optimise(problem, valid, theta, t, devices=s.devices, n_periods=n_periods,
                          mode=s.mode, progress=progress, max_iterations=max(steps, 1))
    for row in state["history"]:  # the costs of the loop, in order
        x = flat(unit_from_theta(to_theta({k: np.asarray(row["params"][k]) for k in s.theta0})))
        tracker.spend(ev.gradient_cost, [row["loss"]], [x])
        if "validation_loss" in row:
            tracker.spend(B_ratio, [math.inf], [x])
    if state["best"] is not None:  # the result is the best validation point
        tracker.best_x = flat(unit_from_theta(as_theta(state["best"]["theta"])))
    return state


# ---------------------------------------------------------------------------
# Costs.

def _time_call(fn: Callable, repeats: int = 2) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def measure_costs(problem: Problem, s: Setup, per_call: int, progress: bool) -> dict:
    """Seconds of one forward candidate (at the searches' batch of ``per_call``
    candidates), of the residuals' Jacobian and, for Adam, of the gradient,
    each after its compilation; their ratios are the costs in rollouts, unless
    ``[tune] jacobian_cost`` > 0 fixes the derivative's."""
    t, n_periods = s.config.tune, s.config.run.periods_for_residual
    theta0 = s.theta0
    x0 = flat(unit_from_theta(theta0))
    layout = layout_of(theta0)
    cands = [theta0] * per_call
    t0 = time.perf_counter()
    scores_per_candidate(problem, cands, t, s.devices, n_periods, per_call)
    compile_fwd = time.perf_counter() - t0
    fwd = _time_call(lambda: scores_per_candidate(problem, cands, t, s.devices, n_periods,
                                                  per_call)) / per_call
    out = dict(forward_s=fwd, forward_compile_s=compile_fwd, candidates_per_call=per_call,
               train_members=len(problem.batch.members), rollout_steps=problem.batch.settings.steps)
    if t.method == "gauss_newton":
        t0 = time.perf_counter()
        residuals_and_jacobian(problem, x0, layout, t, s.devices, n_periods, exact=False)
        out["jacobian_compile_s"] = time.perf_counter() - t0
        out["jacobian_s"] = _time_call(
            lambda: residuals_and_jacobian(problem, x0, layout, t, s.devices, n_periods, exact=False))
        out["jacobian_over_forward"] = out["jacobian_s"] / fwd
        out["gradient_over_forward"] = out["jacobian_over_forward"]
    else:
        t0 = time.perf_counter()
        value_and_gradient(problem, theta0, t, s.devices, n_periods, s.mode)
        out["gradient_compile_s"] = time.perf_counter() - t0
        out["gradient_s"] = _time_call(
            lambda: value_and_gradient(problem, theta0, t, s.devices, n_periods, s.mode))
        out["gradient_over_forward"] = out["gradient_s"] / fwd
        out["jacobian_over_forward"] = out["gradient_over_forward"]
    out["measured_over_forward"] = out["jacobian_over_forward"]
    gradient_cost = t.jacobian_cost if t.jacobian_cost > 0 else None
    if gradient_cost is not None:
        out["jacobian_over_forward"] = out["gradient_over_forward"] = float(gradient_cost)
    out["gradient_cost_given"] = gradient_cost
    if progress:
        print(f"  tune: a forward candidate {fwd * 1e3:.1f} ms, the {t.method} derivative "
              f"{out['measured_over_forward']:.1f} of them (counted as "
              f"{out['jacobian_over_forward']:.1f})", file=sys.stderr)
    return out


def grad_check(problem: Problem, s: Setup, x0: Optional[np.ndarray] = None, steps=None) -> dict:
    """The training loss's gradient in box coordinates at ``x0`` (default: the
    start gains), 2 J^T R from the forward-mode Jacobian, against central
    differences of the loss along each scalar, for each step h; per scalar the
    best step counts. jdvs tune checks it at the tuned point, where every
    member tracks: at start gains that lose the image the loss is dominated
    by the margins' kinks and the failure term's jumps.

    rel_err = |fd - ad| / max(|ad|, 1e-8 max|ad|)."""
    t, n_periods = s.config.tune, s.config.run.periods_for_residual
    steps = tuple(steps or t.grad_check_steps)
    x0 = flat(unit_from_theta(s.theta0)) if x0 is None else np.asarray(x0, dtype=np.float64)
    layout = layout_of(s.theta0)
    R, J, _ = residuals_and_jacobian(problem, x0, layout, t, s.devices, n_periods)
    ad = 2.0 * J.T @ R
    # what Levenberg-Marquardt steps on: the truncated sensitivities' gradient, against the exact one
    R_w, J_w, _ = residuals_and_jacobian(problem, x0, layout, t, s.devices, n_periods, exact=False)
    g_w = 2.0 * J_w.T @ R_w
    cosine = float(g_w @ ad / max(np.linalg.norm(g_w) * np.linalg.norm(ad), 1e-300))
    theta_of = _theta_maker(s)
    loss = lambda x: evaluate(problem, theta_of(x), t, s.devices, n_periods)[0]
    floor = 1e-8 * max(np.max(np.abs(ad)), 1e-300)
    errs = np.full((len(steps), x0.size), np.inf)
    for si, h in enumerate(steps):
        for j in range(x0.size):
            e = np.zeros(x0.size)
            e[j] = h
            fd = (loss(x0 + e) - loss(x0 - e)) / (2 * h)
            errs[si, j] = abs(fd - ad[j]) / max(abs(ad[j]), floor)
    best = errs.min(axis=0)
    return {"max_rel_err": float(best.max()), "steps": list(steps), "coordinates": "box",
            "window_gradient_cosine": cosine,
            "window_gradient_norm_ratio": float(np.linalg.norm(g_w) / max(np.linalg.norm(ad), 1e-300)),
            "per_param": {n: {"autodiff": float(ad[j]), "rel_err": float(best[j]),
                              "rel_err_by_step": errs[:, j].tolist()}
                          for j, n in enumerate(scalar_names(s.theta0))}}


# ---------------------------------------------------------------------------
# Held-out members.

def heldout(c: cfgmod.Config, variants: dict, devices: Optional[int], progress: bool):
    """Held-out members under each variant's controller (``variants``: label ->
    theta, or None for the start gains as written), in one sweep."""
    t = c.tune
    cases = members.heldout_cases(c)
    cc = members.case_config(c, t.heldout_duration, smooth=False)
    batch = members.build_cases(cc, cases)
    as_written = cfgmod.replace(cc, "controller", **{k: getattr(c.controller, k) for k in FLOORS})
    start = members.build_cases(as_written, cases).params
    parts = []
    for label, theta in variants.items():
        p = start if theta is None else to_params(theta, batch.params)
        p = jax.tree.map(lambda x, ref: jnp.broadcast_to(x, ref.shape), p, batch.params)
        parts.append(batch._replace(members=[m._replace(controller=label) for m in batch.members],
                                    params=p))
    big = bt.concatenate(parts)
    # 64 members per call, as sweeps: a 7-joint arm's held-out program (one LAPACK
    # eigh) hung in jaxlib's CPU runtime at 256 per call over 2 devices, every
    # thread waiting for work; 64 (and 256 on one device) ran
    result = runner.run(big, chunk_size=min(len(big.members), 64),
                        periods_for_residual=c.run.periods_for_residual, progress=progress,
                        devices=devices)
    return big, result


def summarise_heldout(result: runner.SweepResult, label: str, diag: float) -> dict:
    m = result.metrics
    idx = [i for i, mem in enumerate(result.members) if mem.controller == label]
    sub = jax.tree.map(lambda x: np.asarray(x)[idx], m)
    scores = heldout_scores(sub, diag)
    status = [met.status_name(x) for x in sub.status]
    return dict(heldout_mean_px_error=float(np.mean(scores)),
                heldout_ok=status.count("ok") + status.count("singular"),
                heldout_status={x: status.count(x) for x in sorted(set(status))},
                heldout_members=[dict(omega=result.members[i].omega,
                                      trajectory=result.members[i].trajectory,
                                      seed=result.members[i].seed, score_px=float(sc),
                                      mean_px_error=(float(m.mean_px_error[i])
                                                     if np.isfinite(m.mean_px_error[i]) else None),
                                      rms_torque=np.where(np.isfinite(m.rms_torque[i]),
                                                          m.rms_torque[i], 0.0).tolist(),
                                      status=met.status_name(m.status[i]))
                                 for i, sc in zip(idx, scores)])


def torque_ratio(tuned: dict, base: dict) -> dict:
    """Per-joint RMS torque of the tuned over the start gains, averaged over the
    held-out members on which both stayed ``ok``."""
    pairs = [(a["rms_torque"], b["rms_torque"]) for a, b in
             zip(tuned["heldout_members"], base["heldout_members"])
             if a["status"] == b["status"] == "ok"]
    if not pairs:
        return dict(per_joint=[], members=0)
    ratio = np.mean([np.asarray(a) / np.asarray(b) for a, b in pairs], axis=0)
    return dict(per_joint=ratio.tolist(), members=len(pairs))


def rank_key(entry: dict):
    """Held-out ranking: more members ok first, then the lower mean score."""
    return (-entry["heldout_ok"], entry["heldout_mean_px_error"])


def tuned_section(theta: dict, start: ctl.ControllerParams) -> dict:
    """The [tuned] table: the tuned numbers, the rest from the start controller."""
    p = to_params(theta, start)
    vec = lambda x: [float(v) for v in np.atleast_1d(np.asarray(x))]
    return dict(a=float(p.a), D=vec(p.D), K_P=vec(p.K_P), K_D=vec(p.K_D), k_Dr=float(p.k_Dr),
                k_Pr=float(p.k_Pr), alpha_r=float(p.alpha_r), dfc_gain=float(p.dfc_gain))


def _write_tuned_config(out_dir: str, c_start: cfgmod.Config, section: dict, config_path: str):
    """tuned.toml: the starting config with the [tuned] section and the 'tuned'
    controller added, checked to load before it is written."""
    tuned_cfg = cfgmod.echo(c_start, out_dir)
    tuned_cfg["run"]["controllers"] = [*ctl.PAPER_CONTROLLERS, "tuned"]
    tuned_cfg["tuned"] = section
    text = ("# Written by jdvs tune from " + str(config_path) + "; jdvs reproduce --config accepts it "
            "and adds the 'tuned' row.\n" + cfgmod.to_toml(tuned_cfg))
    cfgmod.loads(text)
    atomic_write(os.path.join(out_dir, "tuned.toml"), text)


def _median_entry(seeds: list) -> dict:
    vals = [r["heldout_mean_px_error"] for r in seeds]
    return dict(heldout_mean_px_error=float(np.median(vals)),
                heldout_range=[float(np.min(vals)), float(np.max(vals))])


# ---------------------------------------------------------------------------
# The job.

def _runs_plan(t: cfgmod.TuneConfig) -> list:
    return ([(b, k) for b in BASELINES for k in range(t.baseline_seeds)]
            + [("tuner", k) for k in range(t.tuner_seeds)])


def _theta_maker(s: Setup) -> Callable:
    return lambda x: theta_at(s.theta0, x)


def _load_checkpoint(path: str, c: cfgmod.Config, resume: bool) -> tuple[dict, Optional[dict]]:
    """(finished runs, measured costs) of a resumed job; ({}, None) for a new
    one. Read on process 0 and handed to all; InputError naming the file when
    it is not a checkpoint of this config (its content hash: keys, URDF bytes)
    and this code."""
    if not (resume and os.path.exists(path)):
        return {}, None

    def read():
        saved = stream.read_json(path, "tune checkpoint")
        stream.check_fields(path, "tune checkpoint", saved, CHECKPOINT_FIELDS)
        for key, now in (("config_sha256", stream.config_hash(c)), ("code_version", stream.code_version())):
            if saved[key] != now:
                raise InputError(f"--resume: {path} was written for another "
                                 f"{'config' if key == 'config_sha256' else 'jdvs code version'} "
                                 f"({saved[key][:16]}, now {now[:16]}); use the config and code that "
                                 "started it, or rerun without --resume")
        for key, run in saved["runs"].items():
            if not isinstance(run, dict) or not {"x", "train_loss", "rollouts", "milestones",
                                                 "curve"} <= set(run):
                raise InputError(f"{path}: run {key!r} of the tune checkpoint is incomplete; "
                                 "remove the file, or rerun without --resume")
        return saved

    saved = distributed.broadcast_json(read)
    return saved["runs"], saved["cost"]


# what a tune checkpoint holds (checked on --resume); runs: "method/seed" -> run
CHECKPOINT_FIELDS = dict(config_sha256=str, code_version=str, config=dict, runs=dict,
                         cost=dict)


def candidates_per_call(members: int, devices: int) -> int:
    """Candidates scored per batched call by the searches: about 64 member
    rollouts, a multiple of the devices where there are several."""
    per_call = max(1, 64 // members)
    return max(1, per_call - per_call % devices) if devices > 1 else per_call


def run_all(s: Setup, done: dict, costs: Optional[dict], ckpt_path: str, echo: dict, *,
            progress: bool,
            on_run: Optional[Callable[[str, int], None]]) -> tuple[dict, dict, Callable]:
    """Every run of the plan not in ``done`` (baselines, then the tuner, by
    seed), checkpointed after each; (runs, costs, training problem of set k)."""
    t = s.config.tune
    problems = {}
    problem_of = lambda k: problems.setdefault(k, training_problem(s, k))
    per_call = candidates_per_call(len(problem_of(0).batch.members), s.devices)
    if costs is None:
        costs = measure_costs(problem_of(0), s, per_call, progress)
    for method, k in _runs_plan(t):
        key = f"{method}/{k}"
        if key in done:
            continue
        if progress:
            print(f"  tune: {method} seed {k} ...", file=sys.stderr)
        valid = training_problem(s, k, validation=True) if method == "tuner" else None
        t0 = time.perf_counter()
        with stall_report(f"tune: {method} seed {k}"):
            done[key] = run_method(method, k, problem_of(k), s, costs, per_call, valid, progress)
        done[key]["wall_s"] = time.perf_counter() - t0
        write_json(ckpt_path, dict(config_sha256=stream.config_hash(s.config),
                                   code_version=stream.code_version(), config=echo, cost=costs,
                                   runs=done))
        if on_run is not None:
            on_run(method, k)
    return done, costs, problem_of


def choose_tuner_seed(s: Setup, done: dict) -> int:
    """The tuner seed whose result has the lowest loss on the common validation
    set 0 (new noise draws of training set 0): held-out scores choose nothing."""
    t, theta_of = s.config.tune, _theta_maker(s)
    valid0 = training_problem(s, 0, validation=True)
    for k in range(t.tuner_seeds):
        run = done[f"tuner/{k}"]
        run["validation_loss"] = evaluate(valid0, theta_of(run["x"]), t, s.devices,
                                          s.config.run.periods_for_residual)[0]
    return min(range(t.tuner_seeds), key=lambda k: done[f"tuner/{k}"]["validation_loss"])


def judge(s: Setup, done: dict, devices: Optional[int], progress: bool):
    """Every run's result, and its best point at each budget milestone, on the
    held-out members in one sweep: (batch, result, {label: held-out summary})."""
    theta_of = _theta_maker(s)
    variants = {"start": None}
    for key, run in done.items():
        variants[key] = theta_of(run["x"])
        for share, x in run["milestones"].items():
            if x is not None and float(share) < 1.0:
                variants[f"{key}@{share}"] = theta_of(x)
    big, result = heldout(s.config, variants, devices, progress)
    diag = image_diagonal(big.camera)
    return big, result, {label: summarise_heldout(result, label, diag) for label in variants}


def method_entry(method: str, seeds: int, done: dict, held: dict, s: Setup) -> dict:
    """summary.json's entry of one method: the median held-out score over its
    seeds and their range, the summed statuses, one row per seed."""
    theta_of, budget = _theta_maker(s), s.config.tune.budget
    rows = []
    for k in range(seeds):
        key = f"{method}/{k}"
        run, h = done[key], held[key]
        anytime = [dict(share=float(sh), rollouts=float(sh) * budget,
                        heldout_mean_px_error=held.get(f"{key}@{sh}", h)["heldout_mean_px_error"])
                   for sh in run["milestones"]]
        rows.append(dict(seed=k, heldout_mean_px_error=h["heldout_mean_px_error"],
                         heldout_ok=h["heldout_ok"], heldout_status=h["heldout_status"],
                         train_loss=run["train_loss"], rollouts=run["rollouts"],
                         params=natural(theta_of(run["x"])), heldout_members=h["heldout_members"],
                         rms_torque_over_start=torque_ratio(h, held["start"]), anytime=anytime,
                         curve=run["curve"], wall_s=run.get("wall_s"),
                         **{k2: run[k2] for k2 in ("train_loss_terms", "refinements", "screened",
                                                    "resumed", "search_rollouts", "iterations",
                                                    "stopped", "validation_loss", "chosen")
                            if k2 in run}))
    status = {}
    for r in rows:
        for name, count in r["heldout_status"].items():
            status[name] = status.get(name, 0) + count
    return dict(_median_entry(rows), heldout_status=status,
                rollouts=float(np.max([r["rollouts"] for r in rows])), seeds=rows)


def compare(baselines: dict, tuned: dict, base: dict, method: str) -> tuple[dict, list]:
    """The acceptance ratios and the docs' table (start, baselines, tuner)."""
    best = min(baselines, key=lambda b: baselines[b]["heldout_mean_px_error"])
    ref = baselines[best]["heldout_mean_px_error"]
    n_held = len(base["heldout_members"])
    ratios = dict(
        tuned_over_best_baseline=tuned["heldout_mean_px_error"] / ref, best_baseline=best,
        tuned_worst_seed_over_best_baseline=max(r["heldout_mean_px_error"] for r in tuned["seeds"]) / ref,
        tuned_over_start=tuned["heldout_mean_px_error"] / base["heldout_mean_px_error"],
        max_rms_torque_ratio=max((max(r["rms_torque_over_start"]["per_joint"] or [0.0])
                                  for r in tuned["seeds"]), default=None),
        tuned_all_heldout_ok=all(r["heldout_ok"] == n_held for r in tuned["seeds"]))
    table = [dict(method="start gains", heldout_median_px=base["heldout_mean_px_error"],
                  heldout_range_px="-", worst_seed_ok=f"{base['heldout_ok']}/{n_held}", rollouts=0)]
    for name, e in [*baselines.items(), (f"tuned ({method})", tuned)]:
        lo, hi = e["heldout_range"]
        table.append(dict(method=name, heldout_median_px=e["heldout_mean_px_error"],
                          heldout_range_px=f"{lo:.3g}-{hi:.3g}",
                          worst_seed_ok=f"{min(r['heldout_ok'] for r in e['seeds'])}/{n_held}",
                          rollouts=e["rollouts"]))
    return ratios, table


def run_tune(config, out_dir: str, *, resume: bool = False, progress: bool = True,
             devices: Optional[int] = None, source: Optional[str] = None,
             on_run: Optional[Callable[[str, int], None]] = None) -> dict:
    """``jdvs tune``: the tuner and the baselines over their seeds, then every
    result on the held-out members; summary.json, tuned.toml and figures in
    ``out_dir``. ``checkpoint.json`` there holds every finished run; with
    ``resume`` a killed job continues after its last finished run (same config
    required). ``[tune] jacobian_cost`` > 0 fixes a Jacobian's (gradient's)
    cost in rollouts instead of measuring it: the same budget split, and so
    the same result, on every run.
    ``on_run(method, seed)`` is called after each run (tests interrupt there)."""
    t_start = time.perf_counter()
    c = cfgmod.as_config(config)
    s, t = setup(c, devices), c.tune
    config_path = source or cfgmod.source_of(config)
    os.makedirs(out_dir, exist_ok=True)
    echo = cfgmod.echo(c, out_dir)
    ckpt_path = os.path.join(out_dir, "checkpoint.json")
    done, costs = _load_checkpoint(ckpt_path, c, resume)
    done, costs, problem_of = run_all(s, done, costs, ckpt_path, echo, progress=progress, on_run=on_run)
    theta_of = _theta_maker(s)
    for key, run in done.items():  # what each result's training loss is made of
        run["train_loss_terms"] = loss_terms_at(problem_of(int(key.split("/")[1])), theta_of(run["x"]),
                                                t, s.devices, c.run.periods_for_residual)
    chosen = choose_tuner_seed(s, done)
    check = grad_check(problem_of(0), s, np.asarray(done[f"tuner/{chosen}"]["x"]))
    check["at"] = f"tuner seed {chosen}'s result, training set 0"
    big, result, held = judge(s, done, devices, progress)
    base = held["start"]
    baselines = {b: method_entry(b, t.baseline_seeds, done, held, s) for b in BASELINES}
    tuned = method_entry("tuner", t.tuner_seeds, done, held, s)
    ratios, table = compare(baselines, tuned, base, t.method)
    theta_best = _theta_maker(s)(done[f"tuner/{chosen}"]["x"])
    section = tuned_section(theta_best, s.start_params)
    _write_tuned_config(out_dir, c, section, config_path)
    tuned.update(params=natural(theta_best), tuned_section=section, chosen_seed=chosen,
                 heldout_members=held[f"tuner/{chosen}"]["heldout_members"])
    summary = dict(
        config_path=config_path, method=t.method, mode=s.mode if t.method == "adam" else "forward",
        devices=s.devices, budget=t.budget, heldout_failure_px=image_diagonal(big.camera),
        operating_range=dict(omega_range=list(t.omega_range), trajectories=list(t.trajectories)),
        members=dict(train=[m._asdict() for m in members.train_cases(c, 0)],
                     heldout=[m._asdict() for m in members.heldout_cases(c)]),
        baseline=dict(base, params=natural(s.theta0), controller=t.controller),
        baselines=baselines, search_baseline=dict(baselines["random_search"]), tuned=tuned,
        ratios=ratios, ranking=sorted([dict(label=lab, heldout_ok=h["heldout_ok"],
                                            heldout_mean_px_error=h["heldout_mean_px_error"])
                                       for lab, h in held.items() if "@" not in lab], key=rank_key),
        table=table, cost=dict(costs, peak_rss_mb=peak_rss_mb()), grad_check=check, config=echo)
    files = _figures(out_dir, summary, big, result, chosen, ratios["best_baseline"])
    summary.update(files=[os.path.basename(f) for f in files] + ["tuned.toml"],
                   wall_s=time.perf_counter() - t_start)
    write_json(os.path.join(out_dir, "summary.json"), summary)
    return summary


def _figures(out_dir, summary, big, result, chosen, best_baseline) -> list:
    from jdvs import plots

    made = [plots.save(plots.anytime_figure(summary), os.path.join(out_dir, "anytime.png"))]
    labels = {"start": "start gains", f"{best_baseline}/0": f"{best_baseline} (seed 0)",
              f"tuner/{chosen}": f"tuned (seed {chosen})"}
    first_seed = min(m.seed for m in result.members)
    traj = result.members[0].trajectory
    by_omega = {}
    for i, mem in enumerate(result.members):
        if mem.seed == first_seed and mem.trajectory == traj and mem.controller in labels:
            by_omega.setdefault(mem.omega, {})[labels[mem.controller]] = result.member_trace(i)
    what = f"held-out {traj} (seed {first_seed})"
    made.append(plots.save(plots.image_paths_figure(by_omega, what, big.camera),
                           os.path.join(out_dir, "image_paths.png")))
    made.append(plots.save(plots.image_error_figure(by_omega, what),
                           os.path.join(out_dir, "image_error.png")))
    return made


def first_update(config, devices: Optional[int] = None) -> dict:
    """The first Adam step on training set 0: the loss, its gradient (mean over
    members), theta before and after, as lists. It is what a multi-process
    run has to give exactly as one process does (benchmarks/distributed.py)."""
    import optax

    c = cfgmod.as_config(config)
    c = cfgmod.replace(c, "tune", method="adam")
    s = setup(c, devices)
    s = s._replace(checkpoint=sim.Checkpoint.per_step() if s.mode == "reverse" else s.checkpoint)
    train = training_problem(s, 0)
    theta = as_theta(s.theta0)
    loss, g, _ = value_and_gradient(train, theta, c.tune, s.devices, c.run.periods_for_residual, s.mode)
    opt = adam._optimizer(c.tune)
    updates, _ = opt.update(g, opt.init(theta), theta)
    lists = lambda tree: {k: np.asarray(v).tolist() for k, v in tree.items()}
    return dict(loss=loss, gradient=lists(g), start=lists(theta),
                theta=lists(optax.apply_updates(theta, updates)), mode=s.mode,
                members=len(train.batch.members), devices=s.devices,
                processes=distributed.process_count())


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, MB (Linux ru_maxrss)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
