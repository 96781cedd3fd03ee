"""Section 4 in scenario files: floor contact, location modes, roots, attach and detach."""

from __future__ import annotations

import numpy as np
import pytest

from mocapd.animation.attachment import Attached
from mocapd.animation.floor_contact import FloorContact
from mocapd.scenario.script import ScenarioError, load_scenario, play

SCENARIO = """\
version = 1
duration = 2.0
rate = 60

[[agents]]
name = "alice"
[agents.floor]
mode = "touch"

[[agents.actions]]
name = "reach"
kind = "oscillate"
dofs = ["r_shoulder_flexion", "r_elbow_flexion", "l_knee_flexion"]
amplitude = 0.5
offset = 0.8
frequency = 1.0

[[agents.actions]]
name = "turn"
kind = "spin"
speed = 0.5

[[agents]]
name = "box"
skeleton = "box"

[[timeline]]
time = 0.0
agent = "alice"
action = "reach"
command = "start"
duration = 0.0
root = "l_foot"

[[timeline]]
time = 0.0
agent = "alice"
action = "turn"
command = "start"
location = "dynamic"

[[timeline]]
time = 0.5
agent = "box"
command = "attach"
to = "alice"
node = "r_hand"

[[timeline]]
time = 1.5
agent = "box"
command = "detach"
"""


def _load(tmp_path, text: str):
    path = tmp_path / "s4.toml"
    path.write_text(text)
    return load_scenario(path)


def test_a_scenario_attaches_detaches_and_keeps_the_feet_on_the_floor(tmp_path):
    scenario = _load(tmp_path, SCENARIO)
    hand = scenario.agent("alice").skeleton.resolve_node("r_hand")
    relative = None
    for _, t, agents in play(scenario, rate=60):
        alice, box = agents["alice"], agents["box"]
        floor = next(c for c in alice.corrections if isinstance(c, FloorContact))
        assert abs(float(np.min(floor.last_heights))) < 1e-6
        if 0.5 <= t < 1.5 - 1e-9:
            carried = alice.kinematics.global_[hand]
            if relative is None:
                relative = np.linalg.inv(carried) @ box.posture.gm
            np.testing.assert_allclose(box.posture.gm, carried @ relative, atol=1e-12)
        if t > 1.5:
            hook = next(c for c in box.corrections if isinstance(c, Attached))
            assert not hook.attached
    assert relative is not None
    assert alice.actions["turn"].location.mode == "dynamic"
    assert alice.actions["reach"].flow_root == "l_foot"


@pytest.mark.parametrize(("change", "key", "message"), [
    ('to = "alice"', "to", "no agent 'carol'"),
    ('node = "r_hand"', "node", "no joint, segment or node 'r_claw'"),
    ('mode = "touch"', "mode", "one of"),
    ('root = "l_foot"', "root", "no joint, segment or node 'l_hoof'"),
])
def test_bad_section_4_keys_are_located(tmp_path, change, key, message):
    bad = {"to": 'to = "carol"', "node": 'node = "r_claw"', "mode": 'mode = "hover"',
           "root": 'root = "l_hoof"'}[key]
    with pytest.raises(ScenarioError) as err:
        _load(tmp_path, SCENARIO.replace(change, bad))
    texts = [str(e) for e in err.value.errors]
    assert any(f".{key}: " in text and message in text for text in texts), texts
