"""A camera that renders a moving synthetic scene, for rigs without a camera.

    synthetic://?width=640&height=480&fps=20&seed=0&device=/run/egoguide/fake-video0

The scene is a deterministic function of the monotonic time (textured table, two objects on smooth
paths, a rotating bar, the frame number), so consecutive frames differ the way a moving wrist view
does and JPEG sizes are realistic. ``device=PATH`` makes the camera behave like a /dev/videoN node:
while PATH does not exist the camera is unplugged (open and read fail as V4L2 does), which lets tests
and demos pull and replug it, across processes too.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

from egoguide.common.registry import DeviceURL
from egoguide.hw.camera.base import Camera, CameraError, CameraFrame

# colour (BGR), x and y frequency (Hz), phase: two objects moving on smooth Lissajous paths
_OBJECTS = (((0, 90, 230), 0.31, 0.23, 0.0), ((220, 120, 30), 0.17, 0.29, 2.0))


class SyntheticCamera(Camera):
    backend = "synthetic"

    def __init__(self, width: int = 640, height: int = 480, fps: float = 20.0, seed: int = 0,
                 device: str | None = None, url: str = "") -> None:
        import cv2

        self._cv2 = cv2
        self.width, self.height, self.fps = width, height, fps
        self.seed = seed
        self.device = device
        self.url = url
        g = np.random.default_rng(seed)
        small = (g.random((max(height // 16, 2), max(width // 16, 2), 3)) * 120 + 60).astype(np.uint8)
        tex = cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
        fine = g.integers(0, 24, (height, width, 1), dtype=np.uint8)
        self._background = cv2.add(tex, np.repeat(fine, 3, axis=2))
        self._open = False
        self._n = 0
        self._next = 0.0

    def _present(self) -> bool:
        return self.device is None or os.path.exists(self.device)

    def open(self) -> None:
        if self._open:
            return
        if not self._present():
            raise CameraError(f"{self.device} does not exist (camera unplugged)", code="disconnected", fatal=True)
        self._open = True
        self._next = time.monotonic()

    def render(self, t_s: float, index: int = 0) -> np.ndarray:
        """The scene at time ``t_s`` (seconds on the monotonic clock)."""
        cv2 = self._cv2
        w, h = self.width, self.height
        img = self._background.copy()
        s = min(w, h)
        for k, (color, fx, fy, ph) in enumerate(_OBJECTS):
            cx = int(w * (0.5 + 0.35 * math.sin(2 * math.pi * fx * t_s + ph)))
            cy = int(h * (0.5 + 0.3 * math.sin(2 * math.pi * fy * t_s + 1.3 * ph + k)))
            cv2.circle(img, (cx, cy), max(4, s // (7 + 3 * k)), color, -1, cv2.LINE_AA)
        a = 2 * math.pi * 0.1 * t_s
        c = (w // 2, h // 2)
        d = (int(0.4 * s * math.cos(a)), int(0.4 * s * math.sin(a)))
        cv2.line(img, (c[0] - d[0], c[1] - d[1]), (c[0] + d[0], c[1] + d[1]), (40, 200, 40), max(2, s // 60),
                 cv2.LINE_AA)
        cv2.putText(img, f"{index:06d}", (8, max(16, h // 12)), cv2.FONT_HERSHEY_SIMPLEX, max(0.4, s / 800),
                    (255, 255, 255), 1, cv2.LINE_AA)
        return img

    def read(self, timeout: float = 1.0) -> CameraFrame:
        if not self._open:
            self.open()
        delay = self._next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        period = 1.0 / self.fps
        self._next = max(self._next + period, time.monotonic() - period)
        if not self._present():
            self.close()
            raise CameraError(f"{self.device} vanished (camera unplugged)", code="disconnected", fatal=True)
        t = time.monotonic_ns()
        self._n += 1
        return CameraFrame(t, self.render(t / 1e9, self._n), self._n, "capture")

    def close(self) -> None:
        self._open = False


def open_synthetic(u: DeviceURL) -> SyntheticCamera:
    return SyntheticCamera(u.get_int("width", 640, 16, 8192) or 640, u.get_int("height", 480, 16, 8192) or 480,
                           u.get_float("fps", 20.0, 0.1, 1000.0) or 20.0, u.get_int("seed", 0) or 0,
                           u.get_str("device", None) or (u.target or None), u.text)
