"""Runs a camera in its own thread: hands the newest frame to the consumer, counts dropped frames,
and reopens the device with a growing backoff after it disappears."""

from __future__ import annotations

import logging
import threading
import time

from egoguide.common.registry import DeviceError
from egoguide.common.ringbuffer import rate_from_times
from egoguide.common.service import ErrorCounter
from egoguide.hw.camera.base import Camera, CameraError, CameraFrame
from egoguide.protocol import DeviceInfo

log = logging.getLogger(__name__)



class CameraStream:
    """``get(timeout)`` returns each frame at most once, newest first; a frame replaced before anyone
    took it counts as dropped, as does a gap in the camera's own timing (> 1.5 frame periods)."""

    def __init__(self, camera: Camera, name: str = "camera", reopen_min_s: float = 0.2, reopen_max_s: float = 5.0,
                 stale_s: float = 1.0) -> None:
        self.camera = camera
        self.name = name
        self.reopen_min_s, self.reopen_max_s = reopen_min_s, reopen_max_s
        self.stale_ns = int(stale_s * 1e9)
        self.errors = ErrorCounter(f"{name} ({camera.url or camera.backend})", logger=log)
        self.frames = 0
        self.dropped = 0  # replaced before being taken, or missing from the camera's cadence
        self.reconnects = 0
        self.is_open = False
        self._latest: CameraFrame | None = None
        self._taken = True
        self._last_t = 0
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._times: list[int] = []

    def start(self) -> CameraStream:
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-capture", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
        self.camera.close()
        self.is_open = False

    def _run(self) -> None:
        backoff = self.reopen_min_s
        while not self._stop.is_set():
            if not self.is_open:
                try:
                    self.camera.open()
                except DeviceError as e:
                    self.errors.add(e.code, str(e))
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2, self.reopen_max_s)
                    continue
                if self.frames:
                    self.reconnects += 1
                    log.info("%s: %s is back", self.name, self.camera.url)
                self.is_open = True
                self._last_t = 0
                backoff = self.reopen_min_s
            try:
                f = self.camera.read(timeout=1.0)
            except DeviceError as e:
                self.errors.add(e.code, str(e))
                if e.fatal:
                    self.camera.close()
                    self.is_open = False
                continue
            except Exception as e:  # noqa: BLE001 - a driver bug must not end capture for good
                self.errors.add("driver", f"{type(e).__name__}: {e}")
                self.camera.close()
                self.is_open = False
                self._stop.wait(backoff)
                continue
            self._deliver(f)

    def _deliver(self, f: CameraFrame) -> None:
        period = 1e9 / max(self.camera.fps, 0.1)
        if self._last_t and f.t_ns - self._last_t > 1.5 * period:
            self.dropped += int(round((f.t_ns - self._last_t) / period)) - 1
        self._last_t = f.t_ns
        with self._cond:
            if not self._taken:
                self.dropped += 1
            self._latest = f
            self._taken = False
            self.frames += 1
            self._times.append(f.t_ns)
            if len(self._times) > 64:
                del self._times[:32]
            self._cond.notify_all()

    def get(self, timeout: float) -> CameraFrame | None:
        """The newest frame not yet taken, waiting up to ``timeout`` s; None if none came."""
        with self._cond:
            if self._taken:
                self._cond.wait_for(lambda: not self._taken or self._stop.is_set(), timeout)
            if self._taken or self._latest is None:
                return None
            self._taken = True
            return self._latest

    def measured_rate_hz(self, window_s: float = 2.0) -> float:
        now = time.monotonic_ns()
        with self._cond:
            recent = [t for t in self._times if now - t <= window_s * 1e9]
        return rate_from_times(recent, now)

    def info(self) -> DeviceInfo:
        now = time.monotonic_ns()
        if not self.frames:
            state = "down" if self.errors.total else "starting"
        elif not self.is_open or now - self._last_t > self.stale_ns:
            state = "down"
        elif self.frames > 2 * self.camera.fps and self.measured_rate_hz() < 0.8 * self.camera.fps:
            state = "degraded"
        else:
            state = "ok"
        return DeviceInfo(name=self.name, state=state, rate_hz=round(self.measured_rate_hz(), 1), drops=self.dropped,
                          errors=self.errors.total, last_error=self.errors.last_error[:200],
                          backend=self.camera.url or self.camera.backend)


__all__ = ["CameraStream", "CameraError"]
