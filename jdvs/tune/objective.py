"""What every tuning method minimises, and the held-out score.

Training score of one member i (px^2), the sum of squares of its residual
vector r_i (:func:`residuals`):

    S_i = mean_k |e_ik|^2                                  tracking: per-sample image error
        + w_tau mean_j relu(rho_ij - 1 - tol)^2            RMS torque over the start gains'
        + w_sat mean_j relu(peak_ij / tau_max_j - 0.9)^2   (if w_sat > 0)
        + w_per rho_i^2                                    periodicity residual (if w_per > 0)
        + w_hor sum_modes relu(log(n_hor / T) - log(sigma_mode))^2   horizon bound
        + d^2 mean_k [relu(1 - b_ik / m_px)^2 + relu(1 - l_ik / m_q)^2 + relu(2 v_ik - 1)^2]
        + 5 d^2 [member failed]

with e_ik the image error of sample k (px, mean over points), d the image
diagonal (px), b_ik the features' distance to the image border (px; < 0
outside), l_ik the joints' distance to their limits (rad), v_ik
= max|qd| / divergence_qd. The margin terms are smooth and keep a gradient
that points back into the image and away from the limits; the failure term
(out_of_view, joint_limit, diverged) makes a failed member score above any
member that stays ok, whose tracking and margin terms are each at most d^2.
The horizon bound's modes are the *current* gains' slowest: per image row,
the slowest decay rate of the error ODE e'' + K_D e' + K_P e = 0, and (when
k_Dr is tuned) the null-space damping's k_Dr / lambda_max(M(q0)), the decay
rate of a self-motion under joint damping alone. The bound asks the
training horizon T to hold ``horizon_modes`` time constants of each, so that
a slow mode cannot hide beyond the rollout. The training loss is mean_i S_i; every
method (random search, CMA-ES, Levenberg-Marquardt, Adam) minimises it on
the same members.

Held-out score of a member: its mean pixel error, or the image diagonal d if
it failed (never its pre-failure error, never NaN); methods rank by members
ok, then by the mean score.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from jdvs import batch as bt
from jdvs import config as cfgmod
from jdvs import distributed
from jdvs import dynamics as dyn
from jdvs import metrics as met
from jdvs import runner, sim
from jdvs.tune.params import theta_from_unit, to_params

Array = jax.Array
FAILURE_FACTOR = math.sqrt(5.0)  # the failure residual, in image diagonals (see the module doc)


class Problem(NamedTuple):
    """A set of members to score: the batch and each member's torque reference."""

    batch: bt.Batch
    ref_rms: np.ndarray  # (B, n) N m, RMS torque of the start gains


def image_diagonal(camera) -> float:
    """The image diagonal, px (800 for 640 x 480): a failed member's held-out score."""
    return float(math.hypot(float(camera.width), float(camera.height)))


def slow_rate(K_P: Array, K_D: Array) -> Array:
    """Slowest decay rate (1/s) of e'' + K_D e' + K_P e = 0, per image row:
    K_D / 2 when underdamped, else K_P / (K_D / 2 + sqrt(K_D^2 / 4 - K_P))
    (the slow real root, in the form that does not cancel)."""
    disc = 0.25 * K_D * K_D - K_P
    root = jnp.sqrt(jnp.where(disc > 0, disc, 1.0))
    return jnp.where(disc > 0, K_P / (0.5 * K_D + root), 0.5 * K_D)


