"""The inference API the deployment runner calls: absolute targets, widths, α, seeded, batch 1."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from policy_support import tiny_cfg

from egoguide.hw.testing import one_thread
from egoguide.protocol.types import Pose
from egoguide.workstation.policy import actions as A
from egoguide.workstation.policy import load_policy
from egoguide.workstation.policy.inference import Observation
from egoguide.workstation.policy.models.policy import BasePolicy
from egoguide.workstation.policy.sources import open_source
from egoguide.workstation.policy.train import Trainer

DATA = "synthetic:gate?episodes=4&length=20&size=24"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("policies")
    with one_thread():
        for kind in ("base", "direct"):
            Trainer(kind, DATA, root / kind, tiny_cfg(steps=3, image=24), progress=False).fit()
        Trainer("gerp", DATA, root / "gerp", tiny_cfg(steps=3, image=24, act_warmup_frac=0.0), base=str(root / "base"),
                progress=False).fit()
        per_step = tiny_cfg(steps=2, image=24)
        per_step.model.gate = "per_step"
        Trainer("gerp", DATA, root / "gerp_step", per_step, base=str(root / "base"), progress=False).fit()
    return root


def _obs(frame: int = 6, **kw) -> Observation:
    src = open_source(DATA)
    e = src.episodes()[1].id
    a = src.arrays(e)
    d = dict(wrist_image=src.image(e, "wrist", frame), wrist_pose=a.wrist_pose[frame - 1:frame + 1],
             gripper_width=a.gripper_width[frame - 1:frame + 1], head_image=src.image(e, "head", frame),
             head_pose=a.head_pose[frame], task="reach the red target", t_ns=int(a.t_ns[frame]))
    d.update(kw)
    return Observation(**d)


@pytest.mark.parametrize("kind", ["base", "direct", "gerp", "gerp_step"])
def test_predict_gives_absolute_targets_widths_and_alpha(runs, kind):
    p = load_policy(runs / kind, seed=1)
    obs = _obs()
    c = p.predict(obs)
    assert c.poses.shape == (16, 4, 4) and c.widths.shape == (16,) and c.relative.shape == (16, 10)
    t_cur = A.pose7_to_matrix(np.asarray(obs.wrist_pose)[-1])
    np.testing.assert_allclose(c.poses, A.to_absolute(t_cur, c.relative)[0], atol=1e-12)
    np.testing.assert_allclose(c.poses[:, 3], np.broadcast_to([0, 0, 0, 1.0], (16, 4)))
    np.testing.assert_allclose(c.dt_s, (1 + np.arange(16)) / 20.0)
    assert list(c.t_ns - obs.t_ns) == [50_000_000 * (k + 1) for k in range(16)]
    assert isinstance(c.pose(3), Pose) and len(c.as_poses()) == 16
    if kind in ("base", "direct"):
        assert c.alpha is None and c.base_relative is None
    elif kind == "gerp":
        assert isinstance(c.alpha, float) and 0 < c.alpha < 1
        np.testing.assert_allclose(c.relative, (1 - c.alpha) * c.base_relative + c.alpha * c.residual_relative,
                                   atol=1e-5)
    else:
        assert c.alpha.shape == (16,) and ((c.alpha > 0) & (c.alpha < 1)).all()


def test_predictions_are_seeded(runs):
    p = load_policy(runs / "gerp", seed=5)
    a, b = p.predict(_obs()), p.predict(_obs())
    assert not np.allclose(a.relative, b.relative)  # the generator moves on
    p.reset(5)
    np.testing.assert_array_equal(p.predict(_obs()).relative, a.relative)
    np.testing.assert_array_equal(p.predict(_obs(), seed=9).relative, load_policy(runs / "gerp").predict(
        _obs(), seed=9).relative)


def test_stacked_gerp_equals_running_the_two_flows_apart(runs):
    p = load_policy(runs / "gerp")
    batch, _ = p.batch(_obs())
    g = torch.Generator().manual_seed(0)
    nb, nr = torch.randn(1, 16, 10, generator=g), torch.randn(1, 16, 10, generator=g)
    with torch.inference_mode():
        fast = p.model.sample(batch, nb, nr, stacked=p._stacked)
        slow = p.model.sample(batch, nb, nr, stacked=None)
    for k in ("base", "residual", "fused", "alpha"):
        torch.testing.assert_close(fast[k], slow[k], rtol=1e-5, atol=1e-6)


def test_observation_forms(runs):
    p = load_policy(runs / "gerp")
    obs = _obs()
    ref = p.predict(obs, seed=2).relative
    wp = np.asarray(obs.wrist_pose)
    as_pose = [Pose(tuple(x[:3]), tuple(x[3:])) for x in wp]
    as_mat = [A.pose7_to_matrix(x) for x in wp]
    jpeg = cv2.imencode(".png", np.asarray(obs.wrist_image)[:, :, ::-1])[1].tobytes()  # lossless bytes
    for form in (dict(wrist_pose=as_pose), dict(wrist_pose=as_mat), dict(wrist_image=jpeg),
                 dict(head_pose=[obs.head_pose, obs.head_pose]), dict(task=None)):
        np.testing.assert_allclose(p.predict(_obs(**form), seed=2).relative, ref, atol=1e-6)
    # a single current pose stands for a history that has not moved
    one = p.predict(_obs(wrist_pose=wp[-1], gripper_width=obs.gripper_width[-1]), seed=2)
    assert one.relative.shape == (16, 10)


def test_bad_observations_are_refused_clearly(runs):
    p = load_policy(runs / "gerp")
    with pytest.raises(ValueError, match="unknown task"):
        p.predict(_obs(task="juggle"))
    with pytest.raises(ValueError, match="head"):
        p.predict(_obs(head_image=None))
    with pytest.raises(ValueError, match="head_pose"):
        p.predict(_obs(head_pose=None))
    with pytest.raises(ValueError, match="pose"):
        p.predict(_obs(wrist_pose=np.zeros(5)))
    with pytest.raises(ValueError, match="JPEG"):
        p.predict(_obs(wrist_image=b"not a jpeg"))
    base = load_policy(runs / "base")
    assert base.predict(_obs(head_image=None, head_pose=None)).alpha is None  # the base needs no head view


def test_an_external_base_policy_stands_in(tmp_path):
    from policy_support import HoldStill

    assert isinstance(HoldStill(), BasePolicy)
    with one_thread():
        t = Trainer("gerp", DATA, tmp_path / "g", tiny_cfg(steps=4, image=24, act_warmup_frac=0.0),
                    base_factory="policy_support:make_hold_still", base_kwargs={"chunk": 16}, progress=False)
        t.fit()
        assert t.model.base.calls >= 4  # A^b came from the external policy
        p = load_policy(tmp_path / "g")
        c = p.predict(_obs())
    np.testing.assert_allclose(c.base_relative[:, :9], np.broadcast_to([0, 0, 0, 1, 0, 0, 0, 1, 0], (16, 9)),
                               atol=1e-5)
    assert 0 < c.alpha < 1


def test_frozen_dinov2_encoder_option(tmp_path):
    """The guidance package's frozen encoder, loaded from a folder as real weights would be."""
    from transformers import Dinov2Config, Dinov2Model
    from transformers.models.bit.image_processing_pil_bit import BitImageProcessorPil

    torch.manual_seed(0)
    d = tmp_path / "dinov2-tiny"
    Dinov2Model(Dinov2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=32,
                             image_size=28, patch_size=14)).eval().save_pretrained(d)
    BitImageProcessorPil(size={"shortest_edge": 28}, crop_size={"height": 28, "width": 28}).save_pretrained(d)
    cfg = tiny_cfg(steps=2, image=24)
    cfg.model.encoder, cfg.model.encoder_path = "dinov2", str(d)
    with one_thread():
        Trainer("base", DATA, tmp_path / "run", cfg, progress=False).fit()
        p = load_policy(tmp_path / "run")
        c = p.predict(_obs())
    assert c.poses.shape == (16, 4, 4)
    from safetensors.torch import load_file

    keys = load_file(str(tmp_path / "run" / "final" / "model.safetensors")).keys()
    assert not any("backbone" in k for k in keys)  # frozen weights stay in their folder


