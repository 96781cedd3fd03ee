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
