"""Levenberg-Marquardt with a trust region, for residual vectors that cost
a batched rollout each.

Minimises f(x) = |r(x)|^2 inside the box lower <= x <= upper. From x with
residual r and Jacobian J, the step p solves

    min |r + J p|^2   subject to  |p| <= Delta,

i.e. p(lam) = -(J^T J + lam I)^-1 J^T r with lam = 0 if the Gauss-Newton step
fits in the region, else the lam with |p(lam)| = Delta (Moré's condition,
found by bisection on log lam through the SVD of J), then clipped into the
box. The step is taken when the actual decrease over the predicted one,
rho = (f(x) - f(x + p)) / (|r|^2 - |r + J p|^2), exceeds ``ACCEPT``; Delta
shrinks to |p| / 4 when rho < 1/4 and doubles when rho > 3/4 and the step
reached the region's edge. A coordinate on a face of the box whose descent
points outwards is held there for the step (an active set), so that a cut
step does not stall the others. A linear problem is solved in one step when the
first region holds the solution. A Jacobian costs about as many rollouts as
there are unknowns (forward mode), a trial point one: between Jacobians the
model is kept current by Broyden's secant updates from the trial points
(as MINPACK's hybrid methods do), and the exact Jacobian is recomputed when
the model has gone stale. Rejected trials at the point of the last exact
Jacobian do not make it stale: the exact Jacobian there is kept and put back
(free) in place of the secant-updated model, and only the radius shrinks,
so that a refinement whose first trials overshoot neither pays for the same
Jacobian twice nor reads as stalled. A trial whose secant misses the model by more
than SECANT_JUMP times the model's own change, |dr - J p| > 10 |J p|, is
not used: the residual jumped there (a member left the image, the torque
bound's wall), and a secant through a jump would bend the model for the
shorter steps that follow (``benchmarks/tune_secant.py`` compares the
rules from each example arm's start gains: ``results/tune/secant.json``).

Our own small solver rather than optimistix or jaxopt: the residuals and the
Jacobian come from batched, sharded (possibly multi-process) rollouts that
are gathered on the host, and the solve is d x d with d ~ 10, so nothing
gains from tracing the solver; what matters is counting each evaluation
against a budget, which this loop does.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import numpy as np

ACCEPT = 1e-4
SECANT_JUMP = 10.0  # a secant this many times |J p| off the model crosses a jump: not used


class LMResult(NamedTuple):
    x: np.ndarray
    f: float                 # |r(x)|^2
    cost: float              # evaluations spent, in forward-rollout units
    history: list            # one row per evaluation: {"cost", "f", "best_f", "accepted"}
    stopped: str             # "converged" | "budget" | "stalled" | "checked"


def trust_region_step(r: np.ndarray, J: np.ndarray, delta: float) -> np.ndarray:
    """argmin |r + J p| subject to |p| <= delta (the minimum-norm Gauss-Newton
    step if it fits)."""
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    g = U.T @ r
    keep = s > s[0] * 1e-12 if s.size and s[0] > 0 else np.zeros_like(s, dtype=bool)
    step = lambda lam: -Vt.T @ np.where(keep, s * g / (s * s + lam), 0.0)
    p = step(0.0)
    if np.linalg.norm(p) <= delta:
        return p
    lo, hi = -30.0, 2.0 * np.log10(max(s[0], 1e-300)) + 30.0  # |p(lam)| falls with lam
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if np.linalg.norm(step(10.0 ** mid)) > delta:
            lo = mid
        else:
            hi = mid
    return step(10.0 ** hi)


def _free_step(x, r, J, delta, lower, upper) -> np.ndarray:
    """The trust-region step over the coordinates not held by the box: a
    coordinate on a face whose descent direction points out stays (the
    active set), so that the others still move when the full step is cut."""
    g = J.T @ r
    held = ((x <= lower) & (g > 0)) | ((x >= upper) & (g < 0))
    p = np.zeros_like(x)
    if np.any(~held):
        p[~held] = trust_region_step(r, J[:, ~held], delta)
    return p


def _model_step(x, r, J, f, delta, lower, upper, xtol, ftol):
    """("step" | "cut" | "converged", the step p in the box, the model's
    predicted decrease |r|^2 - |r + J p|^2)."""
    free = _free_step(x, r, J, delta, lower, upper)
    p = np.clip(x + free, lower, upper) - x
    lin = r + J @ p
    predicted = f - float(lin @ lin)
    if np.linalg.norm(p) <= xtol * (1.0 + np.linalg.norm(x)):
        return "converged", p, predicted
    if predicted <= ftol * max(f, 1e-300):
        return ("converged" if np.array_equal(p, free) or delta < xtol else "cut"), p, predicted
    return "step", p, predicted


def _radius(rho: float, norm_p: float, delta: float) -> float:
    """The next trust radius: |p| / 4 after a poor model fit, 2 Delta after a
    good one that reached the edge, else Delta."""
    if rho < 0.25:
        return 0.25 * norm_p
    return 2.0 * delta if rho > 0.75 and norm_p >= 0.99 * delta else delta


def broyden_update(J: np.ndarray, p: np.ndarray, dr: np.ndarray) -> np.ndarray:
    """Broyden's rank-one secant update: the J' nearest J (Frobenius) with
    J' p = dr, J' = J + (dr - J p) p^T / (p^T p)."""
    return J + np.outer(dr - J @ p, p) / float(p @ p)


def secant_fits(J: np.ndarray, p: np.ndarray, dr: np.ndarray, accepted: bool) -> bool:
    """Whether the residual change dr over the trial step p updates the model
    J: when it is the secant of a smooth residual, |dr - J p| <= SECANT_JUMP
    |J p|, whether or not the trial was ``accepted``."""
    return float(np.linalg.norm(dr - J @ p)) <= SECANT_JUMP * float(np.linalg.norm(J @ p))


def _trial(residual, x, r, f, J, p, predicted, delta, secant_rule):
    """The residual at the trial point x + p and what it makes of the model:
    (r_trial, f_trial, accepted, the model J secant-updated where the rule
    allows, the next trust radius)."""
    r_trial = np.asarray(residual(x + p), dtype=np.float64)
    finite = bool(np.all(np.isfinite(r_trial)))
    f_trial = float(r_trial @ r_trial) if finite else np.inf
    rho = (f - f_trial) / predicted
    accepted = rho > ACCEPT
    J = broyden_update(J, p, r_trial - r) if finite and secant_rule(J, p, r_trial - r, accepted) else J
    return r_trial, f_trial, accepted, J, _radius(rho, float(np.linalg.norm(p)), delta)


def levenberg_marquardt(residual: Callable[[np.ndarray], np.ndarray],
                        residual_and_jacobian: Callable[[np.ndarray], tuple],
                        x0: np.ndarray, *, budget: float, jacobian_cost: float,
                        residual_cost: float = 1.0, lower=-np.inf, upper=np.inf,
                        delta0: float = 1.0, xtol: float = 1e-10, ftol: float = 1e-15,
                        refresh_after: Optional[int] = None, refresh_rejections: int = 3,
                        stall_ratio: float = 0.0, secant_rule: Callable[..., bool] = secant_fits,
                        check: Optional[Callable[[np.ndarray, float], bool]] = None, check_cost: float = 0.0,
                        on_evaluation: Optional[Callable[[dict], None]] = None) -> LMResult:
    """Minimise |r(x)|^2 from ``x0`` in the box, spending at most ``budget``
    (a Jacobian costs ``jacobian_cost``, a trial point ``residual_cost``);
    ``residual(x)`` -> r, ``residual_and_jacobian(x)`` -> (r, J). The
    Jacobian is recomputed after ``refresh_rejections`` rejected steps in a
    row or ``refresh_after`` accepted ones (default: twice the unknowns),
    Broyden-updated between (module doc); rejections at the point of the last
    exact Jacobian put that Jacobian back instead of recomputing it. Before a new Jacobian the run stops
    ("stalled") if ``stall_ratio`` > 0 and the loss fell by less than that
    fraction since the last one, or ("checked") if ``check(x, f)`` (costing
    ``check_cost``, a caller's early stopping) says not to go on;
    ``secant_rule(J, p, dr, accepted)``: which trials update the model."""
    lower, upper = (np.broadcast_to(np.asarray(b, dtype=np.float64), np.shape(x0)) for b in (lower, upper))
    x = np.clip(np.asarray(x0, dtype=np.float64), lower, upper)
    refresh_after = 2 * x.size if refresh_after is None else refresh_after
    history = []
    if budget < jacobian_cost:
        return LMResult(x, np.inf, 0.0, history, "budget")
    r, J = residual_and_jacobian(x)
    J_exact = J  # the exact Jacobian at x while no step has been accepted since it
    f = f_jacobian = f_trial = best_f = float(r @ r)
    cost = jacobian_cost

    def log(accepted, kind):
        history.append(dict(cost=cost, f=f_trial, best_f=best_f, accepted=accepted, kind=kind))
        if on_evaluation is not None:
            on_evaluation(history[-1])

    log(True, "jacobian")
    delta, stopped, rejected, accepted_since = delta0, "budget", 0, 0
    while cost + residual_cost <= budget:
        if rejected >= refresh_rejections and accepted_since == 0:
            J, rejected = J_exact, 0  # x has not moved: its exact Jacobian is known
        stale = rejected >= refresh_rejections or accepted_since >= refresh_after
        if stale and cost + check_cost + jacobian_cost + residual_cost <= budget:
            if stall_ratio > 0 and f > (1.0 - stall_ratio) * f_jacobian:
                stopped = "stalled"
                break
            if check is not None:
                cost += check_cost
                if not check(x, f):
                    stopped = "checked"
                    break
            r, J = residual_and_jacobian(x)
            J_exact = J
            f = f_jacobian = float(r @ r)
            cost += jacobian_cost
            rejected = accepted_since = 0
            f_trial = f
            log(False, "jacobian")
        what, p, predicted = _model_step(x, r, J, f, delta, lower, upper, xtol, ftol)
        if what == "converged":
            stopped = "converged"
            break
        if what == "cut":
            # the box cut the step into one the model does not favour
            delta = 0.5 * float(np.linalg.norm(p))
            continue
        r_trial, f_trial, accepted, J, delta = _trial(residual, x, r, f, J, p, predicted, delta,
                                                      secant_rule)
        cost += residual_cost
        if accepted:
            x, r, f = x + p, r_trial, f_trial
            best_f = min(best_f, f)
            rejected, accepted_since = 0, accepted_since + 1
        else:
            rejected += 1
        log(bool(accepted), "trial")
        if delta < xtol:
            stopped = "stalled"
            break
    return LMResult(x, f, cost, history, stopped)
