"""EgoGuide wire protocol v1: messages, the msgpack envelope, transports, clock sync, authentication.

This package imports nothing else of EgoGuide. Public entry points::

    from egoguide.protocol import encode, decode, ProtocolError
    data = encode(msg, key=None)        # bytes
    msg = decode(data, key=None)        # a message dataclass, or ProtocolError
"""

from egoguide.protocol.auth import ReplayWindow, generate_key, load_key
from egoguide.protocol.codec import (
    PROTOCOL_MAJOR,
    PROTOCOL_MINOR,
    SPEC_VERSION,
    Encoder,
    Envelope,
    decode,
    decode_envelope,
    encode,
    new_epoch,
)
from egoguide.protocol.errors import (
    AuthError,
    FieldError,
    FragmentError,
    ImageError,
    NonFiniteError,
    OversizeError,
    ProtocolError,
    QuaternionError,
    ReplayError,
    TextFormatError,
    TruncatedError,
    UnknownTypeError,
    VersionError,
)
from egoguide.protocol.exumi import format_exumi, is_exumi, parse_exumi
from egoguide.protocol.limits import DEFAULT_LIMITS, Limits
from egoguide.protocol.messages import (
    MESSAGE_TYPES,
    Buttons,
    DeviceInfo,
    DeviceStatus,
    EdgeFrame,
    Guidance,
    HeadsetPacket,
    Heartbeat,
    Missing,
    RecorderEvent,
    RobotCommand,
    RobotState,
    RobotTarget,
    TaskList,
    TimeSyncReply,
    TimeSyncRequest,
)
from egoguide.protocol.types import Image, Pose, jpeg_size

__all__ = [
    "PROTOCOL_MAJOR", "PROTOCOL_MINOR", "SPEC_VERSION", "Encoder", "Envelope", "decode", "decode_envelope",
    "encode", "new_epoch", "ReplayWindow", "generate_key", "load_key", "AuthError", "FieldError",
    "FragmentError", "ImageError", "NonFiniteError", "OversizeError", "ProtocolError", "QuaternionError",
    "ReplayError", "TextFormatError", "TruncatedError", "UnknownTypeError", "VersionError", "format_exumi",
    "is_exumi", "parse_exumi", "DEFAULT_LIMITS", "Limits", "MESSAGE_TYPES", "Buttons", "DeviceInfo",
    "DeviceStatus", "EdgeFrame", "Guidance", "HeadsetPacket", "Heartbeat", "Missing", "RecorderEvent",
    "RobotCommand", "RobotState", "RobotTarget", "TaskList", "TimeSyncReply", "TimeSyncRequest", "Image",
    "Pose", "jpeg_size",
]
