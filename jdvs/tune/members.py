"""Which members a tuning run trains, validates and is judged on, all drawn
from the declared operating range ``[tune] omega_range`` x ``[tune] trajectories``.

- Held-out: ``heldout_trajectories`` x ``heldout_omegas`` x ``heldout_seeds``
  (seeds [run] seed + 2000 ..); unset lists are the range's trajectories and
  ``heldout_n_omegas`` speeds evenly spaced over the range, its ends included.
- Training set k (one per seed of every method, so that seed k of the tuner
  and of each baseline see the same members): per trajectory,
  ``train_n_omegas`` speeds drawn to span the range, one near each end and
  the rest one per equal stratum between (or the explicit ``train_omegas``),
  never a held-out speed; noise seeds
  [run] seed + 100 k + j; each member starts ``train_offset_px`` px off the
  path in a drawn direction, so that the transient shows the gains' slow modes.
- Validation set k (Adam's early stopping): the training cases with seeds
  [run] seed + 1000 + 100 k + j.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np

from jdvs import batch as bt
from jdvs import config as cfgmod
from jdvs import sim
from jdvs.tune.objective import Problem, evaluate
from jdvs.tune.params import FLOORS, from_params

HELDOUT_SEED0, VALIDATION_SEED0 = 2000, 1000
SET_SEED_STRIDE = 100  # seeds of training set k: [run] seed + 100 k + j
END_BAND = 0.04  # training speeds within 4 % of the range's width of each end


class Case(NamedTuple):
    """One member to build: path, speed (rad/s), noise seed, start offset (px)."""
    trajectory: str
    omega: float
    seed: int
    offset_px: tuple


def heldout_cases(c: cfgmod.Config) -> list:
    t = c.tune
    trajs = t.heldout_trajectories or t.trajectories
    return [Case(tr, float(w), c.run.seed + HELDOUT_SEED0 + s, (0.0, 0.0))
            for tr in trajs for w in heldout_omegas(c) for s in range(t.heldout_seeds)]


def heldout_omegas(c: cfgmod.Config) -> tuple:
    t = c.tune
    if t.heldout_omegas:
        return tuple(float(w) for w in t.heldout_omegas)
    lo, hi = t.omega_range
    return tuple(float(w) for w in np.linspace(lo, hi, t.heldout_n_omegas))


def train_omegas(c: cfgmod.Config, k: int, trajectory_index: int) -> tuple:
    """Training speeds of set k on one path: explicit, or ``train_n_omegas``
    drawn to span the range: one within END_BAND of each end (the ends are
    where the gains are hardest to meet, and held out) and one per equal
    stratum of the interior; a draw that falls on a held-out speed is redrawn."""
    t = c.tune
    if t.train_omegas:
        return tuple(float(w) for w in t.train_omegas)
    lo, hi = t.omega_range
    rng = np.random.default_rng([c.run.seed, k, trajectory_index, 11])
    band = END_BAND * (hi - lo)
    n = t.train_n_omegas
    if n == 1:
        strata = [(lo, hi)]
    else:
        inner = np.linspace(lo + band, hi - band, n - 1)
        strata = [(lo, lo + band)] + list(zip(inner[:-1], inner[1:])) + [(hi - band, hi)]
    held = np.asarray(heldout_omegas(c))
    out = []
    for a, b in strata:
        w = rng.uniform(a, b)
        while np.min(np.abs(held - w)) < 1e-3 * (hi - lo):
            w = rng.uniform(a, b)
        out.append(float(w))
    return tuple(out)


def train_cases(c: cfgmod.Config, k: int, validation: bool = False) -> list:
    t = c.tune
    trajs = t.train_trajectories or t.trajectories
    seeds = t.validation_seeds if validation else t.train_seeds
    seed0 = c.run.seed + SET_SEED_STRIDE * k + (VALIDATION_SEED0 if validation else 0)
    rng = np.random.default_rng([c.run.seed, k, int(validation), 13])
    cases = []
    for i, tr in enumerate(trajs):
        for w in train_omegas(c, k, i):
            for s in range(seeds):
                phi = rng.uniform(0.0, 2.0 * math.pi)
                off = (t.train_offset_px * math.cos(phi), t.train_offset_px * math.sin(phi))
                cases.append(Case(tr, w, seed0 + s, off))
    return cases


def case_config(c: cfgmod.Config, duration: float, smooth: bool) -> cfgmod.Config:
    """The config that builds tuning members: the tuned controller, the tuned
    terms that start at 0 switched on (their static parts), and for training
    the smooth variants of the non-smooth non-idealities."""
    t = c.tune
    c = cfgmod.replace(c, "run", duration=duration, controllers=(t.controller,), seeds=1)
    floors = {k: v for k, v in FLOORS.items() if k in t.params and getattr(c.controller, k) == 0.0}
    if floors:
        c = cfgmod.replace(c, "controller", **floors)
    if smooth:
        c = cfgmod.replace(c, "realism", saturation="smooth",
                           quantize="smooth" if c.realism.quantize != "off" else "off")
    return c


def build_cases(c: cfgmod.Config, cases: list) -> bt.Batch:
    """One batch of ``cases`` built from the case config ``c``, in order."""
    parts = []
    for case in cases:
        cc = cfgmod.replace(c, "run", trajectories=(case.trajectory,), omegas=(case.omega,))
        cc = cfgmod.replace(cc, "start", offset_px=tuple(case.offset_px))
        parts.append(bt.build(cc, first_seed=case.seed - c.run.seed))
    return bt.concatenate(parts)


def problem(c: cfgmod.Config, cases: list, duration: float, devices: int,
            checkpoint: sim.Checkpoint) -> Problem:
    """The scored members of ``cases`` (training: smooth non-idealities, failures
    do not freeze), with the start gains' RMS torque on each as its reference."""
    cc = case_config(c, duration, smooth=True)
    batch = build_cases(cc, cases)
    batch = batch._replace(settings=dataclasses.replace(batch.settings, checkpoint=checkpoint,
                                                        freeze_on="divergence"))
    ones = np.ones((len(batch.members), batch.model.n))
    prob = Problem(batch=batch, ref_rms=ones)
    theta0 = from_params(bt.member(batch.params, 0), c.tune.params)
    _, m = evaluate(prob, theta0, c.tune, devices, c.run.periods_for_residual)
    return prob._replace(ref_rms=np.maximum(np.where(np.isfinite(m.rms_torque), m.rms_torque, 1.0),
                                            1e-6))


