"""The camera interface: frames with their capture time on the monotonic clock.

Backends (``open_camera`` in __init__.py picks one by device string) deliver BGR uint8 frames;
``CameraStream`` (stream.py) runs one in a thread, counts dropped frames and reconnects with a
backoff after an unplug; ``JpegEncoder`` (jpeg.py) makes the wire image.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from egoguide.common.registry import DeviceError


class CameraError(DeviceError):
    """Codes: disconnected (fatal: reopen), read (one failed grab), timeout, config."""

    code = "camera"


@dataclass(frozen=True, slots=True)
class CameraFrame:
    t_ns: int  # capture time, time.monotonic_ns() clock
    image: np.ndarray  # H x W x 3, uint8, BGR (OpenCV order)
    index: int  # frames delivered by this camera since it was opened
    timestamp_source: str = "capture"  # "driver" (kernel buffer time) or "capture" (when read returned)

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])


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
