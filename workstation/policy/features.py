"""Per-frame feature cache for frozen image encoders (``encoder = "pretrained"``).

A frozen encoder maps the same prepared image to the same feature every time, so each sample frame's
feature is computed once — on the evaluation-time image (centre crop, no colour jitter), exactly what
the policy sees when deployed — and training reads it instead of decoding and encoding an image. The
policy then trains only its state, task, projection and flow parts.

One file per view and encoder, under the run folder:

    RUN/features/<view>-<key>.safetensors   one (frames, D) float32 tensor per episode id, rows of frames
                                            that are no sample frame left NaN
    RUN/features/<view>-<key>.json          what the key covers (encoder fingerprint, image settings),
                                            the episodes, the time it took

``key`` hashes the encoder's weights and the image preparation (size, resize mode, crop), so a cache is
reused by a resumed run or a rerun into the same folder only when it would come out the same.
Trade-off: cached features see no image augmentation (the encoder is frozen and was pretrained on
varied scenes; the colour jitter and random crop of end-to-end training do not apply).
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from egoguide.workstation.policy.config import DataConfig
from egoguide.workstation.policy.images import ImageAug, prepare_image

log = logging.getLogger(__name__)


def cacheable(encoder: Any) -> bool:
    return bool(getattr(encoder, "cacheable", False))


def cache_key(encoder: Any, cfg: DataConfig) -> str:
    from egoguide.workstation.policy.models.scene_encoder import fingerprint

    h = hashlib.blake2b(digest_size=8)
    h.update(fingerprint(encoder.backbone).encode())
    h.update(json.dumps([cfg.image_size, cfg.resize, cfg.crop_frac]).encode())
    return h.hexdigest()


class FeatureCache:
    """(episode id, view, frame) -> feature vector; ``views`` are those it holds."""

    def __init__(self, feats: dict[str, dict[str, np.ndarray]]):
        self.feats = feats  # view -> episode id -> (frames, D) float32

    @property
    def views(self) -> tuple[str, ...]:
        return tuple(self.feats)

    def has(self, view: str) -> bool:
        return view in self.feats

    def get(self, episode_id: str, view: str, frame: int) -> np.ndarray:
        row = self.feats[view][episode_id][frame]
        if not np.isfinite(row[0]):
            raise KeyError(f"no cached {view} feature for episode {episode_id} frame {frame}")
        return row


def _prepared(source: Any, episode_id: str, view: str, frames: Sequence[int], cfg: DataConfig) -> np.ndarray:
    aug = ImageAug(crop_frac=cfg.crop_frac)  # what evaluation and inference use: the centre crop
    imgs = [prepare_image(source.image(episode_id, view, int(t)), cfg.image_size, cfg.resize, aug, None)
            for t in frames]
    return np.stack(imgs).transpose(0, 3, 1, 2)


@torch.no_grad()
def compute_features(encoder: Any, images_chw: np.ndarray, batch: int = 256,
                     device: torch.device | str = "cpu") -> np.ndarray:
    out = []
    for i in range(0, len(images_chw), batch):
        x = torch.from_numpy(np.ascontiguousarray(images_chw[i:i + batch])).to(device)
        out.append(encoder.features(x).float().cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0, 0), np.float32)


def build_cache(source: Any, episodes: Sequence[Any], cfg: DataConfig, encoders: dict[str, Any],
                folder: str | Path | None, device: torch.device | str = "cpu", write: bool = True) -> FeatureCache:
    """Features of every sample frame (``EpisodeFrames.frames(cfg)``) of ``episodes`` for each view in
    ``encoders`` (cacheable ones only), loaded from ``folder`` where a matching file holds them all."""
    from safetensors.numpy import load_file, save_file

    feats: dict[str, dict[str, np.ndarray]] = {}
    for view, enc in encoders.items():
        if not cacheable(enc):
            continue
        key = cache_key(enc, cfg)
        path = Path(folder) / f"{view}-{key}.safetensors" if folder is not None else None
        have: dict[str, np.ndarray] = {}
        if path is not None and path.is_file():
            have = dict(load_file(str(path)))
        need = [ep for ep in episodes if ep.info.id not in have
                or len(have[ep.info.id]) != len(ep.width)
                or not np.isfinite(have[ep.info.id][ep.frames(cfg), 0]).all()]
        if need:
            t0, c0 = time.perf_counter(), time.process_time()
            was = enc.training
            enc.eval()
            n_frames = 0
            for ep in need:
                ts = ep.frames(cfg)
                n = len(ep.width)
                f = compute_features(enc, _prepared(source, ep.info.id, view, ts, cfg), device=device)
                arr = np.full((n, f.shape[1] if len(f) else 1), np.nan, np.float32)
                if len(ts):
                    arr[ts] = f
                have[ep.info.id] = arr
                n_frames += len(ts)
            enc.train(was)
            log.info("feature cache %s: %d frames of %d episodes in %.1f s (%.1f CPU s)", view, n_frames,
                     len(need), time.perf_counter() - t0, time.process_time() - c0)
            if path is not None and write:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(".tmp")
                save_file(have, str(tmp))
                tmp.replace(path)
                path.with_suffix(".json").write_text(json.dumps(
                    {"view": view, "key": key, "encoder_fingerprint": enc.source_fingerprint,
                     "image_size": cfg.image_size, "resize": cfg.resize, "crop_frac": cfg.crop_frac,
                     "episodes": sorted(have), "feature_dim": int(next(iter(have.values())).shape[1])}, indent=1))
        feats[view] = have
    return FeatureCache(feats)
