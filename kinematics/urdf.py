"""URDF in and out: a DH table written as a URDF chain, and a float64 reader of serial URDF chains.

:func:`write_urdf` writes a :class:`~kinematics.robot.DHTable` as a chain of revolute joints
whose forward kinematics is the table's, to rounding. Standard DH (paper eq. 2) is
``T = Π_i Rz(θ_i) Tz(d_i) Tx(a_i) Rx(α_i)`` with ``θ_i = q_i + o_i`` (``o_i`` the θ offset),
and a URDF joint is ``origin_i · Rot(axis_i, q_i)``. Since ``Rz(q_i + o_i) = Rz(q_i) Rz(o_i)``,
the product regroups into a joint rotation followed by a fixed link transform::

    T = Rz(q_1) L_1 · Rz(q_2) L_2 · … · Rz(q_n) L_n,   L_i = Rz(o_i) Tz(d_i) Tx(a_i) Rx(α_i)

so joint 1's origin is the identity, joint ``i > 1``'s origin is ``L_{i−1}``, every axis is
``0 0 1``, and a last fixed joint to the tool link carries ``L_n``. ``L_i`` is written exactly
as ``xyz = (a_i cos o_i, a_i sin o_i, d_i)``, ``rpy = (α_i, 0, o_i)`` (``Rz(o_i) Rx(α_i)`` is
URDF's ``Rz(yaw) Ry(pitch) Rx(roll)`` with yaw ``o_i``, roll ``α_i``): no angle is
re-extracted from a matrix. At ``q = 0`` the child link of joint ``i`` is DH frame ``i − 1``,
and the tool link is the flange frame ``n``. Lengths are converted mm → m, and every number
is written with ``repr(float)``, which reads back to the same float64.

A URDF robot calibrated goes back into its own file (:func:`calibrated_copy`: only the calibrated joints'
``<origin>`` change). Otherwise URDF requires ``<limit>`` on revolute joints; :func:`write_urdf` writes the
robot's joint limits where it has them (:mod:`kinematics.limits`; an unbounded joint as ``continuous``), else
placeholders: ``±2π`` rad (:data:`LIMIT_ANGLE`); effort and velocity are always placeholders, :data:`LIMIT_EFFORT`
and :data:`LIMIT_VELOCITY`.
Links carry no inertia or geometry.

:func:`read_urdf` reads the serial chain of a URDF from a base link to a tool link into a
:class:`UrdfChain` in float64 with ``xml.etree`` (our own reader: pytorch-kinematics parses
origins in float32). URDF conventions: ``rpy`` are fixed-axis roll, pitch, yaw,
``R = Rz(yaw) Ry(pitch) Rx(roll)``; a missing ``<origin>`` (or attribute) is the identity
(zero), a missing ``<axis>`` is ``1 0 0``; axes are normalised. ``continuous`` joints are
read as ``revolute`` (the same motion without limits), ``fixed`` joints are folded into the
neighbouring transforms, every other type is refused. A revolute joint's ``<limit lower upper>``
(radians) are its :attr:`UrdfChain.joint_limits` (:mod:`kinematics.limits`); URDF's default of a
missing ``lower`` or ``upper`` is 0, and a revolute joint with no ``<limit>``, or one with neither
bound (effort and velocity only), is read as unbounded, like a ``continuous`` joint, whose limits
are ignored. ``<safety_controller>`` soft limits are not read. Only the joints
between base and tool are interpreted: the rest of the tree (other branches) needs only
names, parents and children. Every error is a ``ValueError`` naming the file and the joint or
link. The chain's lengths are mm, like calbench's; angles are radians.

A :class:`kinematics.chain.Chain` (MDH, Hayati, a URDF read by :func:`kinematics.chain.urdf_chain`, calibrated or
not) is written the same way, joint for joint: joint ``j``'s origin is the product of the chain's fixed steps
since joint ``j − 1`` and of joint ``j``'s own nominal angle, its axis the joint step's (signed) coordinate axis,
and the steps after the last joint are the fixed tool joint; each origin's ``rpy`` is re-extracted from its
rotation (scipy, float64: 1e-16 relative).
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import torch

from kinematics.chain import chain_origins, rpy, urdf_joint_origins
from kinematics.robot import DHTable

MM_PER_M = 1000.0
LIMIT_ANGLE = 2.0 * math.pi
"""Placeholder joint limit written by :func:`write_urdf`, ``±`` this many radians."""
LIMIT_EFFORT = 1000.0
"""Placeholder effort limit (N·m) written by :func:`write_urdf`: URDF requires one."""
LIMIT_VELOCITY = 10.0
"""Placeholder velocity limit (rad/s) written by :func:`write_urdf`: URDF requires one."""
MOVING_TYPES = ("revolute", "continuous")


def write_urdf(robot, path: str | Path, name: str | None = None, base_link: str = "base_link",
               tool_link: str = "flange") -> Path:
    """Writes ``robot`` (a :class:`DHTable` or a :class:`kinematics.chain.Chain`) to ``path`` as a URDF (the
    mapping is in the module docstring) and returns the path.

    Links ``base_link, link_1 … link_n, tool_link``; revolute joints ``joint_1 … joint_n`` (about
    ``z``, the robot's limits or placeholders), then the fixed joint ``{tool_link}_joint``. ``name``: the robot's
    name in the file (default ``robot.name``). A ``ValueError`` if the link names repeat.
    """
    path = Path(path)
    n = robot.n_joints
    links = [base_link, *(f"link_{i}" for i in range(1, n + 1)), tool_link]
    if len(set(links)) != len(links):
        raise ValueError(f"{path}: link names repeat: {', '.join(links)} (choose other base_link/tool_link)")
    if isinstance(robot, DHTable):
        origins = [((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))] + [_link_transform(robot, i) for i in range(n)]
        axes = ["0 0 1"] * n
        source = "a standard DH table"
    else:
        matrices, steps, tip = chain_origins(robot)
        origins = [_pose(m) for m in (*matrices, tip)]
        axes = [_numbers(tuple(step.sign if k == step.axis else 0.0 for k in range(3))) for step in steps]
        source = f"a {robot.parameterisation} chain"
    joint_names = list(getattr(robot, "joint_names", ()) or (f"joint_{i}" for i in range(1, n + 1)))
    limits = tuple(getattr(robot, "joint_limits", ()) or ())
    root = ET.Element("robot", name=robot.name if name is None else name)
    root.append(ET.Comment(f" Written by calbench (kinematics.urdf.write_urdf) from {source}; "
                           f"{'effort and velocity limits' if limits else 'joint limits, effort and velocity'} "
                           "are placeholders. "))
    for link in links:
        ET.SubElement(root, "link", name=link)
    for i in range(n + 1):
        moving = i < n
        bounded = moving and (not limits or all(math.isfinite(v) for v in limits[i]))
        joint = ET.SubElement(root, "joint", name=joint_names[i] if moving else f"{tool_link}_joint",
                              type="revolute" if bounded else "continuous" if moving else "fixed")
        ET.SubElement(joint, "parent", link=links[i])
        ET.SubElement(joint, "child", link=links[i + 1])
        xyz, rpy = origins[i]
        ET.SubElement(joint, "origin", xyz=_numbers(xyz), rpy=_numbers(rpy))
        if moving:
            ET.SubElement(joint, "axis", xyz=axes[i])
            lower, upper = limits[i] if limits and bounded else (-LIMIT_ANGLE, LIMIT_ANGLE)
            bounds = {"lower": repr(lower), "upper": repr(upper)} if bounded else {}
            ET.SubElement(joint, "limit", {**bounds, "effort": repr(LIMIT_EFFORT), "velocity": repr(LIMIT_VELOCITY)})
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
    return path


def calibrated_copy(source: str | Path, chain, base_link: str | None = None, tool_link: str | None = None) -> str:
    """The text of the URDF at ``source`` with the ``<origin>`` of each moving joint of its chain from
    ``base_link`` to ``tool_link`` set to ``chain``'s (the :func:`kinematics.chain.urdf_chain` of that chain,
    calibrated), and every other byte as it was: links, limits, meshes, comments and unknown tags. The chain's
    origin of joint ``j`` is ``F_j O_j`` (``F_j``: the fixed joints folded in before it, ``O_j`` the file's
    origin); the new file origin is ``O_j N_j⁻¹ C_j``, with ``N_j`` the nominal and ``C_j`` the calibrated
    product, so the fixed joints stay as they are. Numbers are written with ``repr(float)`` (metres, radians)."""
    path = Path(source)
    nominal = read_urdf(path, base_link, tool_link)
    if tuple(chain.joint_names) != nominal.joint_names:
        raise ValueError(f"{path}: the calibrated chain's joints {', '.join(chain.joint_names)} are not the file's "
                         f"chain {', '.join(nominal.joint_names)}")
    text = path.read_text(encoding="utf-8")
    joints = {joint.name: joint for joint in _chain_joints(path, base_link, tool_link)[1]}
    for name, combined, calibrated in zip(nominal.joint_names, nominal.origins, urdf_joint_origins(chain)):
        new = _origin(path, joints[name]) @ torch.linalg.inv(combined) @ calibrated
        roll, pitch, yaw = rpy(new[:3, :3])
        text = _with_origin(text, name, _numbers(tuple((new[:3, 3] / MM_PER_M).tolist())),
                            _numbers((roll, pitch, yaw)))
    return text


def _with_origin(text: str, joint: str, xyz: str, rpy_text: str) -> str:
    """``text`` with the ``<origin>`` of the ``<joint name="joint">`` element holding ``xyz`` and ``rpy`` (its
    other attributes, quotes and form kept; one inserted after the joint's start tag where it has none)."""
    start = re.search(rf"<joint\b[^>]*\bname\s*=\s*([\"']){re.escape(joint)}\1[^>]*>", text)
    assert start is not None, joint  # the joint was read from this text
    end = text.index("</joint>", start.end())
    block = text[start.end():end]
    origin = re.search(r"<origin\b[^>]*?(/?)>", block)
    if origin is None:
        indent = re.match(r"\s*", block)
        lead = indent.group(0) if indent is not None else "\n"
        block = f'{lead}<origin xyz="{xyz}" rpy="{rpy_text}"/>' + block
    else:
        tag = origin.group(0)
        for attribute, value in (("xyz", xyz), ("rpy", rpy_text)):
            found = re.search(rf"\b{attribute}\s*=\s*([\"']).*?\1", tag)
            tag = (tag[:found.start()] + f"{attribute}={found.group(1)}{value}{found.group(1)}" + tag[found.end():]
                   if found else tag.replace("<origin", f'<origin {attribute}="{value}"', 1))
        block = block[:origin.start()] + tag + block[origin.end():]
    return text[:start.end()] + block + text[end:]


def _link_transform(robot: DHTable, i: int) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """``L_i = Rz(o_i) Tz(d_i) Tx(a_i) Rx(α_i)`` of row ``i`` (0-based) as URDF ``xyz`` (m) and ``rpy``."""
    a, d, offset = robot.a[i] / MM_PER_M, robot.d[i] / MM_PER_M, robot.theta_offset[i]
    return (a * math.cos(offset), a * math.sin(offset), d), (robot.alpha[i], 0.0, offset)


def _pose(matrix: torch.Tensor) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """A ``(4, 4)`` transform (translation mm) as URDF ``xyz`` (m) and ``rpy`` (scipy's extrinsic ``xyz``
    Euler angles: ``R = Rz(yaw) Ry(pitch) Rx(roll)``)."""
    x, y, z = (float(v) / MM_PER_M for v in matrix[:3, 3])
    return (x, y, z), rpy(matrix[:3, :3])


def _numbers(values: tuple[float, ...]) -> str:
    return " ".join(repr(float(v)) for v in values)


@dataclass(frozen=True)
class UrdfChain:
    """A serial chain of ``n`` revolute joints read from a URDF, float64, lengths in mm.

    The tool frame in the base frame is ``origin_1 Rot(axis_1, q_1) · … · origin_n Rot(axis_n, q_n) · tip``.

    ``joint_names``: the moving joints, base to tool; ``origins: (n, 4, 4)`` each joint's origin
    (the transform from its parent link, translation mm), the fixed joints before it folded in;
    ``axes: (n, 3)`` unit rotation axes in the joint frames; ``tip: (4, 4)`` the fixed joints after
    the last moving joint (the tool link in its child link). ``name`` is the URDF's robot name.
    ``joint_limits``: each moving joint's ``(lower, upper)`` in radians, ``(-inf, inf)`` for a
    ``continuous`` joint or one without bounds (module docstring).
    """

    name: str
    base_link: str
    tool_link: str
    joint_names: tuple[str, ...]
    origins: torch.Tensor
    axes: torch.Tensor
    tip: torch.Tensor
    joint_limits: tuple[tuple[float, float], ...] = ()

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    def frames(self, q: torch.Tensor) -> torch.Tensor:
        """Tool frames, ``q: (N, n)`` radians → ``(N, 4, 4)`` homogeneous transforms (translation mm),
        in ``q``'s dtype (float64 for integer ``q``) and on its device. Rodrigues per joint, batched over ``N``."""
        q = torch.as_tensor(q)
        if not q.is_floating_point():
            q = q.to(torch.float64)
        if q.ndim != 2 or q.shape[1] != self.n_joints:
            raise ValueError(f"joint angles must have shape (N, {self.n_joints}) for {self.name}, got {tuple(q.shape)}")
        frame = torch.eye(4, dtype=q.dtype, device=q.device).expand(q.shape[0], 4, 4)
        for origin, axis, angle in zip(self.origins.to(q), self.axes.to(q), q.T):  # .to(q): q's dtype and device
            frame = frame @ origin @ _rotation(axis, angle)
        return frame @ self.tip.to(q)

    def positions(self, q: torch.Tensor) -> torch.Tensor:
        """Tool positions, ``q: (N, n)`` radians → ``(N, 3)`` mm (see :meth:`frames`)."""
        return self.frames(q)[:, :3, 3]


def _rotation(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues: the rotations by ``angle: (N,)`` about the unit ``axis: (3,)``, ``(N, 4, 4)`` homogeneous.

    ``R = I + sin θ K + (1 − cos θ) K²`` with ``K`` the cross-product matrix of the axis and
    ``1 − cos θ = 2 sin²(θ/2)`` (no cancellation at small angles)."""
    k = axis.new_zeros(4, 4)
    k[0, 1], k[0, 2], k[1, 2] = -axis[2], axis[1], -axis[0]
    k = k - k.T  # [[0, −z, y], [z, 0, −x], [−y, x, 0]], zero last row and column
    sin, versine = torch.sin(angle)[:, None, None], (2.0 * torch.sin(angle / 2.0).square())[:, None, None]
    return torch.eye(4, dtype=axis.dtype, device=axis.device) + sin * k + versine * (k @ k)


class _Joint(NamedTuple):
    """A ``<joint>`` element with the names every joint of the tree must have."""

    name: str
    parent: str
    child: str
    element: ET.Element


def read_urdf(path: str | Path, base_link: str | None = None, tool_link: str | None = None) -> UrdfChain:
    """The serial chain of the URDF at ``path`` from ``base_link`` to ``tool_link``, float64.

    ``base_link`` defaults to the root link of the tree, ``tool_link`` to the leaf reached from the
    base, which must then be the only one (a tree that branches below the base needs ``tool_link``).
    Conventions and the joints accepted are in the module docstring. A ``ValueError`` naming the file
    and the joint or link for a file that is not a URDF tree, a branch without ``tool_link``, a
    tool not below the base, an unsupported joint type, a missing attribute or a malformed number.
    """
    path = Path(path)
    root, chain = _chain_joints(path, base_link, tool_link)
    names, origins, axes, limits = [], [], [], []
    pending = torch.eye(4, dtype=torch.float64)  # the fixed joints since the last moving one
    for joint in chain:
        kind = _required(path, joint.element, "type", f"joint {joint.name!r}")
        if kind not in (*MOVING_TYPES, "fixed"):
            raise ValueError(f"{path}: joint {joint.name!r} is of type {kind!r}; only revolute, continuous "
                             f"(read as revolute) and fixed joints are supported")
        mimic = joint.element.find("mimic")
        if mimic is not None and kind in MOVING_TYPES:
            raise ValueError(f"{path}: joint {joint.name!r} mimics joint {mimic.get('joint', '?')!r} (<mimic>); "
                             f"calbench calibrates chains of independent joints only, so a coupled joint is not "
                             f"read as a joint of its own: choose a tool_link above it or remove the coupling")
        pending = pending @ _origin(path, joint)
        if kind in MOVING_TYPES:
            names.append(joint.name)
            origins.append(pending)
            axes.append(_axis(path, joint))
            limits.append(_limits(path, joint, kind))
            pending = torch.eye(4, dtype=torch.float64)
    if not names:
        raise ValueError(f"{path}: no revolute or continuous joint between links {chain[0].parent!r} "
                         f"and {chain[-1].child!r}")
    return UrdfChain(root.get("name", path.stem), chain[0].parent, chain[-1].child, tuple(names),
                     torch.stack(origins), torch.stack(axes), pending, tuple(limits))


def _chain_joints(path: Path, base_link: str | None, tool_link: str | None) -> tuple[ET.Element, list[_Joint]]:
    """The parsed file's root and the joints of its chain from ``base_link`` to ``tool_link``, in order (the checks
    of :func:`read_urdf` on the tree)."""
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError:
        raise ValueError(f"{path}: URDF file not found") from None
    except OSError as err:
        raise ValueError(f"{path}: cannot read the URDF file ({err.strerror})") from None
    except ET.ParseError as err:
        raise ValueError(f"{path}: not well-formed XML ({err})") from None
    if root.tag != "robot":
        raise ValueError(f"{path}: the root element is <{root.tag}>, a URDF's is <robot>")
    links = [_required(path, element, "name", f"link #{k + 1}") for k, element in enumerate(root.findall("link"))]
    _unique(path, "link", links)
    joints = [_tree_joint(path, element, k, set(links)) for k, element in enumerate(root.findall("joint"))]
    _unique(path, "joint", [joint.name for joint in joints])
    return root, _path(path, links, joints, base_link, tool_link)


def written_origins(path: str | Path, base_link: str | None = None,
                    tool_link: str | None = None) -> list[tuple[str, str, tuple[float, ...]]]:
    """Every joint of the URDF's chain from ``base_link`` to ``tool_link`` (defaults as :func:`read_urdf`'s), fixed
    ones included: its name, type and ``<origin>`` as the file writes it, ``(x, y, z, roll, pitch, yaw)`` in metres
    and radians (a missing one is zero)."""
    path = Path(path)
    read_urdf(path, base_link, tool_link)  # the chain's joint types and numbers checked
    return [(joint.name, joint.element.get("type", ""),
             (*_vector(path, joint, "origin", "xyz", "0 0 0"), *_vector(path, joint, "origin", "rpy", "0 0 0")))
            for joint in _chain_joints(path, base_link, tool_link)[1]]


def _required(path: Path, element: ET.Element, attribute: str, where: str) -> str:
    value = element.get(attribute)
    if value is None:
        raise ValueError(f"{path}: {where}: <{element.tag}> has no {attribute!r} attribute")
    return value


def _unique(path: Path, what: str, names: list[str]) -> None:
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise ValueError(f"{path}: {what} name(s) {', '.join(map(repr, repeated))} declared more than once")


def _tree_joint(path: Path, element: ET.Element, k: int, links: set[str]) -> _Joint:
    name = _required(path, element, "name", f"joint #{k + 1}")
    ends = []
    for tag in ("parent", "child"):
        end = element.find(tag)
        if end is None:
            raise ValueError(f"{path}: joint {name!r} has no <{tag}> element")
        link = _required(path, end, "link", f"joint {name!r}")
        if link not in links:
            raise ValueError(f"{path}: joint {name!r}: {tag} link {link!r} is not declared as a <link>")
        ends.append(link)
    return _Joint(name, ends[0], ends[1], element)


def _path(path: Path, links: list[str], joints: list[_Joint], base: str | None, tool: str | None) -> list[_Joint]:
    """The joints from ``base`` to ``tool`` (defaults as in :func:`read_urdf`), in order."""
    if not joints:
        raise ValueError(f"{path}: the URDF has no joints")
    above: dict[str, _Joint] = {}  # link -> the joint whose child it is
    below: dict[str, list[_Joint]] = {link: [] for link in links}
    for joint in joints:
        if joint.child in above:
            raise ValueError(f"{path}: link {joint.child!r} is the child of joints {above[joint.child].name!r} "
                             f"and {joint.name!r}: not a tree")
        above[joint.child] = joint
        below[joint.parent].append(joint)
    for given, role in ((base, "base_link"), (tool, "tool_link")):
        if given is not None and given not in below:
            raise ValueError(f"{path}: {role} {given!r} is not a link of the URDF")
    if base is None:
        roots = [link for link in links if link not in above and below[link]]
        if len(roots) != 1:
            found = ", ".join(map(repr, roots)) or "none (the joints form a loop)"
            raise ValueError(f"{path}: a URDF tree has one root link, found {found}")
        base = roots[0]
    if tool is None:
        chain, link = [], base
        while below[link]:
            if len(below[link]) > 1:
                children = ", ".join(repr(j.name) for j in below[link])
                raise ValueError(f"{path}: not a serial chain: link {link!r} branches into joints {children} "
                                 f"(name the tool_link)")
            chain.append(below[link][0])
            link = chain[-1].child
            if len(chain) > len(joints):
                raise ValueError(f"{path}: the joints below link {base!r} form a loop")
        if not chain:
            raise ValueError(f"{path}: base_link {base!r} has no joint below it")
        return chain
    chain, link = [], tool
    while link != base:
        if link not in above or len(chain) > len(joints):
            raise ValueError(f"{path}: tool_link {tool!r} is not below base_link {base!r}")
        chain.append(above[link])
        link = chain[-1].parent
    if not chain:
        raise ValueError(f"{path}: base_link and tool_link are the same link {base!r}")
    return chain[::-1]


def _vector(path: Path, joint: _Joint, tag: str, attribute: str, default: str) -> tuple[float, float, float]:
    """The three finite numbers of ``<tag attribute="x y z">`` in ``joint`` (``default`` when absent)."""
    element = joint.element.find(tag)
    text = default if element is None else element.get(attribute, default)
    try:
        x, y, z = (float(v) for v in text.split())
    except ValueError:
        x = y = z = math.nan
    if not all(math.isfinite(v) for v in (x, y, z)):
        raise ValueError(f"{path}: joint {joint.name!r}: <{tag} {attribute}={text!r}> is not three finite numbers")
    return x, y, z


def _origin(path: Path, joint: _Joint) -> torch.Tensor:
    """``(4, 4)`` float64: the joint's ``<origin>``, translation in mm, ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    x, y, z = _vector(path, joint, "origin", "xyz", "0 0 0")
    roll, pitch, yaw = _vector(path, joint, "origin", "rpy", "0 0 0")
    cr, sr, cp, sp, cy, sy = (f(v) for v in (roll, pitch, yaw) for f in (math.cos, math.sin))
    return torch.tensor([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr, x * MM_PER_M],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr, y * MM_PER_M],
        [-sp, cp * sr, cp * cr, z * MM_PER_M],
        [0.0, 0.0, 0.0, 1.0],
    ], dtype=torch.float64)


