"""The workstation daemon's configuration (TOML; see deploy/workstation.example.toml).

Every table maps onto a dataclass, read by the common loader (``egoguide.common.config``): unknown keys
are refused with the list of known ones and values are type-checked, so a typo in a threshold name is an
error at start-up, not a silently ignored setting.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from egoguide.common.config import ConfigError, file_fields, read_toml
from egoguide.common.config import from_dict as config_from_dict
from egoguide.workstation.dashboard.config import DashboardConfig
from egoguide.workstation.filters import FilterConfig
from egoguide.workstation.recorder import RecorderConfig
from egoguide.workstation.store import StoreConfig

DEFAULT_STATE_DIR = "/var/lib/egoguide"
# the WorkstationConfig fields that are tables of their own, not keys of [workstation]
_TABLES = ("ingest", "session_log", "recorder", "store", "filters", "consumers", "dashboard")


@dataclass
class IngestConfig:
    # Where EdgeFrames / DeviceStatus arrive: unicast UDP by default; an LCM URL (udpm://) also works
    # for an edge on a wired link that publishes on the bus.
    urls: list[str] = field(default_factory=lambda: ["udp://?bind=0.0.0.0:7720"])
    # Replies (RecorderEvent, Guidance, TaskList) go to the address each edge's frames come from;
    # a non-zero port sends them to that port on the edge's host instead.
    reply_port: int = 0
    # Republish on this LCM bus ("" = none), for dashboards, lcm-spy, lcm-logger, other processes.
    lcm_url: str = ""
    republish: list[str] = field(default_factory=lambda: ["EdgeFrame", "DeviceStatus", "RecorderEvent",
                                                          "Guidance"])
    channel_prefix: str = ""
    clock_sync: bool = True  # measure each edge's clock offset (NTP-style) for latency figures
    tasks: list[str] = field(default_factory=list)  # offered to the headset (TaskList), if any
    # handeye.json (egoguide calibrate handeye: T_controller_tool): EdgeFrame.wrist_pose is the Quest
    # controller's pose; with a file it becomes the tool point at ingest (workstation/toolpoint.py).
    # "" = none: the stored wrist pose is the controller's. Per sender id in tool_calibrations.
    tool_calibration: str = ""
    tool_calibrations: dict[str, str] = field(default_factory=dict)


@dataclass
class SessionLogConfig:
    enabled: bool = True
    dir: str = ""  # "" = <state_dir>/sessions
    max_file_mb: float = 1024.0  # rotate to a new file past this size


@dataclass
class WorkstationConfig:
    name: str = "workstation"  # our sender id on the wire
    state_dir: str = DEFAULT_STATE_DIR
    store_dir: str = ""  # "" = <state_dir>/store
    key_file: str = ""  # HMAC key shared with the edges ("" = no authentication)
    status_interval_s: float = 1.0
    ingest: IngestConfig = field(default_factory=IngestConfig)
    session_log: SessionLogConfig = field(default_factory=SessionLogConfig)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    store: StoreConfig = field(default_factory=StoreConfig)
    filters: FilterConfig = field(default_factory=FilterConfig)
    consumers: list[dict[str, Any]] = field(default_factory=list)  # [{factory = "mod:fn", options = {}}]
    dashboard: DashboardConfig = field(default_factory=DashboardConfig)  # the web page (workstation/dashboard)

    def validate(self) -> None:
        if self.session_log.max_file_mb <= 0:
            raise ValueError("session_log.max_file_mb must be > 0")
        if self.recorder.silence_timeout_s <= 0:
            raise ValueError("recorder.silence_timeout_s must be > 0")
        for i, c in enumerate(self.consumers):
            if not isinstance(c.get("factory"), str):
                raise ValueError(f"[[consumers]] entry {i} needs a factory = \"module:callable\"")

    @property
    def store_path(self) -> Path:
        return Path(self.store_dir or Path(self.state_dir) / "store")

    @property
    def session_dir(self) -> Path:
        return Path(self.session_log.dir or Path(self.state_dir) / "sessions")


def from_dict(d: dict[str, Any], file: str = "") -> WorkstationConfig:
    """A ``WorkstationConfig`` from the tables of a workstation config (``file``: where they came from, for
    messages). The top-level keys may also be written in a ``[workstation]`` table."""
    d = dict(d)
    ws = d.pop("workstation", {})
    if not isinstance(ws, dict):
        raise ConfigError(f"{file + ': ' if file else ''}[workstation] must be a table", file=file, key="workstation")
    own = {f.name for f in file_fields(WorkstationConfig) if f.name not in _TABLES}
    for k in ws:
        if k not in own:
            raise ConfigError(f"{file + ': ' if file else ''}[workstation] unknown key {k!r} "
                              f"(known: {', '.join(sorted(own))})", file=file, key=f"workstation.{k}")
    recorder = d.get("recorder")
    if isinstance(recorder, dict) and recorder.get("guided") == "auto":
        d["recorder"] = {**recorder, "guided": None}  # "auto": guided when a consumer says it is guiding
    return config_from_dict(WorkstationConfig, {**ws, **d}, file=file, error=ConfigError)


def load(path: str | Path) -> WorkstationConfig:
    return from_dict(read_toml(path, ConfigError), str(path))
