"""The data socket: one ZeroMQ XPUB that binds and publishes single-frame messages.

Every message is ``topic + b"\\0" + msgpack`` (``mocapd.protocol.codec.encode``), so a
latest-only subscriber can set ``CONFLATE``. Postures and sensors frames are encoded
from per-agent and per-device templates (``mocapd.protocol.posture_encoder``: the same
bytes with fewer Python and numpy calls); a posture recording gets the sent payload as
it is. Sequence numbers are kept per topic and only advance for a message that was
really handed to ZeroMQ, so they stay contiguous (``sensors.<device>`` carries the
device's own frame numbers instead).
The socket has a send high-water mark: ZeroMQ drops messages for a subscriber whose
queue is full instead of blocking, so a slow or stuck subscriber never slows the loop
and the daemon's memory stays bounded (about ``send_hwm`` messages per subscriber).

``XPUB_VERBOSE`` reports every subscription; a subscription that matches
``skeleton.<agent>`` makes the loop republish that skeleton (late joiners,
``docs/protocol.md`` 4.2). Used by the loop thread only.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from pathlib import Path
from typing import Any, BinaryIO

import msgpack
import numpy as np
import zmq

from mocapd.protocol import topics
from mocapd.protocol.codec import encode, pack
from mocapd.protocol.control import Prepacked, map_header
from mocapd.protocol.posture_encoder import PostureEncoder, SensorsEncoder
from mocapd.protocol.schema import (
    ActionInfo,
    PostureMessage,
    ProtocolError,
    SensorsMessage,
    Stamps,
    StatusMessage,
)
from mocapd.protocol.skeleton_message import SkeletonMessage
from mocapd.protocol.topics import parse_subscription
from mocapd.rotations import matrix_to_quat_single

log = logging.getLogger(__name__)

#: ``zmq.NOBLOCK`` as a plain int and the posture kind, bound once (every posture)
_NOBLOCK = int(zmq.NOBLOCK)
_POSTURE = topics.POSTURE


class _PackedSkeleton:
    """One agent's skeleton payload, built, validated and packed once per skeleton version:
    publishing it or answering ``get_skeleton`` only packs the ``seq`` field anew."""

    def __init__(self, skeleton: Any, agent: str, tree: Any = None) -> None:
        self.key = (id(skeleton), int(skeleton.version), id(tree))
        #: the payload with ``seq`` 0 (what a recording's header holds)
        bones = _bone_layout(skeleton) if tree is None else tree
        self.payload = SkeletonMessage.from_skeleton(skeleton, agent, bones=bones).to_payload()
        pairs = [(k, pack(k) + pack(v)) for k, v in self.payload.items()]
        at = [k for k, _ in pairs].index("seq")
        self._head = map_header(len(pairs)) + b"".join(b for _, b in pairs[:at]) + pack("seq")
        self._tail = b"".join(b for _, b in pairs[at + 1:])

    def packed(self, seq: int) -> bytes:
        return self._head + pack(int(seq)) + self._tail


def _bone_layout(skeleton: Any) -> Any:
    """The skeleton's bone tree (listed in its skeleton message), or None if it has none."""
    from mocapd.io.bvh import BvhError
    from mocapd.io.retarget_bones import bone_layout

    try:
        return bone_layout(skeleton)
    except (BvhError, AttributeError):
        return None


POSTURE_RECORDING_FORMAT = "mocapd-postures"
POSTURE_RECORDING_VERSION = 1


class PostureRecording:
    """An agent's postures written to a file: a msgpack stream.

    The first object is a header map ``{"format": "mocapd-postures", "version": 1,
    "agent": str, "skeleton": <skeleton payload>}``, then one posture payload map
    (``docs/protocol.md`` 4.1) per published posture, exactly as sent. Read it with
    ``msgpack.Unpacker(file, raw=False)``. Writes are buffered; a crash loses at most
    the buffer's tail, every complete object before it stays readable.
    """

    def __init__(self, path: Path, agent: str, skeleton_payload: dict[str, Any]) -> None:
        self.path = Path(path)
        self.agent = agent
        self.written = 0
        self.errors = 0
        self._file: BinaryIO = open(self.path, "xb")  # noqa: SIM115 - closed by close()
        self._file.write(pack({"format": POSTURE_RECORDING_FORMAT,
                               "version": POSTURE_RECORDING_VERSION, "agent": agent,
                               "skeleton": skeleton_payload}))

    def write(self, payload: dict[str, Any]) -> None:
        """Append one posture payload map."""
        self.write_packed(pack(payload))

    def write_packed(self, packed: bytes) -> None:
        """Append one posture payload already packed (the bytes of a published frame)."""
        try:
            self._file.write(packed)
            self.written += 1
        except (OSError, ValueError) as exc:
            self.errors += 1
            if self.errors == 1:
                log.error("posture recording %s failed: %s", self.path, exc)

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()


