"""PolicyConfig through the common loader: what checkpoints write loads back, unknown keys are refused."""

from __future__ import annotations

import json

import pytest

from egoguide.workstation.policy.checkpoint import FORMAT, FORMAT_VERSION
from egoguide.workstation.policy.config import (
    DataConfig,
    ModelConfig,
    PolicyConfig,
    PolicyConfigError,
    TrainConfig,
)


def _custom() -> PolicyConfig:
    return PolicyConfig(kind="gerp", data=DataConfig(chunk=8, resize="stretch"),
                        model=ModelConfig(conv_channels=(8, 16), encoder_path=None, gate="per_step"),
                        train=TrainConfig(steps=10, betas=(0.8, 0.9), warmup_frac=0.1))


def test_what_a_checkpoint_writes_loads_back_exactly(tmp_path):
    cfg = _custom()
    back = PolicyConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))  # JSON turns tuples into lists
    assert back == cfg and isinstance(back.model.conv_channels, tuple) and back.train.betas == (0.8, 0.9)
    # a checkpoint folder's config.json, as the trainer writes it (format, kind, config, tasks, ...)
    p = tmp_path / "config.json"
    p.write_text(json.dumps({"format": FORMAT, "format_version": FORMAT_VERSION, "kind": "gerp",
                             "config": cfg.to_dict(), "tasks": ["pick"], "step": 10}))
    assert PolicyConfig.load(p) == cfg


def test_a_toml_policy_config(tmp_path):
    p = tmp_path / "policy.toml"
    p.write_text('kind = "direct"\n[data]\nimage_size = 224\n[model]\nhead_channels = [8, 16]\n'
                 '[train]\nlr = 1\nbetas = [0.9, 0.99]\n')
    cfg = PolicyConfig.load(p)
    assert cfg.kind == "direct" and cfg.data.image_size == 224 and cfg.model.head_channels == (8, 16)
    assert cfg.train.lr == 1.0 and isinstance(cfg.train.lr, float) and cfg.train.betas == (0.9, 0.99)


@pytest.mark.parametrize("d, msg", [
    ({"model": {"hiden": 64}}, r"\[model\] unknown key 'hiden'"),
    ({"train": {"steps": 1.5}}, r"\[train\] steps must be an integer"),
    ({"data": {"augment": 1}}, r"\[data\] augment must be true or false"),
    ({"model": {"encoder": "resnet"}}, r"\[model\] encoder must be one of 'conv', 'dinov2', 'clip'"),
    ({"train": {"betas": [0.9]}}, r"betas must be a list of 2"),
    ({"kind": "wrist"}, "kind must be one of base, direct, gerp"),
    ({"optimiser": {}}, r"unknown table \[optimiser\]"),
])
def test_unknown_keys_and_wrong_types_are_refused(d, msg):
    with pytest.raises(PolicyConfigError, match=msg):
        PolicyConfig.from_dict(d)


def test_a_bad_file_is_named(tmp_path):
    p = tmp_path / "cfg.json"
    p.write_text(json.dumps({"data": {"chunk": 8, "chunks": 9}}))
    with pytest.raises(PolicyConfigError, match=r"cfg\.json: \[data\] unknown key 'chunks'"):
        PolicyConfig.load(p)
    p.write_text("{not json")
    with pytest.raises(PolicyConfigError, match=r"cfg\.json: cannot read the JSON config"):
        PolicyConfig.load(p)
