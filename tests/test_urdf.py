"""URDF loader checked against the DH preset of the same arm and against
Pinocchio, an independent dynamics library reading the same file: Puma 560,
fixed-joint merging, prismatic / continuous joints with arbitrary axes and
rotated inertial frames, sub-chains, and the error messages."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import jdvs
from jdvs import dynamics as dyn
from jdvs import robots
from jdvs import transforms as tf

from helpers import assert_rel, random_inertia, rel_err, require_pinocchio

PUMA = Path(__file__).parent / "data" / "puma560.urdf"
TOL = 1e-10
N_STATES = 10

# Eager, not jit: jit compiles once per robot structure (joint names and types
# are static), which costs more here than op-by-op dispatch on a few states.
_fk, _jac, _mass = dyn.forward_kinematics, dyn.jacobian, dyn.mass_matrix
_bias, _grav, _invdyn = dyn.bias_forces, dyn.gravity_forces, dyn.inverse_dynamics


def _states(n, seed, count=N_STATES):
    rng = np.random.default_rng(seed)
    return [(rng.uniform(-np.pi, np.pi, n), rng.normal(size=n), rng.normal(size=n))
            for _ in range(count)]


def _compare(a: jdvs.Robot, b: jdvs.Robot, seed: int, links: bool = False,
             count: int = N_STATES) -> float:
    """Assert that two models of one arm agree in everything observable at random
    states; returns the largest relative discrepancy."""
    worst = 0.0
    for q, qd, qdd in _states(a.n, seed, count):
        pairs = [
            ("camera pose", _fk(a, q).camera, _fk(b, q).camera),
            ("jacobian world", _jac(a, q, frame="world"), _jac(b, q, frame="world")),
            ("jacobian camera", _jac(a, q, frame="camera"), _jac(b, q, frame="camera")),
            ("mass_matrix", _mass(a, q), _mass(b, q)),
            ("bias_forces", _bias(a, q, qd), _bias(b, q, qd)),
            ("gravity_forces", _grav(a, q), _grav(b, q)),
            ("inverse_dynamics", _invdyn(a, q, qd, qdd), _invdyn(b, q, qd, qdd)),
        ]
        if links:
            pairs.append(("link poses", _fk(a, q).links, _fk(b, q).links))
        for what, x, y in pairs:
            assert_rel(x, y, TOL, what=what)
            worst = max(worst, rel_err(x, y))
    return worst


# --------------------------------------------------------------------------
# Pinocchio on the same file.

class _Pinocchio:
    """Pinocchio's model of a URDF file, with jdvs's armature and gravity.

    Joint positions are mapped with ``integrate(neutral, q)``, which turns a
    continuous joint's angle into pinocchio's (cos, sin) pair and leaves the
    other 1-DoF joints as they are.
    """

    def __init__(self, path, armature, gravity=(0.0, 0.0, -9.81)):
        self.pin = pin = require_pinocchio()
        self.model = pin.buildModelFromUrdf(str(path))
        self.model.gravity = pin.Motion(np.asarray(gravity, dtype=float), np.zeros(3))
        self.armature = np.asarray(armature, dtype=float)
        # rotor inertia: pinocchio >= 2.6 has Model.armature (in rnea and crba)
        self.add_armature = not hasattr(self.model, "armature")
        if not self.add_armature:
            self.model.armature = self.armature
        self.data = self.model.createData()

    def joint_names(self):
        return tuple(self.model.names[1:])

    def q(self, q):
        return self.pin.integrate(self.model, self.pin.neutral(self.model), np.asarray(q))

    def mass_matrix(self, q):
        M = self.pin.crba(self.model, self.data, self.q(q))
        M = np.triu(M) + np.triu(M, 1).T  # some versions fill the upper triangle only
        return M + np.diag(self.armature) if self.add_armature else M

    def inverse_dynamics(self, q, qd, qdd):
        tau = self.pin.rnea(self.model, self.data, self.q(q), np.asarray(qd), np.asarray(qdd))
        return tau + self.armature * qdd if self.add_armature else tau.copy()

    def gravity_forces(self, q):
        return self.pin.computeGeneralizedGravity(self.model, self.data, self.q(q)).copy()

    def bias_forces(self, q, qd):
        return self.pin.nonLinearEffects(self.model, self.data, self.q(q), np.asarray(qd)).copy()

    def add_frame(self, name, parent_frame, T):
        """An operational frame at T (4x4) in frame ``parent_frame``."""
        pin = self.pin
        parent = self.model.frames[self.model.getFrameId(parent_frame)]
        placement = parent.placement * pin.SE3(T[:3, :3], T[:3, 3])
        self.model.addFrame(pin.Frame(name, parent.parentJoint, self.model.getFrameId(parent_frame),
                                      placement, pin.FrameType.OP_FRAME))
        self.data = self.model.createData()

    def frame(self, q, name):
        """World pose (4x4) and Jacobians (world, local), rows (v, w), of a frame."""
        pin, fid = self.pin, self.model.getFrameId(name)
        qp = self.q(q)
        pin.computeJointJacobians(self.model, self.data, qp)
        pin.updateFramePlacements(self.model, self.data)
        pose = self.data.oMf[fid].homogeneous.copy()
        jw = pin.getFrameJacobian(self.model, self.data, fid, pin.LOCAL_WORLD_ALIGNED).copy()
        jl = pin.getFrameJacobian(self.model, self.data, fid, pin.LOCAL).copy()
        return pose, jw, jl


def _compare_pinocchio(robot: jdvs.Robot, ref: _Pinocchio, frame: str, seed: int) -> float:
    """Assert jdvs == pinocchio at random states (dynamics, and the camera frame
    against pinocchio's frame ``frame``); returns the largest relative error."""
    assert ref.joint_names() == robot.joint_names
    worst = 0.0
    for q, qd, qdd in _states(robot.n, seed):
        pose, jw, jl = ref.frame(q, frame)
        pairs = [
            ("M", _mass(robot, q), ref.mass_matrix(q)),
            ("rnea", _invdyn(robot, q, qd, qdd), ref.inverse_dynamics(q, qd, qdd)),
            ("gravity", _grav(robot, q), ref.gravity_forces(q)),
            ("bias", _bias(robot, q, qd), ref.bias_forces(q, qd)),
            ("camera pose", _fk(robot, q).camera, pose),
            ("jacobian world", _jac(robot, q, frame="world"), jw),
            ("jacobian camera", _jac(robot, q, frame="camera"), jl),
        ]
        for what, x, y in pairs:
            assert_rel(x, y, TOL, what=f"jdvs vs pinocchio {what}")
            worst = max(worst, rel_err(x, y))
    return worst


# --------------------------------------------------------------------------
# Puma 560.

def _puma_urdf(**kw) -> jdvs.Robot:
    # the published data lump rotor inertia into links, which breaks the triangle
    # inequality: check_triangle=False (test_puma_urdf_needs_check_triangle_off)
    return jdvs.Robot.from_urdf(PUMA, check_triangle=False, armature=robots.puma560().armature, **kw)


def test_puma_urdf_needs_check_triangle_off():
    with pytest.raises(ValueError, match="triangle inequality"):
        jdvs.Robot.from_urdf(PUMA, tip_link="link6", armature=robots.puma560().armature)


def test_puma_urdf_parameters_are_the_dh_preset():
    dh, ur = robots.puma560(), _puma_urdf(tip_link="link6")
    assert ur.joint_types == dh.joint_types
    assert ur.joint_names == tuple(f"joint{i}" for i in range(1, 7))
    for field in ("origin", "axis", "mass", "com", "inertia", "armature", "gravity", "tool"):
        assert_rel(getattr(ur, field), getattr(dh, field), 1e-14, what=field)


@pytest.mark.parametrize("tip", ["link6", "camera_link"])
def test_puma_urdf_matches_dh_preset(tip):
    # camera_link hangs from link6 by a fixed joint at P_6 with no mass: the
    # same camera frame whichever link is the tip
    dh = robots.puma560()
    ur = _puma_urdf(tip_link=tip, camera=np.asarray(dh.tool) if tip == "link6" else None)
    worst = _compare(ur, dh, seed=7, links=True, count=N_STATES if tip == "link6" else 3)
    print(f"puma URDF ({tip}) vs DH: max rel err {worst:.2e}")


def test_puma_urdf_matches_pinocchio():
    robot = _puma_urdf(tip_link="link6")
    ref = _Pinocchio(PUMA, robot.armature)
    worst = _compare_pinocchio(robot, ref, "link6", seed=11)
    print(f"puma jdvs vs pinocchio: max rel err {worst:.2e}")


# --------------------------------------------------------------------------
# Fixed joints.

_LIMIT = '<limit lower="-3" upper="3" effort="10" velocity="1"/>'


def _box(m, ixx, iyy, izz, xyz="0 0 0", rpy="0 0 0"):
    return (f'<inertial><origin xyz="{xyz}" rpy="{rpy}"/><mass value="{m}"/>'
            f'<inertia ixx="{ixx}" ixy="0" ixz="0" iyy="{iyy}" iyz="0" izz="{izz}"/></inertial>')


def _joint(name, jtype, parent, child, xyz="0 0 0", rpy="0 0 0", axis="0 0 1"):
    """A joint element; axis=None leaves <axis> out (URDF default: 1 0 0)."""
    extra = "" if jtype == "fixed" or axis is None else f'<axis xyz="{axis}"/>'
    extra += "" if jtype == "fixed" else _LIMIT
    return (f'<joint name="{name}" type="{jtype}"><parent link="{parent}"/>'
            f'<child link="{child}"/><origin xyz="{xyz}" rpy="{rpy}"/>{extra}</joint>')


PI2 = repr(np.pi / 2)

# A 3-joint arm whose rigid bodies are split over several URDF links: a
# world-fixed pedestal (5 kg, must not count), a 3 kg block bolted to l1 with
# a rotated fixed joint (j2 hangs from the block), a 2 kg sensor bolted to l2
# off the path, and after the last moving joint a 1 kg flange and a 2 kg
# camera_link (the tip) behind it, turned by Ry(90 deg). j3 has no <axis>.
SPLIT = f"""<robot name="split">
  <link name="world"/>
  {_joint("mount", "fixed", "world", "pedestal", xyz="0.1 -0.2 0.3")}
  <link name="pedestal">{_box(5.0, 0.1, 0.1, 0.1)}</link>
  {_joint("j1", "revolute", "pedestal", "l1", xyz="0 0 0.4")}
  <link name="l1">{_box(1.0, 0.01, 0.01, 0.01)}</link>
  {_joint("bracket", "fixed", "l1", "block", xyz="0.2 0 0", rpy=f"0 0 {PI2}")}
  <link name="block">{_box(3.0, 0.02, 0.03, 0.04)}</link>
  {_joint("j2", "revolute", "block", "l2", xyz="0 0.1 0", rpy=f"{PI2} 0 0")}
  <link name="l2">{_box(2.0, 0.005, 0.02, 0.02, xyz="0.15 0 0")}</link>
  {_joint("sensor_mount", "fixed", "l2", "sensor", xyz="0.15 0.1 0")}
  <link name="sensor">{_box(2.0, 0.001, 0.001, 0.001)}</link>
  {_joint("j3", "revolute", "l2", "l3", xyz="0.3 0 0", axis=None)}
  <link name="l3">{_box(1.0, 0.002, 0.01, 0.01, xyz="0.1 0 0")}</link>
  {_joint("flange_joint", "fixed", "l3", "flange", xyz="0.2 0 0")}
  <link name="flange">{_box(1.0, 0.001, 0.001, 0.001)}</link>
  {_joint("camera_joint", "fixed", "flange", "camera_link", xyz="0.05 0 0", rpy=f"0 {PI2} 0")}
  <link name="camera_link">{_box(2.0, 0.001, 0.002, 0.003)}</link>
</robot>"""

# The same arm with the masses merged by hand (parallel-axis theorem):
#   l1 + block: m = 4, c = (3 * 0.2 / 4, 0, 0) = (0.15, 0, 0); the block's
#     diag(0.02, 0.03, 0.04) turned by Rz(90 deg) is diag(0.03, 0.02, 0.04);
#     offsets 0.15 (1 kg) and 0.05 (3 kg) along x add 0.03 about y and z:
#     I = diag(0.04, 0.06, 0.08).
#   j2 origin: bracket then (0, 0.1, 0), Rx(90): p = (0.2, 0, 0) + Rz(90) (0, 0.1, 0)
#     = (0.1, 0, 0), R = Rz(90) Rx(90) -> rpy (90, 0, 90) deg.
#   l2 + sensor: m = 4, c = (0.15, 0.05, 0); offsets 0.05 along y (2 kg each)
#     add 0.01 about x and z: I = diag(0.016, 0.021, 0.031).
#   l3 + flange + camera_link: m = 4, c = ((0.1 + 0.2 + 2 * 0.25) / 4, 0, 0)
#     = (0.2, 0, 0); camera_link's diag(0.001, 0.002, 0.003) turned by Ry(90)
#     is diag(0.003, 0.002, 0.001); offsets -0.1 (1 kg), 0 (1 kg), 0.05 (2 kg)
#     along x add 0.015 about y and z: I = diag(0.006, 0.028, 0.027).
#   j3 axis: the URDF default (1, 0, 0), written out.
#   camera: Tx(0.25) Ry(90 deg) in l3, then the user's camera mount.
MERGED = f"""<robot name="merged">
  <link name="world"/>
  {_joint("j1", "revolute", "world", "l1", xyz="0.1 -0.2 0.7")}
  <link name="l1">{_box(4.0, 0.04, 0.06, 0.08, xyz="0.15 0 0")}</link>
  {_joint("j2", "revolute", "l1", "l2", xyz="0.1 0 0", rpy=f"{PI2} 0 {PI2}")}
  <link name="l2">{_box(4.0, 0.016, 0.021, 0.031, xyz="0.15 0.05 0")}</link>
  {_joint("j3", "revolute", "l2", "l3", xyz="0.3 0 0", axis="1 0 0")}
  <link name="l3">{_box(4.0, 0.006, 0.028, 0.027, xyz="0.2 0 0")}</link>
</robot>"""


def _pose(xyz, rpy) -> np.ndarray:
    """4x4 from URDF-style xyz and rpy."""
    T = np.eye(4)
    T[:3, :3] = tf.np_rpy(*rpy)
    T[:3, 3] = xyz
    return T


MERGED_CAMERA = _pose((0.25, 0.0, 0.0), (0.0, np.pi / 2, 0.0))
MOUNT = _pose((0.01, 0.02, 0.03), (0.3, -0.1, -0.2))  # user's camera mount on the tip link

ARM3 = np.array([0.05, 0.04, 0.03])


def _write(tmp_path, name, text) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_fixed_joint_merge_equals_hand_merged(tmp_path):
    split = jdvs.Robot.from_urdf(_write(tmp_path, "split.urdf", SPLIT), tip_link="camera_link",
                                 camera=MOUNT, armature=ARM3)
    merged = jdvs.Robot.from_urdf(_write(tmp_path, "merged.urdf", MERGED), tip_link="l3",
                                  camera=MERGED_CAMERA @ MOUNT, armature=ARM3)
    assert split.joint_names == ("j1", "j2", "j3")
    assert_rel(split.mass, [4.0, 4.0, 4.0], 1e-15, what="merged masses")
    worst = _compare(split, merged, seed=3, links=True)
    print(f"fixed-joint merge vs hand-merged: max rel err {worst:.2e}")


def test_fixed_joint_merge_equals_unlocked_joints(tmp_path):
    # Make the on-path fixed joints moving (bracket revolute about a skew
    # axis, flange prismatic) and hold them at q = qd = qdd = 0: the bodies
    # then move rigidly, so jdvs's own multi-body algorithms must give the
    # merged model's M and torques - a check with no parallel-axis algebra.
    unlocked = (SPLIT.replace('name="bracket" type="fixed"', 'name="bracket" type="revolute"')
                .replace('<child link="block"/>', '<child link="block"/><axis xyz="1 2 3"/>' + _LIMIT)
                .replace('name="flange_joint" type="fixed"', 'name="flange_joint" type="prismatic"')
                .replace('<child link="flange"/>', '<child link="flange"/><axis xyz="0 1 1"/>' + _LIMIT))
    split = jdvs.Robot.from_urdf(_write(tmp_path, "split.urdf", SPLIT), tip_link="camera_link", armature=ARM3)
    free = jdvs.Robot.from_urdf(_write(tmp_path, "unlocked.urdf", unlocked), tip_link="camera_link",
                     armature=[0.05, 0.0, 0.04, 0.03, 0.0])
    assert free.joint_names == ("j1", "bracket", "j2", "j3", "flange_joint")
    keep = np.array([0, 2, 3])
    lift = lambda x: np.insert(x, [1, 3], 0.0)  # zeros for bracket and flange_joint
    for q, qd, qdd in _states(3, seed=5):
        Q, QD, QDD = lift(q), lift(qd), lift(qdd)
        assert_rel(_mass(split, q), np.asarray(_mass(free, Q))[np.ix_(keep, keep)], TOL, what="M")
        assert_rel(_invdyn(split, q, qd, qdd), np.asarray(_invdyn(free, Q, QD, QDD))[keep], TOL,
                   what="inverse dynamics")
        assert_rel(_fk(split, q).camera, _fk(free, Q).camera, TOL, what="camera pose")


def test_fixed_joint_merge_matches_pinocchio(tmp_path):
    path = _write(tmp_path, "split.urdf", SPLIT)
    robot = jdvs.Robot.from_urdf(path, tip_link="camera_link", armature=ARM3)
    worst = _compare_pinocchio(robot, _Pinocchio(path, ARM3), "camera_link", seed=13)
    print(f"fixed-joint merge vs pinocchio: max rel err {worst:.2e}")


def test_moving_branch_off_the_chain_is_dropped_with_a_warning(tmp_path):
    finger = _joint("finger", "prismatic", "l3", "finger_link", axis="0 1 0")
    text = MERGED.replace("</robot>", f'{finger}<link name="finger_link">{_box(9.0, 1, 1, 1)}</link></robot>')
    with pytest.warns(UserWarning, match="'finger'"):
        robot = jdvs.Robot.from_urdf(_write(tmp_path, "finger.urdf", text), tip_link="l3", armature=ARM3)
    plain = jdvs.Robot.from_urdf(_write(tmp_path, "merged.urdf", MERGED), tip_link="l3", armature=ARM3)
    _compare(robot, plain, seed=4, count=3)


# --------------------------------------------------------------------------
# General joints: revolute, continuous and prismatic about arbitrary axes,
# rotated joint origins and inertial frames, full inertia tensors.

GENERAL_TYPES = ("revolute", "prismatic", "continuous", "revolute", "prismatic", "continuous")


def _general_urdf(seed: int) -> str:
    rng = np.random.default_rng(seed)
    r = lambda *x: " ".join(repr(float(v)) for v in x)
    parts = ['<robot name="general">', '<link name="base"/>']
    for i, jtype in enumerate(GENERAL_TYPES, start=1):
        parent = "base" if i == 1 else f"l{i - 1}"
        limit = "" if jtype == "continuous" else _LIMIT
        parts.append(
            f'<joint name="q{i}" type="{jtype}"><parent link="{parent}"/><child link="l{i}"/>'
            f'<origin xyz="{r(*rng.normal(scale=0.2, size=3))}" rpy="{r(*rng.uniform(-3, 3, 3))}"/>'
            f'<axis xyz="{r(*rng.normal(size=3))}"/>{limit}</joint>')
        m = rng.uniform(0.3, 3.0)
        J = random_inertia(rng, m)
        parts.append(
            f'<link name="l{i}"><inertial>'
            f'<origin xyz="{r(*rng.normal(scale=0.1, size=3))}" rpy="{r(*rng.uniform(-3, 3, 3))}"/>'
            f'<mass value="{r(m)}"/><inertia ixx="{r(J[0, 0])}" ixy="{r(J[0, 1])}" '
            f'ixz="{r(J[0, 2])}" iyy="{r(J[1, 1])}" iyz="{r(J[1, 2])}" izz="{r(J[2, 2])}"/>'
            '</inertial></link>')
    parts.append("</robot>")
    return "\n".join(parts)


def test_general_joints_match_pinocchio(tmp_path):
    rng = np.random.default_rng(21)
    path = _write(tmp_path, "general.urdf", _general_urdf(seed=21))
    n = len(GENERAL_TYPES)
    armature, gravity, camera = rng.uniform(0.01, 0.1, n), rng.normal(size=3) * 5.0, _pose(
        rng.normal(scale=0.1, size=3), rng.uniform(-3, 3, 3))
    robot = jdvs.Robot.from_urdf(path, tip_link=f"l{n}", camera=camera, armature=armature,
                                 gravity=gravity)
    assert robot.joint_types == ("revolute", "prismatic", "revolute") * 2
    ref = _Pinocchio(path, armature, gravity)
    ref.add_frame("camera", f"l{n}", camera)
    worst = _compare_pinocchio(robot, ref, "camera", seed=17)
    print(f"general joints vs pinocchio: max rel err {worst:.2e}")


def test_base_link_gives_the_subchain(tmp_path):
    # Chain l2 -> l6 inside the full chain: with joints 1, 2 at rest (any q,
    # qd = qdd = 0) link 2 is an inertial frame, so the sub-chain with gravity
    # expressed in link 2's axes has the same M block, torques and relative
    # camera pose.
    path = _write(tmp_path, "general.urdf", _general_urdf(seed=22))
    n, g = len(GENERAL_TYPES), np.array([0.0, 0.0, -9.81])
    full = jdvs.Robot.from_urdf(path, tip_link=f"l{n}", armature=np.full(n, 0.02))
    for q, qd, qdd in _states(n, seed=23, count=4):
        qd[:2] = qdd[:2] = 0.0
        T2 = np.asarray(_fk(full, q).links[1])
        sub = jdvs.Robot.from_urdf(path, base_link="l2", tip_link=f"l{n}", armature=np.full(n - 2, 0.02),
                        gravity=T2[:3, :3].T @ g)
        assert sub.joint_names == tuple(f"q{i}" for i in range(3, n + 1))
        assert_rel(_mass(sub, q[2:]), np.asarray(_mass(full, q))[2:, 2:], TOL, what="M block")
        assert_rel(_invdyn(sub, q[2:], qd[2:], qdd[2:]),
                   np.asarray(_invdyn(full, q, qd, qdd))[2:], TOL, what="torques")
        assert_rel(T2 @ np.asarray(_fk(sub, q[2:]).camera), _fk(full, q).camera, TOL,
                   what="camera pose")


# --------------------------------------------------------------------------
# Errors: ValueError naming the file and the element.

ERR_BASE = f"""<robot name="err">
  <link name="base"/>
  {_joint("j1", "revolute", "base", "l1", xyz="0 0 0.1")}
  <link name="l1">{_box(1.0, 0.01, 0.01, 0.01)}</link>
  {_joint("j2", "revolute", "l1", "l2", xyz="0.3 0 0", axis="0 1 0")}
  <link name="l2">{_box(1.0, 0.01, 0.01, 0.01)}</link>
</robot>"""

_J3 = _joint("j3", "revolute", "base", "l2")
ERROR_CASES = {
    "missing link": (('<child link="l2"/>', '<child link="ghost"/>'), {},
                     "joint 'j2': child link 'ghost' not found"),
    "missing parent link": (('<parent link="l1"/>', '<parent link="nowhere"/>'), {},
                            "joint 'j2': parent link 'nowhere' not found"),
    "unknown type": (('type="revolute"><parent link="l1"', 'type="banana"><parent link="l1"'), {},
                     "joint 'j2': unknown type 'banana'"),
    "floating": (('type="revolute"><parent link="l1"', 'type="floating"><parent link="l1"'), {},
                 "joint 'j2': unsupported type 'floating'"),
    "planar": (('type="revolute"><parent link="l1"', 'type="planar"><parent link="l1"'), {},
               "joint 'j2': unsupported type 'planar'"),
    "malformed origin": (('xyz="0.3 0 0"', 'xyz="0.3 abc 0"'), {},
                         "joint 'j2' origin xyz: malformed number 'abc'"),
    "malformed rpy": (('xyz="0.3 0 0" rpy="0 0 0"', 'xyz="0.3 0 0" rpy="0 0 0 0"'), {},
                      "joint 'j2' origin rpy: expected 3 number(s), got 4"),
    "malformed axis": (('<axis xyz="0 1 0"/>', '<axis xyz="0 1,0"/>'), {},
                       "joint 'j2' axis xyz: expected 3 number(s), got 2"),
    "non-finite": (('<axis xyz="0 1 0"/>', '<axis xyz="0 nan 0"/>'), {},
                   "joint 'j2' axis xyz: non-finite number 'nan'"),
    "zero axis": (('<axis xyz="0 1 0"/>', '<axis xyz="0 0 0"/>'), {},
                  "joint 'j2' axis xyz: zero vector"),
    "malformed mass": (('<mass value="1.0"/>', '<mass value="1kg"/>'), {},
                       "link 'l1' inertial mass value: malformed number '1kg'"),
    "negative mass": (('<mass value="1.0"/>', '<mass value="-1.0"/>'), {},
                      "link 'l1' inertial mass value: -1.0 < 0"),
    "malformed inertia": (('iyy="0.01"', 'iyy="x"'), {}, "link 'l1' inertia iyy: malformed number 'x'"),
    "non-physical inertia": (('iyy="0.01"', 'iyy="-0.5"'), {}, "link 'l1' inertia: "),
    "two parents": (("</robot>", f"{_J3}</robot>"), {},
                    "link 'l2' has two parents: joints 'j2' and 'j3'"),
    "duplicate link": (("</robot>", '<link name="l1"/></robot>'), {}, "link 'l1': defined twice"),
    "two roots": (("</robot>", '<link name="orphan"/></robot>'), {},
                  "expected one root link (no joint's child), found ['base', 'orphan']"),
    "tip not descendant": ((), {"base_link": "l2", "tip_link": "l1"},
                           "tip_link 'l1' is not a descendant of base_link 'l2'"),
    "tip not found": ((), {"tip_link": "nope"}, "tip_link 'nope': link not found"),
    "base not found": ((), {"base_link": "nope"}, "base_link 'nope': link not found"),
    "no moving joint": ((), {"tip_link": "base"}, "no moving joint between base_link 'base'"),
    "armature shape": ((), {"armature": [0.1]}, "armature: expected shape (2,)"),
    "camera not rigid": ((), {"camera": 2.0 * np.eye(4)}, "camera: rotation block"),
    "not a robot": (("<robot name", "<model name"), {}, "root element is <model>"),
}


@pytest.mark.parametrize("case", list(ERROR_CASES), ids=list(ERROR_CASES))
def test_errors_name_the_element(tmp_path, case):
    edit, kwargs, message = ERROR_CASES[case]
    text = ERR_BASE
    if edit:
        old, new = edit
        assert old in text, f"test bug: {old!r} not in the base URDF"
        text = text.replace(old, new, 1)
        if case == "not a robot":
            text = text.replace("</robot>", "</model>")
    path = _write(tmp_path, "err.urdf", text)
    kwargs = {"tip_link": "l2", **kwargs}
    with pytest.raises(ValueError, match=re.escape(f"{path}: {message}")):
        jdvs.Robot.from_urdf(path, **kwargs)


def test_malformed_xml(tmp_path):
    path = _write(tmp_path, "bad.urdf", ERR_BASE.replace("</robot>", ""))
    with pytest.raises(ValueError, match=re.escape(f"{path}: not well-formed XML")):
        jdvs.Robot.from_urdf(path, tip_link="l2")


def test_error_base_urdf_loads(tmp_path):
    # the error cases above fail because of their edit, not of the base file
    robot = jdvs.Robot.from_urdf(_write(tmp_path, "ok.urdf", ERR_BASE), tip_link="l2")
    assert robot.joint_names == ("j1", "j2")
