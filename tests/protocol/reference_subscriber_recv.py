"""Frozen copy of the Subscriber's ``recv_frame`` and ``recv`` before the one-socket receive
was written out in ``recv``, as functions of the subscriber (the equivalence reference of
``mocapd.protocol.subscriber.Subscriber.recv``). Do not edit."""

from __future__ import annotations

import time
from typing import Any

import zmq

from mocapd.protocol.subscriber import Message


def recv_frame(self: Any, timeout: float | None = None) -> bytes | None:
    """The next raw frame (undecoded, not counted), or None after ``timeout`` seconds."""
    if self._closed:
        raise RuntimeError("Subscriber is closed")
    timeout_ms = -1 if timeout is None else max(0, int(timeout * 1000))
    if self._single is not None:
        # One socket: a blocking recv with a receive timeout, not a poll then a recv
        # (half the system calls per message; the option set only when it changes).
        sock = self._single
        if timeout_ms != self._rcvtimeo:
            sock.rcvtimeo = self._rcvtimeo = timeout_ms
        try:
            return sock.recv(copy=True)
        except zmq.Again:
            return None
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
    if timeout is None:
        while True:
            frame = self.recv_frame(None)
            if frame is None:
                return None
            msg = self._accept(frame)
            if msg is not None:
                return msg
    deadline = time.monotonic() + timeout
    remaining = timeout
    while True:
        frame = self.recv_frame(remaining)
        if frame is None:
            return None
        msg = self._accept(frame)
        if msg is not None:
            return msg
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:
            return None
