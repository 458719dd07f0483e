"""``jdvs tune``: the controller's numbers by gradient descent through the
differentiable closed loop (noise, latency, model mismatch included).

The tuned numbers theta (``[tune] params``, a subset of K_P, K_D, D, a,
k_Dr, alpha_r, lambda = dfc_gain) are optimised in unconstrained coordinates z:

    K_P, K_D (per image row), k_Dr, alpha_r, lambda = exp(z)        (> 0)
    D = exp(z - mean(z))          (> 0, geometric mean 1: tau does not change when D is scaled)
    a = 1 + 2 tanh(z)             (in (-1, 3); W = M^(-a/2) D M^(-a/2) is SPD for every real a)

A start value of 0 (a term switched off) is replaced by ``FLOORS``. The
objective over the training members i (trajectories x omegas x seeds) is

    J = mean_i [ e_i + w_tau mean_j relu(r_ij - 1 - tol)^2
                     + w_sat mean_j relu(peak_ij / tau_max_j - 0.9)^2 + w_per rho_i ]

with e_i the mean pixel error (px), r_ij the RMS torque of joint j over the
start gains' on the same member, peak_ij the peak torque and rho_i the
periodicity residual (rad). Training uses the smooth variants of the
non-smooth non-idealities (saturation through a tanh above 0.8 tau_max, straight-through
quantisation).
Training and validation run with ``freeze_on = "divergence"``: a member
that leaves the image or a joint limit goes on, and its error and gradient
still count (so that they point back); a diverged member scores
``diverged_loss`` px with zero gradient, and a
member whose gradient is not finite is dropped from the mean: one bad member
never poisons the step.

Gradients: reverse mode through the checkpointed rollout (nested three
levels deep when the DFC ring buffer is in the carry) or forward mode (one jvp per scalar), per
member under vmap, sharded over the devices like sweeps. The optimiser is
optax adam with a cosine schedule after global-norm clipping; early stopping
on validation members (new seeds of the training cases); a checkpoint of
parameters and optimiser state every few steps, from which ``--resume``
continues exactly.

Baselines on held-out members (other paths, speeds and seeds, the config's
own non-idealities): the start gains (the paper's), and a random search over
the same parameters given the tuner's rollout budget, a gradient counted as
its measured cost in forward rollouts.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import sys
import time
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from jdvs import config as cfgmod
from jdvs import distributed
from jdvs import law as ctl
from jdvs import metrics as met
from jdvs import batch as bt
from jdvs import runner, sim
from jdvs.files import atomic_write, write_json

Array = jax.Array

A_MID, A_HALF = 1.0, 2.0        # a = A_MID + A_HALF tanh(z), in (-1, 3)
# Start values used where the config switches a tuned term off (0 has no log).
# alpha_r multiplies grad w of the image Jacobian, ~1e6 px^2/rad^3 on paper_3r: 1e-3 would
# be ~1e3 N m, so its floor and search box sit far lower than the others.
FLOORS = {"k_Dr": 1e-3, "alpha_r": 1e-6, "dfc_gain": 0.05}
# Random-search box in natural units: log-uniform (positive numbers), uniform (a).
SEARCH_RANGES = {"K_P": (1e-2, 1e3), "K_D": (1e-1, 1e2), "D": (0.1, 10.0), "a": (-0.9, 2.9),
                 "k_Dr": (1e-3, 10.0), "alpha_r": (1e-8, 1e-4), "dfc_gain": (1e-2, 10.0)}
HELDOUT_SEED0, VALIDATION_SEED0 = 2000, 1000
# 'auto': forward mode for 2 scalars measured 4.0 rollouts, reverse 9.8 (results/bench, batch
# 1024); the per-scalar slope is from that one point, not measured at other counts
FORWARD_MODE_MAX_SCALARS = 4


# ---------------------------------------------------------------------------
# Parameters.

def values(theta: dict) -> dict:
    """The tuned numbers in their units from unconstrained ``theta``."""
    out = {}
    for name, z in theta.items():
        if name == "D":
            out["D"] = jnp.exp(z - jnp.mean(z))
        elif name == "a":
            out["a"] = A_MID + A_HALF * jnp.tanh(z)
        else:
            out[name] = jnp.exp(z)
    return out


def to_params(theta: dict, base: ctl.ControllerParams) -> ctl.ControllerParams:
    """The controller with the tuned numbers from unconstrained ``theta``."""
    return base.replace(**values(theta))


def from_params(params: ctl.ControllerParams, names) -> dict:
    """Unconstrained theta of one controller (inverse of :func:`to_params`);
    a value of 0 starts at ``FLOORS``."""
    nat = {}
    for name in names:
        x = np.asarray(getattr(params, name), dtype=np.float64)
        nat[name] = np.where(x > 0, x, FLOORS.get(name, 1e-3)) if name not in ("a", "D") else x
    return to_theta(nat)


def as_theta(values: dict) -> dict:
    """theta as float64 arrays of fixed type (a Python float would be weakly
    typed and make every jitted function compile again)."""
    return {k: jnp.asarray(np.asarray(v, dtype=np.float64)) for k, v in values.items()}


def to_theta(nat: dict) -> dict:
    """Unconstrained theta from numbers in their units (a is clipped into (-1, 3))."""
    out = {}
    for name, x in nat.items():
        x = np.asarray(x, dtype=np.float64)
        if name == "D":
            out[name] = np.log(x) - np.mean(np.log(x))
        elif name == "a":
            out[name] = np.arctanh(np.clip((x - A_MID) / A_HALF, -0.999, 0.999))
        else:
            out[name] = np.log(x)
    return as_theta(out)


def natural(theta: dict) -> dict:
    """Tuned numbers in their units (lists), as summary.json and tuned.toml give them."""
    return {k: np.asarray(v).tolist() for k, v in values(theta).items()}


# ---------------------------------------------------------------------------
# Objective.

def objective(m: met.Metrics, ref_rms: Array, tau_max: Array, t: cfgmod.TuneConfig) -> Array:
    """J_i of one member (px), from its metrics; ``diverged_loss`` if it diverged."""
    rise = jax.nn.relu(m.rms_torque / ref_rms - 1.0 - t.torque_tolerance)
    loss = m.mean_px_error + t.torque_weight * jnp.mean(rise ** 2)
    if t.saturation_weight > 0:
        finite = jnp.isfinite(tau_max)
        frac = jnp.where(finite, m.peak_torque / jnp.where(finite, tau_max, 1.0), 0.0)
        loss = loss + t.saturation_weight * jnp.mean(jax.nn.relu(frac - 0.9) ** 2)
    if t.periodicity_weight > 0:
        rho = m.periodicity_residual
        loss = loss + t.periodicity_weight * jnp.where(jnp.isfinite(rho), rho, 0.0)
    bad = (m.status == met.STATUSES.index("diverged")) | ~jnp.isfinite(loss)
    return jnp.where(bad, t.diverged_loss, loss)


class Problem(NamedTuple):
    """A set of members to score: the batch and each member's torque reference."""

    batch: bt.Batch
    ref_rms: np.ndarray  # (B, n) N m, RMS torque of the start gains


