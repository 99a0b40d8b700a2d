"""Typed configurations for policy data, models and training (dataclasses that round-trip through JSON).

One ``PolicyConfig`` is written into every checkpoint's ``config.json``; everything needed to rebuild
the model and its data pipeline at inference time lives here, so a checkpoint folder is self-describing.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from egoguide.common.config import ConfigError, from_dict, read_toml

POLICY_KINDS = ("base", "direct", "gerp")


class PolicyConfigError(ConfigError):
    """A bad policy config (in a file, or in a checkpoint's config.json)."""


# Low-dimensional action layout per chunk step: relative translation (3), 6-D rotation (6), gripper (1).
ACTION_DIM = 10


@dataclass
class DataConfig:
    chunk: int = 16  # K: action steps per chunk
    state_frames: int = 2  # low-dimensional history (current frame and the one before)
    image_frames: int = 1  # camera history; the paper (and this code) uses the current frame only
    action_offset: int = 1  # first chunk step is frame t + offset (0 = the current pose, as UMI stores it)
    image_size: int = 96  # square model input; 224 for real data
    resize: Literal["pad", "stretch"] = "pad"  # letterbox (openpi's resize_with_pad) or plain resize
    val_fraction: float = 0.03
    split_seed: int = 0
    norm_mode: Literal["mean_std", "quantiles"] = "mean_std"
    min_std: float = 1e-4  # floor for std / quantile range, so near-constant dimensions stay finite
    world_pose_in_state: bool = True  # base state includes T^W in the collection frame (paper eq. 1)
    augment: bool = True
    crop_frac: float = 0.95  # random crop of this side fraction in training, centre crop otherwise
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.02  # fraction of a full turn
    num_workers: int = 2
    stats_max_rows: int = 200_000  # rows kept (uniformly strided) for the quantiles
    # frozen pretrained encoders: compute each frame's feature once (centre crop, no augmentation) and
    # train from the cache, RUN/features/ (features.py); false runs the frozen encoder on every sample
    feature_cache: bool = True


@dataclass
class ModelConfig:
    encoder: Literal["conv", "dinov2", "clip", "pretrained"] = "conv"
    encoder_path: str | None = None  # local folder / hub id for the frozen pretrained encoders
    # encoder = "pretrained": train the SceneEncoder too (end to end, for GPUs) instead of freezing it;
    # frozen, its features are computed once per frame and cached (features.py)
    encoder_finetune: bool = False
    conv_channels: tuple[int, ...] = (32, 64, 128, 128)  # one stride-2 stage each
    conv_refine: bool = False  # an extra 3x3 conv at the last stage
    # The egocentric (head) view's conv encoder, in Direct and GERP alike: lighter by default, since that
    # view is the global cue (where things are) and the wrist view carries the fine detail; it keeps
    # GERP's extra cost at batch 1 small. Empty: the same as conv_channels.
    head_channels: tuple[int, ...] = (16, 32, 64, 128)
    keypoints: int = 32  # spatial-softmax keypoints of the conv encoder
    feature_dim: int = 128  # per-view image feature
    state_hidden: int = 128
    task_encoder: Literal["embedding", "clip"] = "embedding"
    task_model: str | None = None  # CLIP text model folder for task_encoder="clip"
    task_dim: int = 32
    hidden: int = 256  # action-expert width (and the observation feature it is conditioned on)
    blocks: int = 3  # residual MLP blocks in the action expert
    # GERP's egocentric branch: its own (lighter) width and depth; 0 = the same as hidden / blocks. The
    # paper's branch trains in 3 h where the wrist-only policy takes 5 h; at batch 1 on a CPU the expert's
    # weight traffic is most of a policy's cost, so a lighter branch is most of what keeps GERP cheap.
    residual_hidden: int = 128
    residual_blocks: int = 3
    mlp_ratio: int = 2
    time_dim: int = 64  # sinusoidal time embedding width
    min_period: float = 4e-3  # openpi posemb_sincos
    max_period: float = 4.0
    flow_steps: int = 10  # Euler steps from t=1 (noise) to t=0 (data)
    noise_samples: int = 1  # flow-matching draws (noise, t) per observation per step; encoders run once
    time_beta_a: float = 1.5  # t ~ Beta(a, b) * scale + offset
    time_beta_b: float = 1.0
    time_scale: float = 0.999
    time_offset: float = 0.001
    # GERP gate
    gate: Literal["scalar", "per_step"] = "scalar"
    gate_hidden: int = 128
    gate_init: float = 0.1  # initial alpha: start close to the base policy
    # A^r in the composed loss: "one_step" = the branch's clean estimate Â^r = x_t − t·v̂ at the flow
    # step's sampled t; "sample" = the value of the branch's 10-step sample (what inference runs) with
    # the gradient of that one-step estimate (straight-through). README: "The composed loss".
    composed_estimate: Literal["one_step", "sample"] = "sample"

@dataclass
class TrainConfig:
    steps: int = 30_000
    batch_size: int = 32  # per process; global batch = batch_size x world size
    lr: float = 3e-4
    min_lr_ratio: float = 0.1  # cosine decays to lr x this
    warmup_frac: float = 1 / 30  # openpi: 1k of 30k steps
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.95)
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    amp: Literal["auto", "bf16", "off"] = "auto"  # auto: bf16 autocast on CUDA, fp32 on CPU
    seed: int = 0
    val_every: int = 0  # 0: steps / 10
    save_every: int = 0  # 0: steps / 10
    keep: int = 2  # checkpoints kept besides the final one
    # also keep RUN/best/: the checkpoint with the lowest value of this validation metric (at each
    # validation); "" keeps none. val_action_mse is the sampled chunk's error, val_loss the FM loss
    select: Literal["", "val_action_mse", "val_loss"] = ""
    log_every: int = 10
    val_batches: int = 8
    # GERP (paper eq. 3 and its curriculum): lambda_act is 0 for the warm-up, ramps linearly to 1, then 1
    lambda_res: float = 1.0
    act_warmup_frac: float = 0.5  # 15K of 30K
    act_ramp_frac: float = 1 / 3  # 10K of 30K
    gate_lr_scale: float = 1.0  # the gate's learning rate relative to the branch's

    def warmup_steps(self) -> int:
        return int(round(self.steps * self.warmup_frac))

    def act_schedule(self) -> tuple[int, int]:
        return int(round(self.steps * self.act_warmup_frac)), int(round(self.steps * self.act_ramp_frac))

    def lambda_act(self, step: int) -> float:
        w, r = self.act_schedule()
        if step < w:
            return 0.0
        if r <= 0:
            return 1.0
        return min(1.0, (step - w) / r)


