"""The latency calibration file (``egoguide calibrate latency`` writes it; the edge applies its camera
delay before pairing). The format lives here, with the other calibration files the services load, so a
service reads it without the calibration suite."""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from egoguide.common.camera_model import MAX_FILE_BYTES, CalibrationError

LATENCY_FORMAT = "egoguide-latency"
LATENCY_VERSION = 1
MAX_DELAY_MS = 1000.0


# -- the latency file -------------------------------------------------------------------------------
@dataclass
class LatencyCalibration:
    camera_delay_ms: float = 0.0
    measured_ms: float | None = None
    applied_ms: float | None = None
    peak_correlation: float | None = None
    signal: str = ""
    clock: dict[str, Any] = field(default_factory=dict)
    created: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"format": LATENCY_FORMAT, "version": LATENCY_VERSION,
                             "camera_delay_ms": round(float(self.camera_delay_ms), 4)}
        for k in ("measured_ms", "applied_ms", "peak_correlation"):
            v = getattr(self, k)
            if v is not None:
                d[k] = round(float(v), 4)
        if self.signal:
            d["signal"] = self.signal
        if self.clock:
            d["clock"] = self.clock
        d["created"] = self.created or time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        if self.meta:
            d["meta"] = self.meta
        return d


def save_latency(path: str | os.PathLike[str], cal: LatencyCalibration) -> Path:
    if not (math.isfinite(cal.camera_delay_ms) and abs(cal.camera_delay_ms) <= MAX_DELAY_MS):
        raise CalibrationError(f"camera_delay_ms {cal.camera_delay_ms!r} is outside ±{MAX_DELAY_MS:g} ms")
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(cal.to_dict(), indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, p)
    return p


def read_format_file(p: Path, fmt: str, version: int) -> tuple[dict[str, Any], bytes]:
    """A small calibration JSON file (``{"format": fmt, "version": version, ...}``), size-limited, and
    its bytes. FileNotFoundError passes through (a missing file can mean "none"); anything else
    unusable is a CalibrationError naming the file."""
    try:
        if p.stat().st_size > MAX_FILE_BYTES:
            raise CalibrationError(f"{p}: larger than {MAX_FILE_BYTES} bytes")
        raw = p.read_bytes()
        d = json.loads(raw.decode("utf-8"))
    except FileNotFoundError:
        raise
    except OSError as e:
        raise CalibrationError(f"{p}: cannot read: {e.strerror or e}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CalibrationError(f"{p}: not valid JSON: {e}") from None
    if not isinstance(d, dict) or d.get("format") != fmt:
        raise CalibrationError(f"{p}: format must be {fmt!r}")
    if d.get("version") != version:
        raise CalibrationError(f"{p}: version {d.get('version')!r:.20} is not {version}")
    return d, raw


def load_latency(path: str | os.PathLike[str]) -> LatencyCalibration:
    p = Path(path)
    d, _ = read_format_file(p, LATENCY_FORMAT, LATENCY_VERSION)
    v = d.get("camera_delay_ms")
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or abs(v) > MAX_DELAY_MS:
        raise CalibrationError(f"{p}: camera_delay_ms must be a number within ±{MAX_DELAY_MS:g} ms")

    def opt(k: str) -> float | None:
        x = d.get(k)
        return float(x) if isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) else None

    return LatencyCalibration(float(v), opt("measured_ms"), opt("applied_ms"), opt("peak_correlation"),
                              str(d.get("signal", ""))[:40], d["clock"] if isinstance(d.get("clock"), dict) else {},
                              str(d.get("created", ""))[:40], d["meta"] if isinstance(d.get("meta"), dict) else {})


def camera_delay_ns(path: str | os.PathLike[str] | None) -> int:
    """What the edge subtracts from each frame's capture time: 0 without a file (or path ""); a file
    that exists but is unusable raises CalibrationError (a wrong delay is worse than a loud error)."""
    if not path:
        return 0
    try:
        cal = load_latency(path)
    except FileNotFoundError:
        return 0
    return int(round(cal.camera_delay_ms * 1e6))
