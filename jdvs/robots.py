"""Preset robots.

``paper_3r``: our model of the paper's arm (Section 4.2: four revolute joints,
three used, geared DC motors, camera at the tip observing a feature moving in a
plane 1 m away). Every number is in :data:`PAPER_3R` below and nowhere else.

``puma560``: the Unimation Puma 560 with the dynamic parameters of
B. Armstrong, O. Khatib, J. Burdick, "The explicit dynamic model and inertial
parameters of the PUMA 560 arm", ICRA 1986, as tabulated (standard DH) in
P. Corke's Robotics Toolbox ``mdl_puma560`` (Corke, "Robotics, Vision and
Control", 2nd ed., 2017).

``panda``: the Franka Emika Panda's 7-joint arm (no hand), from the URDF
``jdvs/data/panda.urdf`` that cites its sources (Franka's kinematics and
limits; the inertial parameters identified by Gaz et al., RA-L 2019).

Each preset's camera frame is its tip link's frame (``[robot] camera_xyz`` /
``camera_rpy`` move the camera in it): paper_3r's DH frame 3, puma560's DH
frame 6, panda's flange ``panda_link8``. :data:`PRESETS` holds, per name, the
builder and the preset's own start pose, joint limits and torque limits.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Callable, Optional

import numpy as np

from jdvs import transforms as tf
from jdvs import urdf
from jdvs.robot import Robot

PANDA_URDF = os.path.join(os.path.dirname(__file__), "data", "panda.urdf")

# The paper's arm, as we model it.
#
# Three parallel revolute axes, horizontal, so the arm moves in the vertical
# world x-z plane and gravity (0, 0, -9.81) acts in that plane. DH frame 0 is
# the world rotated by Rx(+pi/2): the joint axes z_i point along world -y.
# The camera frame is DH frame 3 (tool = I): its optical axis z_3 is the joint
# axis direction, so the camera looks along world -y at a plane parallel to
# the arm's, and in-plane translation plus rotation about the optical axis move
# the image point. Link lengths, masses and inertias are those of a small
# desktop arm; each link is a slender aluminium tube plus its distal motor,
# the last one carries the camera. Armature J_m G^2 with J_m = 1.2e-5 kg m^2
# (a 25 mm graphite-brush DC motor rotor) and gear ratios 50, 50, 30.
PAPER_3R = dict(
    a=(0.30, 0.25, 0.15),          # link lengths, m
    mass=(1.6, 1.1, 0.6),          # kg (link 3 includes the camera, 0.2 kg)
    com_x=(-0.15, -0.12, -0.06),   # centre of mass along x_i from frame i, m (link middle-ish)
    # inertia about the centre of mass in DH frame i (x along the link), kg m^2:
    # slender rod m L^2 / 12 about y and z, a small value about x.
    inertia_diag=(
        (1.0e-3, 1.6 * 0.30**2 / 12, 1.6 * 0.30**2 / 12),
        (7.0e-4, 1.1 * 0.25**2 / 12, 1.1 * 0.25**2 / 12),
        (4.0e-4, 0.6 * 0.15**2 / 12, 0.6 * 0.15**2 / 12),
    ),
    motor_inertia=1.2e-5,          # J_m, kg m^2
    gear_ratio=(50.0, 50.0, 30.0),
    gravity=(0.0, 0.0, -9.81),     # m/s^2, world; in the arm's plane
    feature_distance=1.0,          # m, camera plane to feature plane (paper)
    # Joint limits (rad), ours (the paper gives none): the elbow does not fold
    # through itself (|q2| <= pi - 0.1), and the shoulder and wrist may turn
    # at most one turn either way (cable wrap).
    joint_limits=((-2 * np.pi, 2 * np.pi), (-(np.pi - 0.1), np.pi - 0.1), (-2 * np.pi, 2 * np.pi)),
)

# Two hypotheses about the paper's arm beside PAPER_3R, each derived from
# sizing or geometry, never fitted to the paper's tables (the horizontal one
# is the primary model, picked by the rules of jdvs.scoring: `jdvs score`):
#
# * geared: gear ratios that hold gravity with margin. At G = 50 the 25 mm
#   motor barely holds joint 1's ~6 N m of gravity; a designer picks G of
#   100-150. G = 125, 125, 75 (x2.5) multiplies the armature J_m G^2 by 6.25
#   (0.19, 0.19, 0.068 kg m^2), and the joint torque limits scale with G
#   (configs/paper_geared.toml: tau_max x2.5).
# * horizontal: the same arm moving in a horizontal plane, the camera looking
#   down at a table: gravity along the joint axes (world -y here, the camera's
#   optical axis), so G(q) = 0 and the joints carry no static load.
PAPER_3R_GEARED_RATIO = (125.0, 125.0, 75.0)
PAPER_3R_HORIZONTAL_GRAVITY = (0.0, -9.81, 0.0)


def paper_3r(gear_ratio=None, gravity=None) -> Robot:
    """Planar 3R arm in a vertical plane with an eye-in-hand camera (see
    PAPER_3R); ``gear_ratio`` (3,) and ``gravity`` (3,) m/s^2 replace PAPER_3R's."""
    p = PAPER_3R
    n = 3
    com = np.array([[p["com_x"][i], 0.0, 0.0] for i in range(n)])
    inertia = np.array([np.diag(d) for d in p["inertia_diag"]])
    gear = np.asarray(p["gear_ratio"] if gear_ratio is None else gear_ratio, dtype=np.float64)
    armature = p["motor_inertia"] * gear ** 2
    return Robot.from_dh(
        d=np.zeros(n), a=p["a"], alpha=np.zeros(n), offset=np.zeros(n),
        mass=p["mass"], com=com, inertia=inertia,
        gravity=p["gravity"] if gravity is None else gravity,
        armature=armature, base=tf.np_rot_x(np.pi / 2),
        joint_names=("shoulder", "elbow", "wrist"))


