"""Headless Chromium driven over the Chrome DevTools Protocol (a small client on aiohttp's
WebSocket: Target, Runtime.evaluate, Page.captureScreenshot), for the viewer's tests.

``Chromium.find()`` is the browser's path or None (then the tests skip, saying why).
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import itertools
import json
import os
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import aiohttp
from support import wait_until

NAMES = ("chromium", "chromium-browser", "google-chrome")


class CdpError(RuntimeError):
    """An error reply of the browser, or an exception thrown by evaluated script."""


class Chromium:
    """One headless browser with one page, driven from synchronous test code (the CDP
    client runs on an event loop in a thread of its own)."""

    def __init__(self, url: str, width: int = 1280, height: int = 760) -> None:
        self.url = url
        self.width = width
        self.height = height
        self.exceptions: list[str] = []
        self.console: list[str] = []
        self._ids = itertools.count(1)
        self._waiting: dict[int, asyncio.Future[Any]] = {}
        self._dir = tempfile.TemporaryDirectory(prefix="mocapd-chromium-")
        self._process: subprocess.Popen[bytes] | None = None
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)
        self._session_id: str | None = None

    @staticmethod
    def find() -> str | None:
        for name in NAMES:
            path = shutil.which(name)
            if path:
                return path
        return None

    # ------------------------------------------------------------------ life cycle

    def start(self, timeout: float = 60.0) -> Chromium:
        path = self.find()
        if path is None:
            raise RuntimeError("no chromium on PATH")
        profile = Path(self._dir.name) / "profile"
        self._log = open(Path(self._dir.name) / "stderr.log", "wb")  # noqa: SIM115
        # Chromium puts its singleton socket in a folder of its own under TMPDIR: inside
        # ours, it goes with the profile at close instead of staying in /tmp.
        scratch = Path(self._dir.name) / "tmp"
        scratch.mkdir()
        env = {**os.environ, "TMPDIR": str(scratch)}
        self._process = subprocess.Popen(
            [path, "--headless=new", "--no-sandbox", "--remote-debugging-port=0",
             f"--user-data-dir={profile}", f"--window-size={self.width},{self.height}",
             "--no-first-run", "--no-default-browser-check", "--disable-extensions",
             "--disable-background-networking", "--disable-component-update",
             "--disable-sync", "--mute-audio", "--hide-scrollbars",
             "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             "--disable-background-timer-throttling", "--disable-renderer-backgrounding",
             "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=self._log, env=env,
            start_new_session=True)  # its helper processes share the group: all stop at close
        active = profile / "DevToolsActivePort"
        if not wait_until(lambda: (active.is_file() and len(active.read_text().split()) >= 2)
                          or self._process.poll() is not None, timeout):
            raise RuntimeError("chromium did not open its DevTools port")
        if self._process.poll() is not None:
            raise RuntimeError(f"chromium exited: {self.stderr()[-2000:]}")
        port, path_ = active.read_text().split()[:2]
        self._thread.start()
        self._run(self._connect(f"ws://127.0.0.1:{port}{path_}"), timeout)
        return self

    async def _connect(self, url: str) -> None:
        self._session = aiohttp.ClientSession()
        self._ws = await self._session.ws_connect(url, max_msg_size=64 * 1024 * 1024)
        self._reader = asyncio.create_task(self._read())
        target = await self._call("Target.createTarget", {"url": "about:blank"})
        attached = await self._call("Target.attachToTarget",
                                    {"targetId": target["targetId"], "flatten": True})
        self._session_id = attached["sessionId"]
        await self._call("Runtime.enable", session=True)
        await self._call("Page.enable", session=True)
        await self._call("Emulation.setDeviceMetricsOverride",
                         {"width": self.width, "height": self.height, "deviceScaleFactor": 1,
                          "mobile": False}, session=True)
        await self._call("Page.navigate", {"url": self.url}, session=True)

    async def _read(self) -> None:
        async for msg in self._ws:
            if msg.type != aiohttp.WSMsgType.TEXT:
                continue
            data = json.loads(msg.data)
            if "id" in data:
                future = self._waiting.pop(data["id"], None)
                if future is not None and not future.done():
                    if "error" in data:
                        future.set_exception(CdpError(str(data["error"])))
                    else:
                        future.set_result(data.get("result", {}))
            elif data.get("method") == "Runtime.exceptionThrown":
                details = data["params"]["exceptionDetails"]
                self.exceptions.append(details.get("exception", {}).get("description")
                                       or details.get("text", "?"))
            elif data.get("method") == "Runtime.consoleAPICalled":
                args = data["params"].get("args", [])
                self.console.append(" ".join(str(a.get("value", a.get("description", "")))
                                             for a in args))

    async def _call(self, method: str, params: dict[str, Any] | None = None,
                    session: bool = False) -> Any:
        message: dict[str, Any] = {"id": next(self._ids), "method": method,
                                   "params": params or {}}
        if session:
            message["sessionId"] = self._session_id
        future = self._loop.create_future()
        self._waiting[message["id"]] = future
        await self._ws.send_str(json.dumps(message))
        return await future

    def _run(self, coro: Any, timeout: float = 30.0) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout)

    def stderr(self) -> str:
        with contextlib.suppress(OSError):
            return (Path(self._dir.name) / "stderr.log").read_text(errors="replace")
        return ""

    def close(self) -> None:
        if self._thread.is_alive():
            async def shut() -> None:
                with contextlib.suppress(Exception):
                    await self._ws.close()
                self._reader.cancel()
                await self._session.close()

            with contextlib.suppress(Exception):
                self._run(shut(), 10.0)
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(10.0)
        if self._process is not None and self._process.poll() is None:
            self._process.terminate()
            try:
                self._process.wait(10.0)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait(10.0)
        if self._process is not None:
            # Renderer, GPU and crash-handler processes may outlive the browser and still
            # write into the profile: stop the whole group before removing it.
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self._process.pid, signal.SIGKILL)
        if hasattr(self, "_log"):
            self._log.close()
        for _ in range(50):  # a killed helper's last writes may still land once
            try:
                shutil.rmtree(self._dir.name)
                break
            except FileNotFoundError:
                break
            except OSError:
                time.sleep(0.1)
        self._dir.cleanup()

    def __enter__(self) -> Chromium:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ page

    def evaluate(self, expression: str, timeout: float = 30.0) -> Any:
        """The JSON value of ``expression`` in the page (CdpError if it throws)."""
        result = self._run(self._call("Runtime.evaluate", {
            "expression": expression, "returnByValue": True, "awaitPromise": True},
            session=True), timeout)
        if "exceptionDetails" in result:
            details = result["exceptionDetails"]
            raise CdpError(details.get("exception", {}).get("description")
                           or details.get("text", "?"))
        return result["result"].get("value")

    def screenshot(self, timeout: float = 60.0) -> bytes:
        """A PNG of the page as composited."""
        result = self._run(self._call("Page.captureScreenshot", {"format": "png"},
                                      session=True), timeout)
        return base64.b64decode(result["data"])
