"""Runs a rotary sensor in its own thread at >= 100 Hz into a timestamped ring buffer.

- Each reading is unwrapped (a step of more than half a turn between two readings is taken as a
  wrap, not a jump), so interpolating between 4095 and 1 gives 0, not 2048.
- ``width_at(t_ns)`` interpolates the angle at a frame's time and maps it through the calibration.
- Bad readings are counted by cause; a device that is gone is closed and reopened with a growing
  backoff, while the rest of the edge keeps running.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

from egoguide.common.registry import DeviceError
from egoguide.common.ringbuffer import TimeRing, interpolate_scalar, rate_from_times
from egoguide.common.service import ErrorCounter
from egoguide.hw.rotary.base import RotaryError, RotaryReading, RotarySensor
from egoguide.hw.rotary.calibration import GripperCalibration
from egoguide.protocol import DeviceInfo

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class GripperSample:
    t_ns: int  # the time asked for
    raw: int  # interpolated angle, 0 .. counts-1
    width_m: float | None  # None without a calibration
    age_ns: int  # distance from t_ns to the nearest real reading


class RotarySampler:
    def __init__(self, sensor: RotarySensor, rate_hz: float = 200.0, calibration: GripperCalibration | None = None,
                 capacity: int = 1024, name: str = "encoder", max_gap_ms: float = 50.0, max_hold_ms: float = 25.0,
                 reopen_min_s: float = 0.2, reopen_max_s: float = 5.0, stale_s: float = 0.5) -> None:
        if rate_hz <= 0:
            raise ValueError("rate_hz must be positive")
        self.sensor = sensor
        self.rate_hz = rate_hz
        self.calibration = calibration
        if calibration is not None and calibration.counts != sensor.counts:
            raise ValueError(f"calibration is for {calibration.counts} counts, sensor has {sensor.counts}")
        self.name = name
        self.ring: TimeRing[float] = TimeRing(capacity)
        self.max_gap_ns = int(max_gap_ms * 1e6)
        self.max_hold_ns = int(max_hold_ms * 1e6)
        self.reopen_min_s, self.reopen_max_s = reopen_min_s, reopen_max_s
        self.stale_ns = int(stale_s * 1e9)
        self.errors = ErrorCounter(f"{name} ({sensor.url or sensor.backend})", logger=log)
        self.warnings: dict[str, int] = {}
        self.samples = 0
        self.dropped = 0  # readings the device numbered but we never got
        self.reopens = 0
        self.is_open = False
        self.last_reading: RotaryReading | None = None
        self._last_error_t = 0
        self._last_warning_t = 0
        self._turns = 0
        self._prev_raw: int | None = None
        self._prev_seq: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- thread ---------------------------------------------------------------------------------------
    def start(self) -> RotarySampler:
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-sampler", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.sensor.close()
        self.is_open = False

    def _open(self) -> bool:
        try:
            self.sensor.open()
        except DeviceError as e:
            self._error(e)
            return False
        self.is_open = True
        self._prev_seq = None
        return True

    def _run(self) -> None:
        backoff = self.reopen_min_s
        period = 1.0 / self.rate_hz
        nxt = time.monotonic()
        while not self._stop.is_set():
            if not self.is_open:
                if not self._open():
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2, self.reopen_max_s)
                    continue
                if self.reopens or self.samples:
                    log.info("%s: device %s is back", self.name, self.sensor.url)
                self.reopens += 1
                backoff = self.reopen_min_s
            if not self.sensor.streaming:
                nxt += period
                delay = nxt - time.monotonic()
                if delay > 0:
                    self._stop.wait(delay)
                elif delay < -period:
                    nxt = time.monotonic()  # fell behind: skip, do not burst
            try:
                r = self.sensor.read(timeout=max(0.25, 3 * period))
            except DeviceError as e:
                self._error(e)
                if e.fatal:
                    self.sensor.close()
                    self.is_open = False
                continue
            except Exception as e:  # noqa: BLE001 - a driver bug must not kill the sampler thread
                self._error(RotaryError(f"{type(e).__name__}: {e}", code="driver", fatal=True))
                self.sensor.close()
                self.is_open = False
                continue
            self._accept(r)

    def _error(self, e: DeviceError) -> None:
        self.errors.add(e.code, str(e))
        self._last_error_t = time.monotonic_ns()

    def _accept(self, r: RotaryReading) -> None:
        counts = r.counts
        if self._prev_raw is not None:
            d = r.raw - self._prev_raw
            if d > counts / 2:
                self._turns -= 1
            elif d < -counts / 2:
                self._turns += 1
        self._prev_raw = r.raw
        if r.seq is not None and r.seq_modulus:
            if self._prev_seq is not None:
                gap = (r.seq - self._prev_seq) % r.seq_modulus
                if 1 < gap < r.seq_modulus // 2:
                    self.dropped += gap - 1
            self._prev_seq = r.seq
        w = r.magnet_warning
        if w:
            self.warnings[w] = self.warnings.get(w, 0) + 1
            self._last_warning_t = time.monotonic_ns()
        if self.ring.push(r.t_ns, float(r.raw + self._turns * counts)):
            self.samples += 1
            self.last_reading = r


    def angle_at(self, t_ns: int) -> tuple[float, int] | None:
        """Unwrapped angle (counts, continuous) at ``t_ns`` and the distance to the nearest reading."""
        return interpolate_scalar(self.ring, t_ns, self.max_gap_ns, self.max_hold_ns)

    def width_at(self, t_ns: int) -> GripperSample | None:
        got = self.angle_at(t_ns)
        if got is None:
            return None
        angle, age = got
        raw = int(round(angle)) % self.sensor.counts
        cal = self.calibration
        return GripperSample(t_ns, raw, cal.width(angle % self.sensor.counts) if cal is not None else None, age)

    def measured_rate_hz(self, window_s: float = 1.0) -> float:
        now = time.monotonic_ns()
        return rate_from_times([t for t, _ in self.ring.between(now - int(window_s * 1e9), now)], now)

    def info(self) -> DeviceInfo:
        now = time.monotonic_ns()
        last = self.ring.latest()
        if last is None:
            state = "starting" if self.is_open or not self.errors.total else "down"
        elif now - last[0] > self.stale_ns:
            state = "down"
        elif now - max(self._last_error_t, self._last_warning_t) < 2_000_000_000 or self.calibration is None:
            state = "degraded"
        else:
            state = "ok"
        last_error = self.errors.last_error
        if self.calibration is None and not last_error:
            last_error = "no gripper calibration loaded (run: egoguide calibrate gripper)"
        return DeviceInfo(name=self.name, state=state, rate_hz=round(self.measured_rate_hz(), 1),
                          drops=self.dropped, errors=self.errors.total, last_error=last_error[:200],
                          backend=self.sensor.url or self.sensor.backend)
