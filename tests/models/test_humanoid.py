import json

import numpy as np
import pytest
from support import REPO

from mocapd.animation.kinematics import forward_kinematics
from mocapd.animation.skeleton import NodeType
from mocapd.models.humanoid import HUMANOID_PARTS, build_humanoid, foot_contact_points

REQUIRED_SEGMENTS = [
    "pelvis", "abdomen", "thorax", "neck", "head",
    *[f"{s}_{seg}" for s in "lr" for seg in (
        "clavicle", "upper_arm", "forearm", "hand", "thigh", "shank", "foot", "toes")],
]


@pytest.fixture(scope="module")
def human():
    return build_humanoid(1.75)


def _pos(skel, g, node_name):
    return g[skel.node_index(node_name), :3, 3]


def _fk(skel, **dof_degrees):
    dof = skel.rest_dof.copy()
    for name, value in dof_degrees.items():
        dof[skel.dof_index(name)] = np.radians(value)
    return forward_kinematics(skel, dof, skel.rest_gm)


def test_table1_counts_exactly(human):
    assert human.n_dof == 128
    counts = {part: int(idx.size) for part, idx in human.body_parts.items()}
    assert counts == HUMANOID_PARTS
    assert len(counts) == 19
    main = sum(n for p, n in counts.items() if p not in ("L_HAND", "R_HAND"))
    assert main == 68 and counts["L_HAND"] == counts["R_HAND"] == 30


def test_every_dof_in_exactly_one_part(human):
    owners = np.zeros(human.n_dof, dtype=int)
    for idx in human.body_parts.values():
        owners[idx] += 1
    assert np.all(owners == 1)
    for part, idx in human.body_parts.items():
        assert np.all(np.array(human.body_part_names)[human.part_of_dof[idx]] == part)
    for joint in human.joints:
        assert np.all(human.part_of_dof[joint.dofs] == human.body_part_names.index(joint.body_part))


def test_parents_first_and_single_gm_root(human):
    assert human.parents[0] == -1
    assert np.all(human.parents[1:] < np.arange(1, human.n_nodes))
    assert np.all(human.parents[1:] >= 0)
    assert human.gm_node == 0 and human.node_types[0] == NodeType.JOINT_6DOF
    assert np.count_nonzero(human.node_types == NodeType.JOINT_6DOF) == 1


def test_bvh_friendly_structure(human):
    """Axes are signed coordinate axes, joint nodes co-located, offsets pure translations."""
    assert np.all(np.sort(np.abs(human.dof_axes), axis=1) == [0.0, 0.0, 1.0])
    np.testing.assert_array_equal(human.local_offsets[:, :3, :3],
                                  np.broadcast_to(np.eye(3), (human.n_nodes, 3, 3)))
    for joint in human.joints:
        nodes = human.dof_node[joint.dofs]
        assert nodes[-1] == joint.node
        assert np.all(human.parents[nodes[1:]] == nodes[:-1])
        np.testing.assert_array_equal(human.local_offsets[nodes[1:]],
                                      np.broadcast_to(np.eye(4), (len(nodes) - 1, 4, 4)))
        axes = human.dof_axes[joint.dofs]
        np.testing.assert_allclose(axes @ axes.T, np.eye(len(nodes)))


def test_segments_name_joint_frames(human):
    joint_nodes = {j.node for j in human.joints}
    for seg in REQUIRED_SEGMENTS:
        assert human.segments[seg] in joint_nodes, seg


def test_rest_posture_standing_facing_plus_z(human):
    rest = human.rest_posture()
    np.testing.assert_array_equal(rest.dof, 0.0)
    g = forward_kinematics(human, rest.dof, rest.gm)
    assert _pos(human, g, "head_top")[1] == pytest.approx(1.75)
    for side, sign in (("l", 1.0), ("r", -1.0)):
        shoulder = _pos(human, g, f"{side}_shoulder_flexion")
        wrist = _pos(human, g, f"{side}_wrist_flexion")
        assert sign * shoulder[0] > 0.15  # left side at +X
        # arms hang straight down the sides
        np.testing.assert_allclose(wrist[[0, 2]], shoulder[[0, 2]], atol=1e-12)
        assert shoulder[1] - wrist[1] == pytest.approx((0.186 + 0.146) * 1.75)
        toe, heel = _pos(human, g, f"{side}_toes_tip"), _pos(human, g, f"{side}_ankle_dorsiflexion")
        assert toe[2] > heel[2] + 0.1  # feet point +Z
    for name, contact in foot_contact_points(human).items():
        for key, point in contact.items():
            if key != "node":
                world = g[contact["node"]] @ np.append(point, 1.0)
                assert world[1] == pytest.approx(0.0, abs=1e-12), (name, key)


