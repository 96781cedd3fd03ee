"""``ViewerServer``: the page and its WebSocket, over aiohttp, fed by a :class:`Bridge`.

Routes: ``/`` the page, ``/static/...`` its scripts (three.js and @msgpack/msgpack
vendored, no CDN), ``/ws`` the stream: first a text message ``{"type": "hello", ...}``,
then each daemon frame as one binary message, unchanged (``topic \\0 msgpack``,
``docs/protocol.md``), and once per second a text ``{"type": "bridge", ...}`` with the
bridge's counters (so the page tells a silent daemon from a lost bridge). The socket is
read-only: what a browser sends is ignored; nothing reaches the daemon's control.

Loopback by default (``127.0.0.1:8080``); another address only when asked for by name.
A WebSocket request from a page of another origin (another site in the same browser)
is refused. Each browser has its own sender task and :class:`Outbox`, so a browser that
reads slowly only gets fewer, newer frames.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web

from mocapd import __version__
from mocapd.loopback import is_loopback_host, parse_http
from mocapd.protocol.security import ClientKeys
from mocapd.viewer.bridge import DEFAULT_ENDPOINT, Bridge
from mocapd.viewer.outbox import Outbox

__all__ = ["DEFAULT_HTTP", "STATIC", "ViewerServer", "is_loopback_host", "parse_http"]

log = logging.getLogger(__name__)

DEFAULT_HTTP = "127.0.0.1:8080"
#: the page's files (shipped as package data)
STATIC = Path(__file__).resolve().parent / "static"
#: seconds between two ``bridge`` reports to each browser
REPORT_INTERVAL_S = 1.0
#: what a browser may send in one message (it has nothing to send; ping/pong aside)
MAX_INCOMING = 4096


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


class ViewerServer:
    """The viewer's HTTP + WebSocket server and its bridge to ``endpoint``.

    In an asyncio program: ``await start_async()`` / ``await stop_async()``; elsewhere
    ``start()`` runs it in a thread of its own (the demo does) and ``stop()`` ends it.
    ``port=0`` takes a free port; ``url`` is the page's address once started.
    """

    def __init__(self, endpoint: str = DEFAULT_ENDPOINT, host: str = "127.0.0.1",
                 port: int = 8080, *, curve: ClientKeys | str | os.PathLike[str] | None = None,
                 report_interval: float = REPORT_INTERVAL_S) -> None:
        self.endpoint = endpoint
        self.host = host
        self.port = port
        self.report_interval = report_interval
        self.bridge = Bridge(endpoint, curve=curve)
        self.ignored = 0  #: messages browsers sent (the socket is read-only)
        self.refused = 0  #: WebSocket requests from pages of another origin
        self._runner: web.AppRunner | None = None
        self._tasks: list[asyncio.Task[Any]] = []
        self._senders: set[asyncio.Task[Any]] = set()
        self._transports: set[asyncio.BaseTransport] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        """The page's address (the bound port once started)."""
        return f"http://{_url_host(self.host)}:{self.port}/"

    # ------------------------------------------------------------------ app

    def app(self) -> web.Application:
        """The aiohttp application (routes of the module docstring)."""
        app = web.Application()
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._websocket)
        app.router.add_static("/static/", STATIC, follow_symlinks=False)
        return app

    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})

    def _same_origin(self, request: web.Request) -> bool:
        origin = request.headers.get("Origin")
        if origin is None:
            return True  # not a browser page (a script, a test client)
        return urlsplit(origin).netloc.lower() == request.host.lower()

    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        if not self._same_origin(request):
            self.refused += 1
            log.warning("viewer: WebSocket from origin %s refused (page of another site)",
                        request.headers.get("Origin"))
            return web.Response(status=403, text="the viewer's stream serves its own page only\n")
        ws = web.WebSocketResponse(heartbeat=10.0, compress=False, max_msg_size=MAX_INCOMING)
        await ws.prepare(request)
        transport = request.transport
        if transport is not None:
            self._transports.add(transport)
        box = self.bridge.attach()
        hello = {"type": "hello", "endpoint": self.endpoint, "version": __version__}
        sender = asyncio.create_task(self._send(ws, box, json.dumps(hello)))
        self._senders.add(sender)
        try:
            async for msg in ws:
                if msg.type in (WSMsgType.TEXT, WSMsgType.BINARY):
                    self.ignored += 1
        finally:
            self.bridge.detach(box)
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await sender
            self._senders.discard(sender)
            self._transports.discard(transport)
        return ws

    async def _send(self, ws: web.WebSocketResponse, box: Outbox, hello: str) -> None:
        try:
            await ws.send_str(hello)
            while not ws.closed:
                frames = await box.take()
                if not frames:
                    return
                for frame in frames:
                    if isinstance(frame, str):
                        await ws.send_str(frame)
                    else:
                        await ws.send_bytes(frame)
        except (ConnectionError, RuntimeError) as exc:  # closed under our feet
            log.debug("viewer: browser gone while sending: %s", exc)

    async def _report(self) -> None:
        while True:
            await asyncio.sleep(self.report_interval)
            stats = self.bridge.stats()
            for box in self.bridge.clients:
                stats["superseded"] = box.superseded
                box.put("bridge", json.dumps({"type": "bridge", **stats}))

    # ------------------------------------------------------------------ life cycle

    async def start_async(self) -> str:
        """Bind and start; the page's URL. OSError when the address is taken,
        zmq.ZMQError for an endpoint ZeroMQ cannot connect to."""
        self.bridge.open()
        runner = web.AppRunner(self.app(), handle_signals=False, access_log=None,
                               shutdown_timeout=2.0)
        await runner.setup()
        try:
            site = web.TCPSite(runner, self.host, self.port)
            await site.start()
        except BaseException:
            await runner.cleanup()
            self.bridge.close()
            raise
        self._runner = runner
        address = runner.addresses[0]
        self.port = int(address[1])
        self._tasks = [asyncio.create_task(self.bridge.run(), name="viewer-bridge"),
                       asyncio.create_task(self._report(), name="viewer-report")]
        if not is_loopback_host(self.host):
            log.warning("viewer: serving on %s, not loopback: anyone who reaches it sees "
                        "the postures and status (read-only)", self.url)
        log.info("viewer: %s, bridge to %s", self.url, self.endpoint)
        return self.url

    async def stop_async(self) -> None:
        """Close every browser's socket, the bridge and the HTTP server."""
        # A browser that reads nothing would hold a polite close (its frame never
        # drains): the connections are cut instead, the page reconnects when it can.
        for transport in list(self._transports):
            transport.abort()
        for task in [*self._tasks, *self._senders]:
            task.cancel()
        for task in [*self._tasks, *self._senders]:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._tasks = []
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None

    async def serve(self, started: Callable[[str], None] | None = None) -> None:
        """Start (then ``started(url)``), run until cancelled or SIGTERM (the CLI's mode)."""
        url = await self.start_async()
        if started is not None:
            started(url)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(signal.SIGTERM, stop.set)
        try:
            await stop.wait()
        finally:
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.remove_signal_handler(signal.SIGTERM)
            await self.stop_async()

    def start(self, timeout: float = 10.0) -> ViewerServer:
        """Run in a thread of its own (an event loop there); returns once bound.

        OSError when the address is taken (nothing is left running then).
        """
        loop = asyncio.new_event_loop()
        thread = threading.Thread(target=loop.run_forever, name="mocapd-viewer", daemon=True)
        thread.start()
        try:
            asyncio.run_coroutine_threadsafe(self.start_async(), loop).result(timeout)
        except BaseException:
            loop.call_soon_threadsafe(loop.stop)
            thread.join(timeout)
            loop.close()
            raise
        self._loop, self._thread = loop, thread
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Stop what :meth:`start` started (idempotent)."""
        loop, thread = self._loop, self._thread
        if loop is None or thread is None:
            return
        self._loop = self._thread = None
        try:
            asyncio.run_coroutine_threadsafe(self.stop_async(), loop).result(timeout)
        finally:
            loop.call_soon_threadsafe(loop.stop)
            thread.join(timeout)
            loop.close()

    def call(self, fn: Any, timeout: float = 10.0) -> Any:
        """Run ``fn()`` on the server's loop (thread mode) and return its result: how
        tests and tools read the bridge's state without racing its thread."""
        if self._loop is None:
            return fn()

        async def run() -> Any:
            return fn()

        return asyncio.run_coroutine_threadsafe(run(), self._loop).result(timeout)

    def __enter__(self) -> ViewerServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