def check_range(c: cfgmod.Config) -> None:
    """ConfigError naming the [tune] key whose members leave the declared range,
    or whose held-out speeds are trained on."""
    t = c.tune
    lo, hi = t.omega_range
    if not lo < hi:
        raise cfgmod.ConfigError(f"[tune] omega_range = {list(t.omega_range)}: expected [lo, hi] "
                                 "with 0 < lo < hi, rad/s")
    for key in ("heldout_omegas", "train_omegas"):
        for w in getattr(t, key):
            if not lo - 1e-12 <= w <= hi + 1e-12:
                raise cfgmod.ConfigError(f"[tune] {key}: {w} rad/s lies outside omega_range = "
                                         f"[{lo:g}, {hi:g}]; widen the range or drop the speed")
    for key in ("heldout_trajectories", "train_trajectories"):
        for name in getattr(t, key):
            if name not in t.trajectories:
                raise cfgmod.ConfigError(f"[tune] {key}: {name!r} is not in the operating range's "
                                         f"trajectories = {list(t.trajectories)}; add it there or drop it")
    clash = sorted(set(map(float, t.train_omegas)) & set(heldout_omegas(c)))
    if clash:
        raise cfgmod.ConfigError(f"[tune] train_omegas: {clash} rad/s are held-out speeds "
                                 "(heldout_omegas); held-out members are never trained on")
