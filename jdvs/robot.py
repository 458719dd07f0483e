"""The robot model: an immutable pytree for a serial chain of 1-DoF joints.

Frames. Link i's frame (i = 1..n) is rigidly attached to link i. Its world pose
is

    T_0_i(q) = T_0_{i-1}(q) @ origin[i] @ motion(axis[i], q_i),   T_0_0 = I,

where ``origin[i]`` is the fixed transform from link i-1's frame to joint i's
frame at q_i = 0 (the robot's base pose is folded into ``origin[0]``) and
``motion`` is a rotation by q_i (rad) about ``axis[i]`` for a revolute joint or
a translation by q_i (m) along it for a prismatic one. The camera frame is
``T_0_n @ tool``. This is the URDF convention; standard DH chains are converted
to it by :meth:`Robot.from_dh`.

Pytree rule (as in MJX): every ``jax.Array`` field is a traced leaf - so masses,
inertias, armature, gravity, link transforms and the camera mount can be
vmapped and differentiated without retracing - while the topology
(``joint_types``, ``joint_names``) is static metadata.

Units: SI throughout (m, kg, kg m^2, rad, N, N m).
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jdvs import transforms as tf
from jdvs import urdf
from jdvs.validate import as_array, check_inertia, check_rigid
from jdvs.errors import InputError

REVOLUTE = "revolute"
PRISMATIC = "prismatic"
JOINT_TYPES = (REVOLUTE, PRISMATIC)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Robot:
    """Serial-chain robot: kinematic tree data (static) plus numeric parameters.

    Attributes:
      origin:   (n, 4, 4) joint frame in the parent link frame at q = 0.
      axis:     (n, 3) unit joint axis, in the joint (= child link) frame.
      mass:     (n,) link masses, kg (>= 0).
      com:      (n, 3) centre of mass of link i in link i's frame, m.
      inertia:  (n, 3, 3) rotational inertia about the centre of mass, axes of
                link i's frame, kg m^2 (symmetric PSD).
      armature: (n,) reflected rotor inertia J_m G^2 added to M's diagonal
                (kg m^2 for revolute, kg for prismatic).
      gravity:  (3,) gravitational acceleration in the world frame, m/s^2.
      tool:     (4, 4) camera frame in link n's frame.
      joint_types: static tuple of "revolute" / "prismatic".
      joint_names: static tuple of names (for messages and plots).
    """

    origin: jax.Array
    axis: jax.Array
    mass: jax.Array
    com: jax.Array
    inertia: jax.Array
    armature: jax.Array
    gravity: jax.Array
    tool: jax.Array
    joint_types: tuple = dataclasses.field(metadata=dict(static=True), default=())
    joint_names: tuple = dataclasses.field(metadata=dict(static=True), default=())

    @property
    def n(self) -> int:
        """Number of joints (static)."""
        return len(self.joint_types)

    # ------------------------------------------------------------------
    @classmethod
    def create(
        cls,
        *,
        origin,
        axis,
        mass,
        com,
        inertia,
        joint_types: Sequence[str],
        armature=None,
        gravity=(0.0, 0.0, -9.81),
        tool=None,
        joint_names: Optional[Sequence[str]] = None,
        check_triangle: bool = True,
    ) -> "Robot":
        """Validated constructor from concrete numbers (the URDF convention).

        Raises ValueError naming the field and the fix when a shape or a
        physical constraint is violated. ``check_triangle=False`` skips only
        the inertia triangle inequality, for published data sets that break
        it (see :func:`jdvs.robots.puma560`).
        """
        joint_types = tuple(joint_types)
        n = len(joint_types)
        if n == 0:
            raise InputError("joint_types: a robot needs at least one joint")
        for i, t in enumerate(joint_types):
            if t not in JOINT_TYPES:
                raise InputError(
                    f"joint_types[{i}]: unknown joint type {t!r}; use one of {JOINT_TYPES}")
        origin = as_array("origin", origin, (n, 4, 4))
        axis = as_array("axis", axis, (n, 3))
        norms = np.linalg.norm(axis, axis=1)
        if np.any(norms < 1e-12):
            i = int(np.argmin(norms))
            raise InputError(f"axis[{i}]: joint axis is zero; give a non-zero direction")
        axis = axis / norms[:, None]
        mass = as_array("mass", mass, (n,))
        com = as_array("com", com, (n, 3))
        inertia = as_array("inertia", inertia, (n, 3, 3))
        armature = np.zeros(n) if armature is None else as_array("armature", armature, (n,))
        gravity = as_array("gravity", gravity, (3,))
        tool = np.eye(4) if tool is None else as_array("tool", tool, (4, 4))
        for i in range(n):
            check_rigid(f"origin[{i}]", origin[i])
        check_rigid("tool", tool)
        if np.any(mass < 0):
            i = int(np.argmin(mass))
            raise InputError(f"mass[{i}] = {mass[i]}: masses must be >= 0 kg")
        if np.any(armature < 0):
            i = int(np.argmin(armature))
            raise InputError(f"armature[{i}] = {armature[i]}: armature must be >= 0")
        for i in range(n):
            check_inertia(f"inertia[{i}]", inertia[i], check_triangle)
        if joint_names is None:
            joint_names = tuple(f"joint{i + 1}" for i in range(n))
        joint_names = tuple(str(s) for s in joint_names)
        if len(joint_names) != n:
            raise InputError(f"joint_names: expected {n} names, got {len(joint_names)}")
        f = lambda x: jnp.asarray(x, dtype=jnp.float64)
        return cls(origin=f(origin), axis=f(axis), mass=f(mass), com=f(com),
                   inertia=f(inertia), armature=f(armature), gravity=f(gravity),
                   tool=f(tool), joint_types=joint_types, joint_names=joint_names)

    @classmethod
    def from_dh(
        cls,
        *,
        d,
        a,
        alpha,
        offset,
        mass,
        com,
        inertia,
        gravity=(0.0, 0.0, -9.81),
        joint_types=None,
        armature=None,
        base=None,
        tool=None,
        joint_names=None,
        check_triangle: bool = True,
    ) -> "Robot":
        """Robot from standard (distal) Denavit-Hartenberg parameters.

        Link i's DH frame is ``T_{i-1,i} = Rz(theta_i + offset_i) Tz(d_i)
        Tx(a_i) Rx(alpha_i)`` with theta_i = q_i for a revolute joint; for a
        prismatic joint q_i adds to d_i and theta_i = 0. ``com`` (n, 3) and
        ``inertia`` (n, 3, 3, about the centre of mass) are given in DH frame
        i; ``base`` (4x4) is the world pose of DH frame 0; ``tool`` (4x4) is
        the camera frame in DH frame n.

        Conversion: Rz(q) and Tz(q) commute with Rz(offset) Tz(d), so
        ``T_{i-1,i} = motion_z(q_i) P_i`` with the constant
        ``P_i = Rz(offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``. Our link frame i
        is DH frame i times P_i^-1: origin[0] = base, origin[i] = P_{i-1},
        axis = z, link quantities are moved through P_i and tool -> P_n tool.
        """
        d = as_array("d", d, None)
        n = d.shape[0] if d.ndim == 1 else -1
        if n <= 0:
            raise InputError("d: give a 1-D sequence with one entry per joint")
        a = as_array("a", a, (n,))
        alpha = as_array("alpha", alpha, (n,))
        offset = as_array("offset", offset, (n,))
        com = as_array("com", com, (n, 3))
        inertia = as_array("inertia", inertia, (n, 3, 3))
        joint_types = (REVOLUTE,) * n if joint_types is None else tuple(joint_types)
        if len(joint_types) != n:
            raise InputError(f"joint_types: expected {n} entries (one per DH row), got {len(joint_types)}")
        base = np.eye(4) if base is None else as_array("base", base, (4, 4))
        tool = np.eye(4) if tool is None else as_array("tool", tool, (4, 4))
        P = np.stack([tf.np_rot_z(offset[i]) @ tf.np_trans(0, 0, d[i]) @ tf.np_trans(a[i], 0, 0)
                      @ tf.np_rot_x(alpha[i]) for i in range(n)])
        origin = np.concatenate([base[None], P[:-1]], axis=0)
        R = P[:, :3, :3]
        com_link = np.einsum("nij,nj->ni", R, com) + P[:, :3, 3]
        inertia_link = np.einsum("nij,njk,nlk->nil", R, inertia, R)
        return cls.create(origin=origin, axis=np.tile([0.0, 0.0, 1.0], (n, 1)), mass=mass,
                          com=com_link, inertia=inertia_link, joint_types=joint_types,
                          armature=armature, gravity=gravity, tool=P[-1] @ tool,
                          joint_names=joint_names, check_triangle=check_triangle)

    @classmethod
    def from_urdf(cls, path, *, tip_link, base_link=None, camera=None, armature=None,
                  gravity=None, check_triangle: bool = True) -> "Robot":
        """Robot from a URDF file: the chain from ``base_link`` to ``tip_link``.

        ``camera`` (4x4) is the camera frame in the tip link's frame. The
        arguments and what is read: :func:`jdvs.urdf.chain_arguments`.
        """
        arguments = urdf.chain_arguments(path, tip_link=tip_link, base_link=base_link,
                                         camera=camera, armature=armature, gravity=gravity,
                                         check_triangle=check_triangle)
        try:
            return cls.create(**arguments)
        except ValueError as exc:  # e.g. an armature of the wrong length: name the file too
            raise InputError(f"{path}: {exc}") from None

    def replace(self, **changes) -> "Robot":
        """A copy with some fields replaced (no validation: use under jit)."""
        return dataclasses.replace(self, **changes)


def same_parameters(robot: Robot, other: Robot) -> bool:
    """True when ``robot`` has ``other``'s topology (joint types, names) and
    numbers, value for value. ``robot``'s arrays may carry a leading batch
    axis: then every member must equal ``other``. Reads concrete values:
    traced arguments (inside jit) count as equal, since they cannot be read."""
    if jax.tree.structure(robot) != jax.tree.structure(other):
        return False  # other static data (joint types, names) or another pytree
    for p, m in zip(jax.tree.leaves(robot), jax.tree.leaves(other)):
        if isinstance(p, jax.core.Tracer) or isinstance(m, jax.core.Tracer):
            continue
        p, m = np.asarray(p), np.asarray(m)
        if p.shape != m.shape and p.shape[1:] != m.shape:
            return False
        if not np.array_equal(p, np.broadcast_to(m, p.shape)):
            return False
    return True

