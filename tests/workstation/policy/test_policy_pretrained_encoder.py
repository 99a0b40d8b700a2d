"""The frozen pretrained encoder path (``encoder = "pretrained"``): a SceneEncoder pretrained, saved and
loaded from its folder; a base policy trained on its cached features; the cache equal to features
computed afresh from the evaluation-time images; the checkpoint loading and predicting with the same
frozen weights."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from policy_support import tiny_cfg
from safetensors.torch import load_file

from egoguide.workstation.policy import load_policy
from egoguide.workstation.policy.dataset import PolicyDataset
from egoguide.workstation.policy.features import FeatureCache, build_cache, compute_features
from egoguide.workstation.policy.inference import Observation
from egoguide.workstation.policy.models.scene_encoder import (
    FrozenSceneEncoder,
    load_scene_encoder,
    pretrain,
    save_scene_encoder,
)
from egoguide.workstation.policy.sources import open_source
from egoguide.workstation.policy.train import Trainer

DATA = "synthetic:gate?episodes=3&length=16&size=16"


def squares(n: int, size: int = 16, seed: int = 0):
    """Images with one bright square on noise; target: the square's centre in [-1, 1]."""
    rng = np.random.default_rng(seed)
    imgs = rng.integers(0, 60, (n, size, size, 3), dtype=np.uint8)
    tg = np.zeros((n, 2))
    for i in range(n):
        y, x = rng.integers(2, size - 5, 2)
        imgs[i, y:y + 4, x:x + 4] = (250, 230, 40)
        tg[i] = ((x + 1.5) / (size - 1) * 2 - 1, (y + 1.5) / (size - 1) * 2 - 1)
    return imgs, tg


@pytest.fixture(scope="module")
def encoder_dir(tmp_path_factory):
    imgs, tg = squares(400)
    mask = np.ones_like(tg, bool)
    mask[::3, 1] = False  # undefined targets are left out of the loss
    model, rep = pretrain(imgs, tg, mask, channels=(8, 16), keypoints=8, head_hidden=32, steps=150,
                          batch_size=32, lr=3e-3, seed=0)
    d = save_scene_encoder(tmp_path_factory.mktemp("enc") / "enc", model, {"targets": ["x", "y"], "report": rep})
    return d, rep


def test_pretraining_learns_and_folder_round_trips(encoder_dir):
    d, rep = encoder_dir
    first, last = rep["history"][0]["loss"], rep["history"][-1]["loss"]
    assert last < 0.5 * first, rep["history"]
    assert rep["val_mae"][0] < 0.3  # the square's x, of a [-1, 1] range (chance ≈ 0.5)
    a, meta = load_scene_encoder(d)
    b, _ = load_scene_encoder(d)
    x = torch.from_numpy(squares(5, seed=1)[0]).permute(0, 3, 1, 2)
    assert torch.equal(a.features(x), b.features(x))
    assert a.features(x).shape == (5, a.feature_dim)
    assert meta["fingerprint"] and meta["targets"] == ["x", "y"]


def test_missing_or_foreign_folder_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="pretrain-encoder"):
        load_scene_encoder(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="not a pretrained scene encoder"):
        load_scene_encoder(tmp_path)


def _cfg(d, steps=30):
    cfg = tiny_cfg(steps=steps, select="val_action_mse", val_every=10)
    cfg.data.val_fraction = 0.34
    cfg.model.encoder = "pretrained"
    cfg.model.encoder_path = str(d)
    return cfg


def test_trains_from_cached_features_which_equal_fresh_ones(encoder_dir, tmp_path):
    d, _ = encoder_dir
    out = tmp_path / "run"
    t = Trainer("base", DATA, out, _cfg(d), progress=False)
    enc = t.model.obs.images["wrist"]
    assert isinstance(enc, FrozenSceneEncoder) and enc.cacheable
    frozen = {k: v.clone() for k, v in enc.backbone.state_dict().items()}
    assert all(not p.requires_grad for p in enc.backbone.parameters())
    assert not any(k.startswith("obs.images.wrist.backbone") for k in t.named_params)
    res = t.fit()
    assert res["step"] == 30
    files = list((out / "features").glob("wrist-*.safetensors"))
    assert len(files) == 1
    # the cache against features computed afresh: the same frames, through the evaluation-time images
    src = open_source(DATA)
    eps = t.train_frames + t.val_frames
    fresh_ds = PolicyDataset(src, eps, t.cfg.data, t.tasks, ("wrist",), train=False)
    items = fresh_ds.__getitems__(list(range(len(fresh_ds))))
    imgs = np.stack([it["wrist_image"].numpy() for it in items])
    fresh = compute_features(enc, imgs)
    cache = FeatureCache({"wrist": {k: v.numpy() for k, v in load_file(str(files[0])).items()}})
    cached = np.stack([cache.get(eps[int(it["episode"])].info.id, "wrist", int(it["frame"])) for it in items])
    np.testing.assert_allclose(cached, fresh, rtol=1e-5, atol=1e-5)
    # the trained dataset delivered the cached rows, not images
    train_ds = PolicyDataset(src, t.train_frames, t.cfg.data, t.tasks, ("wrist",), train=True, features=cache)
    it = train_ds.__getitems__([(0, 123)])[0]
    assert "wrist_image" not in it and it["wrist_feat"].shape == (enc.backbone.feature_dim,)
    # the backbone did not move; training changed the projection
    for k, v in enc.backbone.state_dict().items():
        assert torch.equal(v, frozen[k]), k
    # the checkpoint runs with the same frozen weights, from images; the best-by-validation copy exists
    pol = load_policy(out, device="cpu", seed=0)
    for k, v in pol.model.obs.images["wrist"].backbone.state_dict().items():
        assert torch.equal(v, frozen[k]), k
    img = (np.random.default_rng(0).integers(0, 255, (16, 16, 3))).astype(np.uint8)
    chunk = pol.predict(Observation(wrist_image=img, wrist_pose=np.eye(4), gripper_width=0.05))
    assert chunk.poses.shape == (16, 4, 4) and np.isfinite(chunk.poses).all()
    best = json.loads((out / "best" / "config.json").read_text())
    assert best["selected"]["metric"] == "val_action_mse" and best["selected"]["step"] in (10, 20, 30)
    # a rerun into the same folder reuses the cache (same key) without recomputing or rewriting it
    stamp = files[0].stat().st_mtime_ns
    c2 = build_cache(src, eps, t.cfg.data, {"wrist": enc}, out / "features")
    assert files[0].stat().st_mtime_ns == stamp
    e0 = eps[0]
    f0 = int(e0.frames(t.cfg.data)[0])
    np.testing.assert_array_equal(c2.get(e0.info.id, "wrist", f0), cache.get(e0.info.id, "wrist", f0))
    # another image size is another key: a new file, not the stale one
    t.cfg.data.image_size = 12
    build_cache(src, eps, t.cfg.data, {"wrist": enc}, out / "features")
    assert len(list((out / "features").glob("wrist-*.safetensors"))) == 2


def test_end_to_end_option_trains_the_backbone(encoder_dir, tmp_path):
    d, _ = encoder_dir
    cfg = _cfg(d, steps=5)
    cfg.model.encoder_finetune = True
    t = Trainer("base", DATA, tmp_path / "e2e", cfg, progress=False)
    enc = t.model.obs.images["wrist"]
    before = {k: v.clone() for k, v in enc.backbone.state_dict().items()}
    assert not enc.cacheable
    t.fit()
    assert not (tmp_path / "e2e" / "features").exists()
    assert any(not torch.equal(v, before[k]) for k, v in enc.backbone.state_dict().items())
