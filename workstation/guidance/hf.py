"""DINOv2 and CLIP image encoders through ``transformers``, loaded from a local folder or a hub id.

- ``dinov2``: ``Dinov2Model``; the feature is the final-layer-normed CLS token (``pooler_output``) by
  default, or the mean of the normed patch tokens (``pooling = "mean"``). CLS is the default because it is
  the global image descriptor DINOv2's self-distillation objective trains and the one its own k-NN and
  retrieval evaluations use; the patch-token mean is dominated by local texture (the iBOT patch
  objective) and is offered for comparison.
- ``clip``: ``CLIPVisionModelWithProjection``; the feature is ``image_embeds``, the projected embedding that
  CLIP compares with text, i.e. the space in which CLIP's cosine similarities are meaningful.

Nothing is downloaded unless ``EncoderSpec.allow_download`` is set: every ``from_pretrained`` runs with
``local_files_only=True`` and the hub's offline switch is held on while loading, so a hub id resolves only
from the local cache. Preprocessing follows the model's saved ``preprocessor_config.json`` (preprocess.py).
On CUDA the model runs in float16 unless a dtype is given; on CPU in float32.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.workstation.guidance.config import EncoderSpec
from egoguide.workstation.guidance.encoders import Encoder, EncoderError, register_encoder
from egoguide.workstation.guidance.preprocess import CLIP_DEFAULT, DINOV2_DEFAULT, Preprocess

log = logging.getLogger(__name__)

DEFAULT_MODELS = {"dinov2": "facebook/dinov2-small", "clip": "openai/clip-vit-base-patch32"}
_WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin", "model.safetensors.index.json")


@contextlib.contextmanager
def _hub_offline(offline: bool) -> Iterator[None]:
    """Hold the hub's offline switch (env var and the constant huggingface_hub read at import) while loading."""
    if not offline:
        yield
        return
    old_env = os.environ.get("HF_HUB_OFFLINE")
    os.environ["HF_HUB_OFFLINE"] = "1"
    consts: Any = None
    try:
        import huggingface_hub.constants as consts

        old_const = consts.HF_HUB_OFFLINE
        consts.HF_HUB_OFFLINE = True
    except Exception:  # noqa: BLE001 - an older/newer hub without the constant: the env var and local_files_only remain
        consts = None
    try:
        yield
    finally:
        if old_env is None:
            os.environ.pop("HF_HUB_OFFLINE", None)
        else:
            os.environ["HF_HUB_OFFLINE"] = old_env
        if consts is not None:
            consts.HF_HUB_OFFLINE = old_const


def _resolve_device(spec: EncoderSpec) -> tuple[Any, Any]:
    import torch

    dev = spec.device
    if dev == "auto":
        dev = "cuda" if torch.cuda.is_available() else "cpu"
    if dev.startswith("cuda") and not torch.cuda.is_available():
        raise EncoderError(f"encoder {spec.name}: device {spec.device!r} requested but CUDA is not available")
    device = torch.device(dev)
    dt = spec.dtype
    if dt == "auto":
        dt = "float16" if device.type == "cuda" else "float32"
    return device, getattr(torch, dt)


