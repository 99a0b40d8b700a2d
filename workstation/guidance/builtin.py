"""``builtin``: a weight-free, deterministic image encoder for machines without DINOv2/CLIP weights.

Each image is resized to 128×96 (area interpolation) and described over a three-level spatial pyramid
(1×1, 2×2, 4×4 = 21 cells) by
- a colour histogram per cell: 8 hue × 2 saturation bins for chromatic pixels plus 4 brightness bins for
  achromatic ones (saturation or value below a threshold), i.e. 20 bins;
- a gradient-orientation histogram per cell: 9 unsigned orientation bins (0..180°), weighted by the
  Sobel gradient magnitude (HOG-style).
Every cell histogram is L1-normalised (gradients with a floor so flat cells stay small rather than
amplify noise) and square-rooted (Hellinger map), level l is weighted by 2^-l so every level carries the
same weight, and the whole vector (21 × 29 = 609 dims) is L2-normalised. The cosine of two such vectors is
then the average Bhattacharyya affinity of their cell histograms.

Limits (see README): it knows nothing about objects or semantics; it is sensitive to lighting, white
balance and exposure; it is only coarsely sensitive to layout (4×4 cells) and insensitive to small
displacements inside a cell. It tells "the same scene from the same view" from "a different arrangement or
viewpoint" well enough to drive guidance, but its novelty values are not comparable with DINOv2's or
CLIP's, and memories built with it are not reused by them (different fingerprint).
"""

from __future__ import annotations

import hashlib

import numpy as np

from egoguide.workstation.guidance.config import EncoderSpec
from egoguide.workstation.guidance.encoders import Encoder, register_encoder

W, H = 128, 96
GRID = 4  # finest pyramid level: GRID × GRID cells
HUE_BINS, SAT_BINS, GREY_BINS = 8, 2, 4
COLOUR_BINS = HUE_BINS * SAT_BINS + GREY_BINS
ORI_BINS = 9
CHROMA_MIN = 40  # saturation and value (0..255) below this count as achromatic
GRAD_FLOOR = 8.0  # per-pixel gradient magnitude floor in the L1 normaliser (grey levels)
VERSION = 1


def _cell_index() -> np.ndarray:
    ys = (np.arange(H) * GRID) // H
    xs = (np.arange(W) * GRID) // W
    return (ys[:, None] * GRID + xs[None, :]).ravel()


class BuiltinEncoder(Encoder):
    name = "builtin"

    def __init__(self, spec: EncoderSpec | None = None) -> None:
        import cv2

        self._cv2 = cv2
        self._cells = _cell_index()
        self._px_per_cell = np.bincount(self._cells, minlength=GRID * GRID).astype(np.float32)
        self.levels = [1, 2, 4]
        self.dim = sum(g * g for g in self.levels) * (COLOUR_BINS + ORI_BINS)
        self.min_side = H
        desc = f"builtin-v{VERSION} {W}x{H} grid{self.levels} colour{COLOUR_BINS} ori{ORI_BINS}"
        self.fingerprint = hashlib.sha256(desc.encode()).hexdigest()[:16]

    def describe(self) -> str:
        return f"builtin (weight-free colour+gradient pyramid, D={self.dim}, cpu)"

    def _one(self, rgb: np.ndarray) -> np.ndarray:
        cv2 = self._cv2
        interp = cv2.INTER_AREA if rgb.shape[0] >= H and rgb.shape[1] >= W else cv2.INTER_LINEAR
        small = cv2.resize(rgb, (W, H), interpolation=interp)
        hsv = cv2.cvtColor(small, cv2.COLOR_RGB2HSV)  # H 0..179, S, V 0..255
        h = hsv[..., 0].ravel().astype(np.int32)
        s = hsv[..., 1].ravel().astype(np.int32)
        v = hsv[..., 2].ravel().astype(np.int32)
        chroma = (s >= CHROMA_MIN) & (v >= CHROMA_MIN)
        hue_bin = (h * HUE_BINS) // 180
        sat_bin = np.minimum((s - CHROMA_MIN) * SAT_BINS // (256 - CHROMA_MIN), SAT_BINS - 1)
        grey_bin = HUE_BINS * SAT_BINS + np.minimum(v * GREY_BINS // 256, GREY_BINS - 1)
        cbin = np.where(chroma, hue_bin * SAT_BINS + sat_bin, grey_bin)
        colour = np.bincount(self._cells * COLOUR_BINS + cbin, minlength=GRID * GRID * COLOUR_BINS)
        colour = colour.reshape(GRID * GRID, COLOUR_BINS).astype(np.float32)

        grey = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY).astype(np.float32)
        gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3).ravel()
        gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3).ravel()
        mag = np.sqrt(gx * gx + gy * gy) / 4.0  # Sobel's gain is 4 for a unit step per pixel
        ang = np.arctan2(gy, gx) % np.pi
        obin = np.minimum((ang * (ORI_BINS / np.pi)).astype(np.int32), ORI_BINS - 1)
        ori = np.bincount(self._cells * ORI_BINS + obin, weights=mag, minlength=GRID * GRID * ORI_BINS)
        ori = ori.reshape(GRID * GRID, ORI_BINS).astype(np.float32)

        parts = []
        cg = colour.reshape(GRID, GRID, COLOUR_BINS)
        og = ori.reshape(GRID, GRID, ORI_BINS)
        pg = self._px_per_cell.reshape(GRID, GRID)
        for li, g in enumerate(self.levels):
            f = GRID // g  # sum f×f fine cells into one cell of this level
            c = cg.reshape(g, f, g, f, COLOUR_BINS).sum(axis=(1, 3)).reshape(g * g, COLOUR_BINS)
            o = og.reshape(g, f, g, f, ORI_BINS).sum(axis=(1, 3)).reshape(g * g, ORI_BINS)
            npx = pg.reshape(g, f, g, f).sum(axis=(1, 3)).reshape(g * g, 1)
            c = np.sqrt(c / npx)
            o = np.sqrt(o / (o.sum(axis=1, keepdims=True) + GRAD_FLOOR * npx))
            w = 2.0 ** -li
            parts.append((w * c).ravel())
            parts.append((w * o).ravel())
        return np.concatenate(parts)

    def _encode(self, images: list[np.ndarray]) -> np.ndarray:
        return np.stack([self._one(im) for im in images]).astype(np.float32)


@register_encoder("builtin")
def _make(spec: EncoderSpec) -> Encoder:
    return BuiltinEncoder(spec)
