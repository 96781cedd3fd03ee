"""Self-collision query (paper 4.5): capsule pairs, closest points between segments."""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.animation.collision import (
    CollisionError,
    SelfCollision,
    geometry_links,
    segment_distances,
)
from mocapd.animation.kinematics import forward_kinematics


def brute_force_distance(p1, q1, p2, q2, grid: int = 41, rounds: int = 40) -> np.ndarray:
    """Closest distance of segment pairs (P, 3) by sampling points on both segments on a
    grid that zooms in on the best sample, without any closed form."""
    n = len(p1)
    lo_s = np.zeros(n)
    lo_t = np.zeros(n)
    span = np.ones(n)
    u = np.linspace(0.0, 1.0, grid)
    best = np.full(n, np.inf)
    for _ in range(rounds):
        s = np.clip(lo_s[:, None] + span[:, None] * u, 0.0, 1.0)  # (P, grid)
        t = np.clip(lo_t[:, None] + span[:, None] * u, 0.0, 1.0)
        a = p1[:, None, :] + s[:, :, None] * (q1 - p1)[:, None, :]   # (P, grid, 3)
        b = p2[:, None, :] + t[:, :, None] * (q2 - p2)[:, None, :]
        d = np.linalg.norm(a[:, :, None, :] - b[:, None, :, :], axis=-1)  # (P, grid, grid)
        flat = d.reshape(n, -1).argmin(axis=1)
        i, j = np.unravel_index(flat, (grid, grid))
        rows = np.arange(n)
        best = np.minimum(best, d[rows, i, j])
        step = span / (grid - 1)
        lo_s = np.clip(s[rows, i] - 2 * step, 0.0, 1.0)
        lo_t = np.clip(t[rows, j] - 2 * step, 0.0, 1.0)
        span = 4 * step
    return best


def random_segments(rng, n):
    p1 = rng.normal(size=(n, 3))
    q1 = p1 + rng.normal(size=(n, 3)) * rng.uniform(0.0, 2.0, size=(n, 1))
    p2 = rng.normal(size=(n, 3)) * 0.7
    q2 = p2 + rng.normal(size=(n, 3)) * rng.uniform(0.0, 2.0, size=(n, 1))
    return p1, q1, p2, q2


def test_segment_distances_agree_with_sampling_on_random_and_degenerate_pairs():
    rng = np.random.default_rng(7)
    p1, q1, p2, q2 = random_segments(rng, 150)
    # degenerate and special cases appended
    z = np.zeros(3)
    x = np.array([1.0, 0.0, 0.0])
    y = np.array([0.0, 1.0, 0.0])
    extra = [
        (z, z, y, y),                    # two points
        (z, z, -x, x + y),               # a point and a segment
        (-x, x, y, y),                   # a segment and a point above its middle
        (-x, x, -x + y, x + y),          # parallel, overlapping
        (-x, x, 2 * x + y, 3 * x + y),   # parallel, apart along the axis
        (-x, x, -2 * x, 3 * x),          # collinear, overlapping: distance 0
        (-x, x, -y + 0.5 * x, y + 0.5 * x),  # crossing: distance 0
        (z, x, 1e-9 * y, x + 1e-9 * y),  # almost identical
    ]
    for a, b, c, d in extra:
        p1, q1 = np.vstack([p1, a]), np.vstack([q1, b])
        p2, q2 = np.vstack([p2, c]), np.vstack([q2, d])
    distance, s, t = segment_distances(p1, q1, p2, q2)
    expected = brute_force_distance(p1, q1, p2, q2)
    np.testing.assert_allclose(distance, expected, atol=1e-6, rtol=0)
    assert np.all((s >= 0) & (s <= 1) & (t >= 0) & (t <= 1))
    # the parameters give points that are that far apart
    a = p1 + s[:, None] * (q1 - p1)
    b = p2 + t[:, None] * (q2 - p2)
    np.testing.assert_allclose(np.linalg.norm(a - b, axis=1), distance, atol=1e-12)
    np.testing.assert_allclose(distance[-3:-1], 0.0, atol=1e-12)


def world_segments(skeleton, g, names):
    """World segment ends and radius of each named geometry, from its definition."""
    by_name = {geo.name: geo for geo in skeleton.geometries}
    ends, radii = [], []
    for name in names:
        geo = by_name[name]
        m = g[geo.node] @ geo.offset
        size = np.asarray(geo.size)
        if geo.shape == "capsule":
            r, half, axis = size[0], size[1] / 2, m[:3, 1]
        elif geo.shape == "sphere":
            r, half, axis = size[0], 0.0, m[:3, 1]
        else:  # box: inscribed capsule along the longest edge
            k = int(np.argmax(size))
            r = size.min() / 2
            half, axis = max(size[k] / 2 - r, 0.0), m[:3, k]
        ends.append((m[:3, 3] - half * axis, m[:3, 3] + half * axis))
        radii.append(r)
    return ends, np.array(radii)


