"""Frozen copy of the Subscriber's receive path before the single-socket blocking receive
and the one-construction Message (``recv_frame``, ``recv``, ``_accept``, ``_count`` as they
were), as functions of the subscriber (the equivalence reference of
``mocapd.protocol.subscriber.Subscriber``). Do not edit."""

from __future__ import annotations

import logging
import time
from typing import Any

from mocapd.protocol.schema import PostureMessage, ProtocolError
from mocapd.protocol.skeleton_message import SkeletonMessage
from mocapd.protocol.subscriber import Message

log = logging.getLogger("mocapd.protocol.subscriber")


def recv_frame(self: Any, timeout: float | None = None) -> bytes | None:
    """The next raw frame (undecoded, not counted), or None after ``timeout`` seconds."""
    if self._closed:
        raise RuntimeError("Subscriber is closed")
    timeout_ms = None if timeout is None else max(0, int(timeout * 1000))
    if len(self._sockets) == 1:
        # The subscriber's own poller: Socket.poll would build a new one per call.
        sock = self._sockets[0]
        if not self._poller.poll(timeout_ms):
            return None
        return sock.recv(copy=True)
    events = dict(self._poller.poll(timeout_ms))
    # Skeleton (keep-all) socket last in the list: serve it first so postures find it cached.
    for sock in reversed(self._sockets):
        if sock in events:
            return sock.recv(copy=True)
    return None


def recv(self: Any, timeout: float | None = None) -> Message | None:
    """The next valid message, or None if none arrives within ``timeout`` seconds.

    ``timeout=None`` waits forever. Invalid frames are counted in ``errors`` and skipped.
    """
    deadline = None if timeout is None else time.monotonic() + timeout
    while True:
        remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
        frame = self.recv_frame(remaining)
        if frame is None:
            return None
        msg = self._accept(frame)
        if msg is not None:
            return msg
        if deadline is not None and time.monotonic() >= deadline:
            return None


def _accept(self: Any, frame: bytes) -> Message | None:
    received_ns = time.monotonic_ns()
    received_wall = time.time_ns()
    try:
        decoded = self.decoder.decode(frame)
    except ProtocolError as exc:
        self.errors[exc.field] += 1
        if self.errors[exc.field] in (1, 10, 100) or self.errors[exc.field] % 1000 == 0:
            log.warning("bad frame from %s dropped (%d so far for %s): %s",
                        self.endpoint, self.errors[exc.field], exc.field, exc)
        return None
    body = decoded.message
    _count(self, decoded.topic, body.seq)
    msg = Message(
        topic=decoded.topic, kind=decoded.kind, name=decoded.name, seq=body.seq, body=body,
        raw=frame, received_ns=received_ns,
    )
    stamps = getattr(body, "stamps", None)
    if stamps is not None:
        msg.stamps = stamps
        if stamps.publish_ns is not None:
            msg.age_ns = received_ns - stamps.publish_ns
        if stamps.publish_wall_ns is not None:
            msg.wall_age_ns = received_wall - stamps.publish_wall_ns
    if isinstance(body, SkeletonMessage):
        self._store_skeleton(body)
    elif isinstance(body, PostureMessage):
        msg.dof = body.dof.astype(self.dtype)
        msg.joints = None if body.joints is None else body.joints.astype(self.dtype)
        msg.actions = body.actions
        msg.skeleton = self._skeleton_for(body)
        if msg.skeleton is not None and msg.skeleton.n_dof != body.dof.shape[0]:
            self.errors["n_dof"] += 1
            log.warning("posture of %s has %d DOF, its skeleton version %d has %d: dropped",
                        body.agent, body.dof.shape[0], body.skeleton_version,
                        msg.skeleton.n_dof)
            return None
    return msg


def _count(self: Any, topic: str, seq: int) -> None:
    self.received[topic] += 1
    last = self._last_seq.get(topic)
    if last is not None:
        if seq > last + 1:
            self.gaps[topic] += seq - last - 1
        elif seq <= last:
            self.restarts[topic] += 1
            log.info("%s: sequence went from %d back to %d (publisher restarted?)",
                     topic, last, seq)
    self._last_seq[topic] = seq
