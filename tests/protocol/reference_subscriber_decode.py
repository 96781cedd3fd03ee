"""Frozen copy of the frame decoding the Subscriber ran before the template decoder:
``mocapd.protocol.codec.decode`` as it was (the equivalence reference of
``mocapd.protocol.posture_decoder.FrameDecoder``). Do not edit."""

from __future__ import annotations

from mocapd.protocol import topics
from mocapd.protocol.codec import (
    MAX_FRAME_SIZE,
    MESSAGE_TYPES,
    Decoded,
    _split_and_parse,
    unpack,
)
from mocapd.protocol.schema import ProtocolError


def decode(frame: bytes, max_size: int = MAX_FRAME_SIZE) -> Decoded:
    """Parse and validate one frame. Any defect raises ProtocolError naming the field."""
    if len(frame) > max_size:
        raise ProtocolError("frame", f"{len(frame)} bytes is over the limit of {max_size}")
    topic, kind, name, body = _split_and_parse(frame)
    message = MESSAGE_TYPES[kind].from_payload(unpack(body, max_size=max_size))
    if message.name != name:
        field = "device" if kind == topics.SENSORS else "agent"
        raise ProtocolError(field, f"{message.name!r} does not match topic {topic!r}")
    return Decoded(topic=topic, kind=kind, name=name, message=message)
