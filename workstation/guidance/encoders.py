"""Image encoders: one interface, a registry by name.

An encoder turns a batch of RGB uint8 images (each H×W×3; sizes may differ within a batch) into
L2-normalised float32 features of shape (B, D). Memories remember the encoder's ``fingerprint`` (weights,
preprocessing and pooling) and refuse features from another one, so a memory built with one model is
never silently scored with another.

    enc = create_encoder(EncoderSpec("dinov2", model="/models/dinov2-small"))
    feats = enc.encode([rgb_a, rgb_b])          # (2, 384) float32, unit rows

Registered names: ``builtin`` (weight-free, see builtin.py), ``dinov2`` and ``clip`` (transformers, see
hf.py). Add another with ``@register_encoder("name")`` on a factory taking an ``EncoderSpec``.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence

import numpy as np

from egoguide.workstation.guidance.config import EncoderSpec

MAX_SIDE = 4096  # the protocol's image limit; nothing larger reaches an encoder


class EncoderError(RuntimeError):
    """An encoder could not be created or could not encode its input."""


class Encoder(abc.ABC):
    name: str = ""  # registry name
    label: str = ""  # memory label (EncoderSpec.label)
    dim: int = 0
    fingerprint: str = ""  # stable id of weights + preprocessing + pooling
    min_side: int = 0  # the smallest image side the encoder needs before its own resize (decode hint)

    @abc.abstractmethod
    def _encode(self, images: list[np.ndarray]) -> np.ndarray:
        """Checked RGB uint8 images -> (B, D) float32 features (normalised by ``encode``)."""

    @abc.abstractmethod
    def describe(self) -> str:
        """One line for status output: what runs, where and how (e.g. model, device, precision)."""

    def encode(self, images: Sequence[np.ndarray] | np.ndarray) -> np.ndarray:
        imgs = check_images(images)
        if not imgs:
            return np.zeros((0, self.dim), np.float32)
        out = np.asarray(self._encode(imgs), dtype=np.float32)
        if out.shape != (len(imgs), self.dim):
            raise EncoderError(f"{self.name}: produced {out.shape}, expected ({len(imgs)}, {self.dim})")
        return l2_normalize(out)

    def close(self) -> None:  # noqa: B027 - optional hook: release weights / GPU memory
        return None

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.describe()}>"


def l2_normalize(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    if not np.all(np.isfinite(n)):
        raise EncoderError("encoder produced non-finite features")
    # A zero vector (e.g. an all-black image for a histogram encoder) stays zero: cosine 0 to everything.
    return x / np.maximum(n, 1e-12)


def check_images(images: Sequence[np.ndarray] | np.ndarray) -> list[np.ndarray]:
    """Validate and normalise the input: a (B,H,W,3) array or a sequence of (H,W,3)/(H,W)/(H,W,4)
    uint8 arrays -> list of C-contiguous (H,W,3) uint8."""
    if isinstance(images, np.ndarray):
        if images.ndim == 3:
            raise EncoderError("encode() takes a batch: wrap a single image in a list")
        images = list(images)
    out = []
    for i, im in enumerate(images):
        im = np.asarray(im)
        if im.dtype != np.uint8:
            raise EncoderError(f"image {i}: expected uint8 RGB, got {im.dtype}")
        if im.ndim == 2:
            im = np.repeat(im[:, :, None], 3, axis=2)
        elif im.ndim == 3 and im.shape[2] == 1:
            im = np.repeat(im, 3, axis=2)
        elif im.ndim == 3 and im.shape[2] == 4:
            im = im[:, :, :3]
        if im.ndim != 3 or im.shape[2] != 3:
            raise EncoderError(f"image {i}: expected H×W×3, got shape {im.shape}")
        h, w = im.shape[:2]
        if not (1 <= h <= MAX_SIDE and 1 <= w <= MAX_SIDE):
            raise EncoderError(f"image {i}: size {w}×{h} outside 1..{MAX_SIDE}")
        out.append(np.ascontiguousarray(im))
    return out


# --- registry -------------------------------------------------------------------------------------
_REGISTRY: dict[str, Callable[[EncoderSpec], Encoder]] = {}
_LAZY = {"builtin": "egoguide.workstation.guidance.builtin", "dinov2": "egoguide.workstation.guidance.hf",
         "clip": "egoguide.workstation.guidance.hf"}


def register_encoder(name: str) -> Callable[[Callable[[EncoderSpec], Encoder]], Callable[[EncoderSpec], Encoder]]:
    def deco(factory: Callable[[EncoderSpec], Encoder]) -> Callable[[EncoderSpec], Encoder]:
        _REGISTRY[name] = factory
        return factory

    return deco


def available_encoders() -> list[str]:
    return sorted(set(_REGISTRY) | set(_LAZY))


def create_encoder(spec: EncoderSpec | str) -> Encoder:
    if isinstance(spec, str):
        spec = EncoderSpec(spec)
    if spec.name not in _REGISTRY and spec.name in _LAZY:
        import importlib

        importlib.import_module(_LAZY[spec.name])  # registers itself; keeps torch out of builtin-only use
    try:
        factory = _REGISTRY[spec.name]
    except KeyError:
        raise EncoderError(f"unknown encoder {spec.name!r}; available: {', '.join(available_encoders())}") from None
    enc = factory(spec)
    enc.label = spec.label
    return enc


def create_encoders(specs: Sequence[EncoderSpec]) -> list[Encoder]:
    out: list[Encoder] = []
    try:
        for s in specs:
            out.append(create_encoder(s))
    except BaseException:
        for e in out:
            e.close()
        raise
    return out