def _member_objective(settings: sim.SimSettings, n_periods: int, t: cfgmod.TuneConfig):
    def f(theta, plant, model, camera, params, scenario, realism, ref_rms):
        p = to_params(theta, params)
        out = sim.rollout(plant, model, camera, p, scenario, settings, realism)
        m = met.compute_metrics(out, scenario.path.period, n_periods)
        return objective(m, ref_rms, realism.tau_max, t), m
    return f


_BATCHED = (True, False, False, True, True, True, True)  # plant, model, camera, params, scen, real, ref


@functools.lru_cache(maxsize=16)
def forward_fn(settings: sim.SimSettings, n_periods: int, t: cfgmod.TuneConfig, devices: int,
               theta_per_member: bool):
    """(J_i, metrics_i) per member; theta shared or one per member (search).
    Cached (settings and config are frozen, hashable): one compilation per shape."""
    f = _member_objective(settings, n_periods, t)
    return runner.over_members(f, (theta_per_member,) + _BATCHED, devices)[0]


@functools.lru_cache(maxsize=16)
def gradient_fn(settings: sim.SimSettings, n_periods: int, t: cfgmod.TuneConfig, devices: int,
                mode: str):
    """(J_i, metrics_i, dJ_i/dtheta) per member; non-finite or diverged members' gradients zeroed."""
    f = _member_objective(settings, n_periods, t)

    def reverse(theta, *args):
        (loss, m), g = jax.value_and_grad(f, has_aux=True)(theta, *args)
        return loss, m, g

    def forward(theta, *args):
        flat, unravel = ravel_pytree(theta)

        def loss_and_aux(v):
            loss, m = f(unravel(v), *args)
            return loss, (loss, m)

        jac, (loss, m) = jax.jacfwd(loss_and_aux, has_aux=True)(flat)
        return loss, m, unravel(jac)

    vg = reverse if mode == "reverse" else forward

    def masked(theta, *args):
        loss, m, g = vg(theta, *args)
        ok = (m.status != met.STATUSES.index("diverged")) & jnp.isfinite(loss)
        ok = ok & jnp.all(jnp.isfinite(ravel_pytree(g)[0]))
        return loss, m, jax.tree.map(lambda x: jnp.where(ok, x, 0.0), g)

    return runner.over_members(masked, (False,) + _BATCHED, devices)[0]