def _limits(path: Path, joint: _Joint, kind: str) -> tuple[float, float]:
    """A moving joint's ``(lower, upper)`` in radians (module docstring): a revolute joint's ``<limit>``, a missing
    bound 0 as URDF says, ``(-inf, inf)`` for a ``continuous`` joint or a ``<limit>`` with neither bound; a
    ``ValueError`` naming the file and joint for a bound that is not a finite number or ``lower > upper``."""
    element = joint.element.find("limit")
    if kind != "revolute" or element is None or (element.get("lower") is None and element.get("upper") is None):
        return -math.inf, math.inf
    bounds = []
    for attribute in ("lower", "upper"):
        text = element.get(attribute, "0")
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not math.isfinite(value):
            raise ValueError(f"{path}: joint {joint.name!r}: <limit {attribute}={text!r}> is not a finite number "
                             f"(radians)")
        bounds.append(value)
    if bounds[0] > bounds[1]:
        raise ValueError(f"{path}: joint {joint.name!r}: <limit lower={bounds[0]!r} upper={bounds[1]!r}> has lower "
                         f"above upper")
    return bounds[0], bounds[1]


def _axis(path: Path, joint: _Joint) -> torch.Tensor:
    """``(3,)`` float64: the joint's ``<axis xyz>``, normalised (URDF's default ``1 0 0``)."""
    axis = torch.tensor(_vector(path, joint, "axis", "xyz", "1 0 0"), dtype=torch.float64)
    norm = float(axis.norm())
    if norm == 0.0:
        raise ValueError(f"{path}: joint {joint.name!r}: <axis xyz> is the zero vector")
    return axis / norm
