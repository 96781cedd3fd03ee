"""The daemon's posture recordings read back: as a BVH file (``mocapd convert``) and as a
live stream on the daemon's protocol (``mocapd replay``).

A posture recording (``mocapd.daemon.publisher.PostureRecording``, written by the control
op ``start_recording`` with ``agent``) is a msgpack stream: a header map with the agent
and its skeleton payload, then one posture payload per published posture. Every posture
is checked as a subscriber checks it (``PostureMessage.from_payload``) before it is
written or published again: a damaged one is counted and passed over, a cut tail (a
crash during recording) ends the recording where its last whole posture ends.

:class:`RecordingReplay` publishes the recording on an XPUB socket as the daemon does:
``skeleton.<agent>`` to each new subscriber, ``posture.<agent>`` at the recorded pace
(``speed`` times faster), with sequence numbers that go on across loops and stamps moved
to this host's clock so that latencies and ages read as they did live, and a ``status``
message every second. ``mocapd watch``, ``mocapd record-bvh`` and the clients see a
daemon with one agent.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import msgpack
import zmq

from mocapd.daemon.publisher import POSTURE_RECORDING_FORMAT
from mocapd.io.posture_recording import PostureRecorder, RecordingSummary
from mocapd.protocol import topics
from mocapd.protocol.codec import encode
from mocapd.protocol.schema import (
    AgentStatus,
    DaemonStatus,
    PostureMessage,
    ProtocolError,
    Stamps,
    StatusMessage,
)
from mocapd.protocol.skeleton_message import SkeletonMessage

__all__ = ["PostureRecordingFile", "RecordingError", "RecordingReplay", "ReplaySummary",
           "recording_to_bvh"]

log = logging.getLogger(__name__)

#: monotonic stamps moved to the replaying host's clock (``publish_wall_ns`` is set anew)
_MONOTONIC_STAMPS = ("sample_ns", "receive_ns", "decode_ns", "solve_ns", "blend_ns",
                     "publish_ns")


class RecordingError(ValueError):
    """The file is not a readable posture recording; the message names it."""


@dataclass
class PostureRecordingFile:
    """A posture recording's header, opened; :meth:`postures` reads its postures (again
    on every call). ``damaged`` counts postures passed over, ``cut`` says whether the
    last read ended inside an object (a recording cut short)."""

    path: Path
    agent: str
    skeleton: SkeletonMessage
    damaged: int = 0
    cut: bool = False

    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> PostureRecordingFile:
        """Read the header (RecordingError: missing file, another format, bad skeleton)."""
        path = Path(path)
        try:
            with open(path, "rb") as f:
                header = next(iter(_unpacker(f)), None)
        except OSError as exc:
            raise RecordingError(f"{path}: {exc.strerror or exc}") from exc
        except (ValueError, msgpack.UnpackException) as exc:
            raise RecordingError(f"{path}: not a mocapd posture recording ({exc})") from exc
        if not isinstance(header, dict) or header.get("format") != POSTURE_RECORDING_FORMAT:
            raise RecordingError(f"{path}: not a mocapd posture recording (written by the "
                                 "daemon's start_recording with an agent)")
        try:
            skeleton = SkeletonMessage.from_payload(header.get("skeleton"))
        except (ProtocolError, ValueError, TypeError) as exc:
            raise RecordingError(f"{path}: the header's skeleton is not valid: {exc}") from exc
        return cls(path, str(header.get("agent") or skeleton.agent), skeleton)

    def postures(self) -> Iterator[PostureMessage]:
        """Every valid posture in the file, in order."""
        self.damaged, self.cut = 0, False
        with open(self.path, "rb") as f:
            unpacker = _unpacker(f)
            next(unpacker, None)  # the header
            whole = unpacker.tell()  # bytes of whole objects so far
            while True:
                try:
                    payload = next(unpacker)
                    whole = unpacker.tell()
                except StopIteration:
                    # Bytes left over that make no whole object: a cut tail.
                    self.cut = whole < os.fstat(f.fileno()).st_size
                    return
                except (ValueError, msgpack.UnpackException) as exc:
                    self.damaged += 1
                    log.warning("%s: unreadable after posture data (%s): stopped", self.path,
                                exc)
                    return
                try:
                    yield PostureMessage.from_payload(payload)
                except (ProtocolError, ValueError, TypeError) as exc:
                    self.damaged += 1
                    log.info("%s: a damaged posture passed over: %s", self.path, exc)


def _unpacker(f: Any) -> msgpack.Unpacker:
    return msgpack.Unpacker(f, raw=False, strict_map_key=False)


# -- convert -----------------------------------------------------------------------------


def recording_to_bvh(recording: PostureRecordingFile, out: str | os.PathLike[str], *,
                     rate: float | None = None, overwrite: bool = False,
                     target: Any = None) -> RecordingSummary:
    """Write ``recording`` as a BVH (what ``mocapd record-bvh`` would have written live:
    lost postures filled, the frame rate from the stamps unless ``rate``). The file
    appears whole or not at all. FileExistsError without ``overwrite``; ValueError
    (RecordingError, BvhError, SkeletonError) for a recording BVH cannot hold."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(str(out))
    part = out.with_name(f".{out.name}.part")
    recorder = PostureRecorder(part, recording.agent, rate=rate, flush_interval_s=math.inf,
                               target=target)
    try:
        recorder.feed_skeleton(replace(recording.skeleton, agent=recording.agent))
        for posture in recording.postures():
            posture.agent = recording.agent
            recorder.feed_posture(posture)
        summary = recorder.close()
        if not summary.frames:
            raise RecordingError(f"{recording.path}: no posture of {recording.agent} "
                                 "to convert")
        os.replace(part, out)
    finally:
        if part.exists():
            part.unlink()
    return replace(summary, path=out)