class HFVisionEncoder(Encoder):
    """Shared loading, preprocessing and batching for transformers vision towers."""

    kind = ""
    defaults: Preprocess

    def __init__(self, spec: EncoderSpec) -> None:
        import torch

        self.spec = spec
        self.name = self.kind
        if spec.threads:
            torch.set_num_threads(int(spec.threads))
        self.model_ref = spec.model or DEFAULT_MODELS[self.kind]
        self.device, self.dtype = _resolve_device(spec)
        offline = not spec.allow_download
        local = Path(self.model_ref).expanduser()
        is_dir = local.is_dir()
        # A hub id is "org/name"; anything that looks like a path must exist.
        if not is_dir and (self.model_ref.startswith((".", "/", "~")) or self.model_ref.count("/") > 1):
            raise EncoderError(f"encoder {self.kind}: model folder {self.model_ref!r} does not exist")
        if spec.allow_download:
            import huggingface_hub.constants as consts

            if getattr(consts, "HF_HUB_OFFLINE", False):
                raise EncoderError(f"encoder {self.kind}: allow_download is set but HF_HUB_OFFLINE is on in "
                                   "this environment; unset it to download")
        src = str(local) if is_dir else self.model_ref
        try:
            with _hub_offline(offline):
                self.model = self._load(src, local_files_only=offline)
                pp_path = self._find_file(src, "preprocessor_config.json", offline)
                cfg_path = self._find_file(src, "config.json", offline)
        except EncoderError:
            raise
        except (OSError, ValueError) as e:
            hint = ("" if spec.allow_download else
                    " (downloads are off: point 'model' at a folder holding the weights, or set "
                    "allow_download = true / pass --allow-download once to fetch them into the cache)")
            raise EncoderError(f"encoder {self.kind}: cannot load {self.model_ref!r}: {e}{hint}") from None
        self.model.eval().to(self.device, self.dtype)
        self.preprocess = Preprocess.from_file(pp_path, self.defaults)
        self.pp_source = pp_path or "built-in defaults"
        self.min_side = self.preprocess.min_side
        self.dim = self._feature_dim()
        self.fingerprint = self._fingerprint(cfg_path, src if is_dir else None)
        self._torch = torch

    # -- loading -------------------------------------------------------------------------------
    def _load(self, src: str, local_files_only: bool) -> Any:
        raise NotImplementedError

    def _feature_dim(self) -> int:
        raise NotImplementedError

    def _forward(self, pixel_values: Any) -> Any:
        raise NotImplementedError

    @staticmethod
    def _find_file(src: str, filename: str, offline: bool) -> str | None:
        p = Path(src) / filename
        if p.is_file():
            return str(p)
        if Path(src).is_dir():
            return None
        from transformers.utils import cached_file

        try:
            return cached_file(src, filename, local_files_only=offline,
                               _raise_exceptions_for_missing_entries=False)
        except OSError:
            return None

    def _fingerprint(self, cfg_path: str | None, folder: str | None) -> str:
        h = hashlib.sha256()
        h.update(self.kind.encode())
        h.update(json.dumps(self.model.config.to_dict(), sort_keys=True, default=str).encode())
        h.update(json.dumps(self.preprocess.to_dict(), sort_keys=True).encode())
        h.update(self.spec.pooling.encode() if self.kind == "dinov2" else b"")
        # The weights themselves: size + a sample of the file (hashing GBs at start-up would be slow).
        wdir = Path(folder) if folder else (Path(cfg_path).parent if cfg_path else None)
        if wdir is not None:
            for name in _WEIGHT_FILES:
                f = wdir / name
                if f.is_file():
                    st = f.stat()
                    h.update(f"{name}:{st.st_size}".encode())
                    with open(f, "rb") as fh:
                        h.update(fh.read(1 << 20))
                        if st.st_size > 2 << 20:
                            fh.seek(st.st_size - (1 << 20))
                            h.update(fh.read(1 << 20))
        return h.hexdigest()[:16]

    # -- encoding ------------------------------------------------------------------------------
    def describe(self) -> str:
        prec = str(self.dtype).replace("torch.", "")
        pool = f", {self.spec.pooling}" if self.kind == "dinov2" else ""
        return f"{self.kind} ({self.model_ref}{pool}, D={self.dim}, {self.device.type} {prec})"

    def _encode(self, images: list[np.ndarray]) -> np.ndarray:
        torch = self._torch
        out = np.empty((len(images), self.dim), np.float32)
        # Same-size images are batched together (frames from one camera always are).
        by_shape: dict[tuple[int, ...], list[int]] = {}
        for i, im in enumerate(images):
            by_shape.setdefault(im.shape, []).append(i)
        bs = self.spec.batch_size
        with torch.inference_mode():
            for idx in by_shape.values():
                for s in range(0, len(idx), bs):
                    part = idx[s:s + bs]
                    batch = np.stack([images[i] for i in part])
                    px = self.preprocess(batch, device=self.device, dtype=self.dtype)
                    feats = self._forward(px)
                    out[part] = feats.float().cpu().numpy()
        return out

    def close(self) -> None:
        self.model = None
        if self.device.type == "cuda":
            self._torch.cuda.empty_cache()


class Dinov2Encoder(HFVisionEncoder):
    kind = "dinov2"
    defaults = DINOV2_DEFAULT

    def _load(self, src: str, local_files_only: bool) -> Any:
        from transformers import Dinov2Model

        return Dinov2Model.from_pretrained(src, local_files_only=local_files_only)

    def _feature_dim(self) -> int:
        return int(self.model.config.hidden_size)

    def _forward(self, pixel_values: Any) -> Any:
        out = self.model(pixel_values=pixel_values)
        if self.spec.pooling == "mean":
            return out.last_hidden_state[:, 1:, :].mean(dim=1)  # already layer-normed by Dinov2Model
        return out.pooler_output


class ClipEncoder(HFVisionEncoder):
    kind = "clip"
    defaults = CLIP_DEFAULT

    def _load(self, src: str, local_files_only: bool) -> Any:
        from transformers import CLIPVisionModelWithProjection

        return CLIPVisionModelWithProjection.from_pretrained(src, local_files_only=local_files_only)

    def _feature_dim(self) -> int:
        return int(self.model.config.projection_dim)

    def _forward(self, pixel_values: Any) -> Any:
        return self.model(pixel_values=pixel_values).image_embeds


@register_encoder("dinov2")
def _make_dinov2(spec: EncoderSpec) -> Encoder:
    return Dinov2Encoder(spec)


@register_encoder("clip")
def _make_clip(spec: EncoderSpec) -> Encoder:
    return ClipEncoder(spec)
