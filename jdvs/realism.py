"""Non-idealities of a real visual servoing loop, and model mismatch.

Each is off in ``Realism.ideal(n)``; each is a traced number, so a batch can
mix them and gradients flow through them. Where the physical version is not
differentiable (rounding to pixels, a hard torque limit) a smooth variant is
offered and chosen by a static setting (``SimSettings.quantize``,
``SimSettings.saturation``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jdvs.robot import Robot

Array = jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Realism:
    """Non-idealities of a real loop, per member (traced). ``Realism.ideal(n)``
    switches all of them off. Model mismatch is not here: pass a perturbed
    plant robot (:func:`jdvs.realism.perturbed_robot`) and the nominal model.

    pixel_noise_std: white Gaussian noise on each image coordinate, px.
    friction_viscous: (n,) b in tau_f = b qd + F_c tanh(qd / v_c), N m s/rad.
    friction_coulomb: (n,) F_c, N m.  coulomb_velocity: v_c, rad/s (> 0).
    tau_max: (n,) actuator torque limit, N m (inf: none).
    depth_scale: the controller's depth estimate over the true depth.
    key: PRNG key of the pixel noise.
    """

    pixel_noise_std: Array
    friction_viscous: Array
    friction_coulomb: Array
    coulomb_velocity: Array
    tau_max: Array
    depth_scale: Array
    key: Array

    @staticmethod
    def ideal(n: int, seed: int = 0) -> "Realism":
        """No noise, no friction, no torque limit, exact depth, for n joints."""
        f = lambda x: jnp.asarray(x, dtype=jnp.float64)
        return Realism(pixel_noise_std=f(0.0), friction_viscous=f(np.zeros(n)),
                       friction_coulomb=f(np.zeros(n)), coulomb_velocity=f(0.01),
                       tau_max=f(np.full(n, np.inf)), depth_scale=f(1.0),
                       key=jax.random.PRNGKey(seed))

    def replace(self, **changes) -> "Realism":
        """A copy with some fields replaced."""
        return dataclasses.replace(self, **changes)


def friction_torque(realism: Realism, qd: Array) -> Array:
    """tau_f = b qd + F_c tanh(qd / v_c) (N m), opposing motion: qd . tau_f >= 0."""
    return realism.friction_viscous * qd + realism.friction_coulomb * jnp.tanh(qd / realism.coulomb_velocity)


# "smooth" saturation is the identity up to this fraction of tau_max
SMOOTH_SATURATION_KNEE = 0.8


def saturate(tau: Array, tau_max: Array, style: str) -> Array:
    """|tau_i| <= tau_max_i (N m): clip ("hard"), or ("smooth") the identity up
    to the knee k tau_max (k = SMOOTH_SATURATION_KNEE) and a tanh above it,

        tau_s = sign(tau) (k L + (1 - k) L tanh((|tau| - k L) / ((1 - k) L))),  L = tau_max,

    which meets the identity with equal first and second derivatives at the
    knee (tanh' = 1, tanh'' = 0 at 0) and tends to L. Why a knee: the plain
    L tanh(tau / L) delivers less than the law asks at every torque (8 % less
    at half the limit), and an arm that holds its weight near its limits (the
    Panda's training member under jdvs tune) then sags out of the image
    where the real, clipped loop tracks to a pixel. Below the knee the smooth
    loop is the hard one."""
    if style == "smooth":
        finite = jnp.isfinite(tau_max)
        L = jnp.where(finite, tau_max, 1.0)
        knee, span = SMOOTH_SATURATION_KNEE * L, (1.0 - SMOOTH_SATURATION_KNEE) * L
        size = jnp.abs(tau)
        above = jnp.sign(tau) * (knee + span * jnp.tanh((size - knee) / span))
        return jnp.where(finite & (size > knee), above, tau)
    return jnp.clip(tau, -tau_max, tau_max)


def quantize_pixels(s: Array, style: str) -> Array:
    """Integer pixel coordinates. "hard" rounds; "smooth" has the rounded
    value but the identity derivative (straight-through), so gradients live."""
    if style == "hard":
        return jnp.round(s)
    if style == "smooth":
        return s + jax.lax.stop_gradient(jnp.round(s) - s)
    return s


def perturbed_robot(robot: Robot, key: Array, *, mass_rel: float = 0.0, com_abs: float = 0.0,
                    inertia_rel: float = 0.0, armature_rel: float = 0.0) -> Robot:
    """The plant's robot when the controller's model is ``robot``.

    Each link's mass and inertia are scaled by (1 + r), r ~ U(-rel, rel);
    centres of mass move by U(-com_abs, com_abs) m per axis; armature scales
    like mass. Seeded by ``key``; traceable (vmap over keys for a batch of
    plants). Scaling an inertia by a positive factor keeps it physical.
    """
    k = jax.random.split(key, 4)
    n = robot.n
    u = lambda kk, shape: jax.random.uniform(kk, shape, robot.mass.dtype, -1.0, 1.0)
    return robot.replace(
        mass=robot.mass * (1.0 + mass_rel * u(k[0], (n,))),
        com=robot.com + com_abs * u(k[1], (n, 3)),
        inertia=robot.inertia * (1.0 + inertia_rel * u(k[2], (n,)))[:, None, None],
        armature=robot.armature * (1.0 + armature_rel * u(k[3], (n,))))