def test_clip_task_features_travel_in_the_checkpoint(tmp_path):
    import shutil
    import string

    from transformers import CLIPTextConfig, CLIPTextModelWithProjection, CLIPTokenizer

    d = tmp_path / "clip-text-tiny"  # a tiny CLIP text model and tokenizer, loaded as real weights would be
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for ch in string.ascii_lowercase + string.digits:
        vocab[ch] = len(vocab)
        vocab[ch + "</w>"] = len(vocab)
    CLIPTokenizer(vocab=vocab, merges=[]).save_pretrained(d)
    torch.manual_seed(0)
    CLIPTextModelWithProjection(CLIPTextConfig(
        vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
        projection_dim=16, max_position_embeddings=64, bos_token_id=0, eos_token_id=1, pad_token_id=1)
    ).save_pretrained(d)
    cfg = tiny_cfg(steps=2, image=24)
    cfg.model.task_encoder, cfg.model.task_model = "clip", str(d)
    with one_thread():
        Trainer("base", DATA, tmp_path / "run", cfg, progress=False).fit()
        shutil.rmtree(d)  # inference needs no text model for the tasks it was trained on
        p = load_policy(tmp_path / "run")
        assert p.meta["task_feature_dim"] == 16
        assert p.predict(_obs()).poses.shape == (16, 4, 4)
