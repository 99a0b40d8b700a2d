"""Normalisation statistics (computed on the training split, saved in the checkpoint) and the maps.

Statistics per feature and per dimension: mean, std, min, max and the quantiles q01, q10, q50, q90, q99
(LeRobot's ``stats.json`` fields). Two modes, as in LeRobot / openpi:

- ``mean_std``:  (x - mean) / std
- ``quantiles``: 2 (x - q01) / (q99 - q01) - 1

``std`` and ``q99 - q01`` are floored at ``min_std`` so a constant dimension maps to 0 and back exactly
instead of dividing by zero. The map is affine per dimension, so it commutes with GERP's convex blend.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
_QNAMES = ("q01", "q10", "q50", "q90", "q99")


@dataclass
class FeatureStats:
    mean: np.ndarray
    std: np.ndarray
    min: np.ndarray
    max: np.ndarray
    q01: np.ndarray
    q10: np.ndarray
    q50: np.ndarray
    q90: np.ndarray
    q99: np.ndarray
    count: int

    @classmethod
    def compute(cls, x: np.ndarray, max_rows: int = 200_000) -> FeatureStats:
        """x: (N, D). Mean/std are exact (float64); quantiles use an evenly strided subset of rows."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] == 0:
            raise ValueError(f"statistics need a non-empty (N, D) array, got shape {x.shape}")
        sub = x[:: max(1, x.shape[0] // max_rows)] if x.shape[0] > max_rows else x
        q = np.quantile(sub, QUANTILES, axis=0)
        return cls(mean=x.mean(0), std=x.std(0), min=x.min(0), max=x.max(0),
                   q01=q[0], q10=q[1], q50=q[2], q90=q[3], q99=q[4], count=int(x.shape[0]))

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {k: getattr(self, k).tolist() for k in ("mean", "std", "min", "max", *_QNAMES)}
        d["count"] = self.count
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FeatureStats:
        arr = {k: np.asarray(d[k], dtype=np.float64) for k in ("mean", "std", "min", "max", *_QNAMES)}
        return cls(**arr, count=int(d.get("count", 0)))

    def scale_offset(self, mode: str, min_std: float) -> tuple[np.ndarray, np.ndarray]:
        """(scale, offset) with normalised = (x - offset) / scale."""
        if mode == "mean_std":
            return np.maximum(self.std, min_std), self.mean
        if mode == "quantiles":
            half = np.maximum(self.q99 - self.q01, min_std) / 2.0
            return half, (self.q01 + self.q99) / 2.0
        raise ValueError(f"unknown normalisation mode {mode!r} (mean_std, quantiles)")


class NormStats(dict):
    """name -> FeatureStats, JSON-serialisable (the checkpoint's ``norm_stats.json``)."""

    def to_dict(self) -> dict[str, Any]:
        return {k: v.to_dict() for k, v in self.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NormStats:
        return cls({k: FeatureStats.from_dict(v) for k, v in d.items()})


class Normalizer(nn.Module):
    """Per-dimension affine normalisation kept as buffers, so it moves with the model and is saved."""

    scale: torch.Tensor  # buffers (register_buffer), declared for the type checker
    offset: torch.Tensor

    def __init__(self, stats: FeatureStats, mode: str = "mean_std", min_std: float = 1e-4) -> None:
        super().__init__()
        scale, offset = stats.scale_offset(mode, min_std)
        self.register_buffer("scale", torch.as_tensor(scale, dtype=torch.float32))
        self.register_buffer("offset", torch.as_tensor(offset, dtype=torch.float32))

    @property
    def dim(self) -> int:
        return int(self.scale.shape[0])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.offset) / self.scale

    def inverse(self, y: torch.Tensor) -> torch.Tensor:
        return y * self.scale + self.offset


def normalize_np(x: np.ndarray, stats: FeatureStats, mode: str, min_std: float) -> np.ndarray:
    scale, offset = stats.scale_offset(mode, min_std)
    return (np.asarray(x, np.float64) - offset) / scale


def unnormalize_np(y: np.ndarray, stats: FeatureStats, mode: str, min_std: float) -> np.ndarray:
    scale, offset = stats.scale_offset(mode, min_std)
    return np.asarray(y, np.float64) * scale + offset
