"""Image preparation for the policy: crop, resize (letterbox or stretch) and colour jitter, on uint8 RGB.

Runs inside DataLoader workers (cv2, one thread each) and, without the random parts, at inference, so a
deployed policy sees exactly the geometry it was trained on (centre crop instead of the random crop).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class ImageAug:
    crop_frac: float = 1.0
    brightness: float = 0.0
    contrast: float = 0.0
    saturation: float = 0.0
    hue: float = 0.0

    @classmethod
    def from_data_config(cls, cfg, train: bool) -> ImageAug:
        if not (train and cfg.augment):
            return cls(crop_frac=cfg.crop_frac)
        return cls(cfg.crop_frac, cfg.brightness, cfg.contrast, cfg.saturation, cfg.hue)


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG bytes -> RGB uint8 (H, W, 3); a clear error for bytes that are not an image."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"undecodable JPEG ({len(data)} bytes)")
    return img[:, :, ::-1]


def _resize(img: np.ndarray, size: int, mode: str) -> np.ndarray:
    h, w = img.shape[:2]
    interp = cv2.INTER_AREA if max(h, w) > size else cv2.INTER_LINEAR
    if mode == "stretch" or h == w:
        return cv2.resize(img, (size, size), interpolation=interp)
    if mode != "pad":
        raise ValueError(f"unknown resize mode {mode!r} (pad, stretch)")
    s = size / max(h, w)
    nh, nw = max(1, round(h * s)), max(1, round(w * s))
    small = cv2.resize(img, (nw, nh), interpolation=interp)
    out = np.zeros((size, size, 3), np.uint8)
    y0, x0 = (size - nh) // 2, (size - nw) // 2
    out[y0:y0 + nh, x0:x0 + nw] = small
    return out


def prepare_image(img: np.ndarray, size: int, resize: str = "pad", aug: ImageAug = ImageAug(),
                  rng: np.random.Generator | None = None) -> np.ndarray:
    """RGB uint8 (H, W, 3) -> RGB uint8 (size, size, 3). ``rng`` None means deterministic (eval)."""
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected an RGB uint8 (H, W, 3) image, got {img.dtype} {img.shape}")
    h, w = img.shape[:2]
    if aug.crop_frac < 1.0:
        ch, cw = max(1, round(h * aug.crop_frac)), max(1, round(w * aug.crop_frac))
        if rng is None:
            y0, x0 = (h - ch) // 2, (w - cw) // 2
        else:
            y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        img = img[y0:y0 + ch, x0:x0 + cw]
    out = _resize(np.ascontiguousarray(img), size, resize)
    if rng is None or not (aug.brightness or aug.contrast or aug.saturation or aug.hue):
        return out
    x: np.ndarray = out.astype(np.float32)
    if aug.brightness:
        x *= rng.uniform(1 - aug.brightness, 1 + aug.brightness)
    if aug.contrast:
        m = x.mean()
        x = (x - m) * rng.uniform(1 - aug.contrast, 1 + aug.contrast) + m
    if aug.saturation:
        grey = x @ np.array([0.299, 0.587, 0.114], np.float32)
        x = grey[..., None] + (x - grey[..., None]) * rng.uniform(1 - aug.saturation, 1 + aug.saturation)
    x = np.clip(x, 0, 255).astype(np.uint8)
    if aug.hue:
        hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV)
        shift = int(round(rng.uniform(-aug.hue, aug.hue) * 180))
        hsv[..., 0] = ((hsv[..., 0].astype(np.int16) + shift) % 180).astype(np.uint8)
        x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return x
