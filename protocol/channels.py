"""Channel names on the LCM bus and default UDP ports (SPEC.md §6)."""

from __future__ import annotations

# UDP ports (unicast links)
HEADSET_PORT = 7710  # edge listens for HeadsetPacket / TimeSync from the headset
HEADSET_GUIDANCE_PORT = 7711  # headset listens for Guidance / RecorderEvent / TaskList
EDGE_FRAME_PORT = 7720  # workstation listens for EdgeFrame / DeviceStatus from edges
EDGE_CONTROL_PORT = 7721  # edge listens for Guidance / RecorderEvent / TimeSync from the workstation
EXUMI_PORT = 12346  # exUMI's text pose datagrams

# LCM channels (workstation-side bus). Names stay under LCM's 63-character limit.
EDGE_FRAME = "EGOGUIDE_EDGE_FRAME"
DEVICE_STATUS = "EGOGUIDE_DEVICE_STATUS"
HEADSET = "EGOGUIDE_HEADSET"
GUIDANCE = "EGOGUIDE_GUIDANCE"
RECORDER_EVENT = "EGOGUIDE_RECORDER_EVENT"
ROBOT_STATE = "EGOGUIDE_ROBOT_STATE"
ROBOT_COMMAND = "EGOGUIDE_ROBOT_COMMAND"
HEARTBEAT = "EGOGUIDE_HEARTBEAT"
TIME_SYNC = "EGOGUIDE_TIME_SYNC"
TASK_LIST = "EGOGUIDE_TASK_LIST"

BY_TYPE = {
    "EdgeFrame": EDGE_FRAME,
    "DeviceStatus": DEVICE_STATUS,
    "HeadsetPacket": HEADSET,
    "Guidance": GUIDANCE,
    "RecorderEvent": RECORDER_EVENT,
    "RobotState": ROBOT_STATE,
    "RobotCommand": ROBOT_COMMAND,
    "Heartbeat": HEARTBEAT,
    "TimeSyncRequest": TIME_SYNC,
    "TimeSyncReply": TIME_SYNC,
    "TaskList": TASK_LIST,
}
DEFAULT_LCM_URL = "udpm://239.255.76.67:7667?ttl=0"


def channel_for(type_name: str, prefix: str = "") -> str:
    return prefix + BY_TYPE.get(type_name, "EGOGUIDE_" + type_name.upper())
