"""``Subscriber``: receive postures, skeletons, sensor readings and status from the daemon.

One ZeroMQ SUB socket with exact-topic prefix filters in keep-all mode. With
``conflate=True`` (latest-only) every conflated stream gets its own socket, because
``ZMQ_CONFLATE`` keeps one message per socket, not per topic: each named agent's
postures, and the skeleton topics on a separate keep-all socket so that a skeleton
is never conflated away by the postures that follow it.
"""

from __future__ import annotations

import logging
import math
import os
import struct
import time
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zmq

from mocapd.protocol import topics as topic_names
from mocapd.protocol.codec import MAX_FRAME_SIZE, AnyMessage
from mocapd.protocol.control import ControlError
from mocapd.protocol.posture_decoder import FrameDecoder, _Template
from mocapd.protocol.schema import ActionInfo, PostureMessage, ProtocolError, Stamps
from mocapd.protocol.security import ClientKeys, configure_client, load_client_keys
from mocapd.protocol.skeleton_message import SkeletonMessage

log = logging.getLogger(__name__)

DEFAULT_PUB_ENDPOINT = "tcp://127.0.0.1:7701"
#: RCVHWM of the recorder mode (messages; ZeroMQ's default is 1000).
RECORDER_RCVHWM = 1_000_000
#: Minimum seconds between two ``get_skeleton`` requests for the same agent.
SKELETON_RETRY_S = 1.0
#: How long before a posture stream's next posture is due ``recv`` decodes the stream's
#: last frame again, unused, when it is waiting anyway (``warm_up``): at a tracker's
#: 60-120 Hz the decode's code and data are gone from the caches between two postures,
#: and the real one then runs on warm ones (docs/performance.md). Seconds.
WARM_UP_LEAD_S = 0.002
#: Gaps between two postures of a topic longer than this are a pause, not its interval.
WARM_UP_MAX_INTERVAL_S = 0.5


@dataclass(slots=True)
class Message:
    """One received message.

    For postures: ``dof`` (n_dof,) in the subscriber's dtype, ``gm`` (4,4) float64,
    ``joints`` (n_nodes,3) or None, ``actions``, ``stamps`` and ``skeleton`` (the cached
    skeleton if its version matches the posture's, else None). ``age_ns`` is the host
    monotonic time at reception minus the publish stamp: valid when publisher and
    subscriber share a host (None without a publish stamp); ``wall_age_ns`` does the same
    with wall clocks, for other hosts whose clocks are synchronised.
    """

    topic: str
    kind: str
    name: str | None
    seq: int
    body: AnyMessage
    raw: bytes
    received_ns: int
    age_ns: int | None = None
    wall_age_ns: int | None = None
    dof: np.ndarray | None = None
    joints: np.ndarray | None = None
    actions: list[ActionInfo] = field(default_factory=list)
    stamps: Stamps = field(default_factory=Stamps)
    skeleton: SkeletonMessage | None = None
    _gm: np.ndarray | None = field(default=None, repr=False)

    @property
    def gm(self) -> np.ndarray | None:
        """The Global Motion 4x4 matrix of a posture (built on first use), else None."""
        if self._gm is None and isinstance(self.body, PostureMessage):
            self._gm = self.body.gm
        return self._gm


