"""Shared test utilities: tolerance checks and random robots."""

from __future__ import annotations

import jax
import numpy as np

import jdvs
from jdvs import camera as cam
from jdvs import dynamics as dyn
from jdvs.robot import PRISMATIC, REVOLUTE


def rel_err(a, b, floor=1e-12) -> float:
    """Norm-wise relative error ||a - b|| / max(||b||, floor)."""
    a, b = np.asarray(a), np.asarray(b)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), floor))


def assert_rel(a, b, tol, floor=1e-12, what=""):
    e = rel_err(a, b, floor)
    assert e <= tol, f"{what}: relative error {e:.3e} > {tol:.1e}"


@jax.jit  # one program per robot and point count; eager, each operation compiles on its own
def targets_seen(camera, robot, q, pix, depth):
    """World points that ``camera`` on ``robot`` at pose q sees at pixels ``pix`` (k, 2), depths (k,) m."""
    return cam.back_project(camera, dyn.camera_pose(robot, q), pix, depth)


def random_inertia(rng, mass):
    """A physically consistent inertia about the COM: a cloud of point masses."""
    pts = rng.normal(scale=0.1, size=(6, 3))
    pts -= pts.mean(axis=0)
    m = mass / 6.0
    return sum(m * (p @ p * np.eye(3) - np.outer(p, p)) for p in pts) + 1e-4 * np.eye(3)


def random_dh_robot(rng, n, prismatic_prob=0.25) -> jdvs.Robot:
    """Random standard-DH chain with n joints (some prismatic), armature > 0."""
    types = tuple(PRISMATIC if rng.random() < prismatic_prob else REVOLUTE for _ in range(n))
    mass = rng.uniform(0.2, 3.0, n)
    return jdvs.Robot.from_dh(
        d=rng.uniform(-0.3, 0.3, n), a=rng.uniform(0.0, 0.5, n),
        alpha=rng.uniform(-np.pi, np.pi, n), offset=rng.uniform(-np.pi, np.pi, n),
        mass=mass, com=rng.normal(scale=0.1, size=(n, 3)),
        inertia=np.stack([random_inertia(rng, m) for m in mass]),
        gravity=rng.normal(size=3) * 5.0, joint_types=types,
        armature=rng.uniform(0.01, 0.2, n),
        base=jdvs.transforms.np_trans(*rng.normal(size=3)) @ jdvs.transforms.np_rot_x(rng.normal()),
        tool=jdvs.transforms.np_trans(*rng.normal(scale=0.1, size=3)) @ jdvs.transforms.np_rot_z(rng.normal()))


def random_state(rng, n):
    return rng.uniform(-np.pi, np.pi, n), rng.normal(size=n), rng.normal(size=n)


def has_test_extra() -> bool:
    """Whether jdvs's ``test`` extra is installed (every one of its other
    requirements is importable as a distribution)."""
    import importlib.metadata as md
    import re

    try:
        requires = md.requires("jdvs") or []
    except md.PackageNotFoundError:
        return False
    names = [re.split(r"[\s<>=!~;\[]", r, 1)[0] for r in requires if 'extra == "test"' in r]
    others = [n for n in names if n != "pin"]
    try:
        for n in others:
            md.distribution(n)
    except md.PackageNotFoundError:
        return False
    return bool(others)


def require_pinocchio():
    """The pinocchio module (PyPI ``pin``), an independent dynamics reference.
    Missing where the test extra is installed, it is a failure, not a skip: the
    comparisons would silently stop being made."""
    import pytest

    try:
        import pinocchio
    except ImportError as exc:
        if has_test_extra():
            pytest.fail(f"pinocchio is not importable ({exc}) although jdvs[test] is installed: "
                        "pip install 'pin>=3' (jdvs[test] lists it)")
        pytest.skip("pinocchio (PyPI 'pin') is not installed: pip install -e '.[test]'")
    return pinocchio