class Publisher:
    """The daemon's XPUB socket, its per-topic sequence numbers and its counters."""

    def __init__(self, socket: zmq.Socket) -> None:
        self.socket = socket
        # Postures and sensors frames through the socket's own send, without pyzmq's
        # Python layer above it (routing ids and groups, unused here), unless the socket
        # is of a class that has its own send.
        self._frame_send = (super(zmq.Socket, socket).send
                            if isinstance(socket, zmq.Socket)
                            and type(socket).send is zmq.Socket.send else socket.send)
        #: a send was made since the loop last asked the socket for subscriptions: a send
        #: processes the socket's commands, which can take the wake-up of its descriptor
        #: (``zmq.FD``) that a subscription arriving then would have given
        self.sent = False
        self._seq: dict[str, int] = {}
        #: messages published by kind (posture, skeleton, sensors, status)
        self.published: Counter[str] = Counter()
        #: messages ZeroMQ refused to queue (EAGAIN) or that failed to encode
        self.dropped = 0
        self.encode_errors = 0
        self.recordings: dict[str, list[PostureRecording]] = {}
        #: per agent, the bone tree of a target rig its bones are sent on (set_bones)
        self.bone_trees: dict[str, Any] = {}
        #: skeleton payloads built and encoded (once per agent and skeleton version)
        self.skeleton_encodes = 0
        self._skeletons: dict[str, _PackedSkeleton] = {}
        #: per agent, its posture frames' template encoder
        self._posture_encoders: dict[str, PostureEncoder] = {}
        #: per agent, the arguments of its last posture's live encoding (None: it took
        #: the message's way), for :meth:`rehearse`
        self._last_live: dict[str, tuple[Any, ...] | None] = {}
        #: per device, its sensors frames' template encoder
        self._sensors_encoders: dict[str, SensorsEncoder] = {}

    @classmethod
    def bind(cls, context: zmq.Context, endpoint: str, send_hwm: int,
             curve: Any = None) -> Publisher:
        """A bound XPUB socket (CURVE server when ``curve`` keys are given)."""
        from mocapd.protocol.security import configure_server

        sock = context.socket(zmq.XPUB)
        sock.linger = 0
        sock.sndhwm = send_hwm
        sock.setsockopt(zmq.XPUB_VERBOSE, 1)
        if curve is not None:
            configure_server(sock, curve)
        try:
            sock.bind(endpoint)
        except zmq.ZMQError:
            sock.close(linger=0)
            raise
        return cls(sock)

    def close(self) -> None:
        for recs in self.recordings.values():
            for rec in recs:
                rec.close()
        self.recordings.clear()
        self.socket.close(linger=0)

    def next_seq(self, topic: str) -> int:
        return self._seq.get(topic, 0)

    def _send(self, kind: str, topic: str, message: Any) -> bool:
        try:
            frame = encode(message)
        except ProtocolError as exc:
            self.encode_errors += 1
            self.dropped += 1
            log.error("not published on %s (invalid message): %s", topic, exc)
            return False
        return self._send_frame(kind, topic, frame)

    def _send_frame(self, kind: str, topic: str, frame: bytes) -> bool:
        try:
            self.sent = True
            self._frame_send(frame, zmq.NOBLOCK, len(frame) < 65536)
        except zmq.Again:
            self.dropped += 1
            return False
        self._seq[topic] = self._seq.get(topic, 0) + 1
        self.published[kind] += 1
        return True

    # -- messages ------------------------------------------------------------------------

    def posture(self, agent: str, skeleton_version: int, dof: np.ndarray, gm: np.ndarray,
                joints: np.ndarray | None, actions: list[ActionInfo], stamps: Stamps,
                bones: tuple[Any, ...] | None = None,
                timecode: tuple[str, int, str] | None = None, checked: bool = False) -> bool:
        """Publish one posture; ``stamps.publish_ns`` is taken here, just before encoding.
        ``bones``: (root position, local quaternions, bone indices or None, rig name or
        None), if sent; ``timecode``: (label, frame number, rate name), if any;
        ``checked``: ``dof`` and ``joints`` passed the encoder's finiteness and magnitude
        test where they were computed (:meth:`PostureEncoder.encode_live`'s)."""
        # subscripts rather than dict.get calls (every posture; a miss only once)
        try:
            encoder = self._posture_encoders[agent]
        except KeyError:
            encoder = self._posture_encoders[agent] = PostureEncoder(agent)
        topic = encoder.topic
        stamps.publish_ns = time.monotonic_ns()
        stamps.publish_wall_ns = time.time_ns()
        try:
            seq = self._seq[topic]
        except KeyError:
            seq = 0
        # The usual posture straight to its frame; the message only for the others.
        frame = None
        if bones is None and timecode is None:
            live = (seq, skeleton_version, dof, gm, joints, actions, stamps, checked)
            frame = encoder.encode_live(*live)
            self._last_live[agent] = live if frame is not None else None
        if frame is None:
            message = PostureMessage(
                agent=agent, seq=seq, skeleton_version=skeleton_version, dof=dof,
                gm_position=gm[:3, 3], gm_quaternion=matrix_to_quat_single(gm[:3, :3]),
                joints=joints, actions=actions, stamps=stamps,
            )
            if bones is not None:
                (message.bones_root, message.bones, message.bone_indices,
                 message.bones_rig) = bones
            if timecode is not None:
                message.timecode, message.frame, message.timecode_rate = timecode
            try:  # (no helper call in the way)
                frame = encoder.encode(message)
            except ProtocolError as exc:
                self._refused(encoder, exc)
                for rec in self.recordings.get(agent, ()):
                    rec.errors += 1
                return False
        # _send_frame written out (every posture)
        try:
            self.sent = True
            self._frame_send(frame, _NOBLOCK, len(frame) < 65536)
        except zmq.Again:
            self.dropped += 1
            sent = False
        else:
            self._seq[topic] = seq + 1
            self.published[_POSTURE] += 1
            sent = True
        recordings = self.recordings.get(agent) if self.recordings else None
        if recordings:
            payload = frame[len(encoder.prefix):]  # the payload exactly as sent
            for rec in recordings:
                rec.write_packed(payload)
        return sent

    def rehearse(self, agent: str) -> None:
        """Encode ``agent``'s last posture again, if its encoding took the live path, and
        drop the frame (the loop's warm-up: the encoding's code back in the caches);
        nothing sent or counted."""
        live = self._last_live.get(agent)
        if live is not None:
            encoder = self._posture_encoders[agent]
            fast = encoder.fast
            encoder.encode_live(*live)
            encoder.fast = fast

    def sensors(self, frame: Any) -> bool:
        encoder = self._sensors_encoders.get(frame.device)
        if encoder is None:
            encoder = self._sensors_encoders[frame.device] = SensorsEncoder(frame.device)
        topic = encoder.topic
        stamps = Stamps(receive_ns=frame.received_ns or None,
                        decode_ns=frame.decoded_ns or None,
                        publish_ns=time.monotonic_ns(), publish_wall_ns=time.time_ns())
        # seq is the device's frame sequence number (protocol 4.3): a frame the hand-over
        # had to drop shows as a gap.
        message = SensorsMessage.from_sensor_frame(frame, stamps=stamps)
        try:
            encoded = encoder.encode(message)
        except ProtocolError as exc:
            self._refused(encoder, exc)
            return False
        return self._send_frame(topics.SENSORS, topic, encoded)

    def _refused(self, encoder: Any, exc: ProtocolError) -> None:
        """A malformed message ``encoder`` refused with ``exc``: counted, logged, dropped."""
        self.encode_errors += 1
        self.dropped += 1
        log.error("not published on %s (invalid message): %s", encoder.topic, exc)

    def _packed_skeleton(self, agent: str, skeleton: Any) -> _PackedSkeleton:
        cached = self._skeletons.get(agent)
        tree = self.bone_trees.get(agent)
        if cached is None or cached.key != (id(skeleton), int(skeleton.version), id(tree)):
            cached = self._skeletons[agent] = _PackedSkeleton(skeleton, agent, tree)
            self.skeleton_encodes += 1
        return cached

    def skeleton(self, agent: str, skeleton: Any) -> bool:
        """Publish the skeleton (encoded once per skeleton version); True when sent."""
        topic = topics.skeleton_topic(agent)
        try:
            cached = self._packed_skeleton(agent, skeleton)
        except ProtocolError as exc:
            self.encode_errors += 1
            self.dropped += 1
            log.error("not published on %s (invalid message): %s", topic, exc)
            return False
        frame = topic.encode("ascii") + topics.TERMINATOR + cached.packed(self.next_seq(topic))
        try:
            self.sent = True
            self.socket.send(frame, zmq.NOBLOCK, copy=len(frame) < 65536)
        except zmq.Again:
            self.dropped += 1
            return False
        self._seq[topic] = self._seq.get(topic, 0) + 1
        self.published[topics.SKELETON] += 1
        return True

    def skeleton_payload(self, agent: str, skeleton: Any) -> Prepacked:
        """The skeleton payload, packed (the ``get_skeleton`` result), from the cache."""
        seq = max(0, self.next_seq(topics.skeleton_topic(agent)) - 1)
        return Prepacked(self._packed_skeleton(agent, skeleton).packed(seq))

    def skeleton_header(self, agent: str, skeleton: Any) -> dict[str, Any]:
        """The skeleton payload as a map (a posture recording's header), from the cache."""
        return self._packed_skeleton(agent, skeleton).payload

    def status(self, message: StatusMessage, extras: dict[str, Any] | None = None,
               daemon_extras: dict[str, Any] | None = None) -> bool:
        """Publish a status message; ``extras`` are added per agent, ``daemon_extras`` to
        ``daemon`` (minor-version fields)."""
        message.seq = self.next_seq(topics.STATUS)
        message.stamps = Stamps(publish_ns=time.monotonic_ns(), publish_wall_ns=time.time_ns())
        if not extras and not daemon_extras:
            return self._send(topics.STATUS, topics.STATUS, message)
        try:
            payload = status_payload(message, extras or {}, daemon_extras)
        except ProtocolError as exc:
            log.error("status not published: %s", exc)
            self.dropped += 1
            return False
        frame = topics.STATUS.encode() + topics.TERMINATOR + pack(payload)
        try:
            self.sent = True
            self.socket.send(frame, zmq.NOBLOCK)
        except zmq.Again:
            self.dropped += 1
            return False
        self._seq[topics.STATUS] = message.seq + 1
        self.published[topics.STATUS] += 1
        return True

    # -- subscriptions -------------------------------------------------------------------

    def subscriptions(self) -> list[bytes]:
        """The prefixes of the subscriptions reported since the last call (non-blocking)."""
        out = []
        while True:
            try:
                event = self.socket.recv(zmq.NOBLOCK)
            except zmq.Again:
                return out
            parsed = parse_subscription(event)
            if parsed is not None and parsed[0]:
                out.append(parsed[1])


def status_payload(message: StatusMessage, extras: dict[str, Any],
                   daemon_extras: dict[str, Any] | None = None) -> dict[str, Any]:
    """The status payload with per-agent extra fields and extra ``daemon`` fields (readers
    ignore unknown fields)."""
    payload = message.to_payload()
    for entry in payload["agents"]:
        entry.update(extras.get(entry["name"], {}))
    if daemon_extras:
        payload["daemon"].update(daemon_extras)
    return payload


def read_posture_recording(path: str | Path) -> tuple[dict[str, Any], list[PostureMessage]]:
    """The header and the postures of a posture recording."""
    with open(path, "rb") as f:
        unpacker = msgpack.Unpacker(f, raw=False, strict_map_key=False)
        header = next(unpacker)
        if not isinstance(header, dict) or header.get("format") != POSTURE_RECORDING_FORMAT:
            raise ValueError(f"{path}: not a mocapd posture recording")
        return header, [PostureMessage.from_payload(p) for p in unpacker]
