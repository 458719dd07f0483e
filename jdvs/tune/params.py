"""The tuned numbers theta: their unconstrained coordinates and the search box.

The tuned numbers (``[tune] params``, a subset of K_P, K_D, D, a, k_Dr,
k_Pr, alpha_r, lambda = dfc_gain) are optimised in unconstrained coordinates z:

    K_P, K_D (per image row), k_Dr, k_Pr, alpha_r, lambda = exp(z)  (> 0)
    D = exp(z - mean(z))          (> 0, geometric mean 1: tau does not change when D is scaled)
    a = 1 + 2 tanh(z)             (in (-1, 3); W = M^(-a/2) D M^(-a/2) is SPD for every real a)

Searches and Levenberg-Marquardt work in *box coordinates* x in [0, 1]^d
over ``SEARCH_RANGES``: log-uniform for the positive numbers, uniform for a,

    K_P = lo (hi / lo)^x,    a = lo + (hi - lo) x,

so that one unit of x is the box's width in every direction (the search's
sigma, the trust region's radius and the random draws share one scale).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from jdvs import law as ctl

A_MID, A_HALF = 1.0, 2.0        # a = A_MID + A_HALF tanh(z), in (-1, 3)
# Start values used where the config switches a tuned term off (0 has no log).
# alpha_r multiplies grad w of the image Jacobian, ~1e6 px^2/rad^3 on paper_3r: 1e-3 would
# be ~1e3 N m, so its floor and search box sit far lower than the others.
FLOORS = {"k_Dr": 1e-3, "k_Pr": 1e-3, "alpha_r": 1e-6, "dfc_gain": 0.05}
# The box of every method (searches, CMA-ES, the tuner) in natural units: log-uniform
# (positive numbers), uniform (a).
SEARCH_RANGES = {"K_P": (1e-2, 1e3), "K_D": (1e-1, 1e2), "D": (0.1, 10.0), "a": (-0.9, 2.9),
                 "k_Dr": (1e-3, 10.0), "k_Pr": (1e-3, 10.0), "alpha_r": (1e-8, 1e-4),
                 "dfc_gain": (1e-2, 10.0)}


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


def n_scalars(theta: dict) -> int:
    return int(sum(np.size(v) for v in theta.values()))


# ---------------------------------------------------------------------------
# Box coordinates.

def _log_box(name: str) -> tuple[float, float]:
    lo, hi = SEARCH_RANGES[name]
    return math.log(lo), math.log(hi)


def theta_from_unit(x: dict) -> dict:
    """theta from box coordinates ``x`` (a dict like theta, values in [0, 1]);
    differentiable (jnp), so that a Jacobian in x is one jacfwd."""
    out = {}
    for name, u in x.items():
        if name == "a":
            lo, hi = SEARCH_RANGES["a"]
            out[name] = jnp.arctanh((lo + (hi - lo) * u - A_MID) / A_HALF)
        else:
            lo, hi = _log_box(name)
            out[name] = lo + (hi - lo) * u
    return out


def unit_from_theta(theta: dict) -> dict:
    """Box coordinates of ``theta`` (inverse of :func:`theta_from_unit`; D is
    taken at geometric mean 1, the representative :func:`values` uses), clipped
    into [0, 1]: a start outside the box starts on its face."""
    out = {}
    for name, z in theta.items():
        z = np.asarray(z, dtype=np.float64)
        if name == "a":
            lo, hi = SEARCH_RANGES["a"]
            u = (A_MID + A_HALF * np.tanh(z) - lo) / (hi - lo)
        else:
            lo, hi = _log_box(name)
            u = ((z - np.mean(z) if name == "D" else z) - lo) / (hi - lo)
        out[name] = np.clip(u, 0.0, 1.0)
    return as_theta(out)


def flat(tree: dict) -> np.ndarray:
    """The scalars of a theta-like dict as one vector (ravel_pytree's order: sorted keys)."""
    return np.asarray(ravel_pytree(tree)[0])


def unflatten(template: dict, vector) -> dict:
    """The inverse of :func:`flat` for dicts shaped like ``template``."""
    return as_theta(jax.tree.map(np.asarray, ravel_pytree(template)[1](jnp.asarray(vector))))


def scalar_names(theta: dict) -> list:
    """'K_P[0]', ... in the order of :func:`flat`."""
    return [f"{k}[{i}]" for k in sorted(theta) for i in range(np.size(theta[k]))]


def theta_at(template: dict, x) -> dict:
    """theta (float64 numpy leaves) at the flat box coordinates ``x``, shaped
    like ``template``: the host-side inverse of ``flat(unit_from_theta(.))``."""
    return as_theta(jax.tree.map(np.asarray, theta_from_unit(unflatten(template, x))))
