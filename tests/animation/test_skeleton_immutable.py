"""An action is given the skeleton to read: its arrays cannot be made writable again."""

import numpy as np
import pytest

from mocapd.models.humanoid import build_humanoid


@pytest.mark.parametrize("attr", ["rest_dof", "local_offsets", "dof_limits", "dof_axes",
                                  "parents", "rest_gm", "part_of_dof"])
def test_skeleton_arrays_are_immutable(attr):
    skeleton = build_humanoid()
    array = getattr(skeleton, attr)
    with pytest.raises(ValueError):
        array.flat[0] = 1
    with pytest.raises(ValueError):
        array.setflags(write=True)
    part = next(iter(skeleton.body_parts.values()))
    with pytest.raises(ValueError):
        part.setflags(write=True)
    assert np.array_equal(getattr(build_humanoid(), attr), array)


def _mutations(skeleton):
    """Every way an action given the skeleton might try to change it."""
    joint = skeleton.joints[0]
    geometry = skeleton.geometries[0]
    part = next(iter(skeleton.body_parts))
    segment = next(iter(skeleton.segments))
    return {
        "rebind an attribute": lambda: setattr(skeleton, "rest_dof", skeleton.rest_dof.copy()),
        "rebind the version": lambda: setattr(skeleton, "version", 99),
        "add an attribute": lambda: setattr(skeleton, "cache", {}),
        "delete an attribute": lambda: delattr(skeleton, "parents"),
        "append a node name": lambda: skeleton.node_names.append("extra"),
        "rename a DOF": lambda: skeleton.dof_names.__setitem__(0, "x"),
        "drop a joint": lambda: skeleton.joints.pop(),
        "edit a joint's DOF": lambda: joint.dofs.__setitem__(0, 5),
        "rebind a joint field": lambda: setattr(joint, "node", 0),
        "resize a geometry": lambda: geometry.size.__setitem__(0, 9.0),
        "move a geometry": lambda: geometry.offset.__setitem__((0, 3), 1.0),
        "add a geometry": lambda: skeleton.geometries.append(geometry),
        "move a segment": lambda: skeleton.segments.__setitem__(segment, 0),
        "add a body part": lambda: skeleton.body_parts.__setitem__("TAIL", np.arange(2)),
        "edit a body part": lambda: skeleton.body_parts[part].__setitem__(0, 0),
        "rename a body part": lambda: skeleton.body_part_names.__setitem__(0, "X"),
        "edit the extras": lambda: skeleton.extras.__setitem__("height", 3.0),
        "edit a foot contact": lambda: skeleton.extras["foot_contacts"]["l_foot"].__setitem__(
            "heel", (0, 0, 0)),
        "edit a name lookup": lambda: skeleton._dof_index.__setitem__("x", 0),
    }


@pytest.mark.parametrize("mutation", sorted(_mutations(build_humanoid())))
def test_no_mutation_of_the_skeleton_succeeds(mutation):
    skeleton = build_humanoid()
    before = skeleton.to_description()
    with pytest.raises((AttributeError, TypeError, ValueError)):
        _mutations(skeleton)[mutation]()
    assert skeleton.to_description() == before


def test_the_forward_kinematics_plan_is_cached_off_the_skeleton():
    from mocapd.animation.kinematics import fk_plan

    skeleton = build_humanoid()
    assert fk_plan(skeleton) is fk_plan(skeleton)
    assert "_fk_plan" not in vars(skeleton)