def _args(problem: Problem):
    b = problem.batch
    return (b.plant, b.model, b.camera, b.params, b.scenario, b.realism, jnp.asarray(problem.ref_rms))


def _call(fn, theta, args, theta_per_member: bool = False):
    """``fn(theta, *args)`` with this process's rows of the member axes
    (:func:`jdvs.distributed.process_rows`; all of them in one process), and
    every member's outputs back as numpy on every process."""
    rows = distributed.process_rows(len(args[-1]))
    mine = lambda tree: jax.tree.map(lambda x: x[rows], tree)
    local = [mine(a) if b else a for a, b in zip(args, _BATCHED)]
    return distributed.gather(fn(mine(theta) if theta_per_member else theta, *local))


def evaluate(problem: Problem, theta: dict, t: cfgmod.TuneConfig, devices: int,
             n_periods: int) -> tuple[float, met.Metrics]:
    """J(theta) (mean over members) and the members' metrics."""
    fn = forward_fn(runner.rollout_settings(problem.batch), n_periods, t, devices, False)
    loss, m = _call(fn, theta, _args(problem))
    return float(np.mean(loss)), m


def value_and_gradient(problem: Problem, theta: dict, t: cfgmod.TuneConfig, devices: int,
                       n_periods: int, mode: str) -> tuple[float, dict, met.Metrics]:
    """J(theta), dJ/dtheta and the members' metrics (one batched call). The
    mean over members is taken on the host from every member's gradient
    (diverged members' zeroed), so that any split over devices and
    processes gives the same number."""
    fn = gradient_fn(runner.rollout_settings(problem.batch), n_periods, t, devices, mode)
    loss, m, g = _call(fn, theta, _args(problem))
    return float(np.mean(loss)), jax.tree.map(lambda x: jnp.asarray(np.mean(x, axis=0)), g), m


def grad_check(problem: Problem, theta: dict, t: cfgmod.TuneConfig, devices: int, n_periods: int,
               mode: str, steps=(1e-3, 1e-4, 1e-5)) -> dict:
    """Central differences of J along each scalar of theta against the
    autodiff gradient, for each step h; per scalar the best step counts.

    rel_err = |fd - ad| / max(|ad|, 1e-8 max|ad|) (the floor keeps a
    component that is zero by symmetry from dividing by ~0)."""
    _, g, _ = value_and_gradient(problem, theta, t, devices, n_periods, mode)
    flat, unravel = ravel_pytree(theta)
    ad = np.asarray(ravel_pytree(g)[0])
    floor = 1e-8 * max(np.max(np.abs(ad)), 1e-300)
    names = [f"{k}[{i}]" for k in sorted(theta) for i in range(np.size(theta[k]))]
    errs = np.full((len(steps), flat.size), np.inf)
    fds = np.zeros_like(errs)
    for si, h in enumerate(steps):
        for j in range(flat.size):
            e = np.zeros(flat.size)
            e[j] = h
            up = evaluate(problem, unravel(flat + e), t, devices, n_periods)[0]
            dn = evaluate(problem, unravel(flat - e), t, devices, n_periods)[0]
            fds[si, j] = (up - dn) / (2 * h)
            errs[si, j] = abs(fds[si, j] - ad[j]) / max(abs(ad[j]), floor)
    best = errs.min(axis=0)
    return {"max_rel_err": float(best.max()), "steps": list(steps),
            "per_param": {n: {"autodiff": float(ad[j]), "rel_err": float(best[j]),
                              "rel_err_by_step": errs[:, j].tolist()} for j, n in enumerate(names)}}


# ---------------------------------------------------------------------------
# Cases.

def _case_config(c: cfgmod.Config, trajectories, omegas, seeds: int, duration: float,
                 smooth: bool) -> cfgmod.Config:
    t = c.tune
    c = cfgmod.replace(c, "run", duration=duration, trajectories=tuple(trajectories),
                       omegas=tuple(omegas), seeds=seeds, controllers=(t.controller,))
    floors = {k: v for k, v in FLOORS.items() if k in t.params and getattr(c.controller, k) == 0.0}
    if floors:  # a tuned term that starts at 0 is switched on (static settings follow the config)
        c = cfgmod.replace(c, "controller", **floors)
    if smooth:
        c = cfgmod.replace(c, "realism", saturation="smooth",
                           quantize="smooth" if c.realism.quantize != "off" else "off")
    return c


