"""The plain-text pose datagrams of the exUMI Quest app, so an existing exUMI rig works unchanged.

    EE,<Y|N>,<x>,<y>,<z>,<qx>,<qy>,<qz>,<qw>

as sent by exUMI's Unity app (``MainDataRecorder.SendHeadWristPose``: UTF-8 text, one datagram about
every 10 ms, to UDP port 12346). ``Y``/``N`` is the app's recording toggle (the controller's X/Y
button); the seven numbers are the wrist (controller) position in metres and its rotation quaternion
in Unity's world frame, formatted by C#'s ``float.ToString()``. See SPEC.md §9.

Unity's frame is left-handed (x right, y up, z forward); EgoGuide poses use the right-handed OpenXR
convention (x right, y up, z backward), so z is mirrored: position (x, y, -z), quaternion
(-qx, -qy, qz, qw). The mapping is its own inverse; ``format_exumi`` applies it the other way.

exUMI streams only the wrist pose, so the resulting ``HeadsetPacket`` carries an identity head pose with
``head_valid=False``. The app sends no time stamp: the receive time (receiver's clock) stands in.
"""

from __future__ import annotations

import re

from egoguide.protocol.errors import OversizeError, TextFormatError
from egoguide.protocol.limits import DEFAULT_LIMITS, Limits
from egoguide.protocol.messages import HeadsetPacket
from egoguide.protocol.types import Pose, pose_from_wire

EXUMI_PORT = 12346
MAX_TEXT = 256
# A decimal number as C# prints a float ("0.1234567", "-1.5E-05"); no "NaN", "∞", hex or underscores.
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")


def is_exumi(data: bytes | bytearray | memoryview) -> bool:
    """Whether a datagram looks like an exUMI pose line (starts with ``EE,``)."""
    return bytes(data[:3]) == b"EE,"


def parse_exumi(data: bytes | bytearray | memoryview, recv_t_ns: int, limits: Limits = DEFAULT_LIMITS,
                recording: bool | None = None) -> HeadsetPacket:
    """One exUMI datagram -> ``HeadsetPacket`` stamped ``recv_t_ns``. Raises ``ProtocolError`` subclasses:
    ``OversizeError`` (longer than 256 bytes), ``TextFormatError`` (not the format above),
    ``QuaternionError`` (rotation not unit within ``limits.quaternion_tolerance``).

    ``recording``: None (the default) takes the recording state from the Y/N flag, as exUMI means it;
    True/False overrides the flag for a variant app whose flag means something else.
    """
    if len(data) > MAX_TEXT:
        raise OversizeError(f"exUMI datagram of {len(data)} bytes > {MAX_TEXT}")
    try:
        text = bytes(data).decode("ascii").strip()
    except UnicodeDecodeError:
        raise TextFormatError("exUMI datagram is not ASCII text") from None
    parts = text.split(",")
    if len(parts) != 9 or parts[0] != "EE":
        raise TextFormatError(
            f"exUMI datagram must be EE,Y|N,x,y,z,qx,qy,qz,qw (got {len(parts)} comma-separated fields; "
            "a comma decimal separator means the app runs under a non-English culture)")
    flag = parts[1]
    if flag not in ("Y", "N"):
        raise TextFormatError(f"exUMI flag must be Y or N, got {flag[:8]!r}")
    nums = parts[2:]
    for p in nums:
        if _NUMBER.fullmatch(p) is None:
            raise TextFormatError(f"exUMI pose field {p[:16]!r} is not a decimal number")
    x, y, z, qx, qy, qz, qw = (float(p) for p in nums)  # an overflowing exponent gives inf: refused below
    wrist = pose_from_wire(unity_to_egoguide([x, y, z, qx, qy, qz, qw]), limits, "exumi.pose")
    return HeadsetPacket(
        t_ns=recv_t_ns, head=Pose(), wrist=wrist, head_valid=False, wrist_valid=True,
        recording=(flag == "Y") if recording is None else recording,
    )


def unity_to_egoguide(v: list[float]) -> list[float]:
    """[x, y, z, qx, qy, qz, qw] between Unity's left-handed frame and EgoGuide's right-handed one
    (z mirrored). Its own inverse. (0.0 - v keeps -0.0 out, so mirrored zeros print as "0".)"""
    x, y, z, qx, qy, qz, qw = v
    return [x, y, 0.0 - z, 0.0 - qx, 0.0 - qy, qz, qw]


def format_exumi(pose: Pose, recording: bool = False) -> bytes:
    """The datagram exUMI's app would send for ``pose`` (for emulators and tests): Unity's frame."""
    v = unity_to_egoguide([*pose.position, *pose.orientation])
    return "EE,{},{:.7g},{:.7g},{:.7g},{:.7g},{:.7g},{:.7g},{:.7g}".format("Y" if recording else "N", *v).encode()