def residuals(out: sim.Rollout, m: met.Metrics, p, camera, scenario: sim.Scenario, realism,
              ref_rms: Array, settings: sim.SimSettings, t: cfgmod.TuneConfig,
              inertia_max: Array) -> Array:
    """r_i of one member (px), with sum(r_i^2) = S_i of the module doc. Non-finite
    entries are zeroed and the member counts as failed."""
    tr = out.trace
    diag = jnp.hypot(camera.width, camera.height).astype(tr.e.dtype)
    live = (tr.t >= scenario.transient - 0.5 * settings.dt).astype(tr.e.dtype)
    w = live / jnp.sqrt(jnp.maximum(jnp.sum(live), 1.0))          # mean over the window
    k = tr.e.shape[-1] // 2
    n = tr.q.shape[-1]
    parts = [(tr.e * w[:, None] / math.sqrt(k)).reshape(-1)]      # |e_p|^2 averaged over points
    rms = jnp.where(jnp.isfinite(m.rms_torque), m.rms_torque, 0.0)
    parts.append(math.sqrt(t.torque_weight / n) * jax.nn.relu(rms / ref_rms - 1.0 - t.torque_tolerance))
    if t.saturation_weight > 0:
        finite = jnp.isfinite(realism.tau_max)
        frac = jnp.where(finite, m.peak_torque / jnp.where(finite, realism.tau_max, 1.0), 0.0)
        frac = jnp.where(jnp.isfinite(frac), frac, 0.0)
        parts.append(math.sqrt(t.saturation_weight / n) * jax.nn.relu(frac - 0.9))
    if t.periodicity_weight > 0:
        rho = m.periodicity_residual
        parts.append(math.sqrt(t.periodicity_weight) * jnp.where(jnp.isfinite(rho), rho, 0.0)[None])
    if t.horizon_weight > 0:
        need = math.log(t.horizon_modes / t.train_duration)
        rates = slow_rate(p.K_P, p.K_D)
        if "k_Dr" in t.params:
            rates = jnp.concatenate([rates, (p.k_Dr / inertia_max)[None]])
        parts.append(math.sqrt(t.horizon_weight) * jax.nn.relu(need - jnp.log(rates)))
    u, v = tr.s[:, 0::2], tr.s[:, 1::2]
    border = jnp.min(jnp.minimum(jnp.minimum(u, camera.width - u), jnp.minimum(v, camera.height - v)),
                     axis=1)
    parts.append(diag * w * jax.nn.relu(1.0 - border / t.border_margin_px))
    to_limit = jnp.minimum(tr.q - scenario.q_min, scenario.q_max - tr.q)
    to_limit = jnp.min(jnp.where(jnp.isfinite(to_limit), to_limit, jnp.inf), axis=1)
    near = jnp.where(jnp.isfinite(to_limit), jax.nn.relu(1.0 - to_limit / t.limit_margin), 0.0)
    parts.append(diag * w * near)
    speed = jnp.max(jnp.abs(tr.qd), axis=1) / settings.divergence_qd
    parts.append(diag * w * jax.nn.relu(2.0 * speed - 1.0))
    r = jnp.concatenate(parts)
    finite = jnp.isfinite(r)
    failed = met.failed(m.status) | ~jnp.all(finite)
    r = jnp.where(finite, r, 0.0)
    r = jnp.concatenate([r, (FAILURE_FACTOR * diag * failed)[None].astype(r.dtype)])
    sizes = term_sizes(tr.e.shape[0], tr.e.shape[1], n, p.K_P.shape[-1], t)
    assert r.shape == (sum(sizes.values()),), (r.shape, sizes)  # term_sizes is the layout
    return r


def term_sizes(samples: int, rows: int, n: int, gain_rows: int, t: cfgmod.TuneConfig) -> dict:
    """The layout of r_i (:func:`residuals`): each term's name and number of
    entries, in order, for ``samples`` recorded samples of ``rows`` image rows,
    n joints and ``gain_rows`` rows of K_P."""
    sizes = {"tracking": samples * rows, "torque": n}
    if t.saturation_weight > 0:
        sizes["saturation"] = n
    if t.periodicity_weight > 0:
        sizes["periodicity"] = 1
    if t.horizon_weight > 0:
        sizes["horizon"] = gain_rows + ("k_Dr" in t.params)
    sizes.update(border=samples, joint_limit=samples, speed=samples, failure=1)
    return sizes


def loss_terms(r: np.ndarray, sizes: dict) -> dict:
    """The training loss split by term (px^2): for each term of ``sizes``, the
    mean over members of its sum of squares in r (B, L), the rows r_i of the
    members. The terms add up to the loss."""
    r = np.asarray(r, dtype=np.float64).reshape(r.shape[0], -1)
    ends = np.cumsum(list(sizes.values()))
    return {name: float(np.mean(np.sum(r[:, end - size:end] ** 2, axis=1)))
            for (name, size), end in zip(sizes.items(), ends)}


def heldout_scores(m: met.Metrics, diag: float) -> np.ndarray:
    """Each held-out member's score (px): its mean pixel error, the image
    diagonal if it failed (or has no finite error)."""
    err = np.asarray(m.mean_px_error, dtype=np.float64)
    bad = np.asarray(met.failed(np.asarray(m.status))) | ~np.isfinite(err)
    return np.where(bad, diag, err)


# ---------------------------------------------------------------------------
# Batched, compiled evaluations.

def _member_fn(settings: sim.SimSettings, n_periods: int, t: cfgmod.TuneConfig):
    def f(theta, plant, model, camera, params, scenario, realism, ref_rms):
        p = to_params(theta, params)
        out = sim.rollout(plant, model, camera, p, scenario, settings, realism)
        m = met.compute_metrics(out, scenario.path.period, n_periods)
        inertia_max = jnp.max(jnp.linalg.eigvalsh(dyn.mass_matrix(model, scenario.q0)))
        return residuals(out, m, p, camera, scenario, realism, ref_rms, settings, t, inertia_max), m
    return f


_BATCHED = (True, False, False, True, True, True, True)  # plant, model, camera, params, scen, real, ref


