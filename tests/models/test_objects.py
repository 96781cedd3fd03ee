import numpy as np
import pytest

from mocapd.animation.kinematics import forward_kinematics
from mocapd.animation.skeleton import NodeType
from mocapd.models.objects import ObjectError, list_objects, load_object

GOOD = """
name = "door"
version = 2
rest_position = [1.0, 0.0, 0.0]

[[nodes]]
name = "hinge"
type = "joint"
offset = [0.0, 1.0, 0.0]
rotation_deg = [0, 90, 0]
body_part = "LEAF"
dofs = [{ name = "door_opening", axis = "+y", limits_deg = [0, 100], rest_deg = 10 }]

[[nodes]]
name = "knob"
type = "neutral"
parent = "hinge"
offset = [0.0, 0.0, 0.8]

[[geometries]]
name = "leaf"
shape = "box"
node = "hinge"
size = [0.04, 2.0, 0.9]
offset = [0.0, 0.0, 0.45]

[segments]
leaf = "hinge"
"""


def test_shipped_objects_load_with_the_same_node_types():
    assert {"box", "balloon", "horizontal_bar"} <= set(list_objects())
    box = load_object("box")
    assert box.n_dof == 1 and box.body_part_names == ("LID",)
    assert box.node_types[box.gm_node] == NodeType.JOINT_6DOF
    balloon = load_object("balloon")
    assert balloon.n_dof == 5 and set(balloon.segments) == {"grip", "string", "balloon"}
    bar = load_object("horizontal_bar")
    assert bar.n_dof == 0
    g = forward_kinematics(bar, np.zeros(0), bar.rest_gm)
    assert g[bar.node_index("bar"), 1, 3] == pytest.approx(2.5)


def test_box_lid_opens_upwards():
    box = load_object("box")
    dof = np.radians([90.0])
    g = forward_kinematics(box, dof, np.eye(4))
    lid = next(geo for geo in box.geometries if geo.name == "lid")
    centre = g[lid.node] @ lid.offset[:, 3]
    assert centre[1] > 0.3 + 0.1  # the lid's centre rose above the box
    assert centre[2] == pytest.approx(-0.15, abs=0.01)


def test_description_from_a_file(tmp_path):
    path = tmp_path / "door.toml"
    path.write_text(GOOD)
    door = load_object(path)
    assert door.name == "door" and door.version == 2
    assert door.rest_dof[0] == pytest.approx(np.radians(10))
    np.testing.assert_allclose(door.rest_gm[:3, 3], [1, 0, 0])
    g = forward_kinematics(door, np.zeros(1), np.eye(4))
    # the hinge frame is turned 90 degrees about Y: the knob's +z offset points along +x
    np.testing.assert_allclose(g[door.node_index("knob"), :3, 3], [0.8, 1.0, 0.0], atol=1e-12)
    assert door.segments["leaf"] == door.joint("hinge").node


@pytest.mark.parametrize("old, new, key", [
    ('name = "door"\n', "", "name: missing"),
    ('type = "joint"', 'type = "hinge"', "nodes[0].type"),
    ('axis = "+y"', 'axis = "+w"', "nodes[0].dofs[0].axis"),
    ('axis = "+y"', "axis = [0, 0, 0]", "nodes[0].dofs[0].axis"),
    ("limits_deg = [0, 100]", "limits_deg = [100, 0]", "nodes[0].dofs[0].limits_deg"),
    ("limits_deg = [0, 100]", "limits_deg = [0]", "nodes[0].dofs[0].limits_deg"),
    ("rest_deg = 10", "rest_deg = 200", "nodes[0].dofs[0].rest_deg"),
    ('parent = "hinge"', 'parent = "frame"', "nodes[1].parent"),
    ("offset = [0.0, 0.0, 0.8]", 'offset = "far"', "nodes[1].offset"),
    ('shape = "box"', 'shape = "cone"', "geometries[0]"),
    ("size = [0.04, 2.0, 0.9]", "size = [0.04, -2.0, 0.9]", "geometries[0]"),
    ('leaf = "hinge"', 'leaf = "nowhere"', "segments.leaf"),
    ('body_part = "LEAF"', 'body_part = "LEAF"\ncolour = "red"', "nodes[0].colour"),
    ("version = 2", "version = -1", "version"),
    ('name = "knob"', 'name = "hinge"', "nodes[1].name"),
    ('name = "knob"', 'name = "door_opening"', "nodes[1].name"),
])
def test_bad_descriptions_name_file_and_key(tmp_path, old, new, key):
    assert old in GOOD
    path = tmp_path / "bad_door.toml"
    path.write_text(GOOD.replace(old, new, 1))
    with pytest.raises(ObjectError) as info:
        load_object(path)
    assert str(info.value).startswith(f"{path}: {key}"), str(info.value)


def test_broken_toml_and_unknown_names(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("name = \n")
    with pytest.raises(ObjectError, match=r"broken\.toml: invalid TOML"):
        load_object(path)
    with pytest.raises(ObjectError, match="shipped: balloon, box"):
        load_object("piano")
