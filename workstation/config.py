"""The workstation daemon's configuration (TOML; see deploy/workstation.example.toml).

Every table maps onto a dataclass; unknown keys are refused with the list of known ones, so a typo
in a threshold name is an error at start-up, not a silently ignored setting.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from egoguide.workstation.dashboard.config import DashboardConfig
from egoguide.workstation.filters import FilterConfig
from egoguide.workstation.recorder import RecorderConfig, RigInfo
from egoguide.workstation.store import StoreConfig

DEFAULT_STATE_DIR = "/var/lib/egoguide"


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

    @property
    def store_path(self) -> Path:
        return Path(self.store_dir or Path(self.state_dir) / "store")

    @property
    def session_dir(self) -> Path:
        return Path(self.session_log.dir or Path(self.state_dir) / "sessions")


def _build(cls: type, d: dict[str, Any], where: str) -> Any:
    if not isinstance(d, dict):
        raise ValueError(f"[{where}] must be a table")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"unknown setting(s) in [{where}]: {', '.join(unknown)} (known: {', '.join(sorted(known))})")
    return cls(**d)


def from_dict(d: dict[str, Any]) -> WorkstationConfig:
    d = dict(d)
    sub: dict[str, Any] = {}
    if "ingest" in d:
        sub["ingest"] = _build(IngestConfig, d.pop("ingest"), "ingest")
    if "session_log" in d:
        sub["session_log"] = _build(SessionLogConfig, d.pop("session_log"), "session_log")
    if "store" in d:
        sub["store"] = _build(StoreConfig, d.pop("store"), "store")
    if "filters" in d:
        sub["filters"] = FilterConfig.from_dict(d.pop("filters"))
    if "recorder" in d:
        r = dict(d.pop("recorder"))
        rigs = {k: _build(RigInfo, v, f"recorder.rigs.{k}") for k, v in r.pop("rigs", {}).items()}
        if "guided" in r and r["guided"] == "auto":
            r["guided"] = None
        sub["recorder"] = _build(RecorderConfig, {**r, "rigs": rigs}, "recorder")
    if "dashboard" in d:
        sub["dashboard"] = _build(DashboardConfig, d.pop("dashboard"), "dashboard")
    if "consumers" in d:
        cons = d.pop("consumers")
        if not isinstance(cons, list) or not all(isinstance(c, dict) and "factory" in c for c in cons):
            raise ValueError("[[consumers]] entries need a factory = \"module:callable\"")
        sub["consumers"] = cons
    ws = d.pop("workstation", {})
    cfg = _build(WorkstationConfig, {**ws, **d, **sub}, "workstation")
    if cfg.session_log.max_file_mb <= 0:
        raise ValueError("session_log.max_file_mb must be > 0")
    if cfg.recorder.silence_timeout_s <= 0:
        raise ValueError("recorder.silence_timeout_s must be > 0")
    return cfg


def load(path: str | Path) -> WorkstationConfig:
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{p}: {e}") from None
    try:
        return from_dict(data)
    except (ValueError, TypeError) as e:
        raise ValueError(f"{p}: {e}") from None