def _problem(c: cfgmod.Config, first_seed: int, devices: int,
             checkpoint: sim.Checkpoint) -> Problem:
    batch = bt.build(c, first_seed=first_seed)
    batch = batch._replace(settings=dataclasses.replace(batch.settings, checkpoint=checkpoint,
                                                        freeze_on="divergence"))
    ones = np.ones((len(batch.members), batch.model.n))
    problem = Problem(batch=batch, ref_rms=ones)
    # the torque reference: the start gains on the same members (their RMS torque, N m)
    theta0 = from_params(bt.member(batch.params, 0), c.tune.params)
    n_periods = c.run.periods_for_residual
    _, m = evaluate(problem, theta0, c.tune, devices, n_periods)
    return problem._replace(ref_rms=np.maximum(m.rms_torque, 1e-6))


def _divides(n: int, sizes) -> int:
    """The most devices, at most n, that split every member axis in ``sizes``
    evenly; with several processes n itself (every device takes part)."""
    if jax.process_count() > 1:
        if any(s % n for s in sizes):
            raise ValueError(f"--distributed: the tuning batches ({', '.join(map(str, sizes))} "
                             f"members) must split evenly over the {n} devices of all processes; "
                             "change [tune] train_seeds / validation_seeds or the process count")
        return n
    while n > 1 and any(s % n for s in sizes):
        n -= 1  # the member axes must split evenly
    return n


# ---------------------------------------------------------------------------
# The loop.

def _optimizer(t: cfgmod.TuneConfig):
    import optax

    lr = (optax.cosine_decay_schedule(t.learning_rate, t.iterations, alpha=0.1)
          if t.schedule == "cosine" else t.learning_rate)
    return optax.chain(optax.clip_by_global_norm(t.clip_norm), optax.adam(lr))


def _tree_to_lists(tree) -> list:
    return [np.asarray(x).tolist() for x in jax.tree.leaves(tree)]


def _tree_from_lists(template, leaves: list):
    ref = jax.tree.leaves(template)
    if len(ref) != len(leaves):
        raise ValueError("checkpoint: optimiser state does not match this config; remove it")
    new = [jnp.asarray(v, dtype=r.dtype).reshape(r.shape) for v, r in zip(leaves, ref)]
    return jax.tree.unflatten(jax.tree.structure(template), new)


def _time_call(fn: Callable, repeats: int = 2) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def optimise(train: Problem, valid: Problem, theta0: dict, t: cfgmod.TuneConfig, *, devices: int,
             n_periods: int, mode: str, checkpoint_path: Optional[str] = None, resume: bool = False,
             config_echo: Optional[dict] = None, progress: bool = True,
             on_iteration: Optional[Callable[[int], None]] = None) -> dict:
    """Adam on J over ``train``; the best validation point is the result.

    Writes ``checkpoint_path`` every ``checkpoint_every`` steps, on stopping
    and on KeyboardInterrupt; with ``resume`` continues from it (same config
    required). ``on_iteration(k)`` is called after step k (tests interrupt here).
    Returns the history, the best theta and the rollout count.
    """
    import optax

    opt = _optimizer(t)
    theta = as_theta(theta0)
    opt_state = opt.init(theta)
    state = dict(iteration=0, history=[], best=None, since_best=0, stopped="iterations")
    if resume and checkpoint_path and os.path.exists(checkpoint_path):
        with open(checkpoint_path, encoding="utf-8") as fh:
            saved = json.load(fh)
        if config_echo is not None and not same_config(saved.get("config"), config_echo):
            raise ValueError(f"--resume: {checkpoint_path} was written for another config; "
                             "use the same config or remove the checkpoint")
        theta = as_theta(saved["theta"])
        opt_state = _tree_from_lists(opt_state, saved["opt_state"])
        state = {k: saved[k] for k in state}

    def save():
        if checkpoint_path:
            write_json(checkpoint_path, dict(
                config=config_echo, theta={k: np.asarray(v).tolist() for k, v in theta.items()},
                opt_state=_tree_to_lists(opt_state), **state))

    t_start = time.perf_counter()
    try:
        while state["iteration"] < t.iterations and state["stopped"] == "iterations":
            k = state["iteration"]
            loss, g, m = value_and_gradient(train, theta, t, devices, n_periods, mode)
            row = dict(iteration=k, loss=loss, mean_px_error=float(np.mean(m.mean_px_error)),
                       grad_norm=float(optax.tree.norm(g)), params=natural(theta),
                       diverged=int(np.sum(m.status == met.STATUSES.index("diverged"))))
            if (k % t.validate_every == 0) or k == t.iterations - 1:
                row["validation_loss"] = evaluate(valid, theta, t, devices, n_periods)[0]
                best = state["best"]
                if best is None or row["validation_loss"] < best["validation_loss"]:
                    state["best"] = dict(iteration=k, validation_loss=row["validation_loss"],
                                         theta={n: np.asarray(v).tolist() for n, v in theta.items()})
                    state["since_best"] = 0
                else:
                    state["since_best"] += 1
                    if state["since_best"] >= t.patience:
                        state["stopped"] = "early_stopping"
            updates, opt_state = opt.update(g, opt_state, theta)
            theta = as_theta(optax.apply_updates(theta, updates))
            state["history"].append(row)
            state["iteration"] = k + 1
            if progress:
                val = f", validation {row['validation_loss']:.3f}" if "validation_loss" in row else ""
                print(f"\r  tune: step {k + 1}/{t.iterations}, loss {loss:.3f} px{val}, "
                      f"{time.perf_counter() - t_start:.0f} s   ", end="", file=sys.stderr, flush=True)
            if (k + 1) % t.checkpoint_every == 0:
                save()
            if on_iteration is not None:
                on_iteration(k)
    except KeyboardInterrupt:
        save()
        raise
    if progress:
        print(file=sys.stderr)
    save()
    return state


