"""Object agents (a box, a balloon, a horizontal bar...) from declarative TOML files.

An object is a :class:`~mocapd.animation.skeleton.Skeleton` built from the same node types as the
humanoid. The format (documented in ``docs/skeleton.md``)::

    name = "box"                 # required
    version = 1                  # optional, default 1
    description = "..."          # optional
    gm = "global_motion"         # optional: name of the GM root node (the default)
    rest_position = [0, 0, 0]    # optional: rest GM translation, metres

    [[nodes]]                    # in parents-first order
    name = "lid_hinge"           # for a joint: the joint name (nodes are named by DOF)
    type = "joint"               # "joint" | "neutral" | "geometry"
    parent = "global_motion"     # a node name, or a joint name (= its last node)
    offset = [0.0, 0.3, -0.15]   # optional translation, metres
    rotation_deg = [0, 0, 0]     # optional: R = Rx(x) Ry(y) Rz(z), degrees
    body_part = "LID"            # joints only
    dofs = [{ name = "lid_opening", axis = "-x", limits_deg = [0, 110], rest_deg = 0 }]

    [[geometries]]
    name = "body"; shape = "box"; node = "global_motion"; size = [0.4, 0.3, 0.3]
    offset = [0, 0.15, 0]        # optional, and rotation_deg as for nodes

    [segments]
    lid = "lid_hinge"            # segment name -> node or joint name

Bad files raise :class:`ObjectError` naming the file and the key.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mocapd.animation.skeleton import Skeleton, SkeletonBuilder, SkeletonError
from mocapd.rotations import axis_angle_to_matrix
from mocapd.shipped_toml import ShippedTomlError, read_shipped_toml, shipped_names

__all__ = ["ObjectError", "list_objects", "load_object", "object_from_dict"]

_TOP_KEYS = {"name", "version", "description", "gm", "rest_position", "nodes", "geometries",
             "segments"}
_NODE_KEYS = {"name", "type", "parent", "offset", "rotation_deg", "body_part", "dofs"}
_DOF_KEYS = {"name", "axis", "limits_deg", "rest_deg"}
_GEOMETRY_KEYS = {"name", "shape", "node", "size", "offset", "rotation_deg"}


class ObjectError(ValueError):
    """A bad object description: the message starts with ``file: key:``."""


def list_objects() -> list[str]:
    """Names of the shipped object descriptions."""
    return shipped_names("objects")


def load_object(path_or_name: str | Path) -> Skeleton:
    """The object skeleton of a TOML file, or of a shipped object by name (``"box"``)."""
    try:
        data, source = read_shipped_toml(path_or_name, "objects", "object")
    except ShippedTomlError as exc:
        raise ObjectError(str(exc)) from None
    return object_from_dict(data, source)


class _Reader:
    """Typed access to a TOML table with errors that name the file and the key path."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, message: str) -> ObjectError:
        return ObjectError(f"{self.source}: {key}: {message}")

    def check_keys(self, table: dict, allowed: set[str], where: str) -> None:
        extra = sorted(set(table) - allowed)
        if extra:
            key = f"{where}.{extra[0]}" if where else extra[0]
            raise self.fail(key, f"unknown key (allowed: {', '.join(sorted(allowed))})")

    def get(self, table: dict, key: str, where: str, kind: type | tuple, default: Any = ...,
            check: Callable[[Any], bool] | None = None, expect: str = "") -> Any:
        path = f"{where}.{key}" if where else key
        if key not in table:
            if default is ...:
                raise self.fail(path, "missing")
            return default
        value = table[key]
        if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
            raise self.fail(path, f"expected {expect or _kind_name(kind)}, got {value!r}")
        if check is not None and not check(value):
            raise self.fail(path, f"expected {expect}, got {value!r}")
        return value

    def vector(self, table: dict, key: str, where: str, n: int, default: Any = ...) -> Any:
        value = self.get(table, key, where, list, default,
                         lambda v: len(v) == n and all(
                             isinstance(x, int | float) and not isinstance(x, bool)
                             and np.isfinite(x) for x in v),
                         f"a list of {n} finite numbers")
        return value if value is default else np.asarray(value, dtype=np.float64)


def _kind_name(kind: type | tuple) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    names = {str: "a string", int: "an integer", float: "a number", list: "a list",
             dict: "a table", bool: "true/false"}
    return " or ".join(names.get(k, k.__name__) for k in kinds)


def _transform(r: _Reader, table: dict, where: str) -> np.ndarray:
    m = np.eye(4)
    offset = r.vector(table, "offset", where, 3, None)
    if offset is not None:
        m[:3, 3] = offset
    angles = r.vector(table, "rotation_deg", where, 3, None)
    if angles is not None:
        a = np.radians(angles)
        m[:3, :3] = (axis_angle_to_matrix(np.array([1.0, 0, 0]), a[0])
                     @ axis_angle_to_matrix(np.array([0, 1.0, 0]), a[1])
                     @ axis_angle_to_matrix(np.array([0, 0, 1.0]), a[2]))
    return m