@functools.lru_cache(maxsize=16)
def forward_fn(settings: sim.SimSettings, n_periods: int, t: cfgmod.TuneConfig, devices: int,
               theta_per_member: bool):
    """(S_i, metrics_i) per member; theta shared or one per member (searches).
    Cached (settings and config are frozen, hashable): one compilation per shape."""
    f = _member_fn(settings, n_periods, t)

    def score(theta, *args):
        r, m = f(theta, *args)
        return jnp.sum(r * r), m

    return runner.over_members(score, (theta_per_member,) + _BATCHED, devices)[0]


@functools.lru_cache(maxsize=16)
def residual_fn(settings: sim.SimSettings, n_periods: int, t: cfgmod.TuneConfig, devices: int):
    """(r_i, metrics_i) per member at one shared theta (Levenberg-Marquardt's trial points)."""
    return runner.over_members(_member_fn(settings, n_periods, t), (False,) + _BATCHED, devices)[0]


def _unravel(layout: tuple):
    """The unflatten of a theta with ``layout`` ((name, size), ...) (sorted names)."""
    template = {name: jnp.zeros(shape) for name, _, shape in layout}
    return ravel_pytree(template)[1]


def layout_of(theta: dict) -> tuple:
    """The hashable shape of a theta: ((name, size, shape), ...), names sorted."""
    return tuple((k, int(np.size(theta[k])), tuple(np.shape(theta[k]))) for k in sorted(theta))


@functools.lru_cache(maxsize=16)
def jacobian_fn(settings: sim.SimSettings, n_periods: int, t: cfgmod.TuneConfig, devices: int,
                layout: tuple):
    """(r_i, dr_i/dx, metrics_i) per member, x the flat box coordinates
    (:func:`jdvs.tune.params.theta_from_unit`), in forward mode (one jvp per
    scalar, batched by jacfwd). A member whose Jacobian is not finite gets
    zero rows: one bad member never poisons the step."""
    f = _member_fn(settings, n_periods, t)
    unravel = _unravel(layout)

    def jac(x, *args):
        def r_of(v):
            r, m = f(theta_from_unit(unravel(v)), *args)
            return r, (r, m)

        J, (r, m) = jax.jacfwd(r_of, has_aux=True)(x)
        return r, jnp.where(jnp.all(jnp.isfinite(J)), J, 0.0), m

    return runner.over_members(jac, (False,) + _BATCHED, devices)[0]


@functools.lru_cache(maxsize=16)
def gradient_fn(settings: sim.SimSettings, n_periods: int, t: cfgmod.TuneConfig, devices: int,
                mode: str):
    """(S_i, metrics_i, dS_i/dtheta) per member (Adam). A member whose loss or
    gradient is not finite gets a zero gradient and still counts in the mean
    over members (it is not dropped); a failed member with finite numbers keeps
    its margin terms' gradient."""
    f = _member_fn(settings, n_periods, t)

    def score(theta, *args):
        r, m = f(theta, *args)
        return jnp.sum(r * r), m

    def reverse(theta, *args):
        (loss, m), g = jax.value_and_grad(score, has_aux=True)(theta, *args)
        return loss, m, g

    def forward(theta, *args):
        flat, unravel = ravel_pytree(theta)

        def loss_and_aux(v):
            loss, m = score(unravel(v), *args)
            return loss, (loss, m)

        jac, (loss, m) = jax.jacfwd(loss_and_aux, has_aux=True)(flat)
        return loss, m, unravel(jac)

    vg = reverse if mode == "reverse" else forward

    def masked(theta, *args):
        loss, m, g = vg(theta, *args)
        ok = jnp.isfinite(loss) & jnp.all(jnp.isfinite(ravel_pytree(g)[0]))
        return loss, m, jax.tree.map(lambda x: jnp.where(ok, x, 0.0), g)

    return runner.over_members(masked, (False,) + _BATCHED, devices)[0]


def args_of(problem: Problem):
    b = problem.batch
    return (b.plant, b.model, b.camera, b.params, b.scenario, b.realism, jnp.asarray(problem.ref_rms))


def call(fn, theta, args, theta_per_member: bool = False):
    """``fn(theta, *args)`` with this process's rows of the member axes
    (:func:`jdvs.distributed.process_rows`; all of them in one process), and
    every member's outputs back as numpy on every process."""
    rows = distributed.process_rows(len(args[-1]))
    mine = lambda tree: jax.tree.map(lambda x: x[rows], tree)
    local = [mine(a) if b else a for a, b in zip(args, _BATCHED)]
    return distributed.gather(fn(mine(theta) if theta_per_member else theta, *local))


def evaluate(problem: Problem, theta: dict, t: cfgmod.TuneConfig, devices: int,
             n_periods: int) -> tuple[float, met.Metrics]:
    """The training loss mean_i S_i(theta) and the members' metrics."""
    fn = forward_fn(runner.rollout_settings(problem.batch), n_periods, t, devices, False)
    loss, m = call(fn, theta, args_of(problem))
    return float(np.mean(loss)), m


