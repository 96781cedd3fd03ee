"""``Bridge``: the daemon's ZeroMQ PUB stream, frame by frame, to every browser's outbox.

One SUB socket subscribes to ``posture.``, ``skeleton.``, ``sensors.`` and ``status``
(``docs/protocol.md``). Each frame is checked with the protocol's decoder: a frame that
breaks the schema is counted by field, logged (rate-limited) and goes to no browser;
a valid one goes to every browser unchanged (the same bytes: ``topic \\0 msgpack``).

Late joiners. The daemon republishes an agent's skeleton when a subscription matching
its topic arrives (its data socket is an XPUB), so the bridge gets every skeleton when
it subscribes, and again when the daemon restarts (ZeroMQ resubscribes on reconnection).
It keeps the latest skeleton of each agent, and the latest status, and puts them first
into the outbox of each browser that connects. A posture whose ``skeleton_version`` is
not the cached one (the skeleton changed and its message was lost) makes the bridge ask
again, without control access, by subscribing to that agent's exact skeleton topic once
more (at most once per second per agent): the daemon answers any new matching
subscription with the skeleton.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from collections import Counter
from typing import Any

import zmq
import zmq.asyncio

from mocapd.protocol import topics
from mocapd.protocol.codec import MAX_FRAME_SIZE, decode
from mocapd.protocol.schema import ProtocolError
from mocapd.protocol.security import ClientKeys, configure_client, load_client_keys
from mocapd.viewer.outbox import Outbox

__all__ = ["DEFAULT_ENDPOINT", "SKELETON_ASK_S", "SUBSCRIPTIONS", "Bridge"]

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp://127.0.0.1:7701"
#: Every kind of the data socket: postures, skeletons, sensor readings, status.
SUBSCRIPTIONS = (
    topics.subscription(topics.POSTURE),
    topics.subscription(topics.SKELETON),
    topics.subscription(topics.SENSORS),
    topics.subscription(topics.STATUS),
)
#: Least seconds between two skeleton requests for one agent.
SKELETON_ASK_S = 1.0
#: Messages ZeroMQ may queue for the bridge (it reads them as they come; beyond this
#: ZeroMQ drops, which shows as sequence gaps in the page).
RCVHWM = 10_000


class Bridge:
    """Subscriber of the daemon's data socket feeding the browsers' outboxes.

    ``run()`` is the reader coroutine (until cancelled); ``attach()`` gives a new
    browser's outbox, already holding the cached skeletons and status; ``detach(box)``
    forgets it. Everything runs on one asyncio loop (ZeroMQ sockets are not thread-safe).
    """

    def __init__(self, endpoint: str = DEFAULT_ENDPOINT, *,
                 curve: ClientKeys | str | os.PathLike[str] | None = None,
                 max_frame_size: int = MAX_FRAME_SIZE) -> None:
        self.endpoint = endpoint
        self.max_frame_size = max_frame_size
        self._keys = (curve if curve is None or isinstance(curve, ClientKeys)
                      else load_client_keys(curve))
        self._context: zmq.asyncio.Context | None = None
        self._socket: zmq.asyncio.Socket | None = None
        self.clients: list[Outbox] = []
        #: agent -> (skeleton_version, frame) of its latest skeleton
        self.skeletons: dict[str, tuple[int, bytes]] = {}
        #: the latest status frame
        self.status: bytes | None = None
        #: valid frames received, by kind
        self.received: Counter[str] = Counter()
        #: bad frames dropped, by the field the decoder named
        self.errors: Counter[str] = Counter()
        #: skeleton requests made (resubscriptions), by agent
        self.skeleton_asks: Counter[str] = Counter()
        self.last_frame_at: float | None = None
        self._asked_at: dict[str, float] = {}
        self.running = asyncio.Event()

    # ------------------------------------------------------------------ clients

    def attach(self) -> Outbox:
        """A new browser's outbox: the cached skeletons and the latest status first."""
        box = Outbox()
        for agent, (_, frame) in self.skeletons.items():
            box.put(topics.skeleton_topic(agent), frame)
        if self.status is not None:
            box.put(topics.STATUS, self.status)
        self.clients.append(box)
        return box

    def detach(self, box: Outbox) -> None:
        """Forget a browser's outbox (closed, so its sender wakes up and ends)."""
        box.close()
        if box in self.clients:
            self.clients.remove(box)

    # ------------------------------------------------------------------ stream

    def open(self) -> None:
        """Create and connect the socket now (zmq.ZMQError for a malformed endpoint);
        ``run()`` opens it itself when this was not called."""
        if self._socket is None:
            self._socket = self._open()

    def _open(self) -> zmq.asyncio.Socket:
        self._context = zmq.asyncio.Context()
        sock = self._context.socket(zmq.SUB)
        sock.linger = 0
        sock.rcvhwm = RCVHWM
        sock.setsockopt(zmq.MAXMSGSIZE, self.max_frame_size)
        if self._keys is not None:
            configure_client(sock, self._keys)
        for prefix in SUBSCRIPTIONS:
            sock.setsockopt(zmq.SUBSCRIBE, prefix)
        try:
            sock.connect(self.endpoint)
        except zmq.ZMQError:
            sock.close(linger=0)
            self._context.term()
            self._context = None
            raise
        return sock

    async def run(self) -> None:
        """Read the stream and feed the outboxes until cancelled (then close the socket).

        ZeroMQ connects in the background and reconnects by itself when the daemon
        restarts, so this never fails for a daemon that is not (yet) there.
        """
        self.open()
        sock = self._socket
        assert sock is not None
        self.running.set()
        try:
            while True:
                self.handle(await sock.recv())
                # A recv that finds a frame waiting completes without yielding: let the
                # browsers' senders run between frames, or a busy stream starves them.
                await asyncio.sleep(0)
        finally:
            self.running.clear()
            self.close()

    def close(self) -> None:
        """Close the socket (idempotent)."""
        if self._socket is not None:
            self._socket.close(linger=0)
            self._socket = None
        if self._context is not None:
            self._context.term()
            self._context = None

    def handle(self, frame: bytes) -> None:
        """Check one frame and hand it to every outbox (dropped and counted if bad)."""
        try:
            decoded = decode(frame, self.max_frame_size)
        except ProtocolError as exc:
            n = self.errors[exc.field] = self.errors[exc.field] + 1
            if n in (1, 10, 100) or n % 1000 == 0:
                log.warning("bad frame from %s dropped (%d so far for %s): %s",
                            self.endpoint, n, exc.field, exc)
            return
        kind, name, message = decoded.kind, decoded.name, decoded.message
        self.received[kind] += 1
        self.last_frame_at = time.monotonic()
        if kind == topics.SKELETON:
            cached = self.skeletons.get(name)
            if cached is None or cached[0] != message.skeleton_version:
                log.info("skeleton of %s: version %d", name, message.skeleton_version)
            self.skeletons[name] = (message.skeleton_version, frame)
        elif kind == topics.POSTURE:
            cached = self.skeletons.get(name)
            if cached is None or cached[0] != message.skeleton_version:
                self._ask_skeleton(name)
        elif kind == topics.STATUS:
            self.status = frame
        for box in self.clients:
            box.put(decoded.topic, frame)

    def _ask_skeleton(self, agent: str) -> None:
        """Subscribe to ``skeleton.<agent>`` once more: the daemon answers with it."""
        now = time.monotonic()
        if self._socket is None or now - self._asked_at.get(agent, -1e9) < SKELETON_ASK_S:
            return
        self._asked_at[agent] = now
        self.skeleton_asks[agent] += 1
        prefix = topics.subscription(topics.SKELETON, agent)
        # The daemon's XPUB reports every subscription; the broad "skeleton." filter
        # already selects the answer, so the exact one is dropped again at once.
        self._socket.setsockopt(zmq.SUBSCRIBE, prefix)
        self._socket.setsockopt(zmq.UNSUBSCRIBE, prefix)
        log.info("posture of %s without its skeleton: asked the daemon again", agent)

    def stats(self) -> dict[str, Any]:
        """Counters for the page and the logs (JSON-able)."""
        age = None if self.last_frame_at is None else time.monotonic() - self.last_frame_at
        return {
            "endpoint": self.endpoint,
            "clients": len(self.clients),
            "received": dict(self.received),
            "errors": dict(self.errors),
            "skeletons": sorted(self.skeletons),
            "last_frame_age_s": None if age is None else round(age, 3),
        }