def object_from_dict(data: dict, source: str = "<object>") -> Skeleton:
    """Build an object skeleton from an already parsed description (see module doc)."""
    r = _Reader(source)
    r.check_keys(data, _TOP_KEYS, "")
    name = r.get(data, "name", "", str, check=bool, expect="a non-empty string")
    version = r.get(data, "version", "", int, 1, lambda v: v >= 0, "a non-negative integer")
    r.get(data, "description", "", str, "")
    gm_name = r.get(data, "gm", "", str, "global_motion", bool, "a non-empty string")
    b = SkeletonBuilder(name, version)
    b.add_gm(gm_name)
    rest = r.vector(data, "rest_position", "", 3, None)
    if rest is not None:
        b.rest_gm = np.eye(4)
        b.rest_gm[:3, 3] = rest
    joints: dict[str, int] = {}

    def resolve(ref: str, key: str) -> int:
        if ref in joints:
            return joints[ref]
        try:
            return b.node(ref)
        except SkeletonError:
            raise r.fail(key, f"no node or joint {ref!r} defined before this point") from None

    nodes = r.get(data, "nodes", "", list, [])
    for i, node in enumerate(nodes):
        where = f"nodes[{i}]"
        if not isinstance(node, dict):
            raise r.fail(where, "expected a table")
        r.check_keys(node, _NODE_KEYS, where)
        node_name = r.get(node, "name", where, str, check=bool, expect="a non-empty string")
        kind = r.get(node, "type", where, str, check=lambda v: v in ("joint", "neutral",
                                                                     "geometry"),
                     expect='"joint", "neutral" or "geometry"')
        if node_name in joints or b.has_node(node_name):
            raise r.fail(f"{where}.name", f"{node_name!r} is already a node or joint name")
        parent = resolve(r.get(node, "parent", where, str, gm_name), f"{where}.parent")
        offset = _transform(r, node, where)
        try:
            if kind == "joint":
                part = r.get(node, "body_part", where, str, check=bool,
                             expect="a non-empty string")
                dof_list = r.get(node, "dofs", where, list, check=lambda v: 1 <= len(v) <= 3,
                                 expect="a list of 1 to 3 DOF tables")
                specs = []
                for k, dof in enumerate(dof_list):
                    dwhere = f"{where}.dofs[{k}]"
                    if not isinstance(dof, dict):
                        raise r.fail(dwhere, "expected a table")
                    r.check_keys(dof, _DOF_KEYS, dwhere)
                    dname = r.get(dof, "name", dwhere, str, check=bool,
                                  expect="a non-empty string")
                    axis = r.get(dof, "axis", dwhere, (str, list))
                    try:
                        SkeletonBuilder.parse_axis(axis)
                    except (SkeletonError, ValueError, TypeError):
                        raise r.fail(f"{dwhere}.axis", '"+x".."-z" or a non-zero 3-vector, '
                                     f"got {axis!r}") from None
                    limits = r.vector(dof, "limits_deg", dwhere, 2)
                    if limits[0] > limits[1]:
                        raise r.fail(f"{dwhere}.limits_deg", f"min > max: {limits.tolist()}")
                    rest_deg = r.get(dof, "rest_deg", dwhere, (int, float), 0.0)
                    if not limits[0] <= rest_deg <= limits[1]:
                        raise r.fail(f"{dwhere}.rest_deg", f"{rest_deg} is outside limits_deg")
                    specs.append((dname, axis, (float(limits[0]), float(limits[1])),
                                  float(rest_deg)))
                b.add_joint(node_name, parent, offset, specs, part, degrees=True)
                joints[node_name] = b.joint_node(node_name)
            else:
                for key in ("body_part", "dofs"):
                    if key in node:
                        raise r.fail(f"{where}.{key}", f"only joints have {key}")
                if kind == "neutral":
                    b.add_neutral(node_name, parent, offset)
                else:
                    b.add_geometry_node(node_name, parent, offset)
        except SkeletonError as exc:
            raise r.fail(where, str(exc)) from None

    for i, geo in enumerate(r.get(data, "geometries", "", list, [])):
        where = f"geometries[{i}]"
        if not isinstance(geo, dict):
            raise r.fail(where, "expected a table")
        r.check_keys(geo, _GEOMETRY_KEYS, where)
        gname = r.get(geo, "name", where, str, check=bool, expect="a non-empty string")
        shape = r.get(geo, "shape", where, str)
        node_index = resolve(r.get(geo, "node", where, str), f"{where}.node")
        size = r.get(geo, "size", where, list)
        if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in size):
            raise r.fail(f"{where}.size", f"expected numbers, got {size!r}")
        try:
            b.add_geometry(gname, shape, node_index, size, _transform(r, geo, where))
        except SkeletonError as exc:
            raise r.fail(where, str(exc)) from None

    segments = r.get(data, "segments", "", dict, {})
    for seg, ref in segments.items():
        if not isinstance(ref, str):
            raise r.fail(f"segments.{seg}", f"expected a node or joint name, got {ref!r}")
        b.add_segment(seg, resolve(ref, f"segments.{seg}"))
    try:
        return b.build()
    except SkeletonError as exc:
        raise ObjectError(f"{source}: {exc}") from None
