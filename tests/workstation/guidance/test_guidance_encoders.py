"""Encoders: the weight-free builtin one, and DINOv2 / CLIP loaded through the same code as real weights
(tiny randomly initialised models saved to a folder), checked against transformers' own processor+model."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from egoguide.workstation.guidance import EncoderError, EncoderSpec, create_encoder
from egoguide.workstation.guidance.preprocess import DINOV2_DEFAULT, Preprocess


def photo(seed: int, w: int = 160, h: int = 120) -> np.ndarray:
    """A smooth RGB test image with some edges (what a camera frame roughly looks like)."""
    g = np.random.default_rng(seed)
    small = (g.random((h // 10, w // 10, 3)) * 255).astype(np.uint8)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    cv2.rectangle(img, (w // 4, h // 3), (w // 2, h // 2 + 10), tuple(int(x) for x in g.integers(0, 255, 3)), -1)
    return img


# --- builtin ---------------------------------------------------------------------------------------
def test_builtin_is_deterministic_normalised_and_discriminative():
    enc = create_encoder("builtin")
    imgs = [photo(1), photo(2), cv2.resize(photo(1), (320, 240), interpolation=cv2.INTER_LINEAR)]
    a = enc.encode(imgs)
    b = create_encoder("builtin").encode(imgs)
    assert a.dtype == np.float32 and a.shape == (3, enc.dim)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-6)
    # the same scene at another resolution is nearly identical; another scene is not (histogram cosines
    # are compressed towards 1, so compare distances 1 - cos)
    assert (1 - a[0] @ a[2]) < 0.01 * (1 - a[0] @ a[1])
    # a small shift of the camera changes the feature little; a different colour of the object, more
    shifted = np.roll(photo(1), 3, axis=1)
    recoloured = photo(1).copy()
    recoloured[40:70, 40:80] = (255, 0, 255)
    s, r = enc.encode([shifted, recoloured])
    assert a[0] @ s > a[0] @ r


def test_encoder_input_checks():
    enc = create_encoder("builtin")
    with pytest.raises(EncoderError, match="uint8"):
        enc.encode([np.zeros((10, 10, 3), np.float32)])
    with pytest.raises(EncoderError, match="H×W×3"):
        enc.encode([np.zeros((10, 10, 5), np.uint8)])
    with pytest.raises(EncoderError, match="batch"):
        enc.encode(np.zeros((10, 10, 3), np.uint8))
    grey = enc.encode([np.full((50, 60), 128, np.uint8)])  # grey and RGBA are accepted
    rgba = enc.encode([np.full((50, 60, 4), 128, np.uint8)])
    np.testing.assert_allclose(grey, rgba)
    assert enc.encode([]).shape == (0, enc.dim)
    with pytest.raises(EncoderError, match="unknown encoder"):
        create_encoder("nope")


# --- preprocessing ---------------------------------------------------------------------------------
def test_preprocess_reads_old_and_new_config_formats():
    old = Preprocess.from_dict({"size": 224, "crop_size": 224, "resample": 3, "image_mean": [0.5] * 3,
                                "image_std": [0.5] * 3, "do_center_crop": True}, DINOV2_DEFAULT)
    assert old.shortest_edge == 224 and old.crop_hw == (224, 224) and old.mean == (0.5, 0.5, 0.5)
    new = Preprocess.from_dict({"size": {"height": 100, "width": 120}, "crop_size": {"height": 90, "width": 80}},
                               DINOV2_DEFAULT)
    assert new.resize_hw == (100, 120) and new.shortest_edge is None and new.crop_hw == (90, 80)
    assert DINOV2_DEFAULT.resized_hw(480, 640) == (256, 341)  # transformers truncates the long side
    assert DINOV2_DEFAULT.resized_hw(640, 480) == (341, 256)
    with pytest.raises(ValueError, match="unsupported preprocessor size"):
        Preprocess.from_dict({"size": {"foo": 1}}, DINOV2_DEFAULT)


# --- tiny transformers models ----------------------------------------------------------------------
MEAN, STD = [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]


@pytest.fixture(scope="module")
def dinov2_dir(tmp_path_factory):
    import torch
    from transformers import Dinov2Config, Dinov2Model
    from transformers.models.bit.image_processing_pil_bit import BitImageProcessorPil

    torch.manual_seed(0)
    d = tmp_path_factory.mktemp("dinov2-tiny")
    cfg = Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64,
                       image_size=56, patch_size=14)
    Dinov2Model(cfg).eval().save_pretrained(d)
    BitImageProcessorPil(size={"shortest_edge": 64}, crop_size={"height": 56, "width": 56},
                         image_mean=MEAN, image_std=STD).save_pretrained(d)
    return d


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory):
    import torch
    from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection
    from transformers.models.clip.image_processing_pil_clip import CLIPImageProcessorPil

    torch.manual_seed(0)
    d = tmp_path_factory.mktemp("clip-tiny")
    cfg = CLIPVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                           image_size=56, patch_size=14, projection_dim=24)
    CLIPVisionModelWithProjection(cfg).eval().save_pretrained(d)
    CLIPImageProcessorPil(size={"shortest_edge": 56}, crop_size={"height": 56, "width": 56}).save_pretrained(d)
    return d


def _official(kind: str, folder, images, pooling="cls") -> np.ndarray:
    import torch
    from transformers import CLIPVisionModelWithProjection, Dinov2Model
    from transformers.models.bit.image_processing_pil_bit import BitImageProcessorPil
    from transformers.models.clip.image_processing_pil_clip import CLIPImageProcessorPil

    proc = (BitImageProcessorPil if kind == "dinov2" else CLIPImageProcessorPil).from_pretrained(folder)
    px = proc(images=list(images), return_tensors="pt")["pixel_values"]
    with torch.no_grad():
        if kind == "dinov2":
            out = Dinov2Model.from_pretrained(folder).eval()(pixel_values=px)
            f = out.pooler_output if pooling == "cls" else out.last_hidden_state[:, 1:].mean(1)
        else:
            f = CLIPVisionModelWithProjection.from_pretrained(folder).eval()(pixel_values=px).image_embeds
    f = f.numpy()
    return f / np.linalg.norm(f, axis=1, keepdims=True)


@pytest.mark.parametrize("kind,pooling", [("dinov2", "cls"), ("dinov2", "mean"), ("clip", "cls")])
def test_hf_encoder_matches_transformers(kind, pooling, dinov2_dir, clip_dir):
    folder = dinov2_dir if kind == "dinov2" else clip_dir
    enc = create_encoder(EncoderSpec(kind, model=str(folder), device="cpu", batch_size=2, pooling=pooling))
    imgs = [photo(3, 160, 120), photo(4, 120, 160), photo(5, 160, 120)]  # mixed sizes, two batches
    ours = enc.encode(imgs)
    ref = _official(kind, folder, imgs, pooling)
    assert ours.shape == ref.shape == (3, 32 if kind == "dinov2" else 24)
    cos = np.sum(ours * ref, axis=1)
    assert np.all(cos > 0.999), cos
    assert enc.dim == ours.shape[1] and kind in enc.describe() and "cpu float32" in enc.describe()
    # the preprocessing came from the saved file, not the built-in defaults
    assert enc.pp_source.endswith("preprocessor_config.json") and enc.preprocess.crop_hw == (56, 56)


def test_hf_preprocessing_matches_the_official_processor(dinov2_dir):
    from transformers.models.bit.image_processing_pil_bit import BitImageProcessorPil

    enc = create_encoder(EncoderSpec("dinov2", model=str(dinov2_dir)))
    img = photo(7, 640, 480)
    ours = enc.preprocess(img[None]).numpy()
    ref = BitImageProcessorPil.from_pretrained(dinov2_dir)(images=[img], return_tensors="np")["pixel_values"]
    assert ours.shape == ref.shape == (1, 3, 56, 56)
    # PIL's fixed-point filter vs torch's: mostly identical, 99 % within one grey level, a few levels
    # at most (where the filter meets the image border)
    levels = np.abs(ours - ref) * 255 * np.array(STD).reshape(1, 3, 1, 1)
    assert np.mean(levels < 0.01) > 0.5 and np.mean(levels < 1.01) > 0.99 and levels.max() < 5


def test_half_precision_is_close_to_float32(dinov2_dir):
    imgs = [photo(s) for s in range(4)]
    f32 = create_encoder(EncoderSpec("dinov2", model=str(dinov2_dir), device="cpu")).encode(imgs)
    bf16 = create_encoder(EncoderSpec("dinov2", model=str(dinov2_dir), device="cpu", dtype="bfloat16"))
    assert "bfloat16" in bf16.describe()
    assert np.all(np.sum(f32 * bf16.encode(imgs), axis=1) > 0.98)


def test_fingerprint_follows_weights_and_preprocessing(dinov2_dir, tmp_path):
    import shutil

    a = create_encoder(EncoderSpec("dinov2", model=str(dinov2_dir)))
    assert a.fingerprint == create_encoder(EncoderSpec("dinov2", model=str(dinov2_dir))).fingerprint
    assert a.fingerprint != create_encoder(EncoderSpec("dinov2", model=str(dinov2_dir), pooling="mean")).fingerprint
    other = tmp_path / "other"
    shutil.copytree(dinov2_dir, other)
    cfg = json.loads((other / "preprocessor_config.json").read_text())
    cfg["size"] = {"shortest_edge": 80}
    (other / "preprocessor_config.json").write_text(json.dumps(cfg))
    b = create_encoder(EncoderSpec("dinov2", model=str(other)))
    assert b.preprocess.shortest_edge == 80 and b.fingerprint != a.fingerprint


def test_no_download_without_the_flag(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    with pytest.raises(EncoderError, match="downloads are off"):
        create_encoder(EncoderSpec("dinov2", model="facebook/dinov2-small-not-cached"))
    with pytest.raises(EncoderError, match="does not exist"):
        create_encoder(EncoderSpec("clip", model=str(tmp_path / "missing-folder")))
    import os

    assert os.environ.get("HF_HUB_OFFLINE") is None  # the offline switch is only held while loading


def test_cuda_request_without_cuda_is_a_clear_error(dinov2_dir):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(EncoderError, match="CUDA is not available"):
        create_encoder(EncoderSpec("dinov2", model=str(dinov2_dir), device="cuda"))