def value_and_gradient(problem: Problem, theta: dict, t: cfgmod.TuneConfig, devices: int,
                       n_periods: int, mode: str) -> tuple[float, dict, met.Metrics]:
    """The loss, its gradient in theta and the members' metrics (one batched
    call). The mean over members is taken on the host from every member's
    gradient, so that any split over devices and processes gives the same number."""
    fn = gradient_fn(runner.rollout_settings(problem.batch), n_periods, t, devices, mode)
    loss, m, g = call(fn, theta, args_of(problem))
    return float(np.mean(loss)), jax.tree.map(lambda x: jnp.asarray(np.mean(x, axis=0)), g), m


def jacobian_settings(settings: sim.SimSettings, t: cfgmod.TuneConfig, exact: bool) -> sim.SimSettings:
    """The rollout's settings for the residuals' Jacobian: truncated sensitivities
    over ``[tune] sensitivity_window`` seconds, or the exact derivative."""
    window = 0 if exact else int(round(t.sensitivity_window / settings.dt))
    window = 0 if window >= settings.steps else window - window % settings.record_every
    return dataclasses.replace(settings, sensitivity_window=max(window, 0))


def residuals_and_jacobian(problem: Problem, x: np.ndarray, layout: tuple, t: cfgmod.TuneConfig,
                           devices: int, n_periods: int,
                           exact: bool = True) -> tuple[np.ndarray, np.ndarray, met.Metrics]:
    """The stacked residual vector R(x) = [r_1; ...; r_B] / sqrt(B) (so that
    |R|^2 is the training loss) and its Jacobian in the box coordinates x:
    exact, or (``exact=False``) with sensitivities truncated to
    ``[tune] sensitivity_window`` (:func:`jacobian_settings`; R is the same)."""
    settings = jacobian_settings(runner.rollout_settings(problem.batch), t, exact)
    fn = jacobian_fn(settings, n_periods, t, devices, layout)
    r, J, m = call(fn, jnp.asarray(x), args_of(problem))
    B = r.shape[0]
    return (np.asarray(r).reshape(-1) / math.sqrt(B), np.asarray(J).reshape(-1, J.shape[-1]) / math.sqrt(B),
            m)


def residuals_at(problem: Problem, theta: dict, t: cfgmod.TuneConfig, devices: int,
                 n_periods: int) -> np.ndarray:
    """The stacked residual vector R(theta) of :func:`residuals_and_jacobian`, without the Jacobian."""
    fn = residual_fn(runner.rollout_settings(problem.batch), n_periods, t, devices)
    r, _ = call(fn, theta, args_of(problem))
    return np.asarray(r).reshape(-1) / math.sqrt(r.shape[0])


def loss_terms_at(problem: Problem, theta: dict, t: cfgmod.TuneConfig, devices: int,
                  n_periods: int) -> dict:
    """The training loss at theta split by term (:func:`loss_terms`), from the
    residual program that Levenberg-Marquardt's trial points use."""
    b = problem.batch
    R = residuals_at(problem, theta, t, devices, n_periods).reshape(len(b.members), -1)
    settings = runner.rollout_settings(b)
    samples = settings.steps // settings.record_every
    sizes = term_sizes(samples, b.scenario.path.centre.shape[-1], problem.ref_rms.shape[-1],
                       np.shape(to_params(theta, bt.member(b.params, 0)).K_P)[-1], t)
    return loss_terms(R * math.sqrt(len(b.members)), sizes)


def scores_per_candidate(problem: Problem, thetas: list, t: cfgmod.TuneConfig, devices: int,
                         n_periods: int, per_call: int) -> np.ndarray:
    """The training loss of each theta in ``thetas``, ``per_call`` candidates
    (times the problem's members) per batched call; the last call is padded
    with repeats, which are not counted."""
    B = len(problem.batch.members)
    fn = forward_fn(runner.rollout_settings(problem.batch), n_periods, t, devices, True)
    args = args_of(problem)
    tiled = [a if not b else jax.tree.map(lambda x: jnp.tile(x, (per_call,) + (1,) * (x.ndim - 1)), a)
             for a, b in zip(args, _BATCHED)]
    losses = []
    for lo in range(0, len(thetas), per_call):
        chunk = thetas[lo:lo + per_call]
        chunk = chunk + [chunk[-1]] * (per_call - len(chunk))
        theta_b = jax.tree.map(lambda *x: jnp.repeat(jnp.stack(x), B, axis=0), *chunk)
        loss, _ = call(fn, theta_b, tiled, theta_per_member=True)
        losses += list(np.asarray(loss).reshape(per_call, B).mean(axis=1))
    return np.asarray(losses[:len(thetas)])