def random_search(train: Problem, theta0: dict, t: cfgmod.TuneConfig, candidates: int, *,
                  devices: int, n_periods: int, seed: int = 0) -> dict:
    """The best of ``candidates`` points (the start included) by J over ``train``,
    drawn from ``SEARCH_RANGES`` (log-uniform; uniform for a)."""
    rng = np.random.default_rng(seed)
    B = len(train.batch.members)
    points = [dict(theta0)]
    for _ in range(max(candidates - 1, 0)):
        nat = {}
        for name, z in theta0.items():
            lo, hi = SEARCH_RANGES[name]
            size = np.shape(z)
            nat[name] = (rng.uniform(lo, hi, size) if name == "a"
                         else np.exp(rng.uniform(math.log(lo), math.log(hi), size)))
        points.append(to_theta(nat))
    per_call = max(1, 64 // B)  # candidates per batched call
    fn = forward_fn(runner.rollout_settings(train.batch), n_periods, t,
                    _divides(devices, [per_call * B]), True)
    losses = []
    args = _args(train)
    for lo in range(0, len(points), per_call):
        chunk = points[lo:lo + per_call]
        chunk = chunk + [chunk[-1]] * (per_call - len(chunk))
        theta_b = jax.tree.map(lambda *x: jnp.repeat(jnp.stack(x), B, axis=0), *chunk)
        tiled = [a if not b else jax.tree.map(lambda x: jnp.tile(x, (per_call,) + (1,) * (x.ndim - 1)), a)
                 for a, b in zip(args, _BATCHED)]
        loss, _ = _call(fn, theta_b, tiled, theta_per_member=True)
        losses += list(loss.reshape(per_call, B).mean(axis=1))
    losses = losses[:len(points)]
    i = int(np.argmin(losses))
    return dict(theta=points[i], train_loss=float(losses[i]), candidates=len(points),
                rollouts=len(points) * B)




# ---------------------------------------------------------------------------
# The job.

def _n_scalars(theta: dict) -> int:
    return int(sum(np.size(v) for v in theta.values()))


def gradient_mode(t: cfgmod.TuneConfig, theta: dict) -> str:
    """'forward' for at most FORWARD_MODE_MAX_SCALARS scalars, else 'reverse'."""
    if t.gradient != "auto":
        return t.gradient
    return "forward" if _n_scalars(theta) <= FORWARD_MODE_MAX_SCALARS else "reverse"


def tuned_section(theta: dict, start: ctl.ControllerParams) -> dict:
    """The [tuned] table: the tuned numbers, the rest from the start controller."""
    p = to_params(theta, start)
    vec = lambda x: [float(v) for v in np.atleast_1d(np.asarray(x))]
    return dict(a=float(p.a), D=vec(p.D), K_P=vec(p.K_P), K_D=vec(p.K_D), k_Dr=float(p.k_Dr),
                alpha_r=float(p.alpha_r), dfc_gain=float(p.dfc_gain))


def _heldout(c: cfgmod.Config, variants: dict, devices: Optional[int], progress: bool):
    """Held-out members under each variant's controller (``variants``: label ->
    theta, or None for the start gains), in one sweep. The batch is built
    from the config with the tuned terms switched on (their static parts);
    the start gains' numbers from the config as written."""
    t = c.tune
    held = _case_config(c, t.heldout_trajectories, t.heldout_omegas, t.heldout_seeds,
                        t.heldout_duration, smooth=False)
    batch = bt.build(held, first_seed=HELDOUT_SEED0)
    # the floored terms back at their configured values (0): the start gains as written
    as_written = cfgmod.replace(held, "controller", **{k: getattr(c.controller, k) for k in FLOORS})
    start = bt.build(as_written, first_seed=HELDOUT_SEED0).params
    members, params = [], []
    for label, theta in variants.items():
        members += [m._replace(controller=label) for m in batch.members]
        p = start if theta is None else to_params(theta, batch.params)
        params.append(jax.tree.map(lambda x, ref: jnp.broadcast_to(x, ref.shape), p, batch.params))
    cat = lambda *x: jnp.concatenate(x)
    rep = lambda tree: jax.tree.map(cat, *([tree] * len(variants)))
    big = batch._replace(members=members, params=jax.tree.map(cat, *params), plant=rep(batch.plant),
                         scenario=rep(batch.scenario), realism=rep(batch.realism))
    result = runner.run(big, chunk_size=len(members), periods_for_residual=c.run.periods_for_residual,
                       progress=progress, devices=devices)
    return big, result


def _summaries(result: runner.SweepResult, labels) -> dict:
    m = result.metrics
    out = {}
    for label in labels:
        idx = [i for i, mem in enumerate(result.members) if mem.controller == label]
        status = [met.status_name(s) for s in m.status[idx]]
        out[label] = dict(heldout_mean_px_error=float(np.mean(m.mean_px_error[idx])),
                          heldout_rms_torque=np.mean(m.rms_torque[idx], axis=0).tolist(),
                          heldout_status=dict((s, status.count(s)) for s in sorted(set(status))),
                          heldout_members=[dict(omega=result.members[i].omega,
                                                trajectory=result.members[i].trajectory,
                                                seed=result.members[i].seed,
                                                mean_px_error=float(m.mean_px_error[i]),
                                                rms_torque=m.rms_torque[i].tolist(),
                                                status=met.status_name(m.status[i])) for i in idx])
    return out


def _torque_ratio(tuned: dict, base: dict) -> dict:
    """Per-joint RMS torque of the tuned over the start gains, averaged over the
    held-out members on which both stayed ``ok`` (a lost or diverged run's
    torque measures the failure, not the controller)."""
    pairs = [(a["rms_torque"], b["rms_torque"]) for a, b in
             zip(tuned["heldout_members"], base["heldout_members"])
             if a["status"] == b["status"] == "ok"]
    if not pairs:
        return dict(per_joint=[], members=0)
    ratio = np.mean([np.asarray(a) / np.asarray(b) for a, b in pairs], axis=0)
    return dict(per_joint=ratio.tolist(), members=len(pairs))


def _figures(out_dir: str, state: dict, big: bt.Batch, result: runner.SweepResult,
             labels: dict) -> list:
    from jdvs import plots

    made = [plots.save(plots.loss_curve_figure(state["history"],
                                               state["best"]["iteration"] if state["best"] else None),
                       os.path.join(out_dir, "loss_curve.png"))]
    first_seed = min(m.seed for m in result.members)
    by_omega = {}
    traj = result.members[0].trajectory
    for i, mem in enumerate(result.members):
        if mem.seed == first_seed and mem.trajectory == traj:
            by_omega.setdefault(mem.omega, {})[labels[mem.controller]] = result.member_trace(i)
    what = f"held-out {traj} (seed {first_seed}): start gains, random search and tuned"
    made.append(plots.save(plots.image_paths_figure(by_omega, what, big.camera),
                           os.path.join(out_dir, "image_paths.png")))
    made.append(plots.save(plots.image_error_figure(by_omega, what), os.path.join(out_dir, "image_error.png")))
    return made


def _gradient_cost(train: Problem, theta0, t, n_dev: int, n_periods: int, mode: str,
                   progress: bool):
    """The cost of a gradient, measured after its compilation: (compile s, forward
    rollout s, gradient s, finite-difference check of the gradient)."""
    t0 = time.perf_counter()
    value_and_gradient(train, theta0, t, n_dev, n_periods, mode)
    compile_grad_s = time.perf_counter() - t0
    fwd_s = _time_call(lambda: evaluate(train, theta0, t, n_dev, n_periods))
    grad_s = _time_call(lambda: value_and_gradient(train, theta0, t, n_dev, n_periods, mode))
    check = grad_check(train, theta0, t, n_dev, n_periods, mode, t.grad_check_steps)
    if progress:
        print(f"  tune: {mode} mode, gradient {grad_s:.2f} s = {grad_s / fwd_s:.1f} forward "
              f"rollouts (compile {compile_grad_s:.0f} s); grad check max rel err "
              f"{check['max_rel_err']:.1e}", file=sys.stderr)
    return compile_grad_s, fwd_s, grad_s, check


def _write_tuned_config(out_dir: str, c_start: cfgmod.Config, section: dict, config_path: str):
    """tuned.toml: the starting config with the [tuned] section and the 'tuned'
    controller added, checked to load before it is written."""
    tuned_cfg = cfgmod.to_dict(c_start)
    tuned_cfg["run"]["controllers"] = [*ctl.PAPER_CONTROLLERS, "tuned"]
    tuned_cfg["tuned"] = section
    text = ("# Written by jdvs tune from " + config_path + "; jdvs reproduce --config accepts it "
            "and adds the 'tuned' row.\n" + cfgmod.to_toml(tuned_cfg))
    cfgmod.loads(text)  # the file as written must load
    atomic_write(os.path.join(out_dir, "tuned.toml"), text)


class Setup(NamedTuple):
    """What a tuning run starts from: the training and validation cases, the
    device count, the start gains (params and theta), the gradient mode and
    the checkpointing of its reverse pass."""

    train_c: cfgmod.Config
    valid_c: cfgmod.Config
    devices: int
    start_params: ctl.ControllerParams
    theta0: dict
    mode: str
    checkpoint: sim.Checkpoint


def setup(c: cfgmod.Config, devices: Optional[int]) -> Setup:
    """The start of ``jdvs tune`` for config ``c`` (checked)."""
    check_tune_config(c)
    t = c.tune
    train_c = _case_config(c, t.train_trajectories, t.train_omegas, t.train_seeds, t.train_duration, True)
    valid_c = _case_config(c, t.train_trajectories, t.train_omegas, t.validation_seeds,
                           t.train_duration, True)
    B = len(t.train_trajectories) * len(t.train_omegas)
    n_dev = _divides(runner.device_count(devices), [B * t.train_seeds, B * t.validation_seeds])
    start_params = bt.member(bt.build(train_c).params, 0)
    theta0 = from_params(start_params, t.params)
    mode = gradient_mode(t, theta0)
    # reverse mode: recompute each step from its stored carry; with the DFC ring buffer
    # (~120 kB per member at omega 0.5) in the carry, store record blocks' carries instead,
    # nested three levels deep (benchmarks/tune_memory.py)
    ckpt = (sim.Checkpoint.none() if mode == "forward" else
            sim.Checkpoint.nested(3) if train_c.controller.dfc_gain > 0 else sim.Checkpoint.per_step())
    return Setup(train_c, valid_c, n_dev, start_params, theta0, mode, ckpt)


def first_update(config, devices: Optional[int] = None) -> dict:
    """The first Adam step of ``jdvs tune`` on its training members: J,
    dJ/dtheta (mean over members, diverged ones masked), theta before and
    after the update, as lists. It is what a multi-process run has to give
    exactly as one process does (benchmarks/distributed.py)."""
    import optax

    c = cfgmod.as_config(config)
    s = setup(c, devices)
    train = _problem(s.train_c, 0, s.devices, s.checkpoint)
    theta = as_theta(s.theta0)
    loss, g, _ = value_and_gradient(train, theta, c.tune, s.devices, c.run.periods_for_residual, s.mode)
    opt = _optimizer(c.tune)
    updates, _ = opt.update(g, opt.init(theta), theta)
    lists = lambda tree: {k: np.asarray(v).tolist() for k, v in tree.items()}
    return dict(loss=loss, gradient=lists(g), start=lists(theta),
                theta=lists(optax.apply_updates(theta, updates)), mode=s.mode,
                members=len(train.batch.members), devices=s.devices,
                processes=distributed.process_count())


def check_tune_config(c: cfgmod.Config) -> None:
    """ConfigError for a config that jdvs tune cannot tune: float32, or a or D
    through a factor method without the weight family's derivatives."""
    cfgmod.require_float64(c, "jdvs tune")
    if c.run.weight_factor != "eigh" and {"a", "D"} & set(c.tune.params):
        raise cfgmod.ConfigError(f"[run] weight_factor = {c.run.weight_factor!r}: jdvs tune of a "
                                 "or D needs the family's derivatives; set weight_factor = "
                                 "\"eigh\" or drop a and D from [tune] params")


def run_tune(config, out_dir: str, *, resume: bool = False, progress: bool = True,
             devices: Optional[int] = None, source: Optional[str] = None,
             on_iteration: Optional[Callable[[int], None]] = None,
             gradient_cost: Optional[float] = None) -> dict:
    """``jdvs tune``: optimise, compare with the start gains and a random search
    on held-out members, write summary.json, tuned.toml and figures to ``out_dir``.

    The search's rollout budget counts a gradient as ``gradient_cost`` forward
    rollouts; None (jdvs tune): its measured cost, which varies with the
    machine's timings (a number makes the search, and so its rows of the
    summary, the same on every run)."""
    t_start = time.perf_counter()
    c_start = cfgmod.as_config(config)
    st = setup(c_start, devices)
    config_path = source or cfgmod.source_of(config)
    t = c_start.tune
    n_periods = c_start.run.periods_for_residual
    train_c, valid_c, n_dev, start_params = st.train_c, st.valid_c, st.devices, st.start_params
    theta0, mode, ckpt = st.theta0, st.mode, st.checkpoint
    os.makedirs(out_dir, exist_ok=True)

    train = _problem(train_c, 0, n_dev, ckpt)
    valid = _problem(valid_c, VALIDATION_SEED0, n_dev, ckpt)
    compile_grad_s, fwd_s, grad_s, check = _gradient_cost(train, theta0, t, n_dev, n_periods,
                                                          mode, progress)
    ratio = grad_s / fwd_s

    echo = cfgmod.to_dict(c_start)
    state = optimise(train, valid, theta0, t, devices=n_dev, n_periods=n_periods, mode=mode,
                     checkpoint_path=os.path.join(out_dir, "checkpoint.json"), resume=resume,
                     config_echo=echo, progress=progress, on_iteration=on_iteration)
    steps = len(state["history"])
    validations = sum("validation_loss" in h for h in state["history"])
    B_train, B_valid = len(train.batch.members), len(valid.batch.members)
    rollouts = steps * B_train * (ratio if gradient_cost is None else gradient_cost) + validations * B_valid
    theta_best = as_theta(state["best"]["theta"])

    search = random_search(train, theta0, t, max(1, int(round(rollouts / B_train))), devices=n_dev,
                           n_periods=n_periods, seed=c_start.run.seed)
    labels = {t.controller: f"start ({t.controller}, paper gains)", "search": "random search",
              "tuned": "tuned"}
    big, result = _heldout(c_start, {t.controller: None, "search": search["theta"],
                                        "tuned": theta_best}, devices, progress)
    held = _summaries(result, labels)
    base, srch, tuned = held[t.controller], held["search"], held["tuned"]
    torque_rise = _torque_ratio(tuned, base)

    section = tuned_section(theta_best, start_params)
    _write_tuned_config(out_dir, c_start, section, config_path)
    files = _figures(out_dir, state, big, result, labels)
    summary = dict(
        config_path=config_path, mode=mode, devices=n_dev, stopped=state["stopped"],
        baseline=dict(base, params=natural(theta0), controller=t.controller),
        search_baseline=dict(srch, rollouts=search["rollouts"], candidates=search["candidates"],
                             train_loss=search["train_loss"], params=natural(search["theta"])),
        tuned=dict(tuned, params=natural(theta_best), tuned_section=section, rollouts=rollouts,
                   iterations=steps, best_iteration=state["best"]["iteration"],
                   best_validation_loss=state["best"]["validation_loss"],
                   rms_torque_over_baseline=torque_rise),
        ratios=dict(tuned_over_baseline=tuned["heldout_mean_px_error"] / base["heldout_mean_px_error"],
                    tuned_over_search=tuned["heldout_mean_px_error"] / srch["heldout_mean_px_error"],
                    max_rms_torque_ratio=(max(torque_rise["per_joint"])
                                          if torque_rise["per_joint"] else None)),
        cost=dict(forward_s=fwd_s, gradient_s=grad_s, gradient_over_forward=ratio,
                  gradient_compile_s=compile_grad_s, train_members=B_train,
                  validation_members=B_valid, rollout_steps=train.batch.settings.steps,
                  time_per_iteration_s=grad_s,  # the name for the gradient's time
                  peak_rss_mb=peak_rss_mb()),
        grad_check=check, history=state["history"], wall_s=time.perf_counter() - t_start,
        files=[os.path.basename(f) for f in files] + ["tuned.toml"], config=echo)
    write_json(os.path.join(out_dir, "summary.json"), summary)
    return summary


def same_config(saved_echo, echo: dict) -> bool:
    """Whether a checkpoint's config echo (after its JSON round trip, where inf
    is the string "inf") is the config ``echo`` (a ``to_dict``)."""
    try:
        return cfgmod.from_echo(saved_echo) == cfgmod.from_echo(echo)
    except (cfgmod.ConfigError, AttributeError, TypeError):  # not a config echo at all
        return False


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, MB (Linux ru_maxrss)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB
