"""URDF -> the arguments of :meth:`jdvs.Robot.create`: the serial chain from a
base link to a tip link (:meth:`jdvs.Robot.from_urdf` builds the Robot).

The file is parsed by ``defusedxml`` with DTDs forbidden (a URDF needs none,
and a DTD is how entity-expansion and external-entity attacks come in), after
a size check; its joints must form a tree (no loop, one parent per link) of at
most ``MAX_ELEMENTS`` links. What is read:

* ``<joint type>``: ``revolute`` and ``continuous`` (both become "revolute"),
  ``prismatic``, ``fixed``. ``floating`` and ``planar``
  are refused: the Robot is a chain of 1-DoF joints.
* ``<joint><origin xyz rpy/>``: the joint frame in the parent link's frame,
  R = Rz(yaw) Ry(pitch) Rx(roll) (:func:`jdvs.transforms.np_rpy`); missing
  attributes default to zero.
* ``<joint><axis xyz/>``: in the joint frame, normalised; default (1, 0, 0)
  as in the URDF specification.
* ``<joint><limit lower upper effort/>``: read by :func:`chain_limits` (the
  Robot itself carries no limits); a continuous joint or a missing attribute
  has none (+-inf).
* ``<joint><mimic>`` on the chain is refused (the Robot's joints are
  independent); off the chain (a gripper finger) it is dropped with its joint.
* ``<link><inertial>``: ``<origin>`` places the inertial frame in the link
  frame, ``<mass value>``, ``<inertia ixx ixy ixz iyy iyz izz>`` about the
  centre of mass in the inertial frame's axes, which is rotated into the link
  frame as ``R I R^T``. A link without ``<inertial>`` is massless.

Frames. The base link's frame is the world frame. A URDF link frame is the
frame of the joint that carries it, so it is exactly the Robot's link frame
(see :mod:`jdvs.robot`) and no conversion is needed for moving joints.

Fixed joints are merged, as rigid bodies are: the transform of a fixed joint
on the base-to-tip path is folded into the next moving joint's ``origin``, or
into ``tool`` after the last moving joint. Moving link i's rigid body is the
link plus every link hanging from it through fixed joints only (on the path
or off it, e.g. a flange, a sensor or the tip link itself); their masses,
centres of mass and inertias are combined with the parallel-axis theorem.
Links on the base side of the first moving joint are fixed to the world and
contribute nothing. A subtree behind a moving joint that is off the path
(a gripper finger, another arm) cannot be represented and is dropped, with a
warning.

Units: SI (m, kg, kg m^2, rad), as in URDF.
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
import xml.etree.ElementTree as ET  # the Element type only: parsing is defusedxml's
from typing import NamedTuple, Optional, Sequence

import defusedxml
import defusedxml.ElementTree as SafeET
import numpy as np

from jdvs import transforms as tf
from jdvs.validate import as_array, check_inertia, check_rigid, read_text
from jdvs.errors import InputError

# URDF joint type -> Robot joint type
_MOVING = {"revolute": "revolute", "continuous": "revolute", "prismatic": "prismatic"}
_FIXED = "fixed"
_UNSUPPORTED = ("floating", "planar")
MAX_URDF_BYTES = 16 << 20   # a URDF file, bytes (robot descriptions are kB to a few MB)
MAX_ELEMENTS = 10_000       # links (and joints) of a URDF
MAX_CHAIN = 64              # moving joints from base to tip (the law's matrices are n x n, unrolled)


@dataclasses.dataclass(frozen=True)
class _Joint:
    name: str
    type: str            # URDF type: revolute, continuous, prismatic or fixed
    parent: str
    child: str
    origin: np.ndarray   # (4, 4) joint frame in the parent link frame
    axis: np.ndarray     # (3,) unit axis in the joint frame
    limit: tuple = (-math.inf, math.inf, math.inf)  # lower, upper (rad or m), effort (N m or N)
    mimic: bool = False  # the file couples it to another joint (<mimic>)


@dataclasses.dataclass(frozen=True)
class _Inertial:
    """A rigid body's inertial data in some frame F."""

    mass: float          # kg
    com: np.ndarray      # (3,) centre of mass in F, m
    inertia: np.ndarray  # (3, 3) about the centre of mass, F's axes, kg m^2

    def moved(self, T: np.ndarray) -> "_Inertial":
        """The same body expressed in frame G, given T = T_G_F."""
        R = T[:3, :3]
        return _Inertial(self.mass, R @ self.com + T[:3, 3], R @ self.inertia @ R.T)


