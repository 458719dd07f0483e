"""``jdvs chaos``: is the joint motion periodic on a periodic image path, and
what does delayed feedback control (DFC) do to it?

Config (``configs/chaos.toml``) -> one setting (the first controller, omega
and trajectory of ``[run]``) run for ``[chaos] periods`` path periods without
DFC and with DFC at every gain of ``[chaos] dfc_lambdas`` (one batch, one
compilation) -> per member: periodicity residual and Poincare spread over the
last ``measure_periods`` periods, mean image error over the run -> largest
Lyapunov exponent without DFC and with the best DFC gain (tangent propagation
through the same loop) -> ``chaos.json`` (interfaces.md) and figures.

:func:`search` runs many settings at once (controllers x damping x posture x
speeds x paths) without DFC and reports which keep a non-periodic joint motion
while the image is tracked.
"""

from __future__ import annotations

import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from typing import NamedTuple

from jdvs import chaos, ibvs
from jdvs import config as cfgmod
from jdvs import metrics as met
from jdvs import batch as bt
from jdvs import plots, runner
from jdvs.files import write_csv, write_json

# The search behind configs/chaos.toml's setting (docs/chaos.md).
_KINEMATIC = {"dt": 0.005, "control_rate_hz": 200.0, "controllers": ["ibvs"],
              "omegas": [0.5, 1.0, 2.0], "trajectories": ["circle", "rounded_square"]}
_DYNAMIC = {"dt": 0.001, "control_rate_hz": 1000.0,
            "controllers": ["M^-2", "M^-1", "I", "D", "previous"], "omegas": [1.0, 2.0],
            "trajectories": ["circle"]}
DEFAULT_SEARCH = (
    [{"run": dict(_KINEMATIC, path_scale=scale, path_centre=centre)}
     for scale in (0.5, 1.0) for centre in ([320.0, 265.0], [420.0, 300.0])]
    + [{"run": dict(_DYNAMIC), "controller": {"k_Dr": k_Dr}} for k_Dr in (0.1, 1.0)])

# "Tracked": the image error a search member may have and still count.
TRACKED_PX = 30.0
# "Non-periodic": residual over the last periods above this (rad).
NON_PERIODIC_RAD = 1e-2


def study_config(c: cfgmod.Config) -> cfgmod.Config:
    """The chaos setting: first controller / omega / trajectory of [run], run
    for [chaos] periods periods, DFC buffer sized for the path period."""
    omega = c.run.omegas[0]
    duration = c.chaos.periods * 2.0 * math.pi / omega
    duration = round(duration / c.run.record_dt) * c.run.record_dt
    c = cfgmod.replace(c, "run", duration=duration, controllers=c.run.controllers[:1],
                       omegas=(omega,), trajectories=c.run.trajectories[:1], seeds=1,
                       periods_for_residual=c.chaos.measure_periods)
    # any positive gain sizes the DFC ring buffer; the members set their own
    return cfgmod.replace(c, "controller", dfc_gain=1.0)


def _with_gains(batch: bt.Batch, lambdas, lambda_qs) -> bt.Batch:
    """The single-member batch repeated, member j with DFC gains (lambdas[j], lambda_qs[j])."""
    n = len(lambdas)
    tile = lambda x: jnp.repeat(x[:1], n, axis=0)
    params = jax.tree.map(tile, batch.params)
    params = params.replace(dfc_gain=jnp.asarray(lambdas, dtype=jnp.float64),
                            dfc_position_gain=jnp.asarray(lambda_qs, dtype=jnp.float64))
    return batch._replace(members=[batch.members[0]] * n,
                          plant=jax.tree.map(tile, batch.plant), params=params,
                          scenario=jax.tree.map(tile, batch.scenario),
                          realism=jax.tree.map(tile, batch.realism))


def dfc_gain_pairs(c: cfgmod.Config) -> tuple[list, list]:
    """(lambda, lambda_q) of every member: (0, 0) first (no DFC), then the sweep."""
    lams, lqs = list(c.chaos.dfc_lambdas), list(c.chaos.dfc_position_gains)
    if len(lqs) == 1:
        lqs = lqs * len(lams)
    if len(lqs) != len(lams):
        raise cfgmod.ConfigError(f"[chaos] dfc_position_gains: expected 1 or {len(lams)} values "
                                 f"(one per dfc_lambdas entry), got {len(lqs)}")
    return [0.0] + lams, [0.0] + lqs


