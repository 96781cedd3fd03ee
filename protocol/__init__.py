"""The network wire format of mocapd (ZeroMQ + msgpack) and the small clients applications use.

Imports only numpy, msgpack and pyzmq (plus ``mocapd.rotations``, numpy only), so an
application needs nothing else. ``docs/protocol.md`` is the normative description.
"""

from mocapd.protocol.codec import Decoded, decode, encode
from mocapd.protocol.control import ControlError, ErrorCode
from mocapd.protocol.control_client import ControlClient, ControlTimeout
from mocapd.protocol.kinematics import bone_transforms, forward_kinematics
from mocapd.protocol.schema import (
    SCHEMA_VERSION,
    ActionInfo,
    ActionStatus,
    AgentStatus,
    DaemonStatus,
    DeviceStatus,
    PostureMessage,
    ProtocolError,
    SensorsMessage,
    Stamps,
    StatusMessage,
)
from mocapd.protocol.skeleton_message import BoneInfo, SkeletonMessage
from mocapd.protocol.subscriber import Message, Subscriber

__all__ = [
    "SCHEMA_VERSION",
    "ActionInfo",
    "ActionStatus",
    "AgentStatus",
    "BoneInfo",
    "ControlClient",
    "ControlError",
    "ControlTimeout",
    "DaemonStatus",
    "Decoded",
    "DeviceStatus",
    "ErrorCode",
    "Message",
    "PostureMessage",
    "ProtocolError",
    "SensorsMessage",
    "SkeletonMessage",
    "Stamps",
    "StatusMessage",
    "Subscriber",
    "bone_transforms",
    "decode",
    "encode",
    "forward_kinematics",
]