_MASSLESS = _Inertial(0.0, np.zeros(3), np.zeros((3, 3)))


def chain_arguments(
    path,
    *,
    tip_link: str,
    base_link: Optional[str] = None,
    camera=None,
    armature=None,
    gravity=None,
    check_triangle: bool = True,
) -> dict:
    """The keyword arguments of :meth:`jdvs.Robot.create` for the chain of a URDF
    file from ``base_link`` to ``tip_link``.

    Args:
      path: the URDF file (plain URDF; xacro must be expanded first).
      tip_link: the last link of the chain; its frame carries the camera.
      base_link: the link whose frame is the world frame; default the root
        (the one link that is no joint's child).
      camera: (4, 4) camera frame in the tip link's frame, default identity.
      armature: (n,) reflected rotor inertia J_m G^2 per moving joint, in
        chain order (URDF has no field for it), default zero.
      gravity: (3,) m/s^2 in the base link's frame, default (0, 0, -9.81).
      check_triangle: as in :meth:`Robot.create`; pass False for published
        data sets that lump rotor inertia into links.

    ``joint_names`` are the URDF names of the moving joints, base to tip.
    Raises InputError, prefixed with ``path`` and naming the element, for
    malformed XML or numbers, a missing link, an unknown or unsupported
    joint type, a link with two parents, a tip that is not a descendant of
    the base, or a chain without moving joints.
    """
    try:
        return _build(_parse(path), tip_link=tip_link, base_link=base_link, camera=camera,
                      armature=armature, gravity=gravity, check_triangle=check_triangle)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


def chain_limits(path, *, tip_link: str, base_link: Optional[str] = None) -> dict:
    """The ``<limit>`` of each moving joint of the chain (base to tip):
    ``lower``, ``upper`` (n,) rad or m and ``effort`` (n,) N m or N, +-inf
    where the URDF gives none (a continuous joint, a missing attribute)."""
    try:
        chain = _chain(_parse(path), tip_link, base_link)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    lim = np.asarray([j.limit for j in chain.moving], dtype=np.float64)
    return dict(lower=lim[:, 0], upper=lim[:, 1], effort=lim[:, 2])


def _parse(path) -> ET.Element:
    """The root element of a URDF file: size-checked, UTF-8, parsed without DTDs."""
    text = read_text(os.fspath(path), "URDF", MAX_URDF_BYTES)
    try:
        return SafeET.fromstring(text, forbid_dtd=True)
    except SafeET.ParseError as exc:
        raise InputError(f"not well-formed XML ({exc})") from None
    except defusedxml.DTDForbidden:
        raise InputError("has a <!DOCTYPE>; a URDF needs none: remove it (DTDs, entities and "
                         "external references are refused)") from None
    except defusedxml.DefusedXmlException as exc:
        raise InputError(f"refused XML ({type(exc).__name__}: entities and external "
                         "references are not allowed in a URDF)") from None


class _Chain(NamedTuple):
    """The parsed file and the base-to-tip path through it."""
    links: dict
    children_of: dict
    base_link: str
    path: list
    moving: list


