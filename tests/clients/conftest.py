"""The demo the JavaScript client's tests run against (one per module)."""

from __future__ import annotations

import sys
from collections.abc import Iterator

import pytest
from support import REPO, wait_until

from mocapd.protocol import ControlClient, ControlError

sys.path.insert(0, str(REPO / "tests" / "viewer"))  # the viewer tests' harness owns the demo

from viewer_harness import DemoProcess

AGENT = "performer"  #: the demo's agent


class Demo(DemoProcess):
    """``mocapd demo --view`` on free ports (``viewer_harness.DemoProcess``); ``ws`` is its
    bridge's WebSocket URL once it runs."""

    ws = ""


def _bones_on(control: ControlClient) -> bool:
    try:
        control.set_bones(AGENT, enabled=True)
    except (ControlError, TimeoutError):
        return False  # the agent is not there yet
    return True


@pytest.fixture(scope="module")
def demo() -> Iterator[Demo]:
    """The demo with its viewer bridge, the bones field on for its agent."""
    demo = Demo()
    try:
        viewer = demo.wait_viewer()
        with ControlClient(demo.control, timeout=5.0) as control:
            assert wait_until(lambda: _bones_on(control), 60.0), demo.lines
        demo.ws = f"ws://{viewer}/ws"
        yield demo
    finally:
        demo.stop()
