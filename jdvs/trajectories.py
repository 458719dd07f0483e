"""Desired image trajectories s_d(t) with exact first and second derivatives.

Periodic paths are truncated Fourier series in the phase theta = omega t + phase:

    s_d(t) = centre + sum_{h=1..H} cos_h cos(h theta) + sin_h sin(h theta)   (px)

so s_d', s_d'' are exact (no finite differences), every path is C-infinity,
the period is 2 pi / omega, and paths of different shapes batch together as
arrays (pad with zero harmonics). Features are stacked like the image
features: (2k,) for k points, (u1, v1, u2, v2, ...).

* :func:`circle` - the paper's Eq. 28.
* :func:`rounded_square` - Experiment 2's "trajectory with abrupt changes":
  a square of the circle's extent traversed at constant speed, its corners
  rounded (C2 and beyond) by a low-pass of the Fourier series; see
  ``results/trajectories.png``.
* :func:`from_waypoints` - a closed polygon through user waypoints, smoothed
  the same way.
* :class:`FunctionPath` - any user function s_d(t) (derivatives by jvp).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jdvs.errors import InputError

Array = jax.Array

# Eq. 28: s_d = [320 + 166 cos(w t + pi/4), 265 + 160 sin(w t + pi/4)] px.
PAPER_CENTRE = (320.0, 265.0)
PAPER_RADII = (166.0, 160.0)
PAPER_PHASE = np.pi / 4


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FourierPath:
    """Periodic path: centre (m,), cos_coef (H, m), sin_coef (H, m), omega (rad/s),
    phase (rad). Harmonic h multiplies cos(h theta) / sin(h theta)."""

    centre: Array
    cos_coef: Array
    sin_coef: Array
    omega: Array
    phase: Array

    @property
    def period(self) -> Array:
        """2 pi / omega (s)."""
        return 2.0 * jnp.pi / self.omega

    def replace(self, **changes) -> "FourierPath":
        """A copy with some fields replaced (centre, coefficients, omega, phase)."""
        return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class FunctionPath:
    """A user path: ``fn(t) -> s_d (m,)`` in px, any JAX-traceable function.
    Not a batchable leaf (the function is static); derivatives by jvp."""

    fn: Callable[[Array], Array]
    period: float = float("nan")


def desired(path, t: Array) -> tuple[Array, Array, Array]:
    """(s_d, s_d', s_d'') at time t (s): px, px/s, px/s^2."""
    return desired_function(path)(t)


def desired_function(path, orders: tuple[int, ...] = (0, 1, 2)
                     ) -> Callable[[Array], tuple[Array, ...]]:
    """t -> the derivatives ``orders`` of s_d at t (0: s_d px, 1: s_d' px/s,
    2: s_d'' px/s^2), in the order asked; the default is :func:`desired`.

    What does not depend on t is formed once: a loop that evaluates the path
    every step builds the function before the loop, so its series
    coefficients are not rebuilt (or left to the compiler to hoist) at every
    call. A Fourier path sums only the series asked for: the closed loop
    reads s_d and s_d'' at each step and s_d, s_d' at each frame, and the
    path is its largest item of arithmetic (benchmarks/HISTORY.md).
    """
    orders = tuple(int(k) for k in orders)
    if not orders or any(k not in (0, 1, 2) for k in orders):
        raise InputError(f"orders = {orders}: use derivative orders among 0, 1, 2")
    if isinstance(path, FunctionPath):
        f = path.fn
        df = lambda x: jax.jvp(f, (x,), (jnp.ones_like(x),))[1]

        def function_path(t):
            s, sd = jax.jvp(f, (t,), (jnp.ones_like(t),))
            sdd = jax.jvp(df, (t,), (jnp.ones_like(t),))[1] if 2 in orders else None
            return tuple((s, sd, sdd)[k] for k in orders)
        return function_path
    # s_d, s_d', s_d'' are three trigonometric series in theta with the
    # coefficients (cos, sin) = (a, b), (h w b, -h w a), (-(h w)^2 a, -(h w)^2 b):
    # summed together by Clenshaw's recurrence, which needs cos and sin of theta
    # only (not of every harmonic: 2 instead of 4 H transcendentals per call).
    H = path.cos_coef.shape[0]
    hw = (jnp.arange(1, H + 1, dtype=path.cos_coef.dtype) * path.omega)[:, None]
    a, b = path.cos_coef, path.sin_coef
    cos_series = {0: a, 1: hw * b, 2: -(hw**2) * a}
    sin_series = {0: b, 1: -hw * a, 2: -(hw**2) * b}
    alpha_cos = jnp.concatenate([cos_series[k] for k in orders], axis=1)  # (H, len(orders) m)
    alpha_sin = jnp.concatenate([sin_series[k] for k in orders], axis=1)
    m = a.shape[1]
    # both series share the recurrence's multiplier 2 cos(theta): one recurrence
    # over (2, len(orders) m) rows, its coefficients split per harmonic once, here
    alpha = tuple(jnp.stack([alpha_cos, alpha_sin], axis=1))  # H x (2, len(orders) m)

    def fourier_path(t):
        theta = path.omega * t + path.phase
        cos_t, sin_t = jnp.cos(theta), jnp.sin(theta)
        y1, y2 = _clenshaw(alpha, 2.0 * cos_t)
        # cos(h theta): phi0 = 1, phi1 = cos theta; sin(h theta): phi0 = 0, phi1 = sin theta
        total = (y1[0] * cos_t - y2[0]) + y1[1] * sin_t
        rows = [total[i * m:(i + 1) * m] for i in range(len(orders))]
        return tuple(path.centre + r if k == 0 else r for r, k in zip(rows, orders))
    return fourier_path


def _clenshaw(alpha: tuple, two_cos_t: Array) -> tuple[Array, Array]:
    """(y_1, y_2) of the backward recurrence y_h = alpha_h + 2 cos(theta) y_{h+1} - y_{h+2}
    (y_{H+1} = y_{H+2} = 0), for the series sum_{h=1..H} alpha_h phi_h with
    phi_{h+1} = 2 cos(theta) phi_h - phi_{h-1} (phi_h = cos(h theta) or sin(h theta)):
    the sum is y_1 phi_1 - y_2 phi_0. Unrolled over the (static, few) harmonics.
    """
    y1 = jnp.zeros_like(alpha[0])
    y2 = y1
    for alpha_h in reversed(alpha):
        y1, y2 = alpha_h + two_cos_t * y1 - y2, y1
    return y1, y2


def circle(omega, centre=PAPER_CENTRE, radii=PAPER_RADII, phase=PAPER_PHASE,
           harmonics: int = 1) -> FourierPath:
    """Ellipse s_d = centre + (r_u cos(theta), r_v sin(theta)) (Eq. 28 by default).

    ``harmonics`` pads with zero harmonics so it batches with other paths.
    """
    _check_omega(omega)
    cos_coef = np.zeros((harmonics, 2))
    sin_coef = np.zeros((harmonics, 2))
    cos_coef[0, 0], sin_coef[0, 1] = radii
    return _make(centre, cos_coef, sin_coef, omega, phase)


def rounded_square(omega, centre=PAPER_CENTRE, half_extent=PAPER_RADII, phase=PAPER_PHASE,
                   harmonics: int = 24) -> FourierPath:
    """Experiment 2: a square path with sharp-looking, rounded corners.

    The rectangle with half-sides ``half_extent`` (the extent of Eq. 28) is
    traversed at constant speed, counter-clockwise in (u, v) like Eq. 28:
    theta = 0 is the midpoint (hu, 0) of the right side, theta = pi/4 (the
    default phase at t = 0) the corner region (hu, hv) for a near-square.
    The Fourier series is cut at ``harmonics`` with Lanczos sigma factors,
    which rounds each corner over about 1/harmonics of the perimeter without
    ringing; the path is smooth (C-infinity, in particular C2).
    """
    hu, hv = half_extent
    poly = np.array([[hu, 0.0], [hu, hv], [-hu, hv], [-hu, -hv], [hu, -hv]])
    return _polygon_path(poly, omega, centre, phase, harmonics)


def from_waypoints(waypoints, omega, phase=0.0, harmonics: int = 24) -> FourierPath:
    """Closed path through ``waypoints`` (N, m) px at constant speed, smoothed
    by a sigma-tapered Fourier series of ``harmonics`` terms (C-infinity);
    theta = 0 is the first waypoint."""
    pts = np.asarray(waypoints, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[0] < 3:
        raise InputError("waypoints: give an (N, m) array with N >= 3 points")
    centre = pts.mean(axis=0)
    return _polygon_path(pts - centre, omega, centre, phase, harmonics)


def _polygon_path(poly, omega, centre, phase, harmonics, samples=4096) -> FourierPath:
    _check_omega(omega)
    closed = np.concatenate([poly, poly[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.linspace(0.0, arc[-1], samples, endpoint=False)
    pts = np.stack([np.interp(s, arc, closed[:, j]) for j in range(closed.shape[1])], 1)
    spec = np.fft.rfft(pts, axis=0) / samples
    h = np.arange(1, harmonics + 1)
    sigma = np.sinc(h / (harmonics + 1))  # Lanczos factors: no Gibbs overshoot
    cos_coef = 2.0 * spec[1:harmonics + 1].real * sigma[:, None]
    sin_coef = -2.0 * spec[1:harmonics + 1].imag * sigma[:, None]
    centre = np.asarray(centre, dtype=np.float64) + spec[0].real
    return _make(centre, cos_coef, sin_coef, omega, phase)


def _make(centre, cos_coef, sin_coef, omega, phase) -> FourierPath:
    f = lambda x: jnp.asarray(x, dtype=jnp.float64)
    return FourierPath(centre=f(centre), cos_coef=f(cos_coef), sin_coef=f(sin_coef),
                       omega=f(omega), phase=f(phase))


def _check_omega(omega) -> None:
    if isinstance(omega, jax.core.Tracer):  # under jit/vmap: a documented precondition
        return
    w = np.asarray(omega, dtype=np.float64)
    if not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise InputError(f"omega = {omega}: angular speed must be > 0 rad/s")