# -- replay ------------------------------------------------------------------------------


@dataclass
class ReplaySummary:
    """What a replay published."""

    postures: int = 0
    laps: int = 0
    skeletons: int = 0
    dropped: int = 0
    damaged: int = 0
    seconds: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


class RecordingReplay:
    """Publishes a posture recording on ``endpoint`` (bound as an XPUB, as the daemon's
    publish socket) at its recorded pace times ``speed`` (``inf``: as fast as the socket
    takes them), once or in a loop, under its own agent name or ``agent``.

    ``start()`` binds (zmq.ZMQError: an endpoint in use or not bindable); ``run(stop,
    seconds)`` publishes until the end (no loop), ``seconds``, or ``stop`` is set.
    """

    def __init__(self, recording: PostureRecordingFile, endpoint: str, *,
                 speed: float = 1.0, loop: bool = False, agent: str | None = None,
                 send_hwm: int = 10_000, status_interval_s: float = 1.0,
                 context: zmq.Context | None = None) -> None:
        if not (speed > 0):
            raise ValueError(f"speed must be > 0, not {speed}")
        self.recording = recording
        self.endpoint = endpoint
        self.speed = float(speed)
        self.loop = loop
        self.agent = agent or recording.agent
        self.send_hwm = send_hwm
        self.status_interval_s = status_interval_s
        self._context = context or zmq.Context.instance()
        self._socket: zmq.Socket | None = None
        self._skeleton = replace(recording.skeleton, agent=self.agent)
        self._skeleton_seq = 0
        self._posture_seq = 0
        self._status_seq = 0
        self._started = time.monotonic()
        self._last_status = (self._started, 0)
        self.summary = ReplaySummary()

    def start(self) -> RecordingReplay:
        sock = self._context.socket(zmq.XPUB)
        sock.linger = 0
        sock.sndhwm = self.send_hwm
        sock.setsockopt(zmq.XPUB_VERBOSE, 1)
        try:
            sock.bind(self.endpoint)
        except zmq.ZMQError:
            sock.close(linger=0)
            raise
        self._socket = sock
        self._started = time.monotonic()
        self._last_status = (self._started, 0)
        return self

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close(linger=0)
            self._socket = None

    def __enter__(self) -> RecordingReplay:
        return self.start() if self._socket is None else self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the loop ------------------------------------------------------------------------

    def run(self, stop: threading.Event | None = None,
            seconds: float | None = None) -> ReplaySummary:
        """Publish until the recording ends (or, looping, until ``seconds`` or ``stop``)."""
        stop = stop or threading.Event()
        t0 = time.monotonic()
        deadline = None if seconds is None else t0 + seconds
        self._send_skeleton()
        next_status = t0
        lap_start = t0
        while not stop.is_set():
            first_ns: int | None = None
            last_offset = 0.0
            period = 0.0
            sent_in_lap = 0
            for posture in self.recording.postures():
                stamp = posture.stamps.publish_ns
                if first_ns is None:
                    first_ns = stamp
                offset = 0.0 if stamp is None or first_ns is None else \
                    (stamp - first_ns) / 1e9 / self.speed
                if offset > last_offset:
                    period = offset - last_offset
                last_offset = max(last_offset, offset)
                due = lap_start + offset
                while True:
                    now = time.monotonic()
                    if now >= next_status:
                        self._send_status(now)
                        next_status = now + self.status_interval_s
                    if stop.is_set() or (deadline is not None and now >= deadline):
                        return self._finish(t0)
                    wait = min(due, next_status) - now
                    if deadline is not None:
                        wait = min(wait, deadline - now)
                    if wait <= 0 and now >= due:
                        break
                    self._serve_subscriptions(max(0.0, wait))
                self._send_posture(posture)
                sent_in_lap += 1
            self.summary.damaged += self.recording.damaged
            if sent_in_lap == 0:
                break  # nothing to publish: looping would spin
            self.summary.laps += 1
            if not self.loop:
                break
            # The next lap follows one frame period after this lap's last posture.
            lap_start = lap_start + last_offset + (period or 1.0 / 60.0)
        return self._finish(t0)

    def _finish(self, t0: float) -> ReplaySummary:
        self.summary.seconds = time.monotonic() - t0
        return self.summary

    def _serve_subscriptions(self, timeout: float) -> None:
        """Wait up to ``timeout`` s for subscriptions; a new skeleton subscriber gets the
        skeleton at once (as from the daemon)."""
        assert self._socket is not None
        if not self._socket.poll(int(timeout * 1000), zmq.POLLIN):
            return
        while True:
            try:
                event = self._socket.recv(zmq.NOBLOCK)
            except zmq.Again:
                return
            parsed = topics.parse_subscription(event)
            if parsed and parsed[0] and topics.matching_names(parsed[1], topics.SKELETON,
                                                              [self.agent]):
                self._send_skeleton()

    def _send(self, frame: bytes) -> bool:
        assert self._socket is not None
        try:
            self._socket.send(frame, zmq.NOBLOCK, copy=len(frame) < 65536)
            return True
        except zmq.Again:
            self.summary.dropped += 1
            return False

    def _send_skeleton(self) -> None:
        self._skeleton.seq = self._skeleton_seq
        if self._send(encode(self._skeleton)):
            self._skeleton_seq += 1
            self.summary.skeletons += 1

    def _send_posture(self, posture: PostureMessage) -> None:
        posture.agent = self.agent
        posture.seq = self._posture_seq
        posture.stamps = _moved(posture.stamps)
        try:
            frame = encode(posture)
        except ProtocolError as exc:  # from_payload accepted it: should not happen
            self.summary.damaged += 1
            log.error("posture not published: %s", exc)
            return
        if self._send(frame):
            self._posture_seq += 1
            self.summary.postures += 1

    def _send_status(self, now: float) -> None:
        # The "loop" of a replay is its posture rate since the previous status.
        last_now, last_count = self._last_status
        rate = (self.summary.postures - last_count) / (now - last_now) if now > last_now \
            else 0.0
        self._last_status = (now, self.summary.postures)
        message = StatusMessage(
            seq=self._status_seq, devices=[], agents=[AgentStatus(self.agent)],
            daemon=DaemonStatus(uptime_s=now - self._started, loop_rate_hz=rate,
                                published={"posture": self.summary.postures,
                                           "skeleton": self.summary.skeletons},
                                dropped=self.summary.dropped),
            stamps=Stamps(publish_ns=time.monotonic_ns(), publish_wall_ns=time.time_ns()))
        if self._send(encode(message)):
            self._status_seq += 1


def _moved(stamps: Stamps) -> Stamps:
    """The stamps moved so that the posture is published now: every stage keeps its
    recorded duration."""
    now = time.monotonic_ns()
    if stamps.publish_ns is None:
        return Stamps(publish_ns=now, publish_wall_ns=time.time_ns())
    shift = now - stamps.publish_ns
    moved = {name: (None if getattr(stamps, name) is None else getattr(stamps, name) + shift)
             for name in _MONOTONIC_STAMPS}
    return Stamps(**moved, publish_wall_ns=time.time_ns())
