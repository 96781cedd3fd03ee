"""Section 4 through the daemon: floor contact from the config, attach and detach ops."""

from __future__ import annotations

import numpy as np
import pytest
from support import wait_until

from mocapd.animation.attachment import Attached
from mocapd.animation.floor_contact import FloorContact
from mocapd.daemon.config import parse_config
from mocapd.daemon.service import Service
from mocapd.protocol import ControlClient, ControlError, Subscriber
from mocapd.tomlsource import TomlError

CONFIG = """
[daemon]
control = "tcp://127.0.0.1:*"
publish = "tcp://127.0.0.1:*"
rate = 60.0

[[agents]]
name = "alice"
[agents.floor]
mode = "touch"
[[agents.actions]]
kind = "oscillate"
name = "reach"
start = true
duration = 0.0
[agents.actions.params]
dofs = ["r_shoulder_flexion", "r_elbow_flexion", "l_knee_flexion"]
amplitude = 0.5
offset = 0.8
frequency = 1.0

[[agents]]
name = "box"
[agents.skeleton]
type = "object"
object = "box"
"""


@pytest.fixture
def service():
    with Service(parse_config(CONFIG)) as svc:
        yield svc


def test_a_box_carried_by_a_hand_follows_it_and_stays_when_let_go(service):
    ep = service.endpoints
    with ControlClient(ep["control"]) as ctl, Subscriber(ep["publish"], agents=["box"]) as sub:
        with pytest.raises(ControlError, match="no joint, segment or node 'claw'"):
            ctl.attach("box", to="alice", node="claw")
        reply = ctl.attach("box", to="alice", node="r_hand")
        assert reply["chain"] == ["box", "alice"]
        with pytest.raises(ControlError, match="cycle: alice -> box -> alice"):
            ctl.attach("alice", to="box", node="global_motion")
        positions: list[np.ndarray] = []

        def box_moved_far() -> bool:
            msg = sub.recv(timeout=0.2)
            if msg is not None and msg.kind == "posture":
                positions.append(np.array(msg.gm[:3, 3]))
            if len(positions) <= 60:  # a whole cycle of the 1 Hz reach at 60 Hz
                return False
            away = np.linalg.norm(np.array(positions) - box.skeleton.rest_gm[:3, 3], axis=1)
            # at the far end of the reach, where the hand is slow: let go there, so that
            # however late the detach comes the box is left well away from its rest
            return away.max() > 0.1 and away[-1] > 0.8 * away.max()

        box = service.agent("box")
        assert wait_until(box_moved_far, timeout=60), "the carried box did not move with the hand"
        ctl.detach("box")
        with pytest.raises(ControlError, match="not attached"):
            ctl.detach("box")
    service.stop()
    box, alice = service.agent("box"), service.agent("alice")
    hook = next(c for c in box.corrections if isinstance(c, Attached))
    assert not hook.attached
    # let go: the box keeps the last placement the hand gave it (it has no action of its
    # own), not its rest placement
    assert np.linalg.norm(box.posture.gm[:3, 3] - box.skeleton.rest_gm[:3, 3]) > 0.05
    floor = next(c for c in alice.corrections if isinstance(c, FloorContact))
    assert abs(float(np.min(floor.last_heights))) < 1e-4  # the feet on the floor


def test_a_floor_for_an_object_without_feet_is_a_located_error():
    text = CONFIG.replace('object = "box"', 'object = "box"\n[agents.floor]\nmode = "touch"')
    with pytest.raises(TomlError, match=r"agents\[1\]\.floor.*foot"):
        parse_config(text)


CARRIED = CONFIG + """[agents.carried_by]
agent = "alice"
node = "r_hand"
offset = [0.0, -0.1, 0.0]
"""


def test_a_configured_carrier_holds_the_box_from_the_start_and_floor_is_a_control_op():
    with Service(parse_config(CARRIED)) as service, \
            ControlClient(service.endpoints["control"]) as ctl:
        with pytest.raises(ControlError, match="already carried by 'alice'"):
            ctl.attach("box", to="alice", node="r_hand")
        reply = ctl.set_floor("alice", "no_penetration", point=[0.0, -0.5, 0.0])
        assert reply["mode"] == "no_penetration" and reply["point"] == [0.0, -0.5, 0.0]
        with pytest.raises(ControlError, match="foot"):
            ctl.set_floor("box", "touch")
        assert ctl.set_floor("alice", "off") == {"agent": "alice", "mode": "off"}
    box, alice = service.agent("box"), service.agent("alice")
    hand = alice.skeleton.resolve_node("r_hand")
    expected = alice.kinematics.global_[hand].copy()
    expected[:3, 3] += expected[:3, :3] @ np.array([0.0, -0.1, 0.0])
    np.testing.assert_allclose(box.posture.gm, expected, atol=1e-9)
    assert not any(isinstance(c, FloorContact) for c in alice.corrections)


def test_a_carrier_cycle_in_the_config_is_a_located_error():
    # the box carried by alice's hand, and alice by the box
    text = CARRIED.replace("[agents.floor]", '[agents.carried_by]\nagent = "box"\n'
                           'node = "global_motion"\n[agents.floor]', 1)
    with pytest.raises(TomlError, match=r"agents\[1\]\.carried_by.*cycle"):
        parse_config(text)
    with pytest.raises(TomlError, match=r"carried_by\.node.*no joint, segment or node"):
        parse_config(CARRIED.replace('node = "r_hand"', 'node = "r_claw"'))
