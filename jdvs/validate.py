"""Validation of what users hand in: their text files (size, encoding) and
concrete physical data (shapes, rigid transforms, inertia tensors) for the
robot constructors. Each check raises :class:`jdvs.errors.InputError` naming
the file or field and the fix. Used by :mod:`jdvs.config`, :mod:`jdvs.robot`
and :mod:`jdvs.urdf`."""

from __future__ import annotations

import os

import numpy as np

from jdvs.errors import InputError


def as_array(name: str, value, shape) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape`` (None: any); ValueError naming ``name`` otherwise."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: expected numbers, got {value!r} ({exc})") from None
    if shape is not None and arr.shape != tuple(shape):
        raise InputError(f"{name}: expected shape {tuple(shape)}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: contains NaN or inf; give finite numbers")
    return arr


def check_rigid(name: str, T: np.ndarray) -> None:
    """T (4, 4) must be a rigid transform: a proper rotation block and last row [0, 0, 0, 1]."""
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
        raise InputError(f"{name}: rotation block is not a proper rotation (R^T R = I, det R = 1)")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-12):
        raise InputError(f"{name}: last row must be [0, 0, 0, 1]")


def check_inertia(name: str, J: np.ndarray, check_triangle: bool) -> None:
    """J (3, 3, kg m^2, about the centre of mass) must be symmetric positive semi-definite
    and, with ``check_triangle``, meet the rigid-body inequality I1 + I2 >= I3."""
    scale = max(float(np.max(np.abs(J))), 1e-300)
    if not np.allclose(J, J.T, rtol=0, atol=1e-12 * scale):
        raise InputError(f"{name}: inertia tensor must be symmetric (J == J^T)")
    eig = np.linalg.eigvalsh(0.5 * (J + J.T))
    tol = 1e-10 * scale
    if eig[0] < -tol:
        raise InputError(f"{name}: inertia tensor must be positive semi-definite "
                         f"(smallest eigenvalue {eig[0]:.3g})")
    if check_triangle and eig[0] + eig[1] < eig[2] - tol:
        raise InputError(
            f"{name}: principal moments {eig.round(6).tolist()} break the triangle inequality "
            "(I1 + I2 >= I3) of a rigid body; fix the data, or pass check_triangle=False for a "
            "published data set that lumps rotor inertia into a link")


def read_text(path: str, what: str, max_bytes: int, error=InputError) -> str:
    """A user's text file (config, URDF) as str: ``error`` naming ``path`` when it
    is missing, unreadable, larger than ``max_bytes`` or not UTF-8."""
    try:
        size = os.path.getsize(path)
        if size > max_bytes:
            raise error(f"{path}: {size} bytes; a {what} is at most {max_bytes} bytes")
        with open(path, "rb") as fh:
            data = fh.read(max_bytes + 1)
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except OSError as exc:
        raise error(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not UTF-8 text (byte {exc.start}); save the {what} as UTF-8") from None
