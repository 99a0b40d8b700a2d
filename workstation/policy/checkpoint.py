"""Checkpoints: a folder per save, nothing pickled.

    config.json         format/version, kind, PolicyConfig, task vocabulary, step, the base's description
    norm_stats.json     training-split statistics (mean/std/min/max/quantiles) per feature
    model.safetensors   all weights and normaliser buffers (GERP: the frozen base too, so one folder runs)
    ema.safetensors     EMA of the trainable weights (what inference loads by default)
    optimizer.safetensors + trainer_state.json   AdamW moments and hyper-parameters, for ``--resume``

Folders are written under a temporary name, fsynced and renamed, so a crash never leaves half a
checkpoint; ``checkpoints/latest`` names the newest one.

Compatibility: ``config.json`` records ``model_schema`` (``MODEL_SCHEMA``: bumped whenever the code
that turns a ``PolicyConfig`` into layers changes what it builds) next to the full config. Loading
refuses, with an error naming what differs, a checkpoint of another schema, and one whose tensors do
not fit the model this code builds from its config (each differing tensor with both shapes, and the
config fields the checkpoint lacks, which were filled from today's defaults) — rather than leaving
torch's size-mismatch trace, or, for a partial load, silently random layers.
"""

from __future__ import annotations

import importlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from egoguide.workstation.policy.config import PolicyConfig
from egoguide.workstation.policy.models.policy import GERP, BasePolicy, FlowPolicy
from egoguide.workstation.policy.normalize import NormStats

FORMAT = "egoguide-policy"
FORMAT_VERSION = 1
# The model schema: what the model code builds from a config. Checkpoints written before it was recorded
# are schema 1 (the code it was introduced with). Bump it, and say what changed in SCHEMA_CHANGES, when a
# change to models/ makes the same config build different layers.
MODEL_SCHEMA = 1
SCHEMA_CHANGES: dict[int, str] = {1: "the first recorded schema"}


class CheckpointMismatch(ValueError):
    """A checkpoint this code cannot load as it was trained; the message says what differs."""

def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_json(path: Path, obj: Any) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=1)
        f.flush()
        os.fsync(f.fileno())


def _save_tensors(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(path))
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def model_state(model: nn.Module) -> dict[str, torch.Tensor]:
    """The weights to save: everything, except an external base's (its factory loads those)."""
    sd = model.state_dict()
    if isinstance(model, GERP) and not model.internal_base:
        sd = {k: v for k, v in sd.items() if not k.startswith("base.")}
    return sd


def optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            tensors[f"{pid}.{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
    return tensors, {"param_groups": sd["param_groups"]}


def load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, v in tensors.items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def save_checkpoint(path: Path, *, model: nn.Module, meta: dict[str, Any], stats: NormStats,
                    ema: dict[str, torch.Tensor] | None = None, optimizer: torch.optim.Optimizer | None = None,
                    trainer_state: dict[str, Any] | None = None) -> Path:
    path = Path(path)
    tmp = path.with_name(f".tmp-{path.name}-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    _write_json(tmp / "config.json", {"format": FORMAT, "format_version": FORMAT_VERSION,
                                      "model_schema": MODEL_SCHEMA, **meta})
    _write_json(tmp / "norm_stats.json", stats.to_dict())
    _save_tensors(tmp / "model.safetensors", model_state(model))
    if ema:
        _save_tensors(tmp / "ema.safetensors", ema)
    if optimizer is not None:
        tensors, ometa = optimizer_tensors(optimizer)
        _save_tensors(tmp / "optimizer.safetensors", tensors)
        _write_json(tmp / "trainer_state.json", {**(trainer_state or {}), "optimizer": ometa})
    _fsync_dir(tmp)
    if path.exists():
        old = path.with_name(f".old-{path.name}-{os.getpid()}")
        os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, path)
    _fsync_dir(path.parent)
    return path


def resolve(path: str | Path) -> Path:
    """A checkpoint folder, a run folder (its ``final``, else its latest checkpoint), or ``latest``."""
    p = Path(path)
    if (p / "config.json").is_file():
        return p
    if (p / "final" / "config.json").is_file():
        return p / "final"
    for latest in (p / "checkpoints" / "latest", p / "latest"):
        if latest.is_file():
            c = latest.parent / latest.read_text().strip()
            if (c / "config.json").is_file():
                return c
    raise FileNotFoundError(f"no policy checkpoint at {p} (expected config.json, final/ or checkpoints/latest)")


def read_meta(path: Path) -> dict[str, Any]:
    meta = json.loads((Path(path) / "config.json").read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path} is not an EgoGuide policy checkpoint")
    if int(meta.get("format_version", 0)) > FORMAT_VERSION:
        raise ValueError(f"{path} was written by a newer EgoGuide (checkpoint format "
                         f"{meta['format_version']} > {FORMAT_VERSION}); upgrade to load it")
    schema = int(meta.get("model_schema", 1))
    if schema != MODEL_SCHEMA:
        what = SCHEMA_CHANGES.get(max(schema, MODEL_SCHEMA), "")
        raise CheckpointMismatch(
            f"{path} holds a model of schema {schema}; this EgoGuide builds schema {MODEL_SCHEMA}"
            + (f" ({what})" if what else "") + ": retrain it, or load it with the EgoGuide that wrote it")
    return meta