class Subscriber:
    """SUB client of the daemon's PUB socket.

    ``agents``: None for every agent, or a list of agent names (their posture and
    skeleton topics). ``topics``: kinds (``"posture"``, ``"skeleton"``, ``"sensors"``,
    ``"status"``) and/or exact topics (``"sensors.flock"``). ``conflate``: latest-only
    (``ZMQ_CONFLATE``). ``keep_all``: recorder mode (very high ``RCVHWM``, nothing dropped
    on the subscriber side). ``control``: a ControlClient used to fetch a stale skeleton
    at once (else the subscriber waits for the next ``skeleton.<agent>`` message); such a
    fetch blocks ``recv`` for at most the control client's timeout.

    Counters, per topic: ``received``, ``gaps`` (messages missing by sequence number),
    ``restarts`` (sequence went back: the publisher restarted); ``errors`` by field of the
    first defect (bad frames are logged, counted and skipped).

    ``warm_up`` (one socket only, so not with ``conflate``): while ``recv`` waits, about
    :data:`WARM_UP_LEAD_S` before a posture stream's next posture is due (its last one's
    arrival plus its interval), it decodes the stream's last frame once more and drops
    the result, so that the posture that comes next is decoded on warm caches (about
    half the time of a decode after a frame's idle). It changes no message, counter or
    cache; ``warmed`` counts those decodes.

    Not thread-safe (ZeroMQ sockets are not): use and close it from one thread.
    """

    def __init__(
        self,
        endpoint: str = DEFAULT_PUB_ENDPOINT,
        agents: Iterable[str] | None = None,
        topics: Iterable[str] = (topic_names.POSTURE, topic_names.SKELETON),
        conflate: bool = False,
        context: zmq.Context | None = None,
        *,
        keep_all: bool = False,
        rcvhwm: int | None = None,
        dtype: Any = np.float64,
        control: Any = None,
        curve: ClientKeys | str | os.PathLike[str] | None = None,
        max_frame_size: int = MAX_FRAME_SIZE,
        warm_up: bool = True,
    ) -> None:
        if conflate and keep_all:
            raise ValueError("conflate (latest-only) and keep_all (recorder) exclude each other")
        self.endpoint = endpoint
        self.conflate = conflate
        self.dtype = np.dtype(dtype)
        self.control = control
        self.max_frame_size = max_frame_size
        #: the frames' decoder (postures through per-agent templates)
        self.decoder = FrameDecoder(max_frame_size)
        self._keys = (
            curve if curve is None or isinstance(curve, ClientKeys) else load_client_keys(curve)
        )
        self._own_context = context is None
        self._context = context or zmq.Context()
        self._rcvhwm = RECORDER_RCVHWM if keep_all and rcvhwm is None else rcvhwm
        self.received: Counter[str] = Counter()
        self.gaps: Counter[str] = Counter()
        self.restarts: Counter[str] = Counter()
        self.errors: Counter[str] = Counter()
        self.skeletons: dict[str, SkeletonMessage] = {}
        self._last_seq: dict[str, int] = {}
        self._skeleton_asked: dict[str, tuple[int, float]] = {}
        self._sockets: list[zmq.Socket] = []
        self._poller = zmq.Poller()
        #: the socket when there is one (received from directly), and its RCVTIMEO
        self._single: zmq.Socket | None = None
        self._rcvtimeo = -1
        self._closed = False
        self.warm_up = warm_up
        #: the decodes done to warm the caches (``warm_up``)
        self.warmed = 0
        #: posture topic -> (its last fast-path arrival, monotonic s; its interval or 0.0)
        self._arrivals: dict[str, tuple[float, float]] = {}
        #: when to warm up (monotonic s; inf: not now), and the frame and template then
        self._warm_at = math.inf
        self._warm_frame: bytes = b""
        self._warm_template: _Template | None = None
        try:
            self._open(self._filters(agents, topics))
        except BaseException:
            self.close()
            raise

    @classmethod
    def recorder(cls, endpoint: str = DEFAULT_PUB_ENDPOINT, **kwargs: Any) -> Subscriber:
        """A keep-all subscriber for recording: high RCVHWM, every message kept, gaps counted."""
        return cls(endpoint, keep_all=True, **kwargs)

    # ------------------------------------------------------------------ sockets

    @staticmethod
    def _filters(agents: Iterable[str] | None, wanted: Iterable[str]) -> list[tuple[bytes, bool]]:
        """``(prefix, conflatable)`` per subscription."""
        agent_list = None
        if agents is not None:
            # dict.fromkeys: drop repeats, keep the order.
            agent_list = list(dict.fromkeys(topic_names.validate_name(a, "agents") for a in agents))
        if isinstance(wanted, str):
            wanted = [wanted]
        out: list[tuple[bytes, bool]] = []
        for item in wanted:
            if item in (topic_names.POSTURE, topic_names.SKELETON) and agent_list is not None:
                conflatable = item == topic_names.POSTURE
                out += [(topic_names.subscription(item, a), conflatable) for a in agent_list]
            elif item in topic_names.KINDS:
                out.append((topic_names.subscription(item), item != topic_names.SKELETON))
            else:
                kind, name = topic_names.parse_topic(item)
                out.append((topic_names.subscription(kind, name), kind != topic_names.SKELETON))
        if not out:
            raise ValueError("nothing to subscribe to")
        return out

    def _new_socket(self, conflate: bool) -> zmq.Socket:
        sock = self._context.socket(zmq.SUB)
        sock.linger = 0
        sock.setsockopt(zmq.MAXMSGSIZE, self.max_frame_size)
        if "://[" in self.endpoint:
            sock.ipv6 = True  # tcp://[::1]:PORT: ZeroMQ connects to IPv6 only when asked
        if conflate:
            sock.setsockopt(zmq.CONFLATE, 1)
        if self._rcvhwm is not None:
            sock.rcvhwm = self._rcvhwm
        if self._keys is not None:
            configure_client(sock, self._keys)
        self._sockets.append(sock)
        return sock

    def _open(self, filters: list[tuple[bytes, bool]]) -> None:
        if self.conflate:
            groups = [[prefix] for prefix, conflatable in filters if conflatable]
            keep = [prefix for prefix, conflatable in filters if not conflatable]
            plan = [(g, True) for g in groups] + ([(keep, False)] if keep else [])
        else:
            plan = [([prefix for prefix, _ in filters], False)]
        for prefixes, conflate in plan:
            sock = self._new_socket(conflate)
            for prefix in prefixes:
                sock.setsockopt(zmq.SUBSCRIBE, prefix)
            sock.connect(self.endpoint)
            self._poller.register(sock, zmq.POLLIN)
        if len(self._sockets) == 1:
            self._single = self._sockets[0]

    def close(self) -> None:
        """Close the sockets (and the context if this subscriber made it)."""
        if self._closed:
            return
        self._closed = True
        for sock in self._sockets:
            sock.close(linger=0)
        self._sockets.clear()
        self._single = None
        if self._own_context:
            self._context.term()

    def __enter__(self) -> Subscriber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __iter__(self) -> Iterator[Message]:
        """Messages as they come, until the subscriber is closed."""
        while not self._closed:
            msg = self.recv(timeout=0.5)
            if msg is not None:
                yield msg

    # ------------------------------------------------------------------ receive

    def recv_frame(self, timeout: float | None = None) -> bytes | None:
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

    def recv(self, timeout: float | None = None) -> Message | None:
        """The next valid message, or None if none arrives within ``timeout`` seconds.

        ``timeout=None`` waits forever. Invalid frames are counted in ``errors`` and skipped.
        """
        sock = self._single
        deadline = None if timeout is None else time.monotonic() + timeout
        remaining = timeout
        while True:
            if sock is not None:
                if self._warm_at != math.inf and self.warm_up:
                    remaining = self._warm_until_due(sock, deadline, remaining)
                # recv_frame's one-socket receive written out: a function less per message
                # (and max(0, ...) as a comparison: a builtin call less, run cold at 64 Hz)
                if remaining is None:
                    timeout_ms = -1
                else:
                    timeout_ms = int(remaining * 1000)
                    if timeout_ms < 0:
                        timeout_ms = 0
                if timeout_ms != self._rcvtimeo:
                    sock.rcvtimeo = self._rcvtimeo = timeout_ms
                try:
                    frame = sock.recv(copy=True)
                except zmq.Again:
                    return None
            else:  # several sockets (or closed: recv_frame raises)
                frame = self.recv_frame(remaining)
                if frame is None:
                    return None
            received_ns = time.monotonic_ns()
            received_wall = time.time_ns()
            # The usual message, a posture of the FrameDecoder's last template, read and
            # made here: _accept's posture path written out (a function less per message,
            # run cold at 64 Hz); anything else through _accept.
            decoder = self.decoder
            body = None
            if type(decoder) is FrameDecoder:
                template = decoder._last
                if (type(template) is _Template and type(frame) is bytes
                        and len(frame) <= decoder.max_size and frame.startswith(template.start)):
                    try:
                        body = template.read(frame)
                    except (IndexError, struct.error):  # cut short: _accept says so
                        body = None
            if body is None:
                msg = self._accept(frame, received_ns, received_wall)
                if msg is not None:
                    return msg
            else:
                decoder.fast += 1
                topic = template.topic
                if self.warm_up and sock is not None:
                    self._arrived(topic, frame, template)
                seq = body.seq
                self.received[topic] += 1
                last = self._last_seq.get(topic)
                if last is not None and seq != last + 1:
                    self._sequence_jump(topic, last, seq)
                self._last_seq[topic] = seq
                dof = body.dof
                skeleton = self.skeletons.get(body.agent)
                if skeleton is None or skeleton.skeleton_version != body.skeleton_version:
                    skeleton = None if self.control is None else self._skeleton_for(body)
                if skeleton is None or skeleton.n_dof == dof.shape[0]:
                    stamps = body.stamps
                    publish_ns = stamps.publish_ns
                    publish_wall_ns = stamps.publish_wall_ns
                    joints = body.joints
                    dtype = self.dtype
                    return Message(
                        topic, topic_names.POSTURE, template.name, seq, body, frame, received_ns,
                        None if publish_ns is None else received_ns - publish_ns,
                        None if publish_wall_ns is None else received_wall - publish_wall_ns,
                        dof.astype(dtype), None if joints is None else joints.astype(dtype),
                        body.actions, stamps, skeleton)
                self._wrong_n_dof(body, skeleton)
            if deadline is not None:
                remaining = deadline - time.monotonic()
                if remaining <= 0.0:
                    return None

    def _arrived(self, topic: str, frame: bytes, template: _Template) -> None:
        """A posture ``frame`` of ``topic`` read by ``template`` has come: its stream's
        interval, and when to warm up for the next one (on ``recv``'s clock)."""
        now = time.monotonic()
        last = self._arrivals.get(topic)
        interval = 0.0
        if last is not None:
            gap = now - last[0]
            if 0.0 < gap < WARM_UP_MAX_INTERVAL_S:
                interval = gap if last[1] == 0.0 else 0.9 * last[1] + 0.1 * gap
        self._arrivals[topic] = (now, interval)
        # (a stream faster than twice the lead keeps its caches warm by itself)
        if interval > 2.0 * WARM_UP_LEAD_S:
            self._warm_at = now + interval - WARM_UP_LEAD_S
            self._warm_frame = frame
            self._warm_template = template
        else:
            self._warm_at = math.inf

    def _warm_until_due(self, sock: zmq.Socket, deadline: float | None,
                        remaining: float | None) -> float | None:
        """Wait on ``sock`` until the warm-up time (not past the caller's ``deadline``);
        if no frame came by then, warm up. What is left of the caller's timeout."""
        now = time.monotonic()
        wait = self._warm_at - now
        if wait <= 0.0 or (remaining is not None and wait >= remaining):
            return remaining  # late already (the caller was busy), or the caller's sooner
        self._warm_at = math.inf  # (once per posture)
        if not sock.poll(int(wait * 1000.0)):
            self._warm()
        return None if deadline is None else max(0.0, deadline - time.monotonic())

    def _warm(self) -> None:
        """Decode the last posture frame again as ``recv`` does, and drop it."""
        template = self._warm_template
        if template is None:
            return
        try:
            body = template.read(self._warm_frame)
        except (IndexError, struct.error):
            return
        if body is not None:
            joints = body.joints
            Message(template.topic, topic_names.POSTURE, template.name, body.seq, body,
                    self._warm_frame, 0, None, None, body.dof.astype(self.dtype),
                    None if joints is None else joints.astype(self.dtype), body.actions,
                    body.stamps, None)
            self.warmed += 1

    def _accept(self, frame: bytes, received_ns: int | None = None,
                received_wall: int | None = None) -> Message | None:
        """The Message of ``frame`` received at ``received_ns`` (monotonic) and
        ``received_wall`` (both now if not given), or None if it is dropped."""
        if received_ns is None or received_wall is None:
            received_ns = time.monotonic_ns()
            received_wall = time.time_ns()
        # (recv has tried the last template; the decoder's decode tries the templates too)
        try:
            decoded = self.decoder.decode(frame)
        except ProtocolError as exc:
            self.errors[exc.field] += 1
            if self.errors[exc.field] in (1, 10, 100) or self.errors[exc.field] % 1000 == 0:
                log.warning("bad frame from %s dropped (%d so far for %s): %s",
                            self.endpoint, self.errors[exc.field], exc.field, exc)
            return None
        body, topic, kind, name = decoded.message, decoded.topic, decoded.kind, decoded.name
        seq = body.seq
        # the counters (written out: every message)
        self.received[topic] += 1
        last = self._last_seq.get(topic)
        if last is not None and seq != last + 1:
            self._sequence_jump(topic, last, seq)
        self._last_seq[topic] = seq
        stamps = getattr(body, "stamps", None)
        age_ns = wall_age_ns = None
        if stamps is not None:
            if stamps.publish_ns is not None:
                age_ns = received_ns - stamps.publish_ns
            if stamps.publish_wall_ns is not None:
                wall_age_ns = received_wall - stamps.publish_wall_ns
        if isinstance(body, PostureMessage):
            dof = body.dof
            skeleton = self.skeletons.get(body.agent)
            if skeleton is None or skeleton.skeleton_version != body.skeleton_version:
                skeleton = None if self.control is None else self._skeleton_for(body)
            if skeleton is not None and skeleton.n_dof != dof.shape[0]:
                self._wrong_n_dof(body, skeleton)
                return None
            joints = body.joints
            # (one construction: no default list and Stamps made and replaced)
            return Message(topic, kind, name, seq, body, frame, received_ns,
                           age_ns, wall_age_ns, dof.astype(self.dtype),
                           None if joints is None else joints.astype(self.dtype), body.actions,
                           Stamps() if stamps is None else stamps, skeleton)
        if isinstance(body, SkeletonMessage):
            self._store_skeleton(body)
        msg = Message(topic, kind, name, seq, body, frame, received_ns, age_ns,
                      wall_age_ns)
        if stamps is not None:
            msg.stamps = stamps
        return msg

    def _sequence_jump(self, topic: str, last: int, seq: int) -> None:
        """Count a message ``seq`` of ``topic`` after ``last``, not ``last + 1``."""
        if seq > last:
            self.gaps[topic] += seq - last - 1
        else:
            self.restarts[topic] += 1
            log.info("%s: sequence went from %d back to %d (publisher restarted?)",
                     topic, last, seq)

    def _wrong_n_dof(self, body: PostureMessage, skeleton: SkeletonMessage) -> None:
        """Count and log a posture dropped: its DOF count is not its skeleton's."""
        self.errors["n_dof"] += 1
        log.warning("posture of %s has %d DOF, its skeleton version %d has %d: dropped",
                    body.agent, body.dof.shape[0], body.skeleton_version, skeleton.n_dof)

    # ------------------------------------------------------------------ skeleton cache

    def _store_skeleton(self, skeleton: SkeletonMessage) -> None:
        cached = self.skeletons.get(skeleton.agent)
        if cached is None or cached.skeleton_version != skeleton.skeleton_version:
            log.info("skeleton of %s: version %d", skeleton.agent, skeleton.skeleton_version)
        self.skeletons[skeleton.agent] = skeleton

    def _skeleton_for(self, posture: PostureMessage) -> SkeletonMessage | None:
        cached = self.skeletons.get(posture.agent)
        if cached is not None and cached.skeleton_version == posture.skeleton_version:
            return cached
        if self.control is None:
            return None  # the daemon republishes skeleton.<agent> on change: wait for it
        asked = self._skeleton_asked.get(posture.agent)
        now = time.monotonic()
        if asked and asked[0] == posture.skeleton_version and now - asked[1] < SKELETON_RETRY_S:
            return None
        self._skeleton_asked[posture.agent] = (posture.skeleton_version, now)
        try:
            fetched = self.control.get_skeleton(posture.agent)
        except (ControlError, ProtocolError, TimeoutError) as exc:
            log.warning("could not fetch the skeleton of %s: %s", posture.agent, exc)
            return None
        self._store_skeleton(fetched)
        return fetched if fetched.skeleton_version == posture.skeleton_version else None

    def skeleton(self, agent: str) -> SkeletonMessage | None:
        """The cached skeleton of ``agent`` (latest version seen), if any."""
        return self.skeletons.get(agent)
