"""Helpers of the viewer tests: ``mocapd demo --view`` on free ports (the JavaScript
client's tests use it too), a WebSocket reader, a small XPUB publisher playing the
daemon's data socket, and a PNG reader for screenshots (no imaging library needed)."""

from __future__ import annotations

import asyncio
import contextlib
import re
import signal
import struct
import subprocess
import sys
import threading
import time
import zlib
from collections.abc import Callable

import aiohttp
import numpy as np
import zmq
from support import REPO, free_port, wait_until

from mocapd.models.humanoid import build_humanoid
from mocapd.protocol import PostureMessage, SkeletonMessage, encode
from mocapd.protocol import topics as topic_names


class OutputProcess:
    """A ``mocapd`` command in a subprocess (from the repository's root); its output lines
    (stdout and stderr) kept as they come."""

    def __init__(self, *args: str) -> None:
        self.lines: list[str] = []
        self.process = subprocess.Popen(
            [sys.executable, "-m", "mocapd", *args], stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self.lines.append(line.rstrip("\n"))

    def line(self, text: str) -> str | None:
        """The first output line holding ``text``, or None."""
        return next((line for line in self.lines if text in line), None)

    def finish(self, timeout: float = 60.0) -> int:
        """Wait for the exit (and the last line); the exit code."""
        code = self.process.wait(timeout)
        self._reader.join(10.0)
        return code

    def stop(self) -> int:
        """SIGTERM (it ends like Ctrl-C), SIGKILL after 60 s; the exit code."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(60.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(10.0)
        self._reader.join(10.0)
        return self.process.returncode


class DemoProcess(OutputProcess):
    """``mocapd demo --view`` with its data and control sockets on free loopback ports and
    its viewer on a free one; ``wait_viewer`` gives the page's address once it serves."""

    def __init__(self, *extra: str) -> None:
        self.publish = f"tcp://127.0.0.1:{free_port()}"
        self.control = f"tcp://127.0.0.1:{free_port()}"
        super().__init__("demo", "--view", "127.0.0.1:0", "--publish", self.publish,
                         "--control", self.control, *extra)

    def wait_viewer(self, timeout: float = 120.0) -> str:
        """``host:port`` of the viewer once the demo printed its URL (AssertionError with
        the output if it ended or ``timeout`` passed first)."""
        assert wait_until(lambda: self.line("3D viewer on") or self.process.poll() is not None,
                          timeout), self.lines
        viewer = self.line("3D viewer on")
        assert viewer and self.process.poll() is None, self.lines
        match = re.search(r"3D viewer on http://([^/\s]+)/", viewer)
        assert match, viewer
        return match.group(1)


async def until(predicate: Callable[[], object], timeout: float = 20.0,
                interval: float = 0.01) -> bool:
    """The asyncio ``wait_until``: poll until true or the deadline."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return bool(predicate())
        await asyncio.sleep(interval)


def split(frame: bytes) -> tuple[str, bytes]:
    """``(topic, payload)`` of a data frame."""
    topic, _, payload = frame.partition(b"\0")
    return topic.decode("ascii"), payload


class WsReader:
    """A browser stand-in: reads every message of ``/ws`` in a task of its own."""

    def __init__(self, url: str, headers: dict[str, str] | None = None) -> None:
        self.url = url
        self.headers = headers or {}
        self.texts: list[str] = []
        self.frames: list[bytes] = []
        self._session: aiohttp.ClientSession | None = None
        self._ws: aiohttp.ClientWebSocketResponse | None = None
        self._task: asyncio.Task[None] | None = None

    async def __aenter__(self) -> WsReader:
        self._session = aiohttp.ClientSession()
        self._ws = await self._session.ws_connect(self.url, headers=self.headers)
        self._task = asyncio.create_task(self._read())
        return self

    async def _read(self) -> None:
        assert self._ws is not None
        async for msg in self._ws:
            if msg.type == aiohttp.WSMsgType.TEXT:
                self.texts.append(msg.data)
            elif msg.type == aiohttp.WSMsgType.BINARY:
                self.frames.append(msg.data)

    def of_kind(self, kind: str) -> list[bytes]:
        return [f for f in self.frames if split(f)[0].partition(".")[0] == kind]

    async def __aexit__(self, *exc: object) -> None:
        if self._ws is not None:
            await self._ws.close()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self._session is not None:
            await self._session.close()


def posture_frame(agent: str, seq: int, n_dof: int, version: int = 1,
                  joints: np.ndarray | None = None) -> bytes:
    dof = np.full(n_dof, 0.001 * (seq % 1000), np.float32)
    return encode(PostureMessage(
        agent=agent, seq=seq, skeleton_version=version, dof=dof,
        gm_position=np.array([0.0, 1.0, 0.0], np.float32),
        gm_quaternion=np.array([1.0, 0.0, 0.0, 0.0], np.float32), joints=joints))


class FakeDaemon:
    """An XPUB on a free loopback port that answers every subscription matching
    ``skeleton.alice`` with alice's skeleton (at ``skeleton_version``), as the daemon does,
    and publishes alice's postures (``posture_version``) every ``period`` seconds (0: as
    fast as it can), at most for ``max_seconds``. ``extra`` frames are sent once each;
    ``record``: keep every frame sent in ``sent`` by (topic, seq)."""

    def __init__(self, period: float = 0.01, max_seconds: float = 60.0,
                 with_joints: bool = False, record: bool = True,
                 bind: str = "tcp://127.0.0.1:0") -> None:
        self.record = record
        self.skeleton = SkeletonMessage.from_skeleton(build_humanoid(), "alice")
        self.skeleton_version = self.skeleton.skeleton_version
        self.posture_version = self.skeleton.skeleton_version
        self.period = period
        self.max_seconds = max_seconds
        self.joints = np.zeros((self.skeleton.n_nodes, 3), np.float32) if with_joints else None
        self.subscriptions: list[bytes] = []
        self.sent: dict[tuple[str, int], bytes] = {}
        self.extra: list[bytes] = []
        self.posture_seq = 0
        self._skeleton_seq = 0
        self._lock = threading.Lock()
        self.context = zmq.Context()
        self.socket = self.context.socket(zmq.XPUB)
        self.socket.setsockopt(zmq.XPUB_VERBOSE, 1)
        self.socket.sndhwm = 100_000
        self.socket.linger = 0
        self.socket.bind(bind)
        self.endpoint = self.socket.getsockopt_string(zmq.LAST_ENDPOINT)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _send(self, frame: bytes) -> None:
        topic, _ = split(frame)
        seq = int(self.posture_seq if topic.startswith("posture") else self._skeleton_seq)
        if self.record or not self.sent:
            with self._lock:
                self.sent[(topic, seq)] = frame
        self.socket.send(frame)

    def _run(self) -> None:
        deadline = time.monotonic() + self.max_seconds
        next_posture = time.monotonic()
        while not self._stop.is_set() and time.monotonic() < deadline:
            while self.socket.poll(0):
                event = self.socket.recv()
                parsed = topic_names.parse_subscription(event)
                if parsed and parsed[0]:
                    with self._lock:
                        self.subscriptions.append(parsed[1])
                    if topic_names.matching_names(parsed[1], "skeleton", ["alice"]):
                        self._skeleton_seq += 1
                        self.skeleton.seq = self._skeleton_seq
                        self.skeleton.skeleton_version = self.skeleton_version
                        self._send(encode(self.skeleton))
            while self.extra:
                self.socket.send(self.extra.pop(0))
            now = time.monotonic()
            if now >= next_posture:
                self.posture_seq += 1
                self._send(posture_frame("alice", self.posture_seq, self.skeleton.n_dof,
                                         self.posture_version, self.joints))
                next_posture = now + self.period
            if self.period:
                self._stop.wait(min(0.002, self.period))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.socket.close(linger=0)
        self.context.term()


def read_png(data: bytes) -> np.ndarray:
    """The pixels (H, W, channels) uint8 of an 8-bit, non-interlaced PNG (as Chromium
    writes screenshots)."""
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError("not a PNG")
    pos, idat = 8, b""
    width = height = channels = 0
    while pos < len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + length]
        pos += 12 + length
        if kind == b"IHDR":
            width, height, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", body)
            if depth != 8 or interlace:
                raise ValueError(f"PNG of depth {depth}, interlace {interlace}: not read here")
            channels = {0: 1, 2: 3, 4: 2, 6: 4}[colour]
        elif kind == b"IDAT":
            idat += body
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(height, 1 + width * channels)
    # A filter predicts a pixel from its left (a), upper (b) and upper-left (c) neighbours,
    # decoded before it: the pixels of one anti-diagonal (x + y constant) depend only on
    # the diagonals before, so each diagonal is undone in one step. ``out`` holds the
    # image with a zero row above and a zero column to the left (PNG's "outside is 0").
    stride = width + 1
    out = np.zeros(((height + 1) * stride, channels), np.int16)
    lines = raw[:, 1:].reshape(height * width, channels).astype(np.int16)
    kinds = raw[:, 0]
    for d in range(height + width - 1):
        ys = np.arange(max(0, d - width + 1), min(height, d + 1))
        here = (ys + 1) * stride + (d - ys) + 1
        a, b, c = out[here - 1], out[here - stride], out[here - stride - 1]
        kind = kinds[ys][:, None]
        p = a + b - c
        pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
        pred = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))  # Paeth
        pred = np.where(kind == 3, (a + b) >> 1, pred)
        pred = np.where(kind == 2, b, pred)
        pred = np.where(kind == 1, a, pred)
        pred = np.where(kind == 0, 0, pred)
        out[here] = (lines[ys * width + d - ys] + pred) & 255
    return out.reshape(height + 1, stride, channels)[1:, 1:].astype(np.uint8)
