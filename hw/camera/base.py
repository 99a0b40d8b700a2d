"""The camera interface: frames with their capture time on the monotonic clock.

Backends (``open_camera`` in __init__.py picks one by device string) deliver BGR uint8 frames;
``CameraStream`` (stream.py) runs one in a thread, counts dropped frames and reconnects with a
backoff after an unplug; ``JpegEncoder`` (jpeg.py) makes the wire image.
"""

from __future__ import annotations

import abc

import numpy as np

from egoguide.common.registry import DeviceError


class CameraError(DeviceError):
    """Codes: disconnected (fatal: reopen), read (one failed grab), timeout, config."""

    code = "camera"


class CameraFrame:
    """One frame. ``image`` is BGR uint8 (H x W x 3, OpenCV order). A camera that delivers compressed
    frames (a UVC camera in MJPG mode) hands out its own JPEG bytes as ``jpeg`` and no pixels: ``image``
    decodes them on first use, so a consumer that only forwards the JPEG (the edge) never decodes."""

    __slots__ = ("t_ns", "index", "timestamp_source", "jpeg", "_image", "_size")

    def __init__(self, t_ns: int, image: np.ndarray | None, index: int, timestamp_source: str = "capture",
                 jpeg: bytes | None = None, size: tuple[int, int] | None = None) -> None:
        if image is None and jpeg is None:
            raise ValueError("a camera frame needs pixels or JPEG bytes")
        self.t_ns = t_ns  # capture time, time.monotonic_ns() clock
        self.index = index  # frames delivered by this camera since it was opened
        self.timestamp_source = timestamp_source  # "driver" (kernel buffer time) or "capture" (read returned)
        self.jpeg = jpeg  # the device's own JPEG (checked: it has a frame header of ``size``), or None
        self._image = image
        if size is None:
            size = (int(image.shape[1]), int(image.shape[0])) if image is not None else (0, 0)
        self._size = size

    @property
    def image(self) -> np.ndarray:
        if self._image is None:
            from egoguide.hw.camera.jpeg import decode_jpeg

            assert self.jpeg is not None
            self._image = decode_jpeg(self.jpeg)
        return self._image

    @property
    def decoded(self) -> bool:
        """True once pixels exist (delivered so, or decoded on demand)."""
        return self._image is not None

    @property
    def width(self) -> int:
        return self._size[0]

    @property
    def height(self) -> int:
        return self._size[1]

    def __repr__(self) -> str:
        kind = "jpeg" if self.jpeg is not None else "bgr"
        return f"CameraFrame(t_ns={self.t_ns}, {self.width}x{self.height} {kind}, index={self.index})"


class Camera(abc.ABC):
    backend: str = ""
    url: str = ""
    width: int = 640
    height: int = 480
    fps: float = 20.0

    @abc.abstractmethod
    def open(self) -> None:
        """Open the device; raises CameraError(fatal=True) when it is not there. Idempotent."""

    @abc.abstractmethod
    def read(self, timeout: float = 1.0) -> CameraFrame:
        """The next frame (blocks for at most about ``timeout``)."""

    @abc.abstractmethod
    def close(self) -> None: ...

    def __enter__(self) -> Camera:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.url!r})"