def _chain(root: ET.Element, tip_link, base_link) -> _Chain:
    if root.tag != "robot":
        raise InputError(f"root element is <{root.tag}>, expected <robot>")
    links = _parse_links(root)
    joints = _parse_joints(root, links)
    parent_of, children_of = _topology(joints)
    if tip_link not in links:
        raise InputError(f"tip_link {tip_link!r}: link not found")
    if base_link is None:
        base_link = _root_link(links, parent_of)
    elif base_link not in links:
        raise InputError(f"base_link {base_link!r}: link not found")
    path = _path(parent_of, base_link, tip_link)
    moving = [j for j in path if j.type in _MOVING]
    mimic = [j.name for j in moving if j.mimic]
    if mimic:
        raise InputError(f"joint {mimic[0]!r}: <mimic> on the chain to tip_link is not supported "
                         "(each joint of the Robot is driven on its own); remove the <mimic> "
                         "element or choose another tip_link")
    if not moving:
        raise InputError(f"no moving joint between base_link {base_link!r} and "
                         f"tip_link {tip_link!r}; the chain needs at least one")
    if len(moving) > MAX_CHAIN:
        raise InputError(f"{len(moving)} moving joints between base_link {base_link!r} and tip_link "
                         f"{tip_link!r}; a chain has at most {MAX_CHAIN}")
    return _Chain(links, children_of, base_link, path, moving)


def _build(root: ET.Element, *, tip_link, base_link, camera, armature, gravity,
           check_triangle) -> dict:
    links, children_of, base_link, path, moving = _chain(root, tip_link, base_link)

    # Fold each run of fixed joints into the next moving joint's origin; the
    # run after the last moving joint ends in the tip link and goes to the tool.
    origins, T = [], np.eye(4)
    for j in path:
        if j.type == _FIXED:
            T = T @ j.origin
        else:
            origins.append(T @ j.origin)
            T = np.eye(4)
    if camera is None:
        camera = np.eye(4)
    else:
        camera = as_array("camera", camera, (4, 4))
        check_rigid("camera", camera)
    tool = T @ camera

    on_path = {j.name for j in path}
    # The world-fixed part is dropped, but a moving subtree off it is worth a warning.
    _rigid_body(base_link, links, children_of, on_path, check_triangle, world=True)
    bodies = [_rigid_body(j.child, links, children_of, on_path, check_triangle)
              for j in moving]
    return dict(
        origin=np.stack(origins),
        axis=np.stack([j.axis for j in moving]),
        mass=[b.mass for b in bodies],
        com=np.stack([b.com for b in bodies]),
        inertia=np.stack([b.inertia for b in bodies]),
        joint_types=[_MOVING[j.type] for j in moving],
        armature=armature,
        gravity=(0.0, 0.0, -9.81) if gravity is None else gravity,
        tool=tool,
        joint_names=[j.name for j in moving],
        check_triangle=check_triangle,
    )


# --------------------------------------------------------------------------
# Parsing. Every message names the element, so a user can find it in the file.

def _numbers(text: Optional[str], count: int, what: str, default=None) -> np.ndarray:
    if text is None:
        if default is None:
            raise InputError(f"{what}: missing")
        return np.asarray(default, dtype=np.float64)
    tokens = text.split()
    if len(tokens) != count:
        raise InputError(f"{what}: expected {count} number(s), got {len(tokens)} in {text!r}")
    values = []
    for tok in tokens:
        try:
            v = float(tok)
        except ValueError:
            raise InputError(f"{what}: malformed number {tok!r}") from None
        if not math.isfinite(v):
            raise InputError(f"{what}: non-finite number {tok!r}")
        values.append(v)
    return np.asarray(values, dtype=np.float64)


def _origin(elem: Optional[ET.Element], what: str) -> np.ndarray:
    """4x4 transform of an <origin xyz rpy/> element (identity when absent)."""
    T = np.eye(4)
    if elem is None:
        return T
    xyz = _numbers(elem.get("xyz"), 3, f"{what} origin xyz", default=(0.0, 0.0, 0.0))
    rpy = _numbers(elem.get("rpy"), 3, f"{what} origin rpy", default=(0.0, 0.0, 0.0))
    T[:3, :3] = tf.np_rpy(*rpy)
    T[:3, 3] = xyz
    return T


def _name(elem: ET.Element, kind: str) -> str:
    name = elem.get("name")
    if not name:
        raise InputError(f"a <{kind}> element has no name attribute")
    return name


def _parse_links(root: ET.Element) -> dict[str, _Inertial]:
    """Link name -> inertial data in the link frame."""
    links: dict[str, _Inertial] = {}
    elems = root.findall("link")
    if len(elems) > MAX_ELEMENTS:
        raise InputError(f"{len(elems)} links; a URDF here has at most {MAX_ELEMENTS}")
    for elem in elems:
        name = _name(elem, "link")
        if name in links:
            raise InputError(f"link {name!r}: defined twice")
        links[name] = _parse_inertial(elem.find("inertial"), f"link {name!r}")
    return links