class _Runs(NamedTuple):
    """Traces of a batch of settings: t (B, T), q (B, T, n), e (B, T, m) px,
    mean_px (B,), status (B,) index into STATUSES, frozen (B,) the state
    stopped at a failure (a dynamic member's first failure; the kinematic loop
    freezes on divergence only)."""

    t: np.ndarray
    q: np.ndarray
    e: np.ndarray
    mean_px: np.ndarray
    status: np.ndarray
    frozen: np.ndarray


def _measures(runs: _Runs, periods, measure_periods: int) -> list[dict]:
    """Residual and Poincare spread over the last measure_periods, per member;
    inf for a frozen member (it would look perfectly periodic)."""
    periods = np.broadcast_to(np.asarray(periods, dtype=np.float64), runs.mean_px.shape)
    f = jax.vmap(lambda t, q, T: (met.periodicity_residual(t, q, T, measure_periods),
                                  chaos.poincare_spread(chaos.strobe(t, q, T, measure_periods + 1)),
                                  chaos.subharmonic_order(t, q, T, measure_periods)))
    res, spread, order = (np.asarray(x) for x in f(jnp.asarray(runs.t), jnp.asarray(runs.q),
                                                    jnp.asarray(periods)))
    frozen = runs.frozen
    return [dict(periodicity_residual=float(np.inf if frozen[j] else res[j]),
                 poincare_spread=float(np.inf if frozen[j] else spread[j]),
                 subharmonic_order=int(-1 if frozen[j] else order[j]),  # -1: frozen
                 mean_px_error=float(runs.mean_px[j]), status=met.status_name(runs.status[j]))
            for j in range(len(periods))]


def _dynamic_runs(batch: bt.Batch, progress: bool, devices=None, measure_periods: int = 1) -> _Runs:
    res = runner.run(batch, chunk_size=len(batch.members), progress=progress, devices=devices,
                    periods_for_residual=measure_periods)
    status = np.asarray(res.metrics.status)
    return _Runs(t=res.trace.t, q=res.trace.q, e=res.trace.e, mean_px=res.metrics.mean_px_error,
                 status=status, frozen=met.failed(status))


def _ibvs_setup(c: cfgmod.Config, members):
    """Stacked ibvs params and scenarios for members [(omega, trajectory, lambda)]."""
    arm, camera = bt.arm_from_config(c), bt.camera_from_config(c)
    model = arm.model
    params, scens = [], []
    for omega, traj, lam in members:
        scen = bt.scenario_from_config(c, arm._replace(joint_limits=None), camera, traj, omega)
        scens.append(scen.replace(transient=jnp.zeros(())))
        params.append(ibvs.make_ibvs(c.controller.ibvs_gain, lam, 2 * math.pi / omega,
                                     scen.targets.shape[0] * 2))
    max_delay = max(2 * math.pi / om for om, _, _ in members)
    return model, camera, bt.stack(params), bt.stack(scens), max_delay


def _ibvs_runs(c: cfgmod.Config, members) -> _Runs:
    """All members [(omega, trajectory, lambda)] in one vmapped kinematic rollout."""
    model, camera, params, scen, max_delay = _ibvs_setup(c, members)
    dt = c.run.dt
    steps = int(round(c.run.duration / dt))
    every = int(round(c.run.record_dt / dt))
    run = jax.jit(jax.vmap(lambda p, s: ibvs.rollout(model, camera, p, s, dt, steps, every, max_delay)))
    tr = jax.tree.map(np.asarray, run(params, scen))
    err = np.linalg.norm(tr.e.reshape(*tr.e.shape[:2], -1, 2), axis=-1).mean(axis=-1)
    live = ~tr.diverged
    mean_px = (err * live).sum(axis=1) / np.maximum(live.sum(axis=1), 1)
    failure = np.where(tr.diverged.any(1), met.STATUSES.index("diverged"),
                       np.where(tr.out_of_view.any(1), met.STATUSES.index("out_of_view"), 0))
    status = np.asarray(met.status_code(tr.singular.any(1), failure))
    return _Runs(t=tr.t, q=tr.q, e=tr.e, mean_px=mean_px, status=status,
                 frozen=tr.diverged.any(1))


