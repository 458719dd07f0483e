"""Preset robots.

``paper_3r``: our model of the paper's arm (Section 4.2: four revolute joints,
three used, geared DC motors, camera at the tip observing a feature moving in a
plane 1 m away). Every number is in :data:`PAPER_3R` below and nowhere else.

``puma560``: the Unimation Puma 560 with the dynamic parameters of
B. Armstrong, O. Khatib, J. Burdick, "The explicit dynamic model and inertial
parameters of the PUMA 560 arm", ICRA 1986, as tabulated (standard DH) in
P. Corke's Robotics Toolbox ``mdl_puma560`` (Corke, "Robotics, Vision and
Control", 2nd ed., 2017).
"""

from __future__ import annotations

import numpy as np

from jdvs import transforms as tf
from jdvs.robot import Robot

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
)


def paper_3r() -> Robot:
    """Planar 3R arm in a vertical plane with an eye-in-hand camera (see PAPER_3R)."""
    p = PAPER_3R
    n = 3
    com = np.array([[p["com_x"][i], 0.0, 0.0] for i in range(n)])
    inertia = np.array([np.diag(d) for d in p["inertia_diag"]])
    armature = p["motor_inertia"] * np.asarray(p["gear_ratio"]) ** 2
    return Robot.from_dh(
        d=np.zeros(n), a=p["a"], alpha=np.zeros(n), offset=np.zeros(n),
        mass=p["mass"], com=com, inertia=inertia, gravity=p["gravity"],
        armature=armature, base=tf.np_rot_x(np.pi / 2),
        joint_names=("shoulder", "elbow", "wrist"))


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
