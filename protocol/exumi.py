"""The plain-text pose datagrams of the exUMI Quest app, so an existing exUMI rig works unchanged.

    EE,Y,x,y,z,qx,qy,qz,qw      (Y: tracking valid / button pressed state as the app sends it)

exUMI streams only the controller (end-effector) pose; the head pose is absent, so the resulting
``HeadsetPacket`` carries an identity head pose with ``head_valid=False``. The receive time (on the
receiver's clock) stands in for the sample time: the app sends none.
"""

from __future__ import annotations

import math

from .errors import OversizeError, TextFormatError
from .limits import DEFAULT_LIMITS, Limits
from .messages import HeadsetPacket
from .types import Pose

EXUMI_PORT = 12346
MAX_TEXT = 256


def is_exumi(data: bytes) -> bool:
    return data[:3] == b"EE,"


def parse_exumi(data: bytes, recv_t_ns: int, limits: Limits = DEFAULT_LIMITS,
                recording: bool = False) -> HeadsetPacket:
    if len(data) > MAX_TEXT:
        raise OversizeError(f"exUMI datagram of {len(data)} bytes > {MAX_TEXT}")
    try:
        text = data.decode("ascii").strip()
    except UnicodeDecodeError:
        raise TextFormatError("exUMI datagram is not ASCII text") from None
    parts = text.split(",")
    if len(parts) != 9 or parts[0] != "EE":
        raise TextFormatError(f"exUMI datagram must be EE,Y|N,x,y,z,qx,qy,qz,qw (got {len(parts)} fields)")
    flag = parts[1]
    if flag not in ("Y", "N"):
        raise TextFormatError(f"exUMI flag must be Y or N, got {flag!r}")
    try:
        vals = [float(p) for p in parts[2:]]
    except ValueError:
        raise TextFormatError("exUMI pose fields must be numbers") from None
    if not all(math.isfinite(v) for v in vals):
        raise TextFormatError("exUMI pose has NaN or infinite values")
    wrist = Pose.from_list(vals, limits, "exumi.pose")
    return HeadsetPacket(
        t_ns=recv_t_ns, head=Pose(), wrist=wrist, head_valid=False, wrist_valid=flag == "Y",
        recording=recording,
    )


def format_exumi(pose: Pose, valid: bool = True) -> bytes:
    p, q = pose.position, pose.orientation
    return ("EE,%s,%.6f,%.6f,%.6f,%.6f,%.6f,%.6f,%.6f" % ("Y" if valid else "N", *p, *q)).encode()