def _lyapunov(c: cfgmod.Config, batch, lambdas, idx) -> tuple:
    """Largest exponent, its running estimate and times, for members idx."""
    renorm = c.chaos.lyapunov_renorm_steps
    steps = int(round(c.run.duration / c.run.dt)) // renorm * renorm
    if c.run.controllers[0] == "ibvs":
        setting = (c.run.omegas[0], c.run.trajectories[0])
        model, camera, params, scen, max_delay = _ibvs_setup(c, [setting + (lambdas[j],) for j in idx])

        def one(p, s):
            state0, step = ibvs.closed_loop(model, camera, p, s, c.run.dt, max_delay)
            return chaos.lyapunov_exponent(lambda j, x: step(x, None)[0], state0, c.run.dt, steps,
                                           renorm_every=renorm)
        est = jax.jit(jax.vmap(one))(params, scen)
    else:
        take = lambda x: x[np.asarray(idx)]
        settings = runner.rollout_settings(batch)
        one = lambda plant, params, scen, real: chaos.closed_loop_lyapunov(
            plant, batch.model, batch.camera, params, scen, settings, real, renorm_every=renorm)
        est = jax.jit(jax.vmap(one))(*(jax.tree.map(take, x) for x in
                                       (batch.plant, batch.params, batch.scenario, batch.realism)))
    return np.asarray(est.exponents[:, 0]), np.asarray(est.running[:, :, 0]), np.asarray(est.times[0])


def ibvs_residual_and_slope(c: cfgmod.Config):
    """A jitted f(log_lambda) -> (residual, d residual / d log lambda) for the
    ibvs setting: the periodicity residual (rad) at DFC gain exp(log_lambda)
    and its derivative by forward mode (one jvp through the whole rollout:
    cost ~2-3 rollouts, memory that of one)."""
    c = study_config(c)
    setting = (c.run.omegas[0], c.run.trajectories[0])
    model, camera, params, scen, max_delay = _ibvs_setup(c, [setting + (1.0,)])
    params, scen = bt.member(params, 0), bt.member(scen, 0)
    dt = c.run.dt
    steps = int(round(c.run.duration / dt))
    every = int(round(c.run.record_dt / dt))
    period = 2 * math.pi / c.run.omegas[0]

    def residual(log_lam):
        p = params._replace(dfc_gain=jnp.exp(log_lam))
        tr = ibvs.rollout(model, camera, p, scen, dt, steps, every, max_delay)
        return met.periodicity_residual(tr.t, tr.q, period, c.chaos.measure_periods)

    f = jax.jit(lambda x: jax.jvp(residual, (x,), (jnp.ones_like(x),)))
    return lambda log_lam: tuple(float(v) for v in f(jnp.asarray(log_lam, dtype=jnp.float64)))


def tune_lambda(c: cfgmod.Config, lambda0: float, iterations: int, learning_rate: float = 0.3) -> dict:
    """Gradient descent (optax adam on log lambda) on the ibvs setting's
    periodicity residual; the derivative by forward mode."""
    import optax

    if c.run.controllers[0] != "ibvs":
        raise cfgmod.ConfigError("[chaos] tune_lambda_iterations: the gradient-based lambda "
                                 "option runs on the ibvs setting only (controllers = ['ibvs'])")
    f = ibvs_residual_and_slope(c)
    opt = optax.adam(learning_rate)
    x = jnp.asarray(math.log(lambda0))
    state = opt.init(x)
    history = []
    for _ in range(iterations):
        value, slope = f(float(x))
        history.append({"lambda": math.exp(float(x)), "periodicity_residual": value,
                        "d_residual_d_log_lambda": slope})
        updates, state = opt.update(jnp.asarray(slope), state)
        x = optax.apply_updates(x, updates)
    best = min(history, key=lambda h: h["periodicity_residual"])
    return {"lambda": best["lambda"], "periodicity_residual": best["periodicity_residual"],
            "history": history}


