"""Protocol v1 messages. Field names are the wire keys of each body (SPEC.md §5).

Times are integer nanoseconds; the clock a body time refers to is stated per field (the envelope's
timestamp carries its own clock id). Poses are ``Pose`` (metres + unit quaternion xyzw).
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, field

from egoguide.protocol.schema import one_of, register_struct, rng, struct_codec, wire_encoder
from egoguide.protocol.types import Image, Pose

MESSAGE_TYPES: dict[str, type] = {}


def message(name: str) -> Callable[[type], type]:
    """Register a dataclass as a protocol message type named ``name`` on the wire."""

    def deco(cls: type) -> type:
        # TYPE first: the codec's error paths are named after it.
        cls.TYPE = name  # type: ignore[attr-defined]  # added to the class here, not declared by it
        enc, dec = struct_codec(cls)
        hooks = {"_to_body": enc, "_from_body": dec, "_to_wire": wire_encoder(cls),  # _to_wire: the fast path
                 "_to_wire_checked": wire_encoder(cls, checked=True)}
        for attr, fn in hooks.items():  # what codec.py calls
            setattr(cls, attr, staticmethod(fn))
        if name in MESSAGE_TYPES:
            raise RuntimeError(f"duplicate message type {name}")
        MESSAGE_TYPES[name] = cls
        return cls

    return deco


class Buttons(enum.IntFlag):
    """Controller buttons as a bit mask (``HeadsetPacket.buttons``)."""

    TRIGGER = 1
    GRIP = 2
    A = 4  # right controller A / left controller X
    B = 8  # right controller B / left controller Y
    THUMBSTICK = 16
    MENU = 32


class Missing(enum.IntFlag):
    """Bits of ``EdgeFrame.missing``: a set bit means the modality is absent or unusable in this frame."""

    WRIST_IMAGE = 1
    HEAD_IMAGE = 2
    WRIST_POSE = 4
    HEAD_POSE = 8
    GRIPPER = 16
    HEADSET_UNSYNCED = 32  # no headset sample within the pairing window
    CLOCK_UNSYNCED = 64  # no clock-offset estimate for the headset yet

    def names(self) -> list[str]:
        return [m.name.lower() for m in Missing if m in self and m.name]


# EdgeFrame.clock_uncertainty_ns while the headset clock is not synced (Missing.CLOCK_UNSYNCED set): no
# bound is known, and clock_offset_ns is at best a one-way guess. Any negative value reads as this.
CLOCK_UNCERTAINTY_UNKNOWN = -1

RECORD_STATES = ("idle", "recording", "stopped")


@message("HeadsetPacket")
@dataclass(frozen=True)
class HeadsetPacket:
    """Headset -> edge at 72 Hz: head pose T^H, controller (wrist) pose T^W, buttons, recording state."""

    t_ns: int  # sample time, headset clock
    head: Pose
    wrist: Pose
    head_valid: bool = True
    wrist_valid: bool = True
    buttons: int = 0  # Buttons bit mask
    trigger: float = field(default=0.0, metadata=rng(0.0, 1.0))
    recording: bool = False
    partial: bool = False  # this episode starts mid-task (paper §3.2)
    task: str = ""
    head_image: Image | None = None
    head_image_t_ns: int | None = None  # capture time of head_image, headset clock


@message("EdgeFrame")
@dataclass(frozen=True)
class EdgeFrame:
    """Edge -> workstation at 20 Hz: one synchronized observation."""

    index: int  # frame counter since the edge started
    t_ns: int  # wrist-image capture time, edge clock
    wrist_image: Image | None = None
    head_image: Image | None = None
    head_image_t_ns: int | None = None  # edge clock
    wrist_pose: Pose | None = None  # T^W interpolated to t_ns
    head_pose: Pose | None = None  # T^H interpolated to t_ns
    pose_t_ns: int | None = None  # time of the paired (nearest) headset sample, edge clock
    pairing_error_ns: int | None = None  # pose_t_ns - t_ns
    gripper_width_m: float | None = None
    encoder_raw: int | None = None
    clock_offset_ns: int = 0  # headset clock - edge clock, as estimated
    clock_uncertainty_ns: int = 0  # bound on that estimate; CLOCK_UNCERTAINTY_UNKNOWN (-1) while unsynced
    recording: bool = False
    partial: bool = False
    task: str = ""
    buttons: int = 0
    missing: int = 0  # Missing bit mask


@message("Guidance")
@dataclass(frozen=True)
class Guidance:
    """Workstation -> edge -> headset: the three novelty values (0-100, higher = more novel)."""

    frame_index: int
    frame_t_ns: int  # edge clock
    wrist_novelty: float | None = field(default=None, metadata=rng(0.0, 100.0))
    head_novelty: float | None = field(default=None, metadata=rng(0.0, 100.0))
    pose_novelty: float | None = field(default=None, metadata=rng(0.0, 100.0))
    memory_sizes: dict[str, int] = field(default_factory=dict)
    latency_ms: float = 0.0
    status: str = ""
    recorder_state: str = field(default="idle", metadata=one_of(*RECORD_STATES))
    episode_id: str = ""


@dataclass(frozen=True)
class DeviceInfo:
    name: str  # e.g. "camera", "encoder", "headset"
    state: str = field(default="ok", metadata=one_of("starting", "ok", "degraded", "down"))
    rate_hz: float = 0.0
    drops: int = 0
    errors: int = 0
    last_error: str = ""
    backend: str = ""


register_struct(DeviceInfo)


@message("DeviceStatus")
@dataclass(frozen=True)
class DeviceStatus:
    """Edge -> workstation at 1 Hz: per-device health."""

    devices: list[DeviceInfo]
    uptime_s: float = 0.0
    frames_sent: int = 0
    status: str = ""


RECORDER_EVENTS = ("started", "stopped", "accepted", "rejected", "interrupted", "recovered")


@message("RecorderEvent")
@dataclass(frozen=True)
class RecorderEvent:
    """Workstation -> edge/headset/dashboards: what happened to an episode."""

    event: str = field(metadata=one_of(*RECORDER_EVENTS))
    episode_id: str
    rig: str = ""  # sender id of the edge the episode came from
    task: str = ""
    partial: bool = False
    frames: int = 0
    duration_s: float = 0.0
    reasons: list[str] = field(default_factory=list)
    detail: str = ""


@message("TimeSyncRequest")
@dataclass(frozen=True)
class TimeSyncRequest:
    """NTP-style exchange, client -> server. t1 on the client clock."""

    id: int
    t1_ns: int


@message("TimeSyncReply")
@dataclass(frozen=True)
class TimeSyncReply:
    """Server -> client: t2 = request receive time, t3 = reply send time, both on the server clock."""

    id: int
    t1_ns: int
    t2_ns: int
    t3_ns: int


@message("RobotState")
@dataclass(frozen=True)
class RobotState:
    """Robot bridge -> bus."""

    t_ns: int  # robot-bridge clock
    tcp_pose: Pose  # tool point in the robot base frame
    gripper_width_m: float = 0.0
    joints: list[float] = field(default_factory=list)
    mode: str = field(default="idle", metadata=one_of("idle", "tracking", "holding", "stopped", "estop", "fault"))
    last_seq: int = 0  # sequence of the last command applied
    clipped: int = 0  # commands clipped by a safety limit so far
    refused: int = 0  # commands refused so far
    faults: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class RobotTarget:
    t_ns: int  # when the robot should be at this pose, bridge clock
    pose: Pose  # tool point in the robot base frame
    gripper_width_m: float = field(default=0.0, metadata=rng(0.0, 1.0))


register_struct(RobotTarget)


@message("RobotCommand")
@dataclass(frozen=True)
class RobotCommand:
    """Policy runner -> robot bridge: timed absolute targets."""

    seq: int
    targets: list[RobotTarget]
    deadline_ns: int  # the command is stale after this time (bridge clock)
    mode: str = field(default="track", metadata=one_of("track", "hold", "stop", "estop", "reset"))


@message("Heartbeat")
@dataclass(frozen=True)
class Heartbeat:
    role: str  # "edge", "workstation", "headset", "robot-bridge", "runner"
    uptime_s: float = 0.0
    status: str = ""


@message("TaskList")
@dataclass(frozen=True)
class TaskList:
    """Workstation -> edge -> headset: tasks the demonstrator can choose from."""

    tasks: list[str]
    current: str = ""


Message = (
    HeadsetPacket | EdgeFrame | Guidance | DeviceStatus | RecorderEvent | TimeSyncRequest | TimeSyncReply
    | RobotState | RobotCommand | Heartbeat | TaskList
)

__all__ = [
    "MESSAGE_TYPES", "Buttons", "Missing", "CLOCK_UNCERTAINTY_UNKNOWN", "HeadsetPacket", "EdgeFrame", "Guidance", "DeviceInfo",
    "DeviceStatus", "RecorderEvent", "TimeSyncRequest", "TimeSyncReply", "RobotState", "RobotTarget",
    "RobotCommand", "Heartbeat", "TaskList", "Message", "Pose", "Image",
]
