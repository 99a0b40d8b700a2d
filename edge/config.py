"""The edge configuration: a TOML file (deploy/edge.example.toml documents every key) read into
dataclasses by the common loader (``egoguide.common.config``). Unknown sections or keys are errors, so a
typo never silently falls back to a default."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from egoguide.common.config import INTERNAL, from_dict, read_toml
from egoguide.common.config import ConfigError as BaseConfigError
from egoguide.edge.merge import MergeConfig
from egoguide.edge.webconfig import WebSection
from egoguide.protocol.channels import (
    EDGE_CONTROL_PORT,
    EDGE_FRAME_PORT,
    EXUMI_PORT,
    HEADSET_PORT,
)


class ConfigError(BaseConfigError):
    """A bad edge config (the common ``ConfigError``, so callers may catch either)."""


@dataclass
class EdgeSection:
    sender: str = "edge-01"  # this rig's id on the wire (episodes are filed under it)
    key_file: str = ""  # HMAC key for every link; "" = no authentication
    frame_rate_hz: float = 20.0  # frames without a camera image are emitted at this rate while it is down
    status_interval_s: float = 1.0  # DeviceStatus period
    ready_timeout_s: float = 5.0  # wait this long for first data before READY=1 (then ready anyway, degraded)
    metrics_file: str = ""  # write per-frame timing statistics (JSON) here at shutdown


@dataclass
class CameraSection:
    device: str = "v4l2:///dev/video0?width=640&height=480&fps=20"  # "" = no wrist camera
    jpeg_quality: int = 80
    resize: str = ""  # "WxH" to resize before encoding, "" = as captured
    jpeg_passthrough: bool = True  # an MJPG camera's own JPEG is sent as it is when no resize is asked for
    # camera-to-pose delay from `egoguide calibrate latency`: subtracted from each frame's capture time
    # before pairing; a missing file means no delay
    latency_file: str = "/var/lib/egoguide/latency.json"


@dataclass
class EncoderSection:
    device: str = "as5600://1/0x36"  # "" = no gripper encoder
    rate_hz: float = 200.0
    calibration: str = "/var/lib/egoguide/gripper.json"  # from `egoguide calibrate gripper`
    max_gap_ms: float = 50.0  # readings further apart than this are a dropout, not interpolated over
    hold_ms: float = 25.0  # beyond the newest reading, hold its value this long


@dataclass
class HeadsetSection:
    bind: str = f"0.0.0.0:{HEADSET_PORT}"
    exumi_bind: str = f"0.0.0.0:{EXUMI_PORT}"  # exUMI text datagrams; "" = off
    address: str = ""  # the headset's IP; "" = learn it from its packets
    guidance_port: int = 0  # 0: reply to the headset packets' source port (hw/headset/link.py)
    sync_fast_hz: float = 10.0
    sync_slow_hz: float = 5.0
    clock_jump_ms: float = 250.0
    stale_s: float = 1.0


@dataclass
class WorkstationSection:
    # where EdgeFrames and DeviceStatus go, and where Guidance/TimeSync from the workstation arrive
    url: str = f"udp://127.0.0.1:{EDGE_FRAME_PORT}?bind=0.0.0.0:{EDGE_CONTROL_PORT}"


@dataclass
class EdgeConfig:
    edge: EdgeSection = field(default_factory=EdgeSection)
    camera: CameraSection = field(default_factory=CameraSection)
    encoder: EncoderSection = field(default_factory=EncoderSection)
    headset: HeadsetSection = field(default_factory=HeadsetSection)
    workstation: WorkstationSection = field(default_factory=WorkstationSection)
    merge: MergeConfig = field(default_factory=MergeConfig)
    web: WebSection = field(default_factory=WebSection)
    source: str = field(default="", metadata=INTERNAL)  # the file it came from (set by the loader)

    def resize(self) -> tuple[int, int] | None:
        r = self.camera.resize.strip().lower()
        if not r:
            return None
        w, sep, h = r.partition("x")
        if not sep or not w.isdigit() or not h.isdigit() or not (16 <= int(w) <= 8192 and 16 <= int(h) <= 8192):
            raise ConfigError(f"camera.resize must be WxH like 320x240, not {self.camera.resize!r}")
        return int(w), int(h)

    def validate(self) -> None:
        """What dataclass types cannot say (the loader runs it after building the config)."""
        self.check()

    def check(self) -> EdgeConfig:
        """Validate what dataclass types cannot say; returns the config."""
        if not 1 <= self.camera.jpeg_quality <= 100:
            raise ConfigError("camera.jpeg_quality must be 1..100")
        if self.encoder.rate_hz < 100 or self.encoder.rate_hz > 2000:
            raise ConfigError("encoder.rate_hz must be 100..2000 (the width is interpolated at frame times)")
        if not 0.5 <= self.edge.frame_rate_hz <= 200:
            raise ConfigError("edge.frame_rate_hz must be 0.5..200")
        for name in ("bind", "exumi_bind"):
            v = getattr(self.headset, name)
            if v or name == "bind":
                parse_hostport(v, f"headset.{name}")
        self.resize()
        return self


def parse_hostport(text: str, what: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"{what} must be HOST:PORT, not {text!r}")
    return host or "0.0.0.0", int(port)


def config_from_dict(d: dict[str, Any], source: str = "") -> EdgeConfig:
    """An ``EdgeConfig`` from the tables of an edge config (``source``: the file, for messages)."""
    cfg = from_dict(EdgeConfig, d, file=source, error=ConfigError)
    cfg.source = source
    return cfg


def load_config(path: str | Path) -> EdgeConfig:
    p = Path(path)
    try:
        data = read_toml(p, ConfigError)
    except ConfigError as e:
        if not p.exists():
            raise ConfigError(f"{e} (start from deploy/edge.example.toml)", file=str(p)) from None
        raise
    return config_from_dict(data, str(p))