def run_study(c: cfgmod.Config, *, progress: bool = True, lyapunov: bool = True, devices=None) -> dict:
    """Without / with DFC on the chaos setting. Returns the chaos.json dict
    (plus traces and Lyapunov convergence under "_arrays" for the figures)."""
    cfgmod.require_float64(c, "jdvs chaos")
    t0 = time.perf_counter()
    c = study_config(c)
    name = c.run.controllers[0]
    lambdas, lambda_qs = dfc_gain_pairs(c)
    if name == "ibvs":
        setting = (c.run.omegas[0], c.run.trajectories[0])
        batch, runs = None, _ibvs_runs(c, [setting + (lam,) for lam in lambdas])
    else:
        batch = _with_gains(bt.build(c), lambdas, lambda_qs)
        runs = _dynamic_runs(batch, progress, devices, c.chaos.measure_periods)
    run_s = time.perf_counter() - t0
    period = 2.0 * math.pi / c.run.omegas[0]
    # ibvs's DFC acts on positions with gain lambda: it has no lambda_q
    gains = [{"lambda": lam} if name == "ibvs" else {"lambda": lam, "lambda_q": lq}
             for lam, lq in zip(lambdas, lambda_qs)]
    rows = [dict(**g, **meas) for g, meas in zip(gains, _measures(runs, period, c.chaos.measure_periods))]
    # with DFC: the most periodic member among those that keep the image tracked
    base = rows[0]
    ok = [j for j in range(1, len(rows)) if rows[j]["status"] == "ok"
          and rows[j]["mean_px_error"] <= 1.2 * base["mean_px_error"] + 0.5]
    residual = lambda j: (rows[j]["periodicity_residual"]
                          if math.isfinite(rows[j]["periodicity_residual"]) else math.inf)
    best = min(ok or range(1, len(rows)), key=residual)
    out = {"setting": dict(controller=name, omega=c.run.omegas[0],
                           trajectory=c.run.trajectories[0], periods=c.chaos.periods,
                           measure_periods=c.chaos.measure_periods, duration_s=c.run.duration,
                           k_Dr=c.controller.k_Dr, k_Pr=c.controller.k_Pr,
                           ibvs_gain=c.controller.ibvs_gain),
           "without_dfc": dict(rows[0]), "with_dfc": dict(rows[best], best_of_sweep=True,
                                                          qualified=bool(ok)),
           "lambda_sweep": rows[1:], "run_s": run_s}
    arrays = dict(t=runs.t[[0, best]], q=runs.q[[0, best]], e=runs.e[[0, best]], period=period)
    if lyapunov:
        t1 = time.perf_counter()
        lam, running, times = _lyapunov(c, batch, lambdas, [0, best])
        half = len(times) // 2
        for i, key in enumerate(("without_dfc", "with_dfc")):
            out[key]["lyapunov_exponent"] = float(lam[i])
            # convergence: the growth rate over the second half of the run alone
            # (the whole-run estimate carries the transient as ~ -C / t)
            second = (running[i, -1] * times[-1] - running[i, half - 1] * times[half - 1]) / (
                times[-1] - times[half - 1])
            out[key]["lyapunov_exponent_second_half"] = float(second)
        out["lyapunov_s"] = time.perf_counter() - t1
        arrays.update(lyap_t=times, lyap=running)
    if c.chaos.tune_lambda_iterations > 0:
        t1 = time.perf_counter()
        out["lambda_tuned"] = tune_lambda(c, max(c.chaos.dfc_lambdas), c.chaos.tune_lambda_iterations)
        out["lambda_tuned"]["wall_s"] = time.perf_counter() - t1
    out["config"] = cfgmod.to_dict(c)
    out["_arrays"] = arrays
    return out


