"""A small vision encoder pretrained once on labelled scenes, then frozen: the policy's stand-in for a
pretrained vision tower (the paper's π0.5 base starts from one).

``SceneEncoder``: strided conv stages (GroupNorm, SiLU), a spatial soft-argmax over keypoint maps (as
``ConvEncoder``), a global average of the last stage, and a head regressing per-image targets. Its
*feature* is ``[keypoints (x, y, peak), pooled channels, head output]``: what the head predicts (where
each object is relative to the camera, whether it is in view, the gripper's opening) is exactly what a
reaching-and-grasping policy needs, and the keypoints keep the spatial detail the targets leave out.

The encoder knows nothing of where its training images come from: ``pretrain`` takes uint8 images,
float targets and a mask of which targets are defined per image (``egoguide sim pretrain-encoder``
produces them from simulated scenes that belong to no collection). A folder holds it:

    DIR/config.json        format, channels, keypoints, image size, target names, statistics, fingerprint
    DIR/model.safetensors  the weights

``FrozenSceneEncoder`` is the policy's image encoder for ``encoder = "pretrained"``,
``encoder_path = DIR``: the loaded encoder (frozen, or fine-tuned end to end with
``encoder_finetune = true``) and a trainable MLP from its feature to the policy's ``feature_dim``.
Its ``project`` takes a cached feature instead of an image (``features.py``), which is what lets a
policy train its state/flow parts on a CPU in minutes.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from egoguide.workstation.policy.models.encoders import SpatialSoftmax, _groups

FORMAT = "egoguide-scene-encoder"
FORMAT_VERSION = 1


class SceneEncoder(nn.Module):
    def __init__(self, channels: Sequence[int] = (32, 64, 128), keypoints: int = 32, n_targets: int = 1,
                 head_hidden: int = 256, image_size: int = 64):
        super().__init__()
        self.channels, self.keypoints = tuple(int(c) for c in channels), int(keypoints)
        self.n_targets, self.head_hidden, self.image_size = int(n_targets), int(head_hidden), int(image_size)
        layers: list[nn.Module] = []
        c_in = 3
        for i, c in enumerate(self.channels):
            k = 5 if i == 0 else 3
            layers += [nn.Conv2d(c_in, c, k, stride=2, padding=k // 2), nn.GroupNorm(_groups(c), c), nn.SiLU()]
            c_in = c
        self.net = nn.Sequential(*layers)
        self.pool = SpatialSoftmax(c_in, self.keypoints)
        self.trunk_dim = 3 * self.keypoints + c_in
        self.head = nn.Sequential(nn.Linear(self.trunk_dim, self.head_hidden), nn.SiLU(),
                                  nn.Linear(self.head_hidden, self.head_hidden), nn.SiLU(),
                                  nn.Linear(self.head_hidden, self.n_targets))
        self.feature_dim = self.trunk_dim + self.n_targets

    def _resize(self, img_u8: torch.Tensor) -> torch.Tensor:
        x = img_u8.float().mul(1 / 127.5).sub(1.0)
        if x.shape[-1] != self.image_size or x.shape[-2] != self.image_size:
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear", antialias=True,
                              align_corners=False)
        return x

    def trunk(self, img_u8: torch.Tensor) -> torch.Tensor:
        h = self.net(self._resize(img_u8))
        return torch.cat([self.pool(h), h.mean(dim=(2, 3))], dim=-1)

    def forward(self, img_u8: torch.Tensor) -> torch.Tensor:
        """uint8 (B,3,H,W) -> predicted (normalised) targets (B, n_targets)."""
        return self.head(self.trunk(img_u8))

    def features(self, img_u8: torch.Tensor) -> torch.Tensor:
        """uint8 (B,3,H,W) -> the frozen feature (B, feature_dim)."""
        t = self.trunk(img_u8)
        return torch.cat([t, self.head(t)], dim=-1)

    def arch(self) -> dict[str, Any]:
        return {"channels": list(self.channels), "keypoints": self.keypoints, "n_targets": self.n_targets,
                "head_hidden": self.head_hidden, "image_size": self.image_size}


def fingerprint(model: nn.Module) -> str:
    """A hash of the weights (and their names), so a feature cache knows which encoder made it."""
    h = hashlib.blake2b(digest_size=12)
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def save_scene_encoder(path: str | Path, model: SceneEncoder, info: dict[str, Any]) -> Path:
    from safetensors.torch import save_file

    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
              str(p / "model.safetensors"))
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "arch": model.arch(),
            "fingerprint": fingerprint(model), **info}
    (p / "config.json").write_text(json.dumps(meta, indent=1))
    return p


def read_scene_encoder_meta(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    cfg = p / "config.json"
    if not cfg.is_file():
        raise FileNotFoundError(f"{p} holds no pretrained scene encoder (no config.json); make one with "
                                f"`egoguide sim pretrain-encoder --out {p}`")
    meta = json.loads(cfg.read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{p} is not a pretrained scene encoder (format {meta.get('format')!r})")
    if int(meta.get("format_version", 0)) > FORMAT_VERSION:
        raise ValueError(f"{p}: scene encoder format {meta['format_version']} is newer than this code's")
    return meta


def load_scene_encoder(path: str | Path) -> tuple[SceneEncoder, dict[str, Any]]:
    from safetensors.torch import load_file

    meta = read_scene_encoder_meta(path)
    a = meta["arch"]
    model = SceneEncoder(a["channels"], a["keypoints"], a["n_targets"], a["head_hidden"], a["image_size"])
    model.load_state_dict(load_file(str(Path(path) / "model.safetensors")))
    model.eval()
    return model, meta


def pretrain(images: np.ndarray, targets: np.ndarray, mask: np.ndarray, *, channels: Sequence[int] = (32, 64, 128),
             keypoints: int = 32, head_hidden: int = 256, image_size: int | None = None, steps: int = 3000,
             batch_size: int = 64, lr: float = 2e-3, weight_decay: float = 1e-4, val_fraction: float = 0.05,
             seed: int = 0, log: Callable[[str], None] | None = None) -> tuple[SceneEncoder, dict[str, Any]]:
    """Supervised pretraining: masked MSE on standardised targets. images (N,S,S,3) uint8, targets (N,T),
    mask (N,T) bool. Returns the encoder (eval mode) and a report (losses, per-target validation error
    in the targets' own units, statistics, time)."""
    images = np.ascontiguousarray(images)
    n, s = images.shape[0], images.shape[1]
    if images.ndim != 4 or images.shape[3] != 3 or images.dtype != np.uint8:
        raise ValueError(f"images must be (N,S,S,3) uint8, got {images.dtype} {images.shape}")
    targets = np.asarray(targets, np.float64)
    mask = np.asarray(mask, bool)
    # statistics over defined entries only
    cnt = np.maximum(mask.sum(0), 1)
    mean = np.where(mask, targets, 0).sum(0) / cnt
    std = np.sqrt(np.where(mask, (targets - mean) ** 2, 0).sum(0) / cnt)
    std = np.maximum(std, 1e-3)
    z = np.where(mask, (targets - mean) / std, 0.0).astype(np.float32)
    rng = np.random.default_rng(seed)
    perm = rng.permutation(n)
    n_val = max(1, int(round(n * val_fraction))) if n > 10 else 0
    val, tr = perm[:n_val], perm[n_val:]
    torch.manual_seed(seed)
    model = SceneEncoder(channels, keypoints, targets.shape[1], head_hidden, image_size or s)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay, betas=(0.9, 0.95))
    x_all = torch.from_numpy(images).permute(0, 3, 1, 2)  # (N,3,S,S) uint8 view
    z_all, m_all = torch.from_numpy(z), torch.from_numpy(mask.astype(np.float32))
    warm = max(1, steps // 30)

    def lr_at(i: int) -> float:
        if i < warm:
            return lr * (i + 1) / warm
        return lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * (i - warm) / max(1, steps - warm))))

    def loss_of(idx: np.ndarray) -> torch.Tensor:
        ii = torch.from_numpy(idx)
        pred = model(x_all[ii])
        m = m_all[ii]
        return (((pred - z_all[ii]) ** 2) * m).sum() / m.sum().clamp_min(1.0)

    t0 = time.process_time()
    history = []
    order = rng.permutation(tr)
    pos = 0
    model.train()
    for i in range(steps):
        if pos + batch_size > len(order):
            order, pos = rng.permutation(tr), 0
        idx = order[pos:pos + batch_size]
        pos += batch_size
        for g in opt.param_groups:
            g["lr"] = lr_at(i)
        loss = loss_of(idx)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        if (i + 1) % max(1, steps // 20) == 0 or i + 1 == steps:
            history.append({"step": i + 1, "loss": float(loss.detach())})
            if log:
                log(f"step {i + 1}/{steps} loss {float(loss.detach()):.4f}")
    model.eval()
    report: dict[str, Any] = {"steps": steps, "train_images": int(len(tr)), "val_images": int(len(val)),
                              "cpu_s": round(time.process_time() - t0, 1), "history": history,
                              "target_mean": mean.tolist(), "target_std": std.tolist()}
    if n_val:
        with torch.no_grad():
            preds = torch.cat([model(x_all[torch.from_numpy(val[j:j + 256])]) for j in range(0, n_val, 256)])
        pm = preds.numpy() * std + mean
        mv = mask[val]
        err = np.where(mv, np.abs(pm - targets[val]), np.nan)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a target never defined in the validation images
            report["val_mae"] = np.nanmean(err, axis=0).tolist()
            report["val_loss"] = float(np.nanmean(np.where(mv, ((pm - targets[val]) / std) ** 2, np.nan)))
    return model, report


class FrozenSceneEncoder(nn.Module):
    """The policy's view of a pretrained ``SceneEncoder`` folder: frozen backbone + trainable MLP.

    The backbone is a registered submodule (its weights go into the policy checkpoint, so a loaded policy
    runs the exact encoder it was trained with); rebuilding the model reads the folder's architecture.
    With ``finetune`` the backbone trains too (end to end, for GPUs) and features are not cached."""

    def __init__(self, path: str | None, out_dim: int, finetune: bool = False):
        super().__init__()
        if not path:
            raise ValueError("encoder='pretrained' needs encoder_path (a folder written by "
                             "`egoguide sim pretrain-encoder`)")
        backbone, meta = load_scene_encoder(path)
        self.backbone = backbone
        self.source_fingerprint = meta.get("fingerprint", "")
        self.finetune = bool(finetune)
        self.backbone.requires_grad_(self.finetune)
        d = backbone.feature_dim
        self.proj = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, 2 * out_dim), nn.SiLU(), nn.Linear(2 * out_dim, out_dim))
        self.out_dim = out_dim
        if not self.finetune:
            self.backbone.eval()

    @property
    def cacheable(self) -> bool:
        return not self.finetune

    def train(self, mode: bool = True) -> FrozenSceneEncoder:
        super().train(mode)
        if not self.finetune:
            self.backbone.eval()
        return self

    def features(self, img_u8: torch.Tensor) -> torch.Tensor:
        if self.finetune:
            return self.backbone.features(img_u8)
        with torch.no_grad():
            return self.backbone.features(img_u8)

    def project(self, feat: torch.Tensor) -> torch.Tensor:
        return self.proj(feat.float())

    def forward(self, img_u8: torch.Tensor) -> torch.Tensor:
        return self.project(self.features(img_u8))
