"""Image and task encoders.

``ConvEncoder`` (the default, trained from scratch): strided conv stages with GroupNorm, then a spatial
soft-argmax over learned keypoint maps (robomimic / diffusion-policy's SpatialSoftmax), so the feature
keeps *where* things are, which is what a reaching policy needs; then a linear layer.

``PretrainedImageEncoder``: the frozen DINOv2 / CLIP encoders of the guidance package
(``egoguide.workstation.guidance.encoders``), imported only when chosen.

``encoder = "pretrained"``: a ``SceneEncoder`` folder pretrained on labelled simulated scenes, frozen,
its features cacheable per frame (``models/scene_encoder.py``, ``features.py``).

``TaskEncoder``: a learned embedding per task string, or frozen CLIP text features of the task strings
(computed once, kept as a buffer so the checkpoint needs no text model at inference), then a projection.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn


def _groups(c: int) -> int:
    for g in (8, 4, 2):
        if c % g == 0:
            return g
    return 1


class SpatialSoftmax(nn.Module):
    """Keypoint maps -> expected (x, y) in [-1, 1] per keypoint, with a learned temperature, plus how
    peaked each map is (log-sum-exp minus the mean logit): coordinates alone cannot say whether the thing
    a keypoint tracks is in view at all, which is what GERP's gate needs to know."""

    def __init__(self, channels: int, keypoints: int):
        super().__init__()
        self.proj = nn.Conv2d(channels, keypoints, 1)
        self.log_temp = nn.Parameter(torch.zeros(()))
        self._grid: dict[tuple, torch.Tensor] = {}

    def _coords(self, h: int, w: int, like: torch.Tensor) -> torch.Tensor:
        key = (h, w, like.device, like.dtype)
        g = self._grid.get(key)
        if g is None:
            ys, xs = torch.meshgrid(torch.linspace(-1, 1, h, device=like.device, dtype=like.dtype),
                                    torch.linspace(-1, 1, w, device=like.device, dtype=like.dtype),
                                    indexing="ij")
            g = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1)  # (HW, 2)
            self._grid[key] = g
        return g

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        k = self.proj(x)
        b, n, h, w = k.shape
        logits = k.reshape(b, n, h * w) * self.log_temp.exp()
        att = torch.softmax(logits, dim=-1)
        xy = (att @ self._coords(h, w, att)).reshape(b, n * 2)
        peak = torch.logsumexp(logits, dim=-1) - logits.mean(dim=-1)
        return torch.cat([xy, peak], dim=-1)


