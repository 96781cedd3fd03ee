"""A buffered sequence started through the control API (paper 4.5)."""

from __future__ import annotations

import pytest
from support import wait_until
from support.buffer_clips import write_clips

from mocapd.daemon.config import parse_config
from mocapd.daemon.service import Service
from mocapd.protocol import ControlClient, ControlError, Subscriber

CONFIG = """
[daemon]
control = "tcp://127.0.0.1:*"
publish = "tcp://127.0.0.1:*"
rate = 60.0
status_interval = 0.1

[[agents]]
name = "h"
[[agents.actions]]
kind = "keyframe"
name = "attentive"
start = true
duration = 0.0
[agents.actions.params]
clip = "{a}"
location = "off"
[[agents.actions]]
kind = "keyframe"
name = "whats_the_time"
[agents.actions.params]
clip = "{b}"
location = "off"
"""


def test_start_after_plans_a_buffer_beside_the_loop_and_runs_it(tmp_path, humanoid):
    a, b = write_clips(humanoid, tmp_path)
    with Service(parse_config(CONFIG.format(a=a, b=b))) as service:
        ep = service.endpoints
        with ControlClient(ep["control"]) as ctl:
            # "be attentive" is played to its end (1.5 s) before the next one follows it
            with Subscriber(ep["publish"], agents=["h"], topics=("posture",)) as postures:
                times: list[int] = []

                def played() -> bool:
                    msg = postures.recv(timeout=0.2)
                    if msg is not None:
                        times.append(msg.received_ns)
                    return len(times) > 1 and times[-1] - times[0] > 1.6e9

                assert wait_until(played, timeout=60)
            with pytest.raises(ControlError, match="nothing for 'attentive' to follow"):
                ctl.start_action("h", "attentive", after="whats_the_time")
            reply = ctl.start_action("h", "whats_the_time", after="attentive", duration=0.5)
            assert reply["planning"] is True and reply["buffer"] == "auto"
            seen: dict = {}

            def planned() -> bool:
                for agent in ctl.request("status")["agents"]:
                    if agent.get("buffer"):
                        seen.update(agent["buffer"])
                return bool(seen)

            assert wait_until(planned, timeout=60, interval=0.05), "no buffer in status"
    assert seen["direct_max_depth_mm"] > 10.0
    assert seen["buffer"] in ("action", "frame") and seen["cleared"] is True