def search(c: cfgmod.Config, groups: list[dict], *, progress: bool = True, devices=None) -> list[dict]:
    """Many settings without DFC, each run for [chaos] periods of its slowest omega.

    ``groups``: config overrides, e.g. ``{"run": {"controllers": [...], "omegas":
    [1.0]}, "controller": {"k_Dr": 0.1}}``; a group's controllers x omegas x
    trajectories run as one batch (``ibvs``: its omegas, trajectories one by
    one). A row is ``non_periodic`` when the status is ok, the mean image error
    <= TRACKED_PX and the residual over the last measure_periods stays above
    NON_PERIODIC_RAD.
    """
    cfgmod.require_float64(c, "jdvs chaos --search")
    rows = []
    for group in groups:
        cg = c
        for section, changes in group.items():
            cg = cfgmod.replace(cg, section, **changes)
        cg = cfgmod.replace(cg, "controller", dfc_gain=0.0, dfc_position_gain=0.0)
        slowest = min(cg.run.omegas)
        duration = round(cg.chaos.periods * 2 * math.pi / slowest / cg.run.record_dt) * cg.run.record_dt
        cg = cfgmod.replace(cg, "run", duration=duration, seeds=1)
        members, parts = [], []
        dynamic = tuple(n for n in cg.run.controllers if n != "ibvs")
        if dynamic:
            batch = bt.build(cfgmod.replace(cg, "run", controllers=dynamic))
            members += [(m.controller, m.omega, m.trajectory) for m in batch.members]
            parts.append(_dynamic_runs(batch, progress, devices, cg.chaos.measure_periods))
        if "ibvs" in cg.run.controllers:
            kin = [(om, traj, 0.0) for traj in cg.run.trajectories for om in cg.run.omegas]
            members += [("ibvs", om, traj) for om, traj, _ in kin]
            parts.append(_ibvs_runs(cg, kin))
        # members may differ in trace length only if dt differs, which a group fixes
        runs = _Runs(*(np.concatenate([getattr(p, f) for p in parts]) for f in _Runs._fields))
        periods = [2 * math.pi / om for _, om, _ in members]
        for (name, omega, traj), meas in zip(members, _measures(runs, periods, cg.chaos.measure_periods)):
            r = dict(controller=name, omega=omega, trajectory=traj, k_Dr=cg.controller.k_Dr,
                     k_Pr=cg.controller.k_Pr, path_scale=cg.run.path_scale,
                     path_centre=list(cg.run.path_centre), **meas)
            r["non_periodic"] = bool(r["status"] == "ok" and r["mean_px_error"] <= TRACKED_PX
                                     and r["periodicity_residual"] > NON_PERIODIC_RAD)
            rows.append(r)
    return rows


def run_search(config, out_dir: str, *, progress: bool = True, devices=None) -> dict:
    """``jdvs chaos --search``: DEFAULT_SEARCH from the config's other settings,
    written to search.json and search.csv."""
    t0 = time.perf_counter()
    rows = search(cfgmod.as_config(config), DEFAULT_SEARCH, progress=progress, devices=devices)
    out = {"rows": rows, "non_periodic": [r for r in rows if r["non_periodic"]],
           "criteria": dict(tracked_px=TRACKED_PX, non_periodic_rad=NON_PERIODIC_RAD),
           "wall_s": time.perf_counter() - t0}
    os.makedirs(out_dir, exist_ok=True)
    flat = [dict(r, path_centre=" ".join(f"{x:g}" for x in r["path_centre"])) for r in rows]
    write_csv(os.path.join(out_dir, "search.csv"), flat)
    write_json(os.path.join(out_dir, "search.json"), out)
    return out


def run_chaos(config, out_dir: str, *, progress: bool = True, devices=None) -> dict:
    """The ``jdvs chaos`` command: chaos.json and figures in ``out_dir``."""
    t0 = time.perf_counter()
    c = cfgmod.as_config(config)
    out = run_study(c, progress=progress, devices=devices)
    arrays = out.pop("_arrays")
    out["wall_s"] = time.perf_counter() - t0
    out["config"] = cfgmod.echo(c, out_dir)  # its URDF path as seen from out_dir
    os.makedirs(out_dir, exist_ok=True)
    out["files"] = [plots.save(fig, os.path.join(out_dir, name))
                    for name, fig in plots.chaos_figures(arrays, out).items()]
    write_json(os.path.join(out_dir, "chaos.json"), out)
    return out