class ConvEncoder(nn.Module):
    def __init__(self, channels: Sequence[int] = (32, 64, 128, 128), keypoints: int = 32, out_dim: int = 128,
                 refine: bool = False):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for i, c in enumerate(channels):  # every stage halves the resolution: 224 -> 14, 96 -> 6 with four
            k = 5 if i == 0 else 3
            layers += [nn.Conv2d(c_in, c, k, stride=2, padding=k // 2), nn.GroupNorm(_groups(c), c), nn.SiLU()]
            c_in = c
        if refine:  # one more 3x3 conv at the last resolution (more capacity, at full cost of that stage)
            layers += [nn.Conv2d(c_in, c_in, 3, padding=1), nn.GroupNorm(_groups(c_in), c_in), nn.SiLU()]
        self.net = nn.Sequential(*layers)
        self.pool = SpatialSoftmax(c_in, keypoints)
        self.out = nn.Linear(3 * keypoints, out_dim)
        self.out_dim = out_dim

    def forward(self, img_u8: torch.Tensor) -> torch.Tensor:
        """uint8 (B,3,H,W) -> (B, out_dim)."""
        x = img_u8.float().mul_(1 / 127.5).sub_(1.0)
        return self.out(self.pool(self.net(x)))


class PretrainedImageEncoder(nn.Module):
    """A frozen DINOv2 / CLIP image encoder from the guidance package, plus a trainable projection.

    The guidance encoder (``create_encoder(EncoderSpec(kind, model=path))``) takes RGB uint8 images and
    returns L2-normalised features; it does its own preprocessing (the model's processor). It is not a
    submodule: its weights are not trained and not saved in the policy checkpoint, which records the
    path instead (the same folder must be present where the policy is loaded).
    """

    backbone: Any  # the guidance package's encoder, set with object.__setattr__ in __init__

    def __init__(self, kind: str, path: str | None, out_dim: int):
        super().__init__()
        try:
            mod = importlib.import_module("egoguide.workstation.guidance.encoders")
            spec_mod = importlib.import_module("egoguide.workstation.guidance.config")
        except ImportError as e:
            raise RuntimeError(
                f"encoder={kind!r} uses the frozen encoders of egoguide.workstation.guidance.encoders, "
                f"which cannot be imported here ({e}); use encoder='conv'") from e
        if not path:
            raise ValueError(f"encoder={kind!r} needs --encoder-path (a local model folder or hub id)")
        enc = mod.create_encoder(spec_mod.EncoderSpec(kind, model=str(path)))
        object.__setattr__(self, "backbone", enc)  # not a submodule: frozen, not in the state dict
        self.proj = nn.Linear(int(enc.dim), out_dim)
        self.out_dim = out_dim

    def forward(self, img_u8: torch.Tensor) -> torch.Tensor:
        imgs = list(img_u8.permute(0, 2, 3, 1).cpu().numpy())
        feats = torch.as_tensor(self.backbone.encode(imgs), dtype=torch.float32, device=img_u8.device)
        return self.proj(feats)


def make_image_encoder(cfg, view: str = "wrist") -> nn.Module:
    if cfg.encoder == "conv":
        ch = cfg.head_channels if (view == "head" and cfg.head_channels) else cfg.conv_channels
        return ConvEncoder(ch, cfg.keypoints, cfg.feature_dim, cfg.conv_refine)
    if cfg.encoder in ("dinov2", "clip"):
        return PretrainedImageEncoder(cfg.encoder, cfg.encoder_path, cfg.feature_dim)
    if cfg.encoder == "pretrained":  # a SceneEncoder folder (models/scene_encoder.py)
        from egoguide.workstation.policy.models.scene_encoder import FrozenSceneEncoder

        return FrozenSceneEncoder(cfg.encoder_path, cfg.feature_dim, getattr(cfg, "encoder_finetune", False))
    raise ValueError(f"unknown image encoder {cfg.encoder!r} (conv, dinov2, clip, pretrained)")


def clip_text_features(model_dir: str, texts: Sequence[str]) -> torch.Tensor:
    """Projected CLIP text embeddings (L2-normalised) of ``texts`` from a local CLIP folder."""
    from transformers import AutoTokenizer, CLIPTextModelWithProjection

    tok = AutoTokenizer.from_pretrained(model_dir, local_files_only=True)
    model = CLIPTextModelWithProjection.from_pretrained(model_dir, local_files_only=True).eval()
    with torch.no_grad():
        enc = tok(list(texts), padding=True, truncation=True, return_tensors="pt")
        emb = model(**enc).text_embeds
    return F.normalize(emb.float(), dim=-1)


class TaskEncoder(nn.Module):
    embed: nn.Module  # nn.Embedding or nn.Linear, by kind
    features: torch.Tensor  # buffer, kind == "clip" only

    def __init__(self, tasks: Sequence[str], dim: int, kind: str = "embedding", model_dir: str | None = None,
                 features: torch.Tensor | None = None):
        super().__init__()
        self.tasks = list(tasks)
        self.kind = kind
        if kind == "embedding":
            self.embed = nn.Embedding(max(1, len(self.tasks)), dim)
        elif kind == "clip":
            if features is None:
                if not model_dir:
                    raise ValueError("task_encoder='clip' needs --task-model (a local CLIP folder)")
                features = clip_text_features(model_dir, self.tasks)
            self.register_buffer("features", features.float())
            self.embed = nn.Linear(features.shape[1], dim)
        else:
            raise ValueError(f"unknown task encoder {kind!r} (embedding, clip)")

    def forward(self, task_index: torch.Tensor) -> torch.Tensor:
        if self.kind == "embedding":
            return self.embed(task_index)
        return self.embed(self.features[task_index])