def absent_config_fields(config: dict[str, Any]) -> list[str]:
    """``section.field=default`` for each config field the checkpoint's config lacks (written before the
    field existed): the model was rebuilt with today's default there."""
    import dataclasses

    ref = PolicyConfig()
    out = []
    for section in ("data", "model"):
        have = config.get(section, {})
        for f in dataclasses.fields(getattr(ref, section)):
            if f.name not in have:
                out.append(f"{section}.{f.name}={getattr(getattr(ref, section), f.name)!r}")
    return out


def _shape_report(model: nn.Module, sd: dict[str, torch.Tensor], strict: bool) -> list[str]:
    mine = model.state_dict()
    diffs = [f"{k}: {tuple(v.shape)} in the checkpoint, {tuple(mine[k].shape)} here"
             for k, v in sd.items() if k in mine and tuple(v.shape) != tuple(mine[k].shape)]
    if strict:
        diffs += [f"{k}: missing from the checkpoint" for k in mine if k not in sd]
        diffs += [f"{k}: in the checkpoint, not in this model" for k in sd if k not in mine]
    return diffs


def resolve_factory(spec: str):
    """"package.module:callable" -> the callable (external base policies)."""
    mod, _, name = spec.partition(":")
    if not mod or not name:
        raise ValueError(f"a base factory is 'package.module:callable', got {spec!r}")
    obj = importlib.import_module(mod)
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


def _placeholder_features(n: int, d: int | None) -> torch.Tensor | None:
    return None if not d else torch.zeros(n, d)


def build_model(meta: dict[str, Any], stats: NormStats, base: BasePolicy | None = None) -> FlowPolicy | GERP:
    """Rebuild an untrained model of the right shape from a checkpoint's description."""
    cfg = PolicyConfig.from_dict(meta["config"])
    tasks = meta["tasks"]
    feats = _placeholder_features(len(tasks), meta.get("task_feature_dim"))
    if cfg.kind in ("base", "direct"):
        return FlowPolicy(cfg.kind, cfg.model, cfg.data, tasks, stats, feats)
    if cfg.kind != "gerp":
        raise ValueError(f"unknown policy kind {cfg.kind!r}")
    if base is None:
        base = build_base(meta["base"])
    return GERP(base, cfg.model, cfg.data, tasks, stats, feats)


def build_base(desc: dict[str, Any]) -> BasePolicy:
    if desc["kind"] == "internal":
        bstats = NormStats.from_dict(desc["stats"])
        b = build_model(desc["meta"], bstats)
        assert isinstance(b, FlowPolicy)
        return b
    if desc["kind"] == "external":
        return resolve_factory(desc["factory"])(**desc.get("kwargs", {}))
    raise ValueError(f"unknown base kind {desc['kind']!r}")


def load_weights(model: nn.Module, ckpt: Path, use_ema: bool = True) -> None:
    sd = load_file(str(ckpt / "model.safetensors"))
    if use_ema and (ckpt / "ema.safetensors").is_file():
        sd.update(load_file(str(ckpt / "ema.safetensors")))
    strict = not (isinstance(model, GERP) and not model.internal_base)
    if not strict:  # an external base's weights are its factory's; everything else must be there
        sd_keys = {k for k in model.state_dict() if not k.startswith("base.")}
        lacking = sorted(sd_keys - set(sd))
    else:
        lacking = []
    diffs = _shape_report(model, sd, strict) + [f"{k}: missing from the checkpoint" for k in lacking]
    if diffs:
        try:
            absent = absent_config_fields(read_meta(ckpt).get("config", {}))
        except (OSError, ValueError):
            absent = []
        more = f" (and {len(diffs) - 8} more)" if len(diffs) > 8 else ""
        raise CheckpointMismatch(
            f"checkpoint {ckpt} does not fit the model this code builds from its config: "
            + "; ".join(diffs[:8]) + more
            + (f". Config fields the checkpoint lacks (today's defaults used): {', '.join(absent)}" if absent else "")
            + f". Model schema {MODEL_SCHEMA} here; retrain, or load it with the EgoGuide that wrote it")
    model.load_state_dict(sd, strict=False)


def load_model(path: str | Path, device: str | torch.device = "cpu", use_ema: bool = True
               ) -> tuple[nn.Module, dict[str, Any], NormStats]:
    ckpt = resolve(path)
    meta = read_meta(ckpt)
    stats = NormStats.from_dict(json.loads((ckpt / "norm_stats.json").read_text()))
    model = build_model(meta, stats)
    load_weights(model, ckpt, use_ema)
    model.to(device).eval()
    return model, meta, stats


def load_base_policy(path: str | Path, device: str | torch.device = "cpu") -> tuple[FlowPolicy, dict, NormStats]:
    """A trained base (or direct) checkpoint as a frozen BasePolicy for GERP, EMA weights."""
    model, meta, stats = load_model(path, device, use_ema=True)
    if not isinstance(model, FlowPolicy) or model.role != "base":
        raise ValueError(f"{path} holds a {meta['config']['kind']!r} policy; GERP's --base must be a base "
                         f"(Wrist-Only) checkpoint")
    model.requires_grad_(False)
    return model, meta, stats
