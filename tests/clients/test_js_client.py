"""The JavaScript client (``clients/js``) against a real demo: ``npm ci`` then ``node --test``.

The demo runs here on free loopback ports with its viewer bridge, the bones field
switched on for its agent; the Node tests (``clients/js/test``) read it over ZeroMQ and
through the bridge and compare what they decode with ``mocapd.protocol``. Skips, saying
why, where Node.js or npm is missing or the npm registry cannot be reached.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import threading

import pytest
from support import REPO, free_port, wait_until

from mocapd.protocol import ControlClient, ControlError

CLIENT = REPO / "clients" / "js"
AGENT = "performer"
#: npm's words for a registry it cannot reach
OFFLINE = re.compile(r"ENOTFOUND|EAI_AGAIN|ECONNREFUSED|ECONNRESET|ETIMEDOUT|ENETUNREACH|"
                     r"network|offline|socket hang up", re.IGNORECASE)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600), pytest.mark.skipif(
    shutil.which("node") is None or shutil.which("npm") is None,
    reason="Node.js and npm are not installed (Debian: apt-get install nodejs npm): the "
           "JavaScript client's tests run under Node")]


@pytest.fixture(scope="module")
def node_modules() -> None:
    """``npm ci`` in clients/js (the locked versions; zeromq brings its prebuilt binary)."""
    done = subprocess.run(
        ["npm", "ci", "--no-audit", "--no-fund", "--prefer-offline"], cwd=CLIENT,
        capture_output=True, text=True, timeout=600, stdin=subprocess.DEVNULL)
    if done.returncode != 0:
        output = done.stdout + done.stderr
        if OFFLINE.search(output):
            pytest.skip(f"npm ci could not reach the npm registry: {output.strip()[-300:]}")
        pytest.fail(f"npm ci failed:\n{output}")


class Demo:
    """``mocapd demo --view`` in a subprocess on free ports; its output lines as they come."""

    def __init__(self) -> None:
        self.publish = f"tcp://127.0.0.1:{free_port()}"
        self.control = f"tcp://127.0.0.1:{free_port()}"
        self.lines: list[str] = []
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
def demo():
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
        yield demo, f"ws://{match.group(1)}/ws"
    finally:
        demo.stop()


def test_the_javascript_client_reads_the_demo_over_zeromq_and_the_bridge(node_modules, demo):
    process, ws = demo
    env = {**os.environ, "MOCAPD_ZMQ": process.publish, "MOCAPD_WS": ws,
           "MOCAPD_CONTROL": process.control, "MOCAPD_PYTHON": sys.executable}
    done = subprocess.run(["node", "--test", "test/"], cwd=CLIENT, env=env, capture_output=True,
                          text=True, timeout=300, stdin=subprocess.DEVNULL)
    summary = "\n".join(line for line in done.stdout.splitlines() if line.startswith("# "))
    print(summary)
    assert done.returncode == 0, done.stdout[-6000:] + done.stderr[-2000:]
    counts = dict(re.findall(r"^# (pass|fail|skipped) (\d+)$", done.stdout, re.MULTILINE))
    assert int(counts.get("fail", "1")) == 0 and int(counts.get("pass", "0")) >= 11, summary
    assert counts.get("skipped") == "0", summary  # the bridge was there: nothing skipped
