"""Scale-out: a ZeroMQ XSUB/XPUB relay from several daemons to many subscribers.

The XSUB socket connects to every daemon's data endpoint, the XPUB socket binds the
endpoint subscribers connect to. Data frames flow down (daemons -> subscribers)
unchanged, one ZeroMQ frame each as ``docs/protocol.md`` requires; subscriptions flow up
(subscribers -> daemons), so a daemon only sends what someone downstream asked for.
The XPUB is ``XPUB_VERBOSE``: every subscription reaches the daemons, also one already
made by another subscriber, so that a late joiner behind the relay still makes the daemon
republish the skeletons it asks for (``docs/protocol.md`` 4.2).

The forwarding is libzmq's own proxy (``zmq.proxy_steerable``, in C, without the GIL):
a Python loop tops out near 10,000 messages per second on this machine, the C proxy is
not the limit. Its REP control socket (inproc) gives the counters (``STATISTICS``) and a
clean stop (``TERMINATE``); nothing spins, the proxy blocks until traffic or a command
arrives. Agent names must be unique across the daemons, so that topics stay distinct.
"""

from __future__ import annotations

import logging
import struct
import threading
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import zmq

from mocapd.protocol.security import (
    AUTHORIZED_DIR,
    ClientKeys,
    ServerKeys,
    check_bind,
    configure_client,
    configure_server,
    start_authenticator,
)

__all__ = ["Relay", "RelayStats"]

log = logging.getLogger(__name__)

#: Send high-water mark of the XPUB (messages per subscriber): a stuck subscriber loses
#: messages (ZeroMQ drops them) instead of growing the relay's memory.
DEFAULT_SNDHWM = 10_000
#: Seconds to wait for the proxy's answer to a control command.
CONTROL_TIMEOUT_S = 2.0


@dataclass(slots=True)
class RelayStats:
    """Counters of a relay since its start (libzmq's proxy statistics).

    ``messages`` and ``bytes``: data frames received from the daemons; ``forwarded``:
    frames handed to the subscribers' XPUB (ZeroMQ then drops, per subscriber, what a
    full queue cannot take); ``subscriptions``: subscription and unsubscription messages
    passed up to the daemons.
    """

    messages: int = 0
    bytes: int = 0
    forwarded: int = 0
    subscriptions: int = 0