def test_humanoid_pairs_agree_with_sampling_on_random_poses(humanoid):
    rng = np.random.default_rng(3)
    query = SelfCollision(humanoid)
    lo, hi = humanoid.dof_limits[:, 0], humanoid.dof_limits[:, 1]
    for _ in range(4):
        dof = rng.uniform(lo, hi)
        gm = np.array(humanoid.rest_gm)
        gm[:3, 3] += rng.normal(size=3)
        g = forward_kinematics(humanoid, dof, gm)
        depths = query.depths(g)
        names = query.capsules.names
        ends, radii = world_segments(humanoid, g, names)
        i, j = query.pairs[:, 0], query.pairs[:, 1]
        p = np.array([e[0] for e in ends])
        q = np.array([e[1] for e in ends])
        expected = radii[i] + radii[j] - brute_force_distance(p[i], q[i], p[j], q[j])
        np.testing.assert_allclose(depths, expected, atol=1e-6, rtol=0)


def test_a_batch_gives_the_depths_of_each_posture(humanoid):
    rng = np.random.default_rng(5)
    query = SelfCollision(humanoid)
    lo, hi = humanoid.dof_limits[:, 0], humanoid.dof_limits[:, 1]
    dof = rng.uniform(lo, hi, size=(6, humanoid.n_dof))
    g = forward_kinematics(humanoid, dof, humanoid.rest_gm)
    batch = query.depths(g)
    assert batch.shape == (6, len(query.pairs))
    for k in range(6):
        np.testing.assert_allclose(batch[k], query.depths(g[k]), atol=1e-12)


def test_the_rest_posture_has_no_penetration(humanoid):
    query = SelfCollision(humanoid)
    g = forward_kinematics(humanoid, humanoid.rest_dof, humanoid.rest_gm)
    depth, pair = query.worst(g)
    assert depth < 0.0, (depth, pair)
    assert query.penetrating(g) == []
    # the pairs left out are the neighbours that meet at a joint
    names = set(query.pair_names)
    assert ("l_upper_arm", "l_forearm") not in names
    assert ("pelvis", "l_thigh") not in names
    assert ("thorax", "l_hand") in names and ("l_thigh", "r_thigh") in names


def test_a_hand_pushed_into_the_trunk_is_found(humanoid):
    """Upper arm across the chest, elbow bent: the left hand goes into the thorax."""
    dof = np.array(humanoid.rest_dof)
    for name, value in (("l_shoulder_flexion", 0.6), ("l_shoulder_abduction", -0.3),
                        ("l_shoulder_medial_rotation", 1.4), ("l_elbow_flexion", 2.0)):
        dof[humanoid.dof_index(name)] = value
    g = forward_kinematics(humanoid, dof, humanoid.rest_gm)
    query = SelfCollision(humanoid)
    hits = query.penetrating(g)
    assert hits, "no penetration found"
    trunk = {"thorax", "abdomen", "pelvis"}
    assert any({a, b} & trunk and {a, b} & {"l_hand", "l_forearm"} for a, b, _ in hits)
    assert all(d > 0 for _, _, d in hits)
    # the same pose through a query restricted to hand/trunk pairs
    hands = SelfCollision(humanoid, only=(["l_hand", "r_hand"], sorted(trunk)))
    assert set(hands.pair_names) <= {(a, b) for a in sorted(trunk) for b in ("l_hand", "r_hand")}
    assert len(hands.pair_names) == 6


def test_ignored_pairs_and_links(humanoid):
    query = SelfCollision(humanoid, ignored=[("l_hand", "thorax")])
    assert ("thorax", "l_hand") not in query.pair_names
    wider = SelfCollision(humanoid, ignore_links=2)
    assert ("l_thigh", "r_thigh") not in wider.pair_names
    assert len(wider.pairs) < len(SelfCollision(humanoid).pairs)
    with pytest.raises(CollisionError, match="no geometry 'l_wing'"):
        SelfCollision(humanoid, ignored=[("l_wing", "thorax")])
    with pytest.raises(CollisionError, match="shape"):
        SelfCollision(humanoid, shapes=["blob"])
    only_capsules = SelfCollision(humanoid, shapes=["capsule"])
    assert set(only_capsules.capsules.shapes) == {"capsule"}


def test_geometry_links_count_parent_steps(humanoid):
    query = SelfCollision(humanoid, ignore_links=0)
    names = list(query.capsules.names)
    links = geometry_links(humanoid, query.capsules.nodes)

    def n(a, b):
        return links[names.index(a), names.index(b)]

    assert n("l_upper_arm", "l_forearm") == 1
    assert n("l_upper_arm", "l_hand") == 2
    assert n("l_thigh", "r_thigh") == 2
    assert n("pelvis", "abdomen") == 2  # both hang from the virtual root
    assert n("l_hand", "thorax") == 4
