"""The edge configuration: a TOML file (deploy/edge.example.toml documents every key) read into
dataclasses. Unknown sections or keys are errors, so a typo never silently falls back to a default."""

from __future__ import annotations

import dataclasses
import logging
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from egoguide.edge.merge import MergeConfig
from egoguide.edge.webconfig import WebSection
from egoguide.protocol.channels import (
    EDGE_CONTROL_PORT,
    EDGE_FRAME_PORT,
    EXUMI_PORT,
    HEADSET_GUIDANCE_PORT,
    HEADSET_PORT,
)

log = logging.getLogger(__name__)


class ConfigError(ValueError):
    pass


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
    guidance_port: int = HEADSET_GUIDANCE_PORT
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
    source: str = ""  # the file it came from

    def resize(self) -> tuple[int, int] | None:
        r = self.camera.resize.strip().lower()
        if not r:
            return None
        w, sep, h = r.partition("x")
        if not sep or not w.isdigit() or not h.isdigit() or not (16 <= int(w) <= 8192 and 16 <= int(h) <= 8192):
            raise ConfigError(f"camera.resize must be WxH like 320x240, not {self.camera.resize!r}")
        return int(w), int(h)

    def check(self) -> EdgeConfig:
        """Validate what dataclass types cannot say."""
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


def _fill(cls: type, data: Any, where: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"[{where}] must be a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"[{where}]: unknown key(s) {', '.join(unknown)}; known: {', '.join(fields)}")
    kw: dict[str, Any] = {}
    defaults = cls()
    for k, v in data.items():
        want = type(getattr(defaults, k))
        if want is float and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if not isinstance(v, want) or (want is int and isinstance(v, bool)):
            raise ConfigError(f"[{where}] {k} must be {want.__name__}, not {type(v).__name__} ({v!r})")
        kw[k] = v
    try:
        return cls(**kw)
    except ValueError as e:
        raise ConfigError(f"[{where}]: {e}") from None


SECTIONS = {"edge": EdgeSection, "camera": CameraSection, "encoder": EncoderSection, "headset": HeadsetSection,
            "workstation": WorkstationSection, "merge": MergeConfig, "web": WebSection}


def _legacy_merge(merge: Any, where: str) -> Any:
    """``[merge] max_wait_ms`` (how long the edge once waited for the headset sample after a frame) is
    replaced by the merge queue's ``merge_delay_ms``. 0 meant "never wait, lowest latency", which is
    ``merge_delay_ms = 0`` now; any other value is covered by the delay. Accepted, with a warning."""
    if not isinstance(merge, dict) or "max_wait_ms" not in merge:
        return merge
    merge = dict(merge)
    v = merge.pop("max_wait_ms")
    if v == 0 and not isinstance(v, bool) and "merge_delay_ms" not in merge:
        merge["merge_delay_ms"] = 0.0
        log.warning("%s[merge] max_wait_ms is obsolete: max_wait_ms = 0 read as merge_delay_ms = 0 (merge at once)",
                    where)
    else:
        log.warning("%s[merge] max_wait_ms is obsolete and ignored: frames wait up to merge_delay_ms "
                    "(default 60) for the headset sample and head image after them", where)
    return merge


def config_from_dict(d: dict[str, Any], source: str = "") -> EdgeConfig:
    unknown = sorted(set(d) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"unknown section(s) {', '.join(unknown)}; known: {', '.join(SECTIONS)}")
    if "merge" in d:
        d = {**d, "merge": _legacy_merge(d["merge"], f"{source}: " if source else "")}
    parts = {name: _fill(cls, d.get(name, {}), name) for name, cls in SECTIONS.items()}
    return EdgeConfig(**parts, source=source).check()


def load_config(path: str | Path) -> EdgeConfig:
    p = Path(path)
    try:
        d = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such config file (start from deploy/edge.example.toml)") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None
    try:
        return config_from_dict(d, str(p))
    except ConfigError as e:
        raise ConfigError(f"{p}: {e}") from None
