"""Typed configuration of the guidance engine (the ``[guidance]`` table of the workstation config).

Every field has a default a lab rig can start with; ``GuidanceConfig.from_dict`` refuses unknown keys and
bad values with a message that names the key, so a typo in ``workstation.toml`` is caught at start-up.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from egoguide.common.config import ConfigError as BaseConfigError
from egoguide.common.config import from_dict as config_from_dict
from egoguide.common.config import read_toml

VIEWS = ("wrist", "head")


class ConfigError(BaseConfigError):
    """A bad value in the guidance configuration."""


@dataclass
class EncoderSpec:
    """Which image encoder to run and how.

    ``name`` picks the implementation from the registry (``builtin``, ``dinov2``, ``clip``); ``model`` is a
    local folder or a Hugging Face hub id (not used by ``builtin``). Nothing is downloaded unless
    ``allow_download`` is set: by default only a local folder or the local hub cache is read.
    """

    name: str = "builtin"
    model: str = ""
    label: str = ""  # name of its memories ("wrist.<label>"); defaults to ``name``
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    dtype: str = "auto"  # auto (float16 on CUDA, float32 on CPU) | float32 | float16 | bfloat16
    batch_size: int = 16
    pooling: str = "cls"  # dinov2 only: cls | mean
    allow_download: bool = False
    threads: int | None = None  # torch intra-op threads (None: leave torch's setting alone)
    options: dict[str, Any] = field(default_factory=dict)  # encoder-specific extras

    def __post_init__(self) -> None:
        if not self.label:
            self.label = self.name
        if self.batch_size < 1:
            raise ConfigError(f"encoder {self.name}: batch_size must be >= 1")
        if self.pooling not in ("cls", "mean"):
            raise ConfigError(f"encoder {self.name}: pooling must be 'cls' or 'mean', not {self.pooling!r}")
        if self.dtype not in ("auto", "float32", "float16", "bfloat16"):
            raise ConfigError(f"encoder {self.name}: dtype must be auto/float32/float16/bfloat16")
        if not self.label.replace("_", "").replace("-", "").isalnum():
            raise ConfigError(f"encoder label {self.label!r}: use letters, digits, '-' and '_' only")


@dataclass
class GuidanceConfig:
    encoders: list[EncoderSpec] = field(default_factory=lambda: [EncoderSpec("builtin")])
    views: tuple[str, ...] = VIEWS
    # --- scores (paper §3.2) ---
    # image similarity = mean cosine to the k nearest stored features. k sets how many similar stored
    # states it takes for a state to count as covered: k = 1 drops an exact repeat to ~0, larger k asks for
    # about k repeats (a density); 3 is a compromise (see README)
    k: int = 3
    pose_k: int = 1  # pose similarity: nearest neighbour (the paper) unless raised
    min_items: int = 20  # a memory scores only once this many items have a defined reference value
    loo: str = "episode"  # reference distribution: leave-one-"episode"-out or leave-one-"item"-out k-NN
    storage_dtype: str = "float32"  # float32 | float16 (half the RAM; see README for speed)
    memory_device: str = "cpu"  # cpu | cuda (feature rows and search on the GPU, through torch)
    approx: str = ""  # "" (exact only) | hnsw | ivf : faiss index for query search in large memories
    approx_min_items: int = 200_000  # exact search below this size even when ``approx`` is set
    pose_translation_scale_m: float | None = None  # None: estimated from the data
    pose_rotation_scale_deg: float | None = None  # None: estimated from the data
    # --- memory contents ---
    # accepted episodes enter the memories downsampled to this rate; the live path receives episodes the
    # recorder already downsampled to its filters.memory_rate_hz (also 2 Hz): keep the two equal
    memory_rate_hz: float = 2.0
    scope: str = "task"  # task: one memory per task, kept across sessions | session: reset per session
    memory_dir: str = ""  # where memories are saved ("": next to the store when the daemon hosts it)
    persist: bool = True  # False: keep memories in RAM only
    sync_on_start: bool = True  # the daemon's service adds accepted episodes the memory lacks at start
    # --- live loop ---
    rate_hz: float = 10.0  # scoring rate per rig (the paper runs at 2 Hz)
    max_frame_age_s: float = 0.5  # a frame older than this when its turn comes is dropped, not scored
    history_s: float = 30.0  # how long published guidance is kept for ``novelty_at``

    def __post_init__(self) -> None:
        self.views = tuple(self.views)
        for v in self.views:
            if v not in VIEWS:
                raise ConfigError(f"guidance.views: unknown view {v!r} (use {', '.join(VIEWS)})")
        if self.k < 1 or self.pose_k < 1:
            raise ConfigError("guidance.k and guidance.pose_k must be >= 1")
        if self.min_items < 2:
            raise ConfigError("guidance.min_items must be >= 2")
        if self.loo not in ("episode", "item"):
            raise ConfigError("guidance.loo must be 'episode' or 'item'")
        if self.storage_dtype not in ("float32", "float16"):
            raise ConfigError("guidance.storage_dtype must be 'float32' or 'float16'")
        if self.approx not in ("", "hnsw", "ivf"):
            raise ConfigError("guidance.approx must be '', 'hnsw' or 'ivf'")
        if self.scope not in ("task", "session"):
            raise ConfigError("guidance.scope must be 'task' or 'session'")
        if not (0.0 < self.rate_hz <= 100.0):
            raise ConfigError("guidance.rate_hz must be in (0, 100]")
        if self.memory_rate_hz < 0:
            raise ConfigError("guidance.memory_rate_hz must be >= 0 (0 keeps every frame)")
        for s in (self.pose_translation_scale_m, self.pose_rotation_scale_deg):
            if s is not None and not s > 0:
                raise ConfigError("guidance pose scales must be > 0 (or unset to estimate them)")
        labels = [e.label for e in self.encoders]
        if not labels:
            raise ConfigError("guidance.encoders: at least one encoder is needed")
        if len(set(labels)) != len(labels):
            raise ConfigError(f"guidance.encoders: labels must be unique, got {labels}")

    # ------------------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: Mapping[str, Any], table: str = "guidance", file: str = "") -> GuidanceConfig:
        """From a ``[guidance]``-style table (the guidance consumer's options), through the common loader:
        unknown keys and wrong types are refused naming the key. An encoder may be given by name alone."""
        d = dict(d)
        if isinstance(d.get("encoders"), list | tuple):
            d["encoders"] = [{"name": e} if isinstance(e, str) else e for e in d["encoders"]]
        return config_from_dict(cls, d, table=table, file=file, error=ConfigError)

    @classmethod
    def from_toml(cls, path: str | Path, section: str = "guidance") -> GuidanceConfig:
        return cls.from_dict(read_toml(path, ConfigError).get(section, {}), table=section, file=str(path))

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["views"] = list(self.views)
        return d
