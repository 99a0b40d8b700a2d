"""An emulated V4L2 capture device behind the real ``V4L2Camera`` code.

    emulated-v4l2://?width=640&height=480&fps=20&fourcc=MJPG&quality=80&device=/run/egoguide/fake-video0

It speaks the part of ``cv2.VideoCapture`` that ``V4L2Camera`` uses (``isOpened``, ``set``, ``get``,
``grab``, ``retrieve``, ``release``) the way OpenCV's V4L2 backend does for a UVC camera in MJPG mode:
frames are JPEG buffers stamped on the monotonic clock (``CAP_PROP_POS_MSEC``); with
``CAP_PROP_CONVERT_RGB`` on (OpenCV's default) ``retrieve`` decodes them to BGR, with it off it returns
the raw buffer as a 1 x N uint8 array, padded with zeros as some drivers pad ``bytesused``. So the
camera's passthrough and decode paths, the JPEG check and the edge's encoder run exactly as they would
on a device. The JPEGs are the synthetic scene (synthetic.py), encoded once up front (a pool of
``pool`` frames replayed in turn), so the emulator itself costs next to nothing per frame and a
benchmark of the edge measures the edge. ``device=PATH`` emulates unplugging, as ``synthetic://`` does.
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np

from egoguide.common.registry import DeviceURL
from egoguide.hw.camera.opencv import V4L2Camera


class EmulatedCapture:
    """``cv2.VideoCapture`` as OpenCV's V4L2 backend behaves for an MJPG camera."""

    def __init__(self, width: int, height: int, fps: float, quality: int = 80, pool: int = 20, seed: int = 0,
                 device: str | None = None, pad: int = 4096) -> None:
        import cv2

        from egoguide.hw.camera.synthetic import SyntheticCamera

        self._cv2 = cv2
        self.device = device
        self.fps = fps
        self.props: dict[int, float] = {cv2.CAP_PROP_FRAME_WIDTH: float(width), cv2.CAP_PROP_FRAME_HEIGHT: float(height),
                                        cv2.CAP_PROP_FPS: float(fps), cv2.CAP_PROP_CONVERT_RGB: 1.0}
        scene = SyntheticCamera(width, height, fps, seed)
        params = [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)]
        self.frames = []
        for i in range(max(1, pool)):
            ok, buf = cv2.imencode(".jpg", scene.render(i / fps, i), params)
            assert ok
            self.frames.append(np.concatenate([buf.reshape(-1), np.zeros(pad, np.uint8)]).reshape(1, -1))
        self._open = device is None or os.path.exists(device)
        self._n = 0
        self._next = time.monotonic()
        self._t_ms = 0.0
        self.decodes = 0  # frames retrieve() decoded (the backend's own conversion)

    def isOpened(self) -> bool:  # noqa: N802 - cv2.VideoCapture's name
        return self._open

    def set(self, prop: int, value: float) -> bool:
        if prop == self._cv2.CAP_PROP_FOURCC:
            return int(value) == self._cv2.VideoWriter.fourcc(*"MJPG")  # VideoWriter_fourcc: not in the stubs
        self.props[prop] = float(value)
        return True

    def get(self, prop: int) -> float:
        if prop == self._cv2.CAP_PROP_POS_MSEC:
            return self._t_ms
        return self.props.get(prop, 0.0)

    def grab(self) -> bool:
        if not self._open or (self.device is not None and not os.path.exists(self.device)):
            return False
        delay = self._next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        self._next = max(self._next + 1.0 / self.fps, time.monotonic() - 1.0 / self.fps)
        self._t_ms = time.monotonic_ns() / 1e6  # the kernel's buffer time on CLOCK_MONOTONIC
        self._n += 1
        return True

    def retrieve(self) -> tuple[bool, Any]:
        buf = self.frames[self._n % len(self.frames)]
        if self.props.get(self._cv2.CAP_PROP_CONVERT_RGB, 1.0):
            self.decodes += 1
            return True, self._cv2.imdecode(buf.reshape(-1), self._cv2.IMREAD_COLOR)
        return True, buf

    def release(self) -> None:
        self._open = False


def open_emulated_v4l2(u: DeviceURL) -> V4L2Camera:
    w, h = u.get_int("width", 640, 16, 8192) or 640, u.get_int("height", 480, 16, 8192) or 480
    fps = u.get_float("fps", 20.0, 0.1, 1000.0) or 20.0
    quality = u.get_int("quality", 80, 1, 100) or 80
    pool = u.get_int("pool", 20, 1, 1000) or 20
    seed = u.get_int("seed", 0) or 0
    device = u.get_str("device", None) or None
    fourcc = u.get_str("fourcc", "MJPG") or "MJPG"

    def capture(_dev: str) -> EmulatedCapture:
        return EmulatedCapture(w, h, fps, quality, pool, seed, device)

    return V4L2Camera(device or "emulated", w, h, fps, fourcc, u.get_bool("driver_timestamps", True), u.text,
                      raw=u.get_bool("raw", True), capture=capture)
