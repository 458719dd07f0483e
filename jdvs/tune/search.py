"""Derivative-free methods over the box [0, 1]^d of box coordinates
(:mod:`jdvs.tune.params`): random search, a scrambled Sobol sequence, and
CMA-ES. Each spends a budget counted in forward rollouts of the training
batch (one per candidate) and returns the best candidate by training loss.

``score(xs)`` takes a list of candidates (d,) and returns their losses; it
batches them into as few rollout calls as it can.
"""

from __future__ import annotations

import math
import warnings
from typing import Callable, NamedTuple, Sequence

import numpy as np


class SearchResult(NamedTuple):
    x: np.ndarray          # best candidate (d,)
    f: float               # its training loss
    cost: float            # rollouts spent (candidates scored)
    history: list          # per scored batch: {"cost", "best_f"}
    ranked: list           # every candidate scored, best first: [(f, x), ...]
    state: object = None   # CMA-ES: the strategy, which :func:`cmaes_continue` resumes


def _scored(score: Callable, xs: Sequence[np.ndarray], history: list, cost0: float,
            best0: float) -> tuple[np.ndarray, float]:
    fs = np.asarray(score(list(xs)), dtype=np.float64)
    fs = np.where(np.isfinite(fs), fs, np.inf)
    history.append(dict(cost=cost0 + len(xs), best_f=float(min(best0, fs.min()))))
    return fs, cost0 + len(xs)


def _finish(xs: list, fs: list, cost: float, history: list, state=None) -> SearchResult:
    order = np.argsort(fs, kind="stable")
    ranked = [(float(fs[i]), np.asarray(xs[i])) for i in order]
    return SearchResult(ranked[0][1], ranked[0][0], cost, history, ranked, state)


def candidates_search(score: Callable, xs: Sequence[np.ndarray], chunk: int) -> SearchResult:
    """Score the given candidates, ``chunk`` at a time (for the anytime history)."""
    history, all_f, cost, best = [], [], 0.0, math.inf
    for lo in range(0, len(xs), chunk):
        fs, cost = _scored(score, xs[lo:lo + chunk], history, cost, best)
        all_f += list(fs)
        best = min(best, float(fs.min()))
    return _finish(list(xs), all_f, cost, history)


def random_candidates(d: int, n: int, seed: int) -> list:
    """n points uniform in [0, 1]^d (log-uniform over the box in natural units)."""
    rng = np.random.default_rng(seed)
    return list(rng.uniform(0.0, 1.0, size=(n, d)))


def sobol_candidates(d: int, n: int, seed: int) -> list:
    """The first n points of a scrambled Sobol sequence in [0, 1]^d
    (scipy.stats.qmc; its balance warning for n not a power of 2 is silenced:
    the budget decides n)."""
    from scipy.stats import qmc

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return list(qmc.Sobol(d, scramble=True, seed=seed).random(n)) if n > 0 else []


def random_search(score: Callable, x_start: np.ndarray, budget: int, seed: int,
                  chunk: int) -> SearchResult:
    """The start point and budget - 1 uniform draws over the box."""
    xs = [np.asarray(x_start)] + random_candidates(len(x_start), max(budget - 1, 0), seed)
    return candidates_search(score, xs[:max(budget, 1)], chunk)


def cmaes(score: Callable, x_start: np.ndarray, budget: int, seed: int,
          sigma0: float = 0.25) -> SearchResult:
    """CMA-ES (the ``cma`` package) from ``x_start`` with sigma0 a quarter of the
    box's width, its default population, bounded to the box; generations until
    the next would exceed the budget. The result's ``state`` resumes it
    (:func:`cmaes_continue`)."""
    import cma

    es = cma.CMAEvolutionStrategy(np.asarray(x_start, dtype=np.float64), sigma0,
                                  {"bounds": [0.0, 1.0], "seed": int(seed) + 1, "verbose": -9})
    found = _generations(es, score, budget)
    if not found.ranked:  # a budget below one population: the start point alone
        history = []
        fs, cost = _scored(score, [np.asarray(x_start)], history, 0.0, math.inf)
        return _finish([np.asarray(x_start)], list(fs), cost, history, es)
    return found


def cmaes_continue(state, score: Callable, budget: float) -> SearchResult:
    """More generations of the CMA-ES run ``state`` (a :func:`cmaes` result's),
    until the next would exceed ``budget`` rollouts; the new candidates only.
    The run goes on with its mean, step size and covariance: a longer search,
    not a restart."""
    return _generations(state, score, budget)


def _generations(es, score: Callable, budget: float) -> SearchResult:
    history, xs_all, fs_all, cost, best = [], [], [], 0.0, math.inf
    while cost + es.popsize <= budget and not es.stop():
        xs = [np.asarray(x) for x in es.ask()]
        fs, cost = _scored(score, xs, history, cost, best)
        best = min(best, float(fs.min()))
        # cma minimises; an infinite loss (a non-finite member) ranks last
        es.tell(xs, list(np.where(np.isfinite(fs), fs, 1e300)))
        xs_all += xs
        fs_all += list(fs)
    if not xs_all:
        return SearchResult(None, math.inf, 0.0, history, [], es)
    return _finish(xs_all, fs_all, cost, history, es)