def _parse_inertial(elem: Optional[ET.Element], what: str) -> _Inertial:
    if elem is None:
        return _MASSLESS
    T = _origin(elem.find("origin"), f"{what} inertial")
    mass_elem = elem.find("mass")
    if mass_elem is None:
        raise InputError(f"{what} inertial: missing <mass>")
    mass = float(_numbers(mass_elem.get("value"), 1, f"{what} inertial mass value")[0])
    if mass < 0:
        raise InputError(f"{what} inertial mass value: {mass} < 0; masses must be >= 0 kg")
    inertia_elem = elem.find("inertia")
    if inertia_elem is None:
        raise InputError(f"{what} inertial: missing <inertia>")
    c = {k: float(_numbers(inertia_elem.get(k), 1, f"{what} inertia {k}")[0])
         for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
    inertia = np.array([[c["ixx"], c["ixy"], c["ixz"]],
                        [c["ixy"], c["iyy"], c["iyz"]],
                        [c["ixz"], c["iyz"], c["izz"]]])
    # Physical validity is a rotation-invariant property of the tensor as
    # written; it is checked only for links the chain uses (see _rigid_body).
    return _Inertial(mass, np.zeros(3), inertia).moved(T)


def _parse_joints(root: ET.Element, links: dict[str, _Inertial]) -> list[_Joint]:
    joints, seen = [], set()
    for elem in root.findall("joint"):
        name = _name(elem, "joint")
        what = f"joint {name!r}"
        if name in seen:
            raise InputError(f"{what}: defined twice")
        seen.add(name)
        jtype = elem.get("type")
        if jtype in _UNSUPPORTED:
            raise InputError(f"{what}: unsupported type {jtype!r}; a serial chain of "
                             "1-DoF joints takes revolute, continuous, prismatic or fixed")
        if jtype not in _MOVING and jtype != _FIXED:
            raise InputError(f"{what}: unknown type {jtype!r}; use revolute, continuous, "
                             "prismatic or fixed")
        ends = {}
        for end in ("parent", "child"):
            e = elem.find(end)
            link = None if e is None else e.get("link")
            if not link:
                raise InputError(f"{what}: missing <{end} link=...>")
            if link not in links:
                raise InputError(f"{what}: {end} link {link!r} not found")
            ends[end] = link
        axis = np.array([1.0, 0.0, 0.0])
        axis_elem = elem.find("axis")
        if jtype != _FIXED and axis_elem is not None:
            axis = _numbers(axis_elem.get("xyz"), 3, f"{what} axis xyz", default=axis)
        norm = float(np.linalg.norm(axis))
        if norm < 1e-12:
            raise InputError(f"{what} axis xyz: zero vector; give a non-zero direction")
        joints.append(_Joint(name, jtype, ends["parent"], ends["child"],
                             _origin(elem.find("origin"), what), axis / norm,
                             _limit(elem.find("limit"), jtype, what),
                             mimic=elem.find("mimic") is not None))
    return joints


def _limit(elem: Optional[ET.Element], jtype: str, what: str) -> tuple:
    """(lower, upper, effort) of a <limit>; a continuous joint has no position limits."""
    get = lambda key, default: (default if elem is None or elem.get(key) is None
                                else float(_numbers(elem.get(key), 1, f"{what} limit {key}")[0]))
    lower, upper = get("lower", -math.inf), get("upper", math.inf)
    if jtype == "continuous":
        lower, upper = -math.inf, math.inf
    elif lower >= upper:
        raise InputError(f"{what} limit: lower = {lower} must be < upper = {upper}")
    effort = get("effort", math.inf)
    return lower, upper, (effort if effort > 0 else math.inf)


# --------------------------------------------------------------------------
# Topology.

def _topology(joints: Sequence[_Joint]) -> tuple[dict[str, _Joint], dict[str, list[_Joint]]]:
    """child link -> its joint; parent link -> joints to its children."""
    parent_of: dict[str, _Joint] = {}
    children_of: dict[str, list[_Joint]] = {}
    for j in joints:
        if j.child in parent_of:
            raise InputError(f"link {j.child!r} has two parents: joints "
                             f"{parent_of[j.child].name!r} and {j.name!r}; a URDF is a tree")
        parent_of[j.child] = j
        children_of.setdefault(j.parent, []).append(j)
    _check_no_loop(parent_of)
    return parent_of, children_of


def _check_no_loop(parent_of: dict[str, _Joint]) -> None:
    """With one parent per link, the joints form a tree unless walking up from
    some link comes back to it (a loop of joints, e.g. fixed ones through the base)."""
    cleared: set[str] = set()  # links known to lead up to a root
    for start in parent_of:
        walked, link = {}, start  # link -> its place in the walk (dicts keep order)
        while link in parent_of and link not in cleared:
            if link in walked:
                loop = list(walked)[walked[link]:]
                raise InputError(f"joints {[parent_of[k].name for k in loop]} form a loop through "
                                 f"links {loop}; a URDF is a tree: remove one of them")
            walked[link] = len(walked)
            link = parent_of[link].parent
        cleared.update(walked)


def _root_link(links: dict[str, _Inertial], parent_of: dict[str, _Joint]) -> str:
    roots = [name for name in links if name not in parent_of]
    if len(roots) != 1:
        raise InputError(f"expected one root link (no joint's child), found {roots}; "
                         "give base_link")
    return roots[0]


def _path(parent_of: dict[str, _Joint], base: str, tip: str) -> list[_Joint]:
    """Joints from base to tip, in that order (walking up from the tip)."""
    path, link, seen = [], tip, {tip}
    while link != base:
        if link not in parent_of:
            raise InputError(f"tip_link {tip!r} is not a descendant of base_link {base!r}")
        j = parent_of[link]
        path.append(j)
        link = j.parent
        if link in seen:
            raise InputError(f"joint {j.name!r} closes a kinematic loop through link {link!r}")
        seen.add(link)
    return path[::-1]


def _rigid_body(link: str, links: dict[str, _Inertial], children_of: dict[str, list[_Joint]],
                on_path: set[str], check_triangle: bool, world: bool = False) -> _Inertial:
    """``link`` plus everything attached to it through fixed joints, in its frame.

    Stops at moving joints: the next one on the path starts the next body;
    an off-path one (and its subtree) is dropped with a warning. ``world``:
    the base side, whose bodies are fixed and need no validation.
    """
    parts, stack = [], [(link, np.eye(4))]
    while stack:
        name, T = stack.pop()
        body = links[name]
        if not world:
            check_inertia(f"link {name!r} inertia", body.inertia, check_triangle)
        parts.append(body.moved(T))
        for j in children_of.get(name, []):
            if j.type == _FIXED:
                stack.append((j.child, T @ j.origin))
            elif j.name not in on_path:
                warnings.warn(f"joint {j.name!r} ({j.type}) is off the chain to the tip; "
                              f"link {j.child!r} and its subtree are ignored", stacklevel=4)
    return _combine(parts)


def _combine(parts: Sequence[_Inertial]) -> _Inertial:
    """One rigid body from several in a common frame (parallel-axis theorem):
    m = sum m_k, c = sum m_k c_k / m, I = sum I_k + m_k (|r_k|^2 1 - r_k r_k^T)
    with r_k = c_k - c."""
    if len(parts) == 1:
        return parts[0]  # exact: no re-centring round-off for a lone link
    mass = float(sum(p.mass for p in parts))
    if mass == 0.0:
        # massless: no parallel-axis terms, and the centre of mass is immaterial
        com = np.zeros(3)
    else:
        com = sum(p.mass * p.com for p in parts) / mass
    inertia = np.zeros((3, 3))
    for p in parts:
        r = p.com - com
        inertia = inertia + p.inertia + p.mass * (r @ r * np.eye(3) - np.outer(r, r))
    # R I R^T leaves rounding-level asymmetry; the tensor is symmetric by definition
    return _Inertial(mass, com, 0.5 * (inertia + inertia.T))
