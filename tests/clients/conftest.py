"""The demo the JavaScript client's tests run against (one per module)."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator

import pytest
from support import REPO, free_port, wait_until

from mocapd.protocol import ControlClient, ControlError

AGENT = "performer"  #: the demo's agent


class Demo:
    """``mocapd demo --view`` in a subprocess on free ports; its output lines as they come.
    ``ws`` is its bridge's WebSocket URL once it runs."""

    def __init__(self) -> None:
        self.publish = f"tcp://127.0.0.1:{free_port()}"
        self.control = f"tcp://127.0.0.1:{free_port()}"
        self.lines: list[str] = []
        self.ws = ""
        self.process = subprocess.Popen(
            [sys.executable, "-m", "mocapd", "demo", "--view", "127.0.0.1:0",
             "--publish", self.publish, "--control", self.control],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, cwd=REPO)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self.lines.append(line.rstrip("\n"))

    def line(self, text: str) -> str | None:
        return next((line for line in self.lines if text in line), None)

    def stop(self) -> int:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(60.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(10.0)
        self._reader.join(10.0)
        return self.process.returncode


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
        assert wait_until(lambda: demo.line("3D viewer on") or demo.process.poll() is not None,
                          120.0), demo.lines
        viewer = demo.line("3D viewer on")
        assert viewer and demo.process.poll() is None, demo.lines
        match = re.search(r"3D viewer on http://([^/\s]+)/", viewer)
        assert match, viewer
        with ControlClient(demo.control, timeout=5.0) as control:
            assert wait_until(lambda: _bones_on(control), 60.0), demo.lines
        demo.ws = f"ws://{match.group(1)}/ws"
        yield demo
    finally:
        demo.stop()