def test_positive_values_do_what_the_names_say(human):
    g = _fk(human, l_shoulder_flexion=90)
    s, w = _pos(human, g, "l_shoulder_flexion"), _pos(human, g, "l_wrist_flexion")
    np.testing.assert_allclose(w - s, [0, 0, (0.186 + 0.146) * 1.75], atol=1e-12)
    g = _fk(human, r_shoulder_abduction=90)
    s, w = _pos(human, g, "r_shoulder_flexion"), _pos(human, g, "r_wrist_flexion")
    np.testing.assert_allclose(w - s, [-(0.186 + 0.146) * 1.75, 0, 0], atol=1e-12)
    g = _fk(human, l_knee_flexion=90)
    k, a = _pos(human, g, "l_knee_flexion"), _pos(human, g, "l_ankle_dorsiflexion")
    assert a[2] < k[2] - 0.3 and a[1] == pytest.approx(k[1])
    g = _fk(human, lumbar_lower_flexion=30)
    assert _pos(human, g, "head_top")[2] > 0.3
    g = _fk(human, lumbar_lower_lateral_bend=20)
    assert _pos(human, g, "head_top")[0] > 0.2  # bends to the left (+X)
    g = _fk(human, head_rotation=90)
    nose = g[human.segments["head"]] @ np.array([0, 0, 1.0, 0])
    np.testing.assert_allclose(nose[:3], [1, 0, 0], atol=1e-12)  # turns left
    g = _fk(human, l_elbow_flexion=90, l_elbow_pronation=90)
    palm = g[human.segments["l_hand"]] @ np.array([-1.0, 0, 0, 0])  # palm normal at rest
    np.testing.assert_allclose(palm[:3], [0, -1, 0], atol=1e-12)  # pronated: palm down


def test_right_side_mirrors_left(human):
    rng = np.random.default_rng(3)
    left = [i for i, n in enumerate(human.dof_names) if n.startswith("l_")]
    right = [human.dof_index("r_" + human.dof_names[i][2:]) for i in left]
    np.testing.assert_allclose(human.dof_limits[left], human.dof_limits[right])
    dof = np.zeros(human.n_dof)
    values = rng.uniform(-1, 1, len(left))
    dof[left] = values
    dof[right] = values
    g = forward_kinematics(human, dof, np.eye(4))
    lnodes = [i for i, n in enumerate(human.node_names) if n.startswith("l_")]
    rnodes = [human.node_index("r_" + human.node_names[i][2:]) for i in lnodes]
    mirrored = g[lnodes, :3, 3] * [-1, 1, 1]
    np.testing.assert_allclose(g[rnodes, :3, 3], mirrored, atol=1e-12)


def test_height_scales_lengths_and_is_checked():
    small, big = build_humanoid(1.5), build_humanoid(1.8)
    np.testing.assert_allclose(small.local_offsets[:, :3, 3] * 1.2, big.local_offsets[:, :3, 3])
    np.testing.assert_allclose(small.rest_gm[1, 3] * 1.2, big.rest_gm[1, 3])
    for bad in (0.0, -1.0, float("nan"), 10.0):
        with pytest.raises(ValueError, match="height"):
            build_humanoid(bad)


def test_limits_contain_rest_and_are_anatomical(human):
    lo, hi = np.degrees(human.dof_limits).T
    assert np.all(lo <= 0) and np.all(hi >= 0) and np.all(hi > lo)
    knee = human.dof_index("l_knee_flexion")
    assert hi[knee] >= 130 and lo[knee] == 0
    assert hi[human.dof_index("r_elbow_flexion")] >= 140


def test_description_is_json_and_complete(human):
    desc = json.loads(json.dumps(human.to_description()))
    assert len(desc["nodes"]) == human.n_nodes and len(desc["dofs"]) == 128
    assert {p["name"]: p["dof_count"] for p in desc["body_parts"]} == HUMANOID_PARTS
    assert desc["dofs"][human.dof_index("l_shoulder_flexion")]["axis"] == [-1.0, 0.0, 0.0]
    assert set(REQUIRED_SEGMENTS) <= set(desc["segments"])
    assert {g["shape"] for g in desc["geometries"]} >= {"capsule", "box", "sphere"}


def test_geometry_on_segments(human):
    names = {g.name for g in human.geometries}
    for seg in ("head", "thorax", "pelvis", "l_upper_arm", "r_forearm", "l_thigh", "r_shank",
                "l_foot", "r_hand"):
        assert seg in names
    upper = next(g for g in human.geometries if g.name == "l_upper_arm")
    assert upper.node == human.segments["l_upper_arm"]
    # the capsule's centre is half way down the upper arm
    np.testing.assert_allclose(upper.offset[:3, 3], [0, -0.186 * 1.75 / 2, 0], atol=1e-12)


def test_docs_table_matches_the_model(human):
    text = (REPO / "docs" / "skeleton.md").read_text()
    for d, name in enumerate(human.dof_names):
        if name.startswith("r_"):
            continue  # documented as the mirror of the left side
        k = int(np.argmax(np.abs(human.dof_axes[d])))
        axis = ("+" if human.dof_axes[d, k] > 0 else "-") + "xyz"[k]
        lo, hi = np.degrees(human.dof_limits[d])
        assert f"| `{name}` | {axis} | {lo:g} | {hi:g} |" in text, name