@dataclass
class PolicyConfig:
    kind: str = "base"
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def validate(self) -> None:
        if self.kind not in POLICY_KINDS:
            raise ValueError(f"kind must be one of {', '.join(POLICY_KINDS)}, not {self.kind!r}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], file: str = "") -> PolicyConfig:
        """From ``to_dict``'s output (a checkpoint's ``config.json``) or a TOML file's tables, through the
        common loader: unknown keys and wrong types are refused naming the key (JSON lists become tuples)."""
        return from_dict(cls, d, file=file, error=PolicyConfigError)

    @classmethod
    def load(cls, path: str | Path) -> PolicyConfig:
        """A PolicyConfig file: TOML (``kind``, ``[data]``, ``[model]``, ``[train]``), or JSON, either a
        saved ``to_dict`` or a checkpoint's ``config.json`` (whose ``config`` is used)."""
        p = Path(path)
        if p.suffix != ".json":
            return cls.from_dict(read_toml(p, PolicyConfigError), str(p))
        try:
            d = json.loads(p.read_text())
        except (OSError, ValueError) as e:
            raise PolicyConfigError(f"{p}: cannot read the JSON config: {e}", file=str(p)) from None
        if isinstance(d, dict) and "format" in d and isinstance(d.get("config"), dict):
            d = d["config"]  # a checkpoint's config.json: format, kind, config, tasks, ...
        if not isinstance(d, dict):
            raise PolicyConfigError(f"{p}: a PolicyConfig must be a JSON object", file=str(p))
        return cls.from_dict(d, str(p))
