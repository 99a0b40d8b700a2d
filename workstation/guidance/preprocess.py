"""Image preprocessing that matches a transformers image processor's saved configuration, in torch.

It reproduces what ``BitImageProcessor`` (DINOv2) and ``CLIPImageProcessor`` do, without torchvision or
PIL and on the model's device: resize (shortest edge, truncating the long edge as transformers does, or an
exact height × width), round to uint8 levels (the processors resize uint8 images through PIL), center
crop (zero-padded when the image is smaller, as transformers does), rescale and normalise. Resizing uses
torch's antialiased bicubic/bilinear filters, which follow PIL's: the result differs from the official
processor by at most one grey level per pixel when downscaling (tested).

The configuration is read from ``preprocessor_config.json`` beside the weights when there is one; the
old formats (``size: 224``, ``crop_size: 224``) are understood.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

# PIL resampling codes as stored in preprocessor_config.json
_RESAMPLE = {0: "nearest", 2: "bilinear", 3: "bicubic"}
_FALLBACK = {1: "bicubic", 4: "bilinear", 5: "bilinear"}  # lanczos / box / hamming: nearest torch filter

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


@dataclass(frozen=True)
class Preprocess:
    do_resize: bool = True
    shortest_edge: int | None = 224  # resize the shorter side to this (keep aspect)...
    resize_hw: tuple[int, int] | None = None  # ...or to exactly (height, width)
    resample: int = 3
    do_center_crop: bool = True
    crop_hw: tuple[int, int] = (224, 224)
    do_rescale: bool = True
    rescale_factor: float = 1.0 / 255.0
    do_normalize: bool = True
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD

    # ------------------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: dict[str, Any], defaults: Preprocess) -> Preprocess:
        kw: dict[str, Any] = {}
        if "do_resize" in d:
            kw["do_resize"] = bool(d["do_resize"])
        if "size" in d and d["size"] is not None:
            s = d["size"]
            if isinstance(s, int):  # old format; both processors use default_to_square=False
                kw["shortest_edge"], kw["resize_hw"] = int(s), None
            elif isinstance(s, dict) and s.get("shortest_edge"):
                if s.get("longest_edge"):
                    raise ValueError("preprocessor size with both shortest_edge and longest_edge is not supported")
                kw["shortest_edge"], kw["resize_hw"] = int(s["shortest_edge"]), None
            elif isinstance(s, dict) and s.get("height") and s.get("width"):
                kw["shortest_edge"], kw["resize_hw"] = None, (int(s["height"]), int(s["width"]))
            else:
                raise ValueError(f"unsupported preprocessor size {s!r}")
        if "resample" in d and d["resample"] is not None:
            kw["resample"] = int(d["resample"])
        if "do_center_crop" in d:
            kw["do_center_crop"] = bool(d["do_center_crop"])
        if "crop_size" in d and d["crop_size"] is not None:
            c = d["crop_size"]
            if isinstance(c, int):
                kw["crop_hw"] = (int(c), int(c))
            elif isinstance(c, dict) and c.get("height") and c.get("width"):
                kw["crop_hw"] = (int(c["height"]), int(c["width"]))
            else:
                raise ValueError(f"unsupported preprocessor crop_size {c!r}")
        for key in ("do_rescale", "do_normalize"):
            if key in d:
                kw[key] = bool(d[key])
        if d.get("rescale_factor") is not None:
            kw["rescale_factor"] = float(d["rescale_factor"])
        for key, name in (("image_mean", "mean"), ("image_std", "std")):
            if d.get(key) is not None:
                v = d[key]
                v = [v] * 3 if isinstance(v, (int, float)) else list(v)
                if len(v) != 3:
                    raise ValueError(f"{key} must have 3 values")
                kw[name] = tuple(float(x) for x in v)
        return _replace(defaults, **kw)

    @classmethod
    def from_file(cls, path: str | Path | None, defaults: Preprocess) -> Preprocess:
        if path is None or not Path(path).is_file():
            return defaults
        return cls.from_dict(json.loads(Path(path).read_text()), defaults)

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}

    @property
    def filter(self) -> str:
        return _RESAMPLE.get(self.resample) or _FALLBACK.get(self.resample, "bicubic")

    def resized_hw(self, h: int, w: int) -> tuple[int, int]:
        """Output size of the resize step, exactly as transformers computes it."""
        if not self.do_resize:
            return h, w
        if self.resize_hw is not None:
            return self.resize_hw
        s = int(self.shortest_edge or 0)
        short, long = (w, h) if w <= h else (h, w)
        new_long = int(s * long / short)
        return (new_long, s) if w <= h else (s, new_long)

    @property
    def min_side(self) -> int:
        return int(self.shortest_edge or min(self.resize_hw or self.crop_hw))

    # ------------------------------------------------------------------------------------------
    def __call__(self, batch: np.ndarray, device: Any = "cpu", dtype: Any = None) -> Any:
        """(B, H, W, 3) uint8 RGB (same size) -> (B, 3, h, w) normalised float tensor on ``device``."""
        import torch
        import torch.nn.functional as F

        x = torch.from_numpy(np.ascontiguousarray(batch)).to(device)
        x = x.permute(0, 3, 1, 2).float()
        b, _, h, w = x.shape
        if self.do_resize:
            oh, ow = self.resized_hw(h, w)
            if (oh, ow) != (h, w):
                mode = self.filter
                if mode == "nearest":
                    x = F.interpolate(x, size=(oh, ow), mode="nearest-exact")
                else:
                    x = F.interpolate(x, size=(oh, ow), mode=mode, align_corners=False, antialias=True)
                x = x.round_().clamp_(0.0, 255.0)  # PIL returns uint8 levels
        if self.do_center_crop:
            x = _center_crop(x, *self.crop_hw)
        if self.do_rescale:
            x = x * self.rescale_factor
        if self.do_normalize:
            m = torch.tensor(self.mean, device=x.device).view(1, 3, 1, 1)
            s = torch.tensor(self.std, device=x.device).view(1, 3, 1, 1)
            x = (x - m) / s
        return x if dtype is None else x.to(dtype)


def _center_crop(x: Any, ch: int, cw: int) -> Any:
    """transformers' center_crop: slice when it fits, else zero-pad around the image first."""
    import torch

    _, _, h, w = x.shape
    top, left = (h - ch) // 2, (w - cw) // 2
    if top >= 0 and left >= 0 and top + ch <= h and left + cw <= w:
        return x[:, :, top:top + ch, left:left + cw]
    nh, nw = max(ch, h), max(cw, w)
    out = torch.zeros(x.shape[0], x.shape[1], nh, nw, dtype=x.dtype, device=x.device)
    tp, lp = math.ceil((nh - h) / 2), math.ceil((nw - w) / 2)
    out[:, :, tp:tp + h, lp:lp + w] = x
    top, left = top + tp, left + lp
    return out[:, :, max(0, top):min(nh, top + ch), max(0, left):min(nw, left + cw)]


def _replace(p: Preprocess, **kw: Any) -> Preprocess:
    d = dict(p.__dict__)
    d.update(kw)
    return Preprocess(**d)


DINOV2_DEFAULT = Preprocess(shortest_edge=256, crop_hw=(224, 224), resample=3, mean=IMAGENET_MEAN, std=IMAGENET_STD)
CLIP_DEFAULT = Preprocess(shortest_edge=224, crop_hw=(224, 224), resample=3, mean=CLIP_MEAN, std=CLIP_STD)
