"""JPEG encoding of camera frames at a configured quality, with an optional resize first.

A camera that delivers its own JPEG (UVC in MJPG mode) is passed through unchanged when its size is
what was asked for and ``passthrough`` is on: no decode, no re-encode (on a Pi 4 that saves roughly
10-15 ms of a core per 640x480 frame). The bytes are checked as the protocol checks them (a JPEG
frame header of the stated size); anything else is decoded and encoded as usual, and counted."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from egoguide.hw.camera.base import CameraFrame
from egoguide.protocol import Image
from egoguide.protocol.errors import ProtocolError
from egoguide.protocol.types import jpeg_size


@dataclass
class JpegEncoder:
    quality: int = 80
    width: int | None = None  # resize to this size first (both or neither)
    height: int | None = None
    passthrough: bool = True  # send a camera's own JPEG as it is when its size suits
    passed: int = 0  # frames sent as the camera's JPEG
    encoded: int = 0  # frames encoded here
    refused: int = 0  # camera JPEGs that failed the check (decoded and re-encoded instead)

    def __post_init__(self) -> None:
        if not 1 <= self.quality <= 100:
            raise ValueError(f"JPEG quality must be 1..100, not {self.quality}")
        if (self.width is None) != (self.height is None):
            raise ValueError("give both width and height to resize, or neither")
        import cv2

        self._cv2 = cv2
        self._params = [int(cv2.IMWRITE_JPEG_QUALITY), int(self.quality)]

    def encode_frame(self, frame: CameraFrame) -> Image:
        """The wire image of a camera frame: the camera's JPEG when it suits, else encoded here."""
        if self.passthrough and frame.jpeg is not None:
            want = (self.width, self.height) if self.width is not None else (frame.width, frame.height)
            try:
                size = jpeg_size(frame.jpeg)
            except ProtocolError:
                size = None
            if size is not None and size == (frame.width, frame.height) == want:
                self.passed += 1
                return Image(bytes(frame.jpeg), size[0], size[1])
            if size is None:
                self.refused += 1
        return self.encode(frame.image)

    def encode(self, image: np.ndarray) -> Image:
        cv2 = self._cv2
        if self.width is not None and self.height is not None and \
                (image.shape[1], image.shape[0]) != (self.width, self.height):
            shrink = self.width < image.shape[1]
            image = cv2.resize(image, (self.width, self.height),
                               interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        ok, buf = cv2.imencode(".jpg", image, self._params)
        if not ok:
            raise ValueError("JPEG encoding failed")
        self.encoded += 1
        return Image(buf.tobytes(), int(image.shape[1]), int(image.shape[0]))


def decode_jpeg(data: bytes) -> np.ndarray:
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("not a decodable JPEG")
    return img
