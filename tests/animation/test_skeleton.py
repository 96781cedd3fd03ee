import numpy as np
import pytest

from mocapd.animation.skeleton import NodeType, Posture, SkeletonBuilder, SkeletonError
from mocapd.models.humanoid import build_humanoid


def _arm():
    b = SkeletonBuilder("arm")
    root = b.add_gm()
    b.add_joint("shoulder", root, [0, 1, 0], [
        ("shoulder_flexion", "-x", (-60, 180)), ("shoulder_abduction", "+z", (-45, 180))],
        "UPPER", degrees=True)
    b.add_joint("elbow", b.joint_node("shoulder"), [0, -0.3, 0],
                [("elbow_flexion", "-x", (0, 150), 10)], "LOWER", degrees=True)
    b.add_neutral("hand", b.joint_node("elbow"), [0, -0.25, 0])
    b.add_segment("forearm", b.joint_node("elbow"))
    b.add_geometry("forearm", "capsule", b.joint_node("elbow"), [0.03, 0.2], [0, -0.125, 0])
    return b


def test_builder_makes_consistent_arrays():
    s = _arm().build()
    assert s.n_nodes == 5 and s.n_dof == 3
    assert list(s.node_types) == [NodeType.JOINT_6DOF, NodeType.JOINT_1DOF, NodeType.JOINT_1DOF,
                                  NodeType.JOINT_1DOF, NodeType.NEUTRAL]
    assert list(s.parents) == [-1, 0, 1, 2, 3]
    assert list(s.node_dof) == [-1, 0, 1, 2, -1]
    assert list(s.dof_node) == [1, 2, 3]
    np.testing.assert_allclose(s.dof_axes[0], [-1, 0, 0])
    np.testing.assert_allclose(np.degrees(s.dof_limits[2]), [0, 150])
    assert s.rest_dof[2] == pytest.approx(np.radians(10))
    j = s.joint("shoulder")
    assert list(j.dofs) == [0, 1] and j.node == 2 and j.body_part == "UPPER"
    assert s.segments == {"forearm": 3}
    assert s.body_part_names == ("UPPER", "LOWER") and list(s.part_of_dof) == [0, 0, 1]
    np.testing.assert_array_equal(s.body_part_mask(["LOWER"]), [False, False, True])


def test_lookups_name_what_is_missing():
    s = _arm().build()
    assert s.node_index("hand") == 4 and s.dof_index("elbow_flexion") == 2
    with pytest.raises(KeyError, match="wrist"):
        s.node_index("wrist")
    with pytest.raises(KeyError, match="knee"):
        s.joint("knee")
    with pytest.raises(ValueError, match="TAIL"):
        s.body_part_mask(["UPPER", "TAIL"])


def test_skeleton_arrays_are_read_only():
    s = _arm().build()
    with pytest.raises(ValueError):
        s.dof_limits[0, 0] = 0.0
    with pytest.raises(ValueError):
        s.local_offsets[1, 0, 3] = 1.0


@pytest.mark.parametrize("mutate, message", [
    (lambda b: b.add_neutral("hand", "global_motion"), "duplicate node"),
    (lambda b: b.add_neutral("x", "nowhere"), "unknown parent"),
    (lambda b: b.add_joint("k", 0, None, [("k1", "w", (0, 1))], "P"), "axis"),
    (lambda b: b.add_joint("k", 0, None, [("k1", "x", (1, 0))], "P"), "limits"),
    (lambda b: b.add_joint("k", 0, None, [("k1", "x", (0, 1), 2)], "P"), "rest value"),
    (lambda b: b.add_joint("k", 0, None, [("elbow_flexion", "x", (0, 1))], "P"), "duplicate DOF"),
    (lambda b: b.add_gm("second"), "one Global Motion"),
    (lambda b: b.add_geometry("g", "cone", 0, [1.0]), "shape"),
    (lambda b: b.add_geometry("g", "box", 0, [1.0, 2.0]), "3 positive"),
])
def test_bad_descriptions_are_refused(mutate, message):
    b = _arm()
    with pytest.raises(SkeletonError, match=message):
        mutate(b)
        b.build()


def test_posture_copy_is_independent():
    s = build_humanoid()
    p = s.rest_posture()
    assert p.dof.shape == (128,) and p.gm.shape == (4, 4)
    q = p.copy()
    q.dof[0] = 1.0
    q.gm[0, 3] = 5.0
    assert p.dof[0] == 0.0 and p.gm[0, 3] == 0.0
    assert isinstance(q, Posture)
    # the rest posture is a fresh copy each time, not the skeleton's own arrays
    p.dof[1] = 2.0
    assert s.rest_posture().dof[1] == 0.0


def test_description_round_trips_structure():
    s = _arm().build()
    d = s.to_description()
    assert tuple(n["name"] for n in d["nodes"]) == s.node_names
    assert [n["parent"] for n in d["nodes"]] == [-1, 0, 1, 2, 3]
    assert d["nodes"][0]["type"] == "joint_6dof" and d["nodes"][4]["type"] == "neutral"
    assert d["joints"][1] == {"name": "elbow", "dofs": [2], "node": 3, "body_part": "LOWER"}
    assert d["body_parts"][0] == {"name": "UPPER", "dof_count": 2, "dofs": [0, 1]}
    assert d["geometries"][0]["size"] == [0.03, 0.2]


def test_cli_prints_tables_and_json(capsys):
    import json

    from mocapd.cli.main import main

    assert main(["skeleton"]) == 0
    out = capsys.readouterr().out
    assert "humanoid v1: 142 nodes, 128 DOF, 19 body parts" in out
    assert "L_HAND      30" in out and "l_elbow_flexion" in out
    assert main(["skeleton", "--json", "--height", "1.6"]) == 0
    desc = json.loads(capsys.readouterr().out)
    assert len(desc["dofs"]) == 128 and desc["extras"]["height"] == 1.6
    assert main(["skeleton", "--object", "box"]) == 0
    assert "lid_opening" in capsys.readouterr().out
    assert main(["skeleton", "--object", "piano"]) == 2
    assert "no object 'piano'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:  # refused by the parser's number type
        main(["skeleton", "--height", "0"])
    assert exit_.value.code == 2
