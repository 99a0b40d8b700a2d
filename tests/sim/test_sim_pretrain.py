"""Pretraining scenes for the frozen encoder (sim/pretrain.py): reproducible, labelled consistently with
what the wrist camera shows, drawn from world seeds no collection or evaluation uses; and the
``sim pretrain-encoder`` command writes a folder the policy's ``encoder = "pretrained"`` loads."""

from __future__ import annotations

import numpy as np
import torch

from egoguide.cli.main import main
from egoguide.sim.eval import trial_seed
from egoguide.sim.pretrain import PRETRAIN_SEED_BASE, TARGET_NAMES, PretrainDataConfig, scene_sample
from egoguide.workstation.policy.models.scene_encoder import FrozenSceneEncoder, read_scene_encoder_meta


def test_scenes_are_reproducible_and_labelled():
    cfg = PretrainDataConfig(images=40)
    a = [scene_sample({}, cfg, i) for i in range(40)]
    b = [scene_sample({}, cfg, i) for i in (3, 7)]
    np.testing.assert_array_equal(a[3][0], b[0][0])
    np.testing.assert_array_equal(a[7][1], b[1][1])
    names = list(TARGET_NAMES)
    imgs = np.stack([x[0] for x in a])
    tg, mk = np.stack([x[1] for x in a]), np.stack([x[2] for x in a])
    assert imgs.shape == (40, 64, 64, 3) and imgs.dtype == np.uint8
    assert len({x[0].tobytes() for x in a}) == 40  # every scene differs
    iu, ii = names.index("cube.u"), names.index("cube.in_view")
    # pixel centroids exist exactly where the object is in view, and lie in the image
    np.testing.assert_array_equal(mk[:, iu], mk[:, ii] & (tg[:, ii] > 0.5))
    assert np.all(np.abs(tg[mk[:, iu], iu]) <= 1.0)
    # an object in view is in front of the camera
    iz = names.index("cube.z")
    assert np.all(tg[mk[:, iu], iz] > 0)
    # every scene has a gripper opening within the gripper's range, and gravity is a unit vector
    g = tg[:, [names.index(f"g_{c}") for c in "xyz"]]
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-9)
    w = tg[:, names.index("width")]
    assert np.all((w >= 0) & (w <= 0.0851))
    # scenes of several tasks: the sort task's objects are labelled in some, absent in others
    ip = names.index("green_pepper.x")
    assert 0 < mk[:, ip].sum() < 40


def test_world_seeds_are_disjoint_from_collection_and_evaluation():
    coll = [int(np.random.SeedSequence([s, i]).generate_state(1)[0]) for s in range(3) for i in range(50)]
    evals = [trial_seed(s, i) for s in range(3) for i in range(50)]
    assert max(coll + evals) < 2**32 <= PRETRAIN_SEED_BASE


def test_cli_writes_a_loadable_encoder(tmp_path, capsys):
    out = tmp_path / "enc"
    rc = main(["sim", "pretrain-encoder", "--out", str(out), "--images", "48", "--steps", "4", "--batch-size", "8",
               "--channels", "8,16", "--keypoints", "4", "--threads", "1"])
    assert rc == 0
    assert "val loss" in capsys.readouterr().out
    meta = read_scene_encoder_meta(out)
    assert meta["data"]["world_seeds"] == [PRETRAIN_SEED_BASE, PRETRAIN_SEED_BASE + 47]
    assert meta["targets"] == list(TARGET_NAMES)
    enc = FrozenSceneEncoder(str(out), 16)
    x = torch.zeros(2, 3, 64, 64, dtype=torch.uint8)
    assert enc(x).shape == (2, 16)