class Relay:
    """Forward the data of ``upstream`` daemon endpoints to subscribers of ``bind``.

    ``server_keys`` (with ``authorized_dir``) make the XPUB a CURVE server that accepts
    only the clients whose public keys are in that folder; binding off loopback needs
    them (:func:`~mocapd.protocol.security.check_bind`). ``upstream_keys`` make the XSUB
    a CURVE client of daemons that require it. ``endpoint`` is the bound address (with
    the port ZeroMQ chose for ``tcp://127.0.0.1:0``).

    :meth:`start` runs the proxy in a thread; :meth:`run` runs it in the caller's. Either
    way :meth:`stop` (from another thread) ends it and closes the sockets.
    """

    def __init__(self, upstream: Sequence[str], bind: str, *,
                 context: zmq.Context | None = None, server_keys: ServerKeys | None = None,
                 authorized_dir: str | None = None, upstream_keys: ClientKeys | None = None,
                 sndhwm: int = DEFAULT_SNDHWM) -> None:
        if not upstream:
            raise ValueError("a relay needs at least one upstream endpoint")
        check_bind(bind, server_keys)
        self.upstream = list(upstream)
        self._final: RelayStats | None = None
        self._own_context = context is None
        self._context = context or zmq.Context()
        self._auth = None
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._done = threading.Event()
        self._lock = threading.Lock()  # the requester socket is used by one thread at a time
        control_address = f"inproc://mocapd-relay-{uuid.uuid4().hex}"
        self._proxy_sockets: list[zmq.Socket] = []
        self._requester: zmq.Socket | None = None
        try:
            if server_keys is not None:
                self._auth = start_authenticator(self._context, authorized_dir or AUTHORIZED_DIR)
            self._xpub = self._socket(zmq.XPUB)
            self._xpub.setsockopt(zmq.XPUB_VERBOSE, 1)
            self._xpub.sndhwm = sndhwm
            if server_keys is not None:
                configure_server(self._xpub, server_keys)
            self._xpub.bind(bind)
            self.endpoint = self._xpub.getsockopt_string(zmq.LAST_ENDPOINT) or bind
            self._xsub = self._socket(zmq.XSUB)
            if upstream_keys is not None:
                configure_client(self._xsub, upstream_keys)
            for endpoint in self.upstream:
                self._xsub.connect(endpoint)
            self._control = self._socket(zmq.REP)
            self._control.bind(control_address)
            self._requester = self._context.socket(zmq.REQ)
            self._requester.linger = 0
            self._requester.connect(control_address)
        except BaseException:
            self._close_sockets()
            self._close_context()
            raise

    def _socket(self, kind: int) -> zmq.Socket:
        sock = self._context.socket(kind)
        sock.linger = 0
        self._proxy_sockets.append(sock)
        return sock

    # ------------------------------------------------------------------ running

    def run(self) -> None:
        """Forward until :meth:`stop` (blocking); the proxy owns the sockets meanwhile."""
        log.info("relay: %s -> %s", ", ".join(self.upstream), self.endpoint)
        self._running.set()
        try:
            zmq.proxy_steerable(self._xsub, self._xpub, None, self._control)
        except zmq.ContextTerminated:
            pass
        finally:
            self._close_sockets()
            self._done.set()
        log.info("relay stopped")

    def start(self) -> Relay:
        """Run the proxy in a background thread (returns self)."""
        if self._thread is not None:
            raise RuntimeError("relay already started")
        self._thread = threading.Thread(target=self.run, name="mocapd-relay", daemon=True)
        self._thread.start()
        self._running.wait(CONTROL_TIMEOUT_S)
        return self

    @property
    def running(self) -> bool:
        """Whether the proxy is forwarding (started and not yet stopped)."""
        return self._running.is_set() and not self._done.is_set()

    def _command(self, command: bytes) -> list[bytes] | None:
        """Send a command to the proxy's control socket; its reply, or None on timeout."""
        with self._lock:
            if self._requester is None or not self._running.is_set() or self._done.is_set():
                return None
            self._requester.send(command)
            if not self._requester.poll(int(CONTROL_TIMEOUT_S * 1000)):
                log.warning("relay: no answer to %s", command.decode())
                # A REQ that lost its reply cannot send again: replace it.
                self._requester.close(linger=0)
                self._requester = None
                return None
            return self._requester.recv_multipart()

    @property
    def stats(self) -> RelayStats:
        """The counters now (the last ones taken once the relay stopped)."""
        if self._final is not None:
            return self._final
        parts = self._command(b"STATISTICS")
        if parts is None or len(parts) != 8:
            return RelayStats()
        # Eight native uint64: frontend (XSUB) received messages, bytes, sent messages,
        # bytes; backend (XPUB) received messages, bytes, sent messages, bytes.
        values = [struct.unpack("=Q", p)[0] for p in parts]
        return RelayStats(messages=values[0], bytes=values[1], forwarded=values[6],
                          subscriptions=values[4])

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the proxy (from another thread than :meth:`run`'s) and close everything.
        Idempotent."""
        if self._final is None:
            self._final = self.stats
            self._command(b"TERMINATE")
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.warning("relay thread did not stop within %.1f s", timeout)
                return
        elif self._running.is_set():
            self._done.wait(timeout)
        else:
            self._close_sockets()  # never ran
        with self._lock:
            if self._requester is not None:
                self._requester.close(linger=0)
                self._requester = None
        self._close_context()

    def _close_sockets(self) -> None:
        for sock in self._proxy_sockets:
            sock.close(linger=0)
        self._proxy_sockets.clear()

    def _close_context(self) -> None:
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
        if self._own_context and not self._proxy_sockets and self._requester is None:
            self._context.term()
            self._own_context = False

    def __enter__(self) -> Relay:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()