def paper_3r_geared() -> Robot:
    """paper_3r with gear ratios that hold gravity with margin (PAPER_3R_GEARED_RATIO)."""
    return paper_3r(gear_ratio=PAPER_3R_GEARED_RATIO)


def paper_3r_horizontal() -> Robot:
    """paper_3r moving in a horizontal plane: gravity along the joint axes, G(q) = 0."""
    return paper_3r(gravity=PAPER_3R_HORIZONTAL_GRAVITY)



def puma560() -> Robot:
    """Puma 560 (6R), Armstrong et al. 1986 / Corke ``mdl_puma560``.

    Link 1 has zero mass (its inertia about the joint-1 axis is lumped in,
    as published). Its tabulated inertia diag(0, 0.35, 0) and link 3's
    diag(0.066, 0.086, 0.0125) break the rigid-body triangle inequality: the
    published tables lump rotor inertia into links. We keep the published
    numbers (so results compare with the Robotics Toolbox) and skip only that
    check. Armature = J_m G^2 from the same table. Base at the world origin,
    gravity -z, camera frame = DH frame 6.
    """
    pi2 = np.pi / 2
    I = [(0.0, 0.35, 0.0), (0.13, 0.524, 0.539), (0.066, 0.086, 0.0125),
         (1.8e-3, 1.3e-3, 1.8e-3), (0.3e-3, 0.4e-3, 0.3e-3), (0.15e-3, 0.15e-3, 0.04e-3)]
    jm = np.array([200e-6, 200e-6, 200e-6, 33e-6, 33e-6, 33e-6])
    gear = np.array([-62.6111, 107.815, -53.7063, 76.0364, 71.923, 76.686])
    return Robot.from_dh(
        d=(0.0, 0.0, 0.15005, 0.4318, 0.0, 0.0),
        a=(0.0, 0.4318, 0.0203, 0.0, 0.0, 0.0),
        alpha=(pi2, 0.0, -pi2, pi2, -pi2, 0.0),
        offset=np.zeros(6),
        mass=(0.0, 17.4, 4.8, 0.82, 0.34, 0.09),
        com=((0.0, 0.0, 0.0), (-0.3638, 0.006, 0.2275), (-0.0203, -0.0141, 0.070),
             (0.0, 0.019, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.032)),
        inertia=np.array([np.diag(v) for v in I]),
        gravity=(0.0, 0.0, -9.81),
        armature=jm * gear**2,
        check_triangle=False,
        joint_names=tuple(f"joint{i}" for i in range(1, 7)))


# A start pose of each arm away from its singular poses: Corke's "nominal"
# table-top pose qn of the Puma 560, and the Panda's ready pose (the flange,
# and so the camera, looking down).
PUMA560_HOME = (0.0, np.pi / 4, np.pi, 0.0, np.pi / 4, 0.0)
PANDA_HOME = (0.0, 0.0, 0.0, -1.5708, 0.0, 1.5708, -0.7853)


def panda(camera=None) -> Robot:
    """Franka Emika Panda arm (7R) from ``PANDA_URDF``; camera frame (4x4) in
    the flange's frame, default identity."""
    return Robot.from_urdf(PANDA_URDF, tip_link="panda_link8", camera=camera)


def _panda_limits(key: str) -> tuple:
    lim = urdf.chain_limits(PANDA_URDF, tip_link="panda_link8")
    if key == "effort":
        return tuple(float(v) for v in lim["effort"])
    return tuple((float(lo), float(hi)) for lo, hi in zip(lim["lower"], lim["upper"]))


@dataclasses.dataclass(frozen=True)
class Preset:
    """A named robot: its builder and its own start pose, joint limits
    ((n, 2) [min, max] rad, None: none published) and torque limits ((n,) N m,
    None: none published)."""

    build: Callable[[], Robot]
    home: tuple
    joint_limits: Optional[tuple] = None
    tau_max: Optional[tuple] = None


PAPER_3R_HOME = (-0.3, 2.2, 0.5)
PRESETS = {
    "paper_3r": Preset(paper_3r, PAPER_3R_HOME, PAPER_3R["joint_limits"]),
    "paper_3r_geared": Preset(paper_3r_geared, PAPER_3R_HOME, PAPER_3R["joint_limits"]),
    "paper_3r_horizontal": Preset(paper_3r_horizontal, PAPER_3R_HOME, PAPER_3R["joint_limits"]),
    "puma560": Preset(puma560, PUMA560_HOME),
    "panda": Preset(panda, PANDA_HOME, _panda_limits("limits"), _panda_limits("effort")),
}
