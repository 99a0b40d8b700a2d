"""Cameras through OpenCV: a V4L2 device, or a video file played back in real time.

    v4l2:///dev/video0?width=640&height=480&fps=20&fourcc=MJPG
    video://clips/demo.mp4?fps=20&loop=1&width=640&height=480

V4L2 frame time: OpenCV's V4L2 backend reports the kernel buffer timestamp as CAP_PROP_POS_MSEC. Most
UVC drivers stamp buffers on CLOCK_MONOTONIC (V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC), the clock the edge
uses, so when the value is a plausible monotonic time (in the last second) it is used as the capture
time; otherwise (other drivers, other OpenCV builds) the time ``read`` returned is.

MJPG: with ``fourcc=MJPG`` the camera's own JPEG is handed out undecoded (``CAP_PROP_CONVERT_RGB`` off:
OpenCV's V4L2 backend then returns the raw buffer), checked for a frame header as the protocol checks
it, and decoded only if a consumer asks for pixels (``CameraFrame.image``); the edge sends it as it is
when no resize is configured. ``raw=0`` restores OpenCV's own decoding. ``emulated-v4l2://`` drives this
same class with an emulated capture device (hw/camera/v4l2_emulator.py).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

from egoguide.common.registry import BackendUnavailable, DeviceURL
from egoguide.hw.camera.base import Camera, CameraError, CameraFrame
from egoguide.protocol.errors import ProtocolError
from egoguide.protocol.types import jpeg_size

MAX_JPEG_BYTES = 8 << 20  # a raw buffer larger than this is not one frame of any UVC camera we support


def _cv2():
    try:
        import cv2
    except ImportError as e:
        raise BackendUnavailable(f"cameras need OpenCV (pip install opencv-python-headless): {e}") from None
    return cv2


class V4L2Camera(Camera):
    backend = "v4l2"

    def __init__(self, device: str, width: int = 640, height: int = 480, fps: float = 20.0, fourcc: str = "",
                 driver_timestamps: bool = True, url: str = "", raw: bool = True,
                 capture: Callable[[str], Any] | None = None) -> None:
        self.device = device
        self.width, self.height, self.fps = width, height, fps
        self.fourcc = fourcc
        self.driver_timestamps = driver_timestamps
        self.url = url
        self.raw_wanted = raw and fourcc.upper() == "MJPG"
        self.raw = False  # the backend accepted CONVERT_RGB off and hands out JPEG buffers
        self._capture = capture  # None: OpenCV's V4L2 backend on a device node
        self.cap: Any = None
        self._n = 0
        self._fails = 0

    def open(self) -> None:
        if self.cap is not None:
            return
        cv2 = _cv2()
        if self._capture is not None:
            cap = self._capture(self.device)
        else:
            if not os.path.exists(self.device):
                raise CameraError(f"{self.device} does not exist (camera unplugged?)", code="disconnected",
                                  fatal=True)
            cap = cv2.VideoCapture(self.device, cv2.CAP_V4L2)
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"cannot open {self.device} (in use, or no permission: is the user in the 'video' "
                              "group?)", code="disconnected", fatal=True)
        if self.fourcc:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*self.fourcc))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        cap.set(cv2.CAP_PROP_FPS, self.fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 2)  # a deep driver queue only adds latency
        # The camera's own JPEG, undecoded: only the V4L2 backend honours this, and only for compressed
        # formats; a backend that refuses keeps decoding (and says so by returning False).
        self.raw = bool(self.raw_wanted and cap.set(cv2.CAP_PROP_CONVERT_RGB, 0))
        self.cap = cap
        self._fails = 0

    def read(self, timeout: float = 1.0) -> CameraFrame:
        cv2 = _cv2()
        if self.cap is None:
            self.open()
        assert self.cap is not None
        ok = self.cap.grab()
        now = time.monotonic_ns()
        if not ok:
            self._fails += 1
            if self._fails >= 3 or not os.path.exists(self.device):
                self.close()
                raise CameraError(f"{self.device} stopped delivering frames (unplugged?)", code="disconnected",
                                  fatal=True)
            raise CameraError(f"{self.device}: grab failed", code="read")
        ok, img = self.cap.retrieve()
        if not ok or img is None:
            raise CameraError(f"{self.device}: retrieve failed", code="read")
        self._fails = 0
        jpeg = None
        if self.raw and (img.ndim == 1 or (img.ndim == 2 and 1 in img.shape)):
            jpeg, size = self._check_jpeg(img.tobytes())
        t, src = now, "capture"
        if self.driver_timestamps:
            ms = self.cap.get(cv2.CAP_PROP_POS_MSEC)
            drv = int(ms * 1e6) if ms and ms > 0 else 0
            if 0 <= now - drv < 1_000_000_000:
                t, src = drv, "driver"
        self._n += 1
        if jpeg is not None:
            return CameraFrame(t, None, self._n, src, jpeg=jpeg, size=size)
        return CameraFrame(t, img, self._n, src)

    def _check_jpeg(self, data: bytes) -> tuple[bytes, tuple[int, int]]:
        """The JPEG in a raw MJPG buffer, as the protocol will check it: a frame header (SOF) with the
        image size; bytes after the last EOI (a driver's padding) are cut."""
        if len(data) > MAX_JPEG_BYTES:
            raise CameraError(f"{self.device}: a {len(data)}-byte buffer is not one frame", code="corrupt")
        end = data.rfind(b"\xff\xd9")
        if end > 0:
            data = data[: end + 2]
        try:
            size = jpeg_size(data)
        except ProtocolError as e:
            raise CameraError(f"{self.device}: the camera's JPEG is unusable ({e})", code="corrupt") from None
        return data, size

    def close(self) -> None:
        if self.cap is not None:
            self.cap.release()
            self.cap = None


class VideoFileCamera(Camera):
    """Plays a file at ``fps`` (the file's own rate unless given), stamped when each frame is due."""

    backend = "video"

    def __init__(self, path: str, fps: float | None = None, loop: bool = True, width: int | None = None,
                 height: int | None = None, url: str = "") -> None:
        self.path = path
        self._fps = fps
        self.loop = loop
        self._size = (width, height) if width and height else None
        self.url = url
        self.cap = None
        self._n = 0
        self._next = 0.0

    def open(self) -> None:
        if self.cap is not None:
            return
        cv2 = _cv2()
        if not os.path.exists(self.path):
            raise CameraError(f"video file {self.path} not found", code="disconnected", fatal=True)
        cap = cv2.VideoCapture(self.path)
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"cannot decode video file {self.path}", code="disconnected", fatal=True)
        self.cap = cap
        file_fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
        self.fps = float(self._fps or (file_fps if 1 <= file_fps <= 240 else 20.0))
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.width, self.height = self._size or (w, h)
        self._next = time.monotonic()

    def read(self, timeout: float = 1.0) -> CameraFrame:
        cv2 = _cv2()
        if self.cap is None:
            self.open()
        assert self.cap is not None
        delay = self._next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        self._next = max(self._next + 1.0 / self.fps, time.monotonic() - 1.0 / self.fps)
        if not os.path.exists(self.path):  # the "device" went away (moved, unmounted)
            self.close()
            raise CameraError(f"video file {self.path} vanished", code="disconnected", fatal=True)
        ok, img = self.cap.read()
        if not ok and self.loop:
            self.cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, img = self.cap.read()
        if not ok or img is None:
            self.close()
            raise CameraError(f"video file {self.path} ended", code="disconnected", fatal=True)
        if self._size and (img.shape[1], img.shape[0]) != self._size:
            img = cv2.resize(img, self._size, interpolation=cv2.INTER_AREA)
        self._n += 1
        return CameraFrame(time.monotonic_ns(), img, self._n, "capture")

    def close(self) -> None:
        if self.cap is not None:
            self.cap.release()
            self.cap = None


def open_v4l2(u: DeviceURL) -> V4L2Camera:
    dev = u.target or "/dev/video0"
    if dev.isdigit():
        dev = f"/dev/video{dev}"
    fourcc = u.get_str("fourcc", "") or ""
    if fourcc and len(fourcc) != 4:
        raise CameraError(f"{u.text}: fourcc must be 4 characters, e.g. MJPG", code="config")
    return V4L2Camera(dev, u.get_int("width", 640, 16, 8192) or 640, u.get_int("height", 480, 16, 8192) or 480,
                      u.get_float("fps", 20.0, 0.1, 1000.0) or 20.0, fourcc,
                      u.get_bool("driver_timestamps", True), u.text, raw=u.get_bool("raw", True))


def open_video(u: DeviceURL) -> VideoFileCamera:
    path = u.target
    if not path:
        raise CameraError(f"{u.text}: expected video://PATH", code="config")
    w, h = u.get_int("width", None, 16, 8192), u.get_int("height", None, 16, 8192)
    if (w is None) != (h is None):
        raise CameraError(f"{u.text}: give both width and height, or neither", code="config")
    return VideoFileCamera(path, u.get_float("fps", None, 0.1, 1000.0), u.get_bool("loop", True), w, h, u.text)
