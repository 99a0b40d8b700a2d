"""Gripper calibration: raw encoder angle -> finger opening in metres, aware of the encoder's wrap.

An absolute encoder's zero is wherever the magnet happened to be glued, so the travel from closed
to open may cross 4095 -> 0. The calibration therefore works on the angle *relative to closed*, in
the opening direction, taken modulo one turn and cut at the middle of the arc the gripper never
visits: a reading slightly past closed stays slightly negative instead of jumping a whole turn.
Travel must be less than one turn (a gripper joint moves far less).

Captured points (closed, fully open, any known widths between) give a piecewise-linear map; two
points give a straight line. Beyond the ends it extrapolates the end segments (and never goes below
0 m). Files are JSON, written atomically::

    {"format": "egoguide.gripper_calibration", "version": 1, "counts": 4096, "closed_raw": 3900.0,
     "direction": 1, "points": [[0.0, 0.0], [1000.0, 0.085]], "raw_points": [[3900.0, 0.0], ...],
     "source": "serial:///dev/ttyACM0", "created": "2026-01-01T12:00:00+00:00"}
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

FORMAT = "egoguide.gripper_calibration"
VERSION = 1
MIN_TRAVEL_COUNTS = 20


class CalibrationError(ValueError):
    pass


def wrapped_diff(a: float, b: float, counts: int) -> float:
    """a - b on a circle of ``counts``, in (-counts/2, counts/2]."""
    d = (a - b) % counts
    return d - counts if d > counts / 2 else d


def circular_mean(raws: list[float], counts: int) -> float:
    """Mean of angle readings that may straddle the wrap (4095, 0, 1 -> ~0, not ~1365)."""
    if not raws:
        raise CalibrationError("no readings to average")
    s = sum(math.sin(2 * math.pi * r / counts) for r in raws)
    c = sum(math.cos(2 * math.pi * r / counts) for r in raws)
    return (math.atan2(s, c) * counts / (2 * math.pi)) % counts


@dataclass
class GripperCalibration:
    counts: int
    closed_raw: float
    direction: int  # +1: the raw angle grows as the gripper opens
    points: list[tuple[float, float]]  # (counts from closed in the opening direction, width m), sorted
    raw_points: list[tuple[float, float]] = field(default_factory=list)
    source: str = ""
    created: str = ""

    @property
    def travel(self) -> float:
        return self.points[-1][0]

    @property
    def max_width_m(self) -> float:
        return self.points[-1][1]

    def relative(self, raw: float) -> float:
        d = ((raw - self.closed_raw) * self.direction) % self.counts
        if d >= self.travel + (self.counts - self.travel) / 2:
            d -= self.counts
        return d

    def width(self, raw: float) -> float:
        x = self.relative(raw)
        pts = self.points
        if x <= pts[0][0]:
            i = 0
        elif x >= pts[-1][0]:
            i = len(pts) - 2
        else:
            i = next(k for k in range(len(pts) - 1) if pts[k][0] <= x <= pts[k + 1][0])
        (x0, y0), (x1, y1) = pts[i], pts[i + 1]
        return max(0.0, y0 + (y1 - y0) * (x - x0) / (x1 - x0))

    @classmethod
    def fit(cls, samples: list[tuple[float, float]], counts: int = 4096, source: str = "") -> GripperCalibration:
        """From (raw angle, known width in m) pairs: at least closed and fully open."""
        if len(samples) < 2:
            raise CalibrationError("need at least two positions (closed and fully open)")
        for raw, w in samples:
            if not (0 <= raw < counts) or not math.isfinite(w) or w < 0 or w > 1.0:
                raise CalibrationError(f"bad calibration point raw={raw} width={w} m")
        ordered = sorted(samples, key=lambda s: s[1])
        closed_raw, closed_w = ordered[0]
        widest_raw, _ = ordered[-1]
        span = wrapped_diff(widest_raw, closed_raw, counts)
        if abs(span) < MIN_TRAVEL_COUNTS:
            raise CalibrationError(
                f"the encoder moved only {abs(span):.0f} counts between closed and fully open: is the magnet "
                "fixed to the finger joint, and did the gripper really open?")
        direction = 1 if span > 0 else -1
        pts = sorted((((r - closed_raw) * direction) % counts, w) for r, w in ordered[1:])
        pts.insert(0, (0.0, closed_w))
        for (xa, ya), (xb, yb) in zip(pts, pts[1:], strict=False):
            if xb - xa < 1 or yb <= ya:
                raise CalibrationError(
                    "widths do not grow with the angle from closed to open: check the order of the captures "
                    f"(at {xa:.0f} counts {ya * 1000:.1f} mm, at {xb:.0f} counts {yb * 1000:.1f} mm)")
        if pts[-1][0] > counts * 0.95:
            raise CalibrationError("the travel is (almost) a full turn; the wrap cannot be resolved")
        return cls(counts, float(closed_raw), direction, [(float(x), float(y)) for x, y in pts],
                   [(float(r), float(w)) for r, w in samples], source,
                   datetime.now(UTC).isoformat(timespec="seconds"))

    # -- files ------------------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": VERSION, "counts": self.counts, "closed_raw": self.closed_raw,
                "direction": self.direction, "points": [list(p) for p in self.points],
                "raw_points": [list(p) for p in self.raw_points], "source": self.source, "created": self.created}

    def save(self, path: str | os.PathLike[str]) -> Path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=p.name + ".", dir=p.parent)
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(self.to_json(), f, indent=2)
                f.write("\n")
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, p)
        except BaseException:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            raise
        return p

    @classmethod
    def from_json(cls, d: Any, where: str = "calibration") -> GripperCalibration:
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise CalibrationError(f"{where}: not a gripper calibration file (format {FORMAT!r} expected)")
        if d.get("version") != VERSION:
            raise CalibrationError(f"{where}: calibration version {d.get('version')!r} not supported")
        try:
            counts = int(d["counts"])
            closed = float(d["closed_raw"])
            direction = int(d["direction"])
            points = [(float(x), float(y)) for x, y in d["points"]]
            raw_points = [(float(x), float(y)) for x, y in d.get("raw_points", [])]
        except (KeyError, TypeError, ValueError) as e:
            raise CalibrationError(f"{where}: malformed calibration ({e})") from None
        ok = (counts >= 2 and direction in (1, -1) and 0 <= closed < counts and len(points) >= 2
              and points[0][0] == 0.0
              and all(b[0] > a[0] and b[1] > a[1] for a, b in zip(points, points[1:], strict=False))
              and points[-1][0] < counts and all(math.isfinite(v) for p in points for v in p))
        if not ok:
            raise CalibrationError(f"{where}: inconsistent calibration values")
        return cls(counts, closed, direction, points, raw_points, str(d.get("source", "")), str(d.get("created", "")))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> GripperCalibration:
        p = Path(path)
        try:
            d = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise CalibrationError(f"{p}: not valid JSON ({e})") from None
        return cls.from_json(d, str(p))
