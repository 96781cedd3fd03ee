"""Self-collision query on the segment geometry, vectorised (paper section 4.5).

Every geometry of the skeleton is seen as a capsule: a segment (the shape's axis) swept
by a sphere. Two capsules penetrate when the distance between their segments is less
than the sum of their radii; the *penetration depth* of a pair is ``r_a + r_b - d``
(positive: they overlap by that much; negative: the clearance between them).

- ``capsule``: exact (axis along the geometry frame's Y, ``size = (radius, length)``
  with ``length`` the cylindrical part, so the segment runs ``+-length / 2``).
- ``sphere``: exact (a capsule of length 0).
- ``box``: approximated by the capsule inscribed in it along its longest edge (radius
  half the smallest extent, the rounded ends touching the two faces across the longest
  edge): a conservative stand-in that never reports a contact the box does not have,
  and misses touches of the box's corners and edges and of the flatter faces' margins.
- ``cylinder``: treated as the capsule of the same radius and length (its caps rounded).

Pairs that touch by construction are left out: two geometries within ``ignore_links``
parent links of each other in the geometry tree (see :func:`geometry_links`; by default
a geometry and its parent, which meet at a joint), and any pair named in ``ignored``.
The query for all remaining pairs is one numpy pass: the closest points between every
pair of segments (clamped to both segments, degenerate and parallel segments included),
for one posture or a batch.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from mocapd.animation.skeleton import Skeleton

__all__ = [
    "CapsuleSet",
    "CollisionError",
    "SelfCollision",
    "capsules_of",
    "geometry_links",
    "segment_distances",
]

_SHAPES = ("capsule", "sphere", "box", "cylinder")
_EPS = 1e-12


class CollisionError(ValueError):
    """The collision query cannot be set up as asked."""


@dataclass(frozen=True)
class CapsuleSet:
    """The skeleton's geometries as capsules.

    ``names`` (G,) geometry names, ``nodes`` (G,) node index, ``radius`` (G,),
    ``half_length`` (G,) half the segment's length, ``centre`` (G, 3) and ``axis`` (G, 3)
    the segment's centre and unit direction in the node frame.
    """

    names: tuple[str, ...]
    shapes: tuple[str, ...]
    nodes: np.ndarray
    radius: np.ndarray
    half_length: np.ndarray
    centre: np.ndarray
    axis: np.ndarray


def capsules_of(skeleton: Skeleton, shapes: Iterable[str] = _SHAPES) -> CapsuleSet:
    """The geometries of ``skeleton`` whose shape is in ``shapes``, as capsules."""
    shapes = tuple(shapes)
    unknown = sorted(set(shapes) - set(_SHAPES))
    if unknown:
        raise CollisionError(f"unknown shape(s) {', '.join(unknown)}; shapes: "
                             f"{', '.join(_SHAPES)}")
    names, kinds, nodes, radius, half, centre, axis = [], [], [], [], [], [], []
    for g in skeleton.geometries:
        if g.shape not in shapes:
            continue
        size = np.asarray(g.size, dtype=float)
        off = np.asarray(g.offset, dtype=float)
        if g.shape in ("capsule", "cylinder"):
            r, h, direction = size[0], size[1] / 2.0, off[:3, 1]
        elif g.shape == "sphere":
            r, h, direction = size[0], 0.0, off[:3, 1]
        else:  # box: the inscribed capsule along the longest edge
            order = np.argsort(size)
            r = size[order[0]] / 2.0
            h = max(size[order[2]] / 2.0 - r, 0.0)
            direction = off[:3, order[2]]
        names.append(g.name)
        kinds.append(g.shape)
        nodes.append(g.node)
        radius.append(r)
        half.append(h)
        centre.append(off[:3, 3])
        axis.append(direction / np.linalg.norm(direction))
    return CapsuleSet(tuple(names), tuple(kinds), np.array(nodes, dtype=np.intp),
                      np.array(radius, dtype=float), np.array(half, dtype=float),
                      np.array(centre, dtype=float).reshape(-1, 3),
                      np.array(axis, dtype=float).reshape(-1, 3))


def geometry_links(skeleton: Skeleton, nodes: Sequence[int]) -> np.ndarray:
    """(G, G) number of parent links between geometries carried by ``nodes``.

    The geometry tree: a geometry's parent is the geometry on its node's nearest strict
    ancestor that carries one (the first of them when a node carries several); the
    geometries with none hang from one virtual root. Two geometries on one node are 0
    links apart, a geometry and its parent 1 (they meet at a joint), two children of
    one geometry (or two root geometries) 2, and so on.
    """
    nodes = [int(n) for n in nodes]
    first: dict[int, int] = {}
    for i, node in enumerate(nodes):
        first.setdefault(node, i)
    parents = skeleton.parents
    g = len(nodes)
    root = g  # the virtual root
    parent = np.full(g + 1, -1, dtype=np.intp)
    for i, node in enumerate(nodes):
        if first[node] != i:  # a second geometry of a node: a child of the first one,
            parent[i] = first[node]  # and 0 links away from it (fixed below)
            continue
        up = int(parents[node])
        while up >= 0 and up not in first:
            up = int(parents[up])
        parent[i] = first[up] if up >= 0 else root
    depth = np.zeros(g + 1, dtype=int)
    order = sorted(range(g), key=lambda i: (nodes[i], i))  # parents before children
    for i in order:
        depth[i] = depth[parent[i]] + 1

    def links(a: int, b: int) -> int:
        count = 0
        while a != b:
            if depth[a] < depth[b]:
                a, b = b, a
            # stepping from a node's second geometry to its first costs no link
            count += 0 if nodes[a] == nodes[parent[a]] else 1
            a = int(parent[a])
        return count

    nodes.append(-1)  # the virtual root's "node"
    out = np.zeros((g, g), dtype=int)
    for i in range(g):
        for j in range(i + 1, g):
            out[i, j] = out[j, i] = links(i, j)
    return out


def segment_distances(p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest distance between segments [p1, q1] and [p2, q2], broadcast over (..., 3).

    Returns ``(distance, s, t)``: the closest points are ``p1 + s (q1 - p1)`` and
    ``p2 + t (q2 - p2)`` with ``s, t`` in [0, 1]. Zero-length and parallel segments are
    handled (Ericson, "Real-Time Collision Detection", 5.1.9, vectorised with ``where``).
    """
    d1 = q1 - p1
    d2 = q2 - p2
    r = p1 - p2
    # The five dot products in one pass: (d1, d2, r) against (d1, d2, r).
    stacked = np.stack(np.broadcast_arrays(d1, d2, r))
    gram = (stacked[:, None] * stacked[None, :]).sum(axis=-1)
    a, b, c = gram[0, 0], gram[0, 1], gram[0, 2]
    e, f = gram[1, 1], gram[1, 2]
    point1 = a <= _EPS
    point2 = e <= _EPS
    safe_a = np.where(point1, 1.0, a)
    safe_e = np.where(point2, 1.0, e)
    denom = a * e - b * b
    general = denom > _EPS * np.maximum(a * e, _EPS)
    s = np.where(general, np.clip((b * f - c * e) / np.where(general, denom, 1.0), 0.0, 1.0),
                 0.0)
    t = (b * s + f) / safe_e
    # t outside [0, 1]: clamp it and recompute s for the clamped t.
    below = t < 0.0
    above = t > 1.0
    s = np.where(below, np.clip(-c / safe_a, 0.0, 1.0), s)
    s = np.where(above, np.clip((b - c) / safe_a, 0.0, 1.0), s)
    t = np.clip(t, 0.0, 1.0)
    # Degenerate segments.
    s = np.where(point1, 0.0, s)
    t = np.where(point1, np.clip(f / safe_e, 0.0, 1.0), t)
    s = np.where(point2 & ~point1, np.clip(-c / safe_a, 0.0, 1.0), s)
    t = np.where(point2, 0.0, t)
    gap = r + s[..., None] * d1 - t[..., None] * d2
    return np.sqrt((gap * gap).sum(axis=-1)), s, t


