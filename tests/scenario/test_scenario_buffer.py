"""A buffer between two keyframe actions, asked for in a scenario (paper 4.5)."""

from __future__ import annotations

import pytest
from support.buffer_clips import hand_trunk, write_clips

from mocapd.animation.kinematics import forward_kinematics
from mocapd.scenario.animate import render
from mocapd.scenario.script import ScenarioError, load_scenario

SCENARIO = """\
version = 1
duration = 4.0
rate = 60

[[agents]]
name = "h"

[[agents.actions]]
name = "attentive"
kind = "keyframe"
clip = "{a}"
location = "off"

[[agents.actions]]
name = "whats_the_time"
kind = "keyframe"
clip = "{b}"
location = "off"

[[timeline]]
time = 0.0
action = "attentive"
command = "start"
duration = 0.0

[[timeline]]
time = 1.5
action = "whats_the_time"
command = "start"
duration = 0.5
after = "attentive"
buffer = "{strategy}"
"""


def _depth(tmp_path, humanoid, strategy: str) -> float:
    a, b = write_clips(humanoid, tmp_path)
    path = tmp_path / f"{strategy}.toml"
    path.write_text(SCENARIO.format(a=a, b=b, strategy=strategy))
    rendering = render(load_scenario(path))
    g = forward_kinematics(rendering.skeleton, rendering.dof, rendering.gm)
    return float(hand_trunk(rendering.skeleton).depths(g).max())


def test_the_scenario_buffer_clears_the_collision_of_the_direct_transition(tmp_path,
                                                                          humanoid):
    direct = _depth(tmp_path, humanoid, "off")
    buffered = _depth(tmp_path, humanoid, "auto")
    assert direct > 0.01       # a hand through the trunk, centimetres deep
    assert buffered <= 0.0     # clear with the buffer


def test_a_buffer_needs_the_action_it_follows(tmp_path, humanoid):
    a, b = write_clips(humanoid, tmp_path)
    text = SCENARIO.format(a=a, b=b, strategy="auto").replace('after = "attentive"\n', "")
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError, match="buffer: a buffer goes between two actions"):
        load_scenario(path)
