"""An out-of-tree action that reads device frames, installed by pip, driven by the daemon.

The plugin (``tests/data/plugin_pkg``, kind ``sensor-elbow``) is a frame consumer: it
names its device in the ``devices`` parameter and bends the right elbow by the rotation
angle of one sensor. A daemon configured with a simulated Flock feeds it, with no edit
of mocapd: the posture it publishes carries that angle.
"""

from __future__ import annotations

import numpy as np
import pytest
from support import wait_until
from support.plugin_install import installed_plugins

from mocapd.daemon.config import parse_config
from mocapd.daemon.service import Service
from mocapd.protocol import ControlClient, ControlError, Subscriber
from mocapd.rotations import rotvec_to_quat
from mocapd.simulators.flock import FlockSimulator
from mocapd.simulators.source import TrackSource
from mocapd.tomlsource import TomlError

ANGLE = 0.9  # rad, the turn of bird 1 about its y axis


@pytest.fixture
def consumer_plugin(tmp_path):
    with installed_plugins(tmp_path) as target:
        yield target


def _config(port: str, extra: str = "") -> str:
    return f"""
[daemon]
control = "tcp://127.0.0.1:*"
publish = "tcp://127.0.0.1:*"
rate = 50.0

[[devices]]
name = "flock"
model = "flock"
[devices.link]
port = "{port}"
[devices.settings]
birds = 2
point_wait_s = 0.05
autoconfig_wait_s = 0.15
status_wait_s = 0.05
command_wait_s = 0.0

[[agents]]
name = "alice"
[[agents.actions]]
kind = "sensor-elbow"
name = "elbow"
start = true
duration = 0.0
{extra}
"""


def _turned_birds() -> TrackSource:
    """Bird 1 turned by ANGLE, bird 2 not: a still pose."""
    orientation = np.array([rotvec_to_quat(np.array([0.0, ANGLE, 0.0])), [1.0, 0, 0, 0]])
    position = np.array([[0.3, 0.0, 0.0], [0.0, 0.3, 0.0]])
    return TrackSource(np.array([0.0]), position[None], orientation[None], loop=False)


def test_a_pip_installed_frame_consumer_is_fed_by_its_configured_device(consumer_plugin,
                                                                        humanoid):
    elbow = humanoid.dof_index("r_elbow_flexion")
    sim = FlockSimulator(birds=2, autoconfig_s=0.05, source=_turned_birds()).start()
    try:
        config = parse_config(_config(sim.path))
        assert config.agents[0].actions[0].devices == ["flock"]  # the only device, by default
        with Service(config) as service:
            with Subscriber(service.endpoints["publish"], agents=["alice"]) as sub:
                seen: list[float] = []

                def elbow_bent() -> bool:
                    got = sub.recv(timeout=0.2)
                    if got is not None and got.kind == "posture":
                        seen.append(float(got.dof[elbow]))
                    return bool(seen) and abs(seen[-1] - ANGLE) < 0.01

                assert wait_until(elbow_bent, timeout=30), f"elbow values seen: {seen[-5:]}"
            # The control server knows it reads frames without knowing its kind.
            with ControlClient(service.endpoints["control"]) as ctl:
                with pytest.raises(ControlError, match="read device frames"):
                    ctl.start_action("alice", "second", kind="sensor-elbow")
                with pytest.raises(ControlError, match="no action that takes a calibration"):
                    ctl.calibrate("alice")
    finally:
        sim.stop()


def test_a_frame_consumer_naming_an_unknown_device_is_a_located_config_error(
        consumer_plugin):
    with pytest.raises(TomlError, match=r"devices.*no device called 'bench'"):
        parse_config(_config("/dev/null", '[agents.actions.params]\ndevices = ["bench"]'))
