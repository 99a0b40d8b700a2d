"""Checkpoints record the model schema and the config that built them; loading one this code cannot
rebuild as trained fails with an error naming what differs (not torch's size-mismatch trace, and never
a silently partial model)."""

from __future__ import annotations

import json
import shutil

import pytest
from deploy_support import tiny_policies

from egoguide.workstation.policy import load_policy
from egoguide.workstation.policy.checkpoint import MODEL_SCHEMA, CheckpointMismatch, resolve


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return resolve(tiny_policies(tmp_path_factory.mktemp("schema-ckpts"))["base"])


def _copy(ckpt, tmp_path, edit):
    dst = tmp_path / "ckpt"
    shutil.copytree(ckpt, dst)
    meta = json.loads((dst / "config.json").read_text())
    edit(meta)
    (dst / "config.json").write_text(json.dumps(meta))
    return dst


def test_a_checkpoint_records_its_schema_and_config(ckpt):
    meta = json.loads((ckpt / "config.json").read_text())
    assert meta["model_schema"] == MODEL_SCHEMA
    assert meta["config"]["model"]["hidden"] == 32 and meta["config"]["kind"] == "base"
    load_policy(ckpt)


def test_a_layer_size_change_names_the_tensors_and_both_shapes(ckpt, tmp_path):
    def widen(meta):
        meta["config"]["model"]["hidden"] = 48

    with pytest.raises(CheckpointMismatch) as e:
        load_policy(_copy(ckpt, tmp_path, widen))
    msg = str(e.value)
    assert "does not fit" in msg and "in the checkpoint" in msg and "48" in msg and "32" in msg


def test_a_field_the_checkpoint_lacks_is_named_with_the_default_used(ckpt, tmp_path):
    def older(meta):  # written before model.hidden existed: today's default (256) would be used
        del meta["config"]["model"]["hidden"]

    with pytest.raises(CheckpointMismatch, match=r"model\.hidden=256"):
        load_policy(_copy(ckpt, tmp_path, older))


def test_another_model_schema_is_refused(ckpt, tmp_path):
    def newer(meta):
        meta["model_schema"] = MODEL_SCHEMA + 1

    with pytest.raises(CheckpointMismatch, match=f"schema {MODEL_SCHEMA + 1}.*schema {MODEL_SCHEMA}"):
        load_policy(_copy(ckpt, tmp_path, newer))


def test_a_checkpoint_from_before_schema_versioning_loads_as_schema_1(ckpt, tmp_path):
    def legacy(meta):
        del meta["model_schema"]

    assert MODEL_SCHEMA == 1  # when this changes, legacy checkpoints must be refused instead
    load_policy(_copy(ckpt, tmp_path, legacy))
