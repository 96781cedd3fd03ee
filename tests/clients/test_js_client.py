"""The JavaScript client (``clients/js``) against a real demo: ``npm ci`` then ``node --test``;
and in headless Chromium through the viewer's bridge.

The demo runs here on free loopback ports with its viewer bridge, the bones field
switched on for its agent; the Node tests (``clients/js/test``) read it over ZeroMQ and
through the bridge and compare what they decode with ``mocapd.protocol``; they skip,
saying why, where Node.js or npm is missing or the npm registry cannot be reached. The
browser test serves a page that loads ``clients/js/src`` (msgpack: the viewer's vendored
copy, by an import map) and reaches the bridge through a reverse proxy on the page's own
origin; what the page decodes is compared with ``mocapd.protocol``. It skips without
Chromium.
"""

from __future__ import annotations

import asyncio
import base64
import itertools
import os
import re
import shutil
import subprocess
import sys
import threading

import aiohttp
import numpy as np
import pytest
from aiohttp import web
from support import REPO, wait_until
from viewer.chromium_cdp import Chromium

from mocapd.protocol import ControlClient, decode, forward_kinematics

CLIENT = REPO / "clients" / "js"
AGENT = "performer"
#: npm's words for a registry it cannot reach
OFFLINE = re.compile(r"ENOTFOUND|EAI_AGAIN|ECONNREFUSED|ECONNRESET|ETIMEDOUT|ENETUNREACH|"
                     r"network|offline|socket hang up", re.IGNORECASE)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]
needs_node = pytest.mark.skipif(
    shutil.which("node") is None or shutil.which("npm") is None,
    reason="Node.js and npm are not installed (Debian: apt-get install nodejs npm): the "
           "JavaScript client's tests run under Node")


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


@needs_node
def test_the_javascript_client_reads_the_demo_over_zeromq_and_the_bridge(node_modules, demo):
    env = {**os.environ, "MOCAPD_ZMQ": demo.publish, "MOCAPD_WS": demo.ws,
           "MOCAPD_CONTROL": demo.control, "MOCAPD_PYTHON": sys.executable}
    done = subprocess.run(["node", "--test", "test/"], cwd=CLIENT, env=env, capture_output=True,
                          text=True, timeout=300, stdin=subprocess.DEVNULL)
    summary = "\n".join(line for line in done.stdout.splitlines() if line.startswith("# "))
    print(summary)
    assert done.returncode == 0, done.stdout[-6000:] + done.stderr[-2000:]
    counts = dict(re.findall(r"^# (pass|fail|skipped) (\d+)$", done.stdout, re.MULTILINE))
    assert int(counts.get("fail", "1")) == 0 and int(counts.get("pass", "0")) >= 11, summary
    assert counts.get("skipped") == "0", summary  # the bridge was there: nothing skipped


PAGE = """<!doctype html>
<meta charset="utf-8">
<title>mocapd JavaScript client</title>
<script type="importmap">{"imports": {"@msgpack/msgpack": "/msgpack/index.mjs"}}</script>
<script type="module">
import { connect, forwardKinematics } from "/src/index.js";
window.result = null;
const client = await connect({ ws: `ws://${location.host}/ws`, agents: ["performer"] });
const seqs = [];
client.on("posture", (posture, event) => {
  seqs.push(posture.seq);
  if (window.result || !event.skeleton || !posture.bones || seqs.length < 20) return;
  let raw = "";
  for (const byte of event.raw) raw += String.fromCharCode(byte);
  window.result = {
    seq: posture.seq, dof: Array.from(posture.dof), nDof: posture.nDof,
    skeletonNDof: event.skeleton.nDof, raw: btoa(raw), seqs: seqs.slice(),
    fk: Array.from(forwardKinematics(event.skeleton, posture)),
    agents: client.agentNames(), state: client.state, errors: client.errors,
  };
});
</script>
"""


class PageServer:
    """The page above, ``clients/js/src`` and the viewer's vendored msgpack on a free
    loopback port, and ``/ws`` passed on to the bridge: a reverse proxy, so that the page
    and its WebSocket share one origin, as the bridge requires (docs/viewer.md)."""

    def __init__(self, bridge: str) -> None:
        self.bridge = bridge
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.runner: web.AppRunner | None = None
        self.port = asyncio.run_coroutine_threadsafe(self._start(), self.loop).result(30.0)

    async def _start(self) -> int:
        app = web.Application()
        app.router.add_get("/", self._page)
        app.router.add_get("/ws", self._proxy)
        app.router.add_static("/src", CLIENT / "src")
        app.router.add_static("/msgpack", REPO / "mocapd" / "viewer" / "static" / "vendor"
                              / "msgpack")
        self.runner = web.AppRunner(app)
        await self.runner.setup()
        site = web.TCPSite(self.runner, "127.0.0.1", 0)
        await site.start()
        return self.runner.addresses[0][1]

    async def _page(self, _: web.Request) -> web.Response:
        return web.Response(text=PAGE, content_type="text/html")

    async def _proxy(self, request: web.Request) -> web.WebSocketResponse:
        page = web.WebSocketResponse()
        await page.prepare(request)
        async with aiohttp.ClientSession() as session, session.ws_connect(self.bridge) as up:
            async for msg in up:
                if msg.type == aiohttp.WSMsgType.BINARY:
                    await page.send_bytes(msg.data)
                elif msg.type == aiohttp.WSMsgType.TEXT:
                    await page.send_str(msg.data)
                if page.closed:
                    break
        return page

    def close(self) -> None:
        if self.runner is not None:
            asyncio.run_coroutine_threadsafe(self.runner.cleanup(), self.loop).result(30.0)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10.0)


@pytest.mark.skipif(Chromium.find() is None, reason="chromium is not installed (Debian: "
                    "apt-get install chromium; .ci/run installs it): the browser test needs one")
def test_the_javascript_client_runs_in_a_browser_through_the_bridge(demo):
    server = PageServer(demo.ws)
    page = None
    try:
        page = Chromium(f"http://127.0.0.1:{server.port}/").start()
        assert wait_until(lambda: page.evaluate("window.result"), 60.0), (
            page.exceptions, page.console)
        result = page.evaluate("window.result")
        assert not page.exceptions, page.exceptions
    finally:
        if page is not None:
            page.close()
        server.close()
    assert result["state"] == "connected" and result["agents"] == [AGENT]
    assert result["errors"] == {}
    assert result["nDof"] == result["skeletonNDof"] == len(result["dof"])
    assert all(b > a for a, b in itertools.pairwise(result["seqs"])), result["seqs"]
    # What the page decoded is what mocapd.protocol decodes from the same frame.
    posture = decode(base64.b64decode(result["raw"])).message
    assert posture.seq == result["seq"]
    assert result["dof"] == [float(x) for x in posture.dof]
    with ControlClient(demo.control, timeout=10.0) as control:
        skeleton = control.get_skeleton(AGENT)
    assert skeleton.skeleton_version == posture.skeleton_version
    expected = forward_kinematics(skeleton, posture).reshape(-1)
    assert np.abs(np.array(result["fk"]) - expected).max() < 1e-9
