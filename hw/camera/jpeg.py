"""JPEG encoding of camera frames at a configured quality, with an optional resize first."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from egoguide.protocol import Image


@dataclass
class JpegEncoder:
    quality: int = 80
    width: int | None = None  # resize to this size first (both or neither)
    height: int | None = None

    def __post_init__(self) -> None:
        if not 1 <= self.quality <= 100:
            raise ValueError(f"JPEG quality must be 1..100, not {self.quality}")
        if (self.width is None) != (self.height is None):
            raise ValueError("give both width and height to resize, or neither")
        import cv2

        self._cv2 = cv2
        self._params = [int(cv2.IMWRITE_JPEG_QUALITY), int(self.quality)]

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
        return Image(buf.tobytes(), int(image.shape[1]), int(image.shape[0]))


def decode_jpeg(data: bytes) -> np.ndarray:
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("not a decodable JPEG")
    return img