class SelfCollision:
    """Penetration depths of every relevant pair of a skeleton's capsules.

    ``shapes`` chooses the geometries taken (default all, boxes approximated: see the
    module doc). A pair is left out when its geometries are within ``ignore_links``
    parent links in the geometry tree (default 1: one node's geometries and a geometry
    and its parent, which meet at a joint; 2 also leaves out siblings and a geometry and
    its grandparent) and when it is named in ``ignored`` (pairs of geometry names,
    either order).
    ``only`` keeps just the pairs with one geometry in each of two name groups
    (for example the hands against the trunk).

    ``pairs`` (P, 2) geometry indices, ``pair_names`` their names. :meth:`depths` takes
    world transforms of every node ((n_nodes, 4, 4) or a batch (..., n_nodes, 4, 4), as
    :func:`~mocapd.animation.kinematics.forward_kinematics` or
    :attr:`KinematicState.global_ <mocapd.animation.kinematics.KinematicState.global_>`
    give them) and returns (..., P) depths in metres: positive where two capsules
    overlap.
    """

    def __init__(
        self,
        skeleton: Skeleton,
        *,
        shapes: Iterable[str] = _SHAPES,
        ignore_links: int = 1,
        ignored: Iterable[tuple[str, str]] = (),
        only: tuple[Iterable[str], Iterable[str]] | None = None,
    ) -> None:
        if int(ignore_links) != ignore_links or ignore_links < 0:
            raise CollisionError(f"ignore_links must be a whole number >= 0, got {ignore_links!r}")
        self.skeleton = skeleton
        self.capsules = capsules_of(skeleton, shapes)
        caps = self.capsules
        index = {name: i for i, name in enumerate(caps.names)}
        skip: set[frozenset[int]] = set()
        for pair in ignored:
            a, b = pair
            for name in (a, b):
                if name not in index:
                    raise CollisionError(f"{skeleton.name}: no geometry {name!r} among "
                                         f"{', '.join(caps.names)}")
            skip.add(frozenset((index[a], index[b])))
        groups = None
        if only is not None:
            groups = []
            for group in only:
                members = set()
                for name in group:
                    if name not in index:
                        raise CollisionError(f"{skeleton.name}: no geometry {name!r} among "
                                             f"{', '.join(caps.names)}")
                    members.add(index[name])
                groups.append(members)
        links = geometry_links(skeleton, caps.nodes)
        pairs = []
        g = len(caps.names)
        for i in range(g):
            for j in range(i + 1, g):
                if links[i, j] <= ignore_links or frozenset((i, j)) in skip:
                    continue
                if groups is not None and not (
                    (i in groups[0] and j in groups[1]) or (j in groups[0] and i in groups[1])
                ):
                    continue
                pairs.append((i, j))
        self.ignore_links = int(ignore_links)
        self.pairs = np.array(pairs, dtype=np.intp).reshape(-1, 2)
        self.pair_names = tuple((caps.names[i], caps.names[j]) for i, j in pairs)
        used = np.unique(self.pairs)
        self._used = used
        where = np.full(g, -1, dtype=np.intp)
        where[used] = np.arange(len(used))
        self._a = where[self.pairs[:, 0]]
        self._b = where[self.pairs[:, 1]]
        self._nodes = caps.nodes[used]
        # Segment ends in the node frame, homogeneous: (U, 4) each.
        ends = caps.half_length[used, None] * caps.axis[used]
        ones = np.ones((len(used), 1))
        self._p = np.concatenate([caps.centre[used] - ends, ones], axis=1)
        self._q = np.concatenate([caps.centre[used] + ends, ones], axis=1)
        self._radius_sum = caps.radius[self.pairs[:, 0]] + caps.radius[self.pairs[:, 1]]

    def endpoints(self, globals_: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World ends (..., U, 3) of the segments of the geometries used by the pairs."""
        g = np.asarray(globals_, dtype=float)[..., self._nodes, :3, :]
        p = (g @ self._p[:, :, None])[..., 0]
        q = (g @ self._q[:, :, None])[..., 0]
        return p, q

    def depths(self, globals_: np.ndarray) -> np.ndarray:
        """(..., P) penetration depth of every pair (metres; positive: overlap)."""
        p, q = self.endpoints(globals_)
        d, _, _ = segment_distances(p[..., self._a, :], q[..., self._a, :],
                                    p[..., self._b, :], q[..., self._b, :])
        return self._radius_sum - d

    def worst(self, globals_: np.ndarray) -> tuple[float, tuple[str, str] | None]:
        """The largest depth over pairs (and frames of a batch) and the pair it is on."""
        if not len(self.pairs):
            return -np.inf, None
        depth = self.depths(globals_)
        flat = depth.reshape(-1, len(self.pairs))
        k = int(np.argmax(flat.max(axis=0)))
        return float(flat[:, k].max()), self.pair_names[k]

    def penetrating(self, globals_: np.ndarray, tolerance: float = 0.0
                    ) -> list[tuple[str, str, float]]:
        """``(geometry, geometry, depth)`` of the pairs deeper than ``tolerance`` (the
        largest depth over a batch), deepest first."""
        if not len(self.pairs):
            return []
        depth = self.depths(globals_).reshape(-1, len(self.pairs)).max(axis=0)
        hits = np.nonzero(depth > tolerance)[0]
        hits = hits[np.argsort(-depth[hits])]
        return [(*self.pair_names[k], float(depth[k])) for k in hits]
