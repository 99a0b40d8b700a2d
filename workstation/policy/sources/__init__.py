"""Where training episodes come from: one small interface, several backends chosen by a spec string.

``open_source(spec)`` accepts

- ``synthetic:NAME?episodes=N&length=L&size=S&seed=X``: procedurally rendered episodes built for tests
  and benchmarks (see ``synthetic.py``); nothing on disk;
- ``sim:TASK?episodes=N&size=S``: demonstrations collected in the simulated world (``egoguide.sim``),
  in memory (see ``sim.py``);
- a folder that holds a LeRobotDataset v3.0 (``meta/info.json``): our export, read with pyarrow + PyAV;
- a folder that holds the native episode store (``egoguide.workstation.store``).

Every backend hands out the same things: the episode list, per-episode low-dimensional arrays, and RGB
frames on demand (decoded inside the DataLoader workers, so the main process never touches JPEG/video).
Backends must be picklable and open files lazily, per process.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

VIEWS = ("wrist", "head")


@dataclass(frozen=True)
class EpisodeInfo:
    id: str
    task: str
    length: int
    fps: float = 20.0
    partial: bool = False
    meta: dict = field(default_factory=dict, compare=False, hash=False)


@dataclass
class EpisodeArrays:
    """Per-frame low-dimensional streams of one episode (N frames)."""

    t_ns: np.ndarray  # (N,) int64
    wrist_pose: np.ndarray  # (N,7) xyz + qxyzw, collection frame
    head_pose: np.ndarray  # (N,7)
    gripper_width: np.ndarray  # (N,) metres
    missing: np.ndarray  # (N,) int, egoguide.protocol.messages.Missing bits

    def __post_init__(self) -> None:
        n = len(self.t_ns)
        for name in ("wrist_pose", "head_pose", "gripper_width", "missing"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"episode arrays disagree in length: {name} has {len(getattr(self, name))}, "
                                 f"t_ns has {n}")


@runtime_checkable
class EpisodeSource(Protocol):
    def episodes(self) -> list[EpisodeInfo]: ...

    def arrays(self, episode_id: str) -> EpisodeArrays: ...

    def image(self, episode_id: str, view: str, index: int) -> np.ndarray:
        """RGB uint8 (H, W, 3) frame ``index`` of ``view`` ("wrist" or "head")."""
        ...


# Sources that are not folders, by prefix -> "module:class" with a ``from_spec(spec)``. The policy code
# knows the name only: ``sim:`` is the simulated world's collection (egoguide.sim), imported on use.
SPEC_SOURCES: dict[str, str] = {
    "synthetic": "egoguide.workstation.policy.sources.synthetic:SyntheticSource",
    "sim": "egoguide.sim.source:SimSource",
}


def open_source(spec: str | Path) -> EpisodeSource:
    s = str(spec)
    prefix = s.split(":", 1)[0] if ":" in s else ""
    if prefix in SPEC_SOURCES:
        import importlib

        module, _, cls = SPEC_SOURCES[prefix].partition(":")
        return getattr(importlib.import_module(module), cls).from_spec(s)
    path, _, query = s.partition("?")
    root = Path(path).expanduser()
    if not root.exists():
        raise FileNotFoundError(f"no dataset at {root} (a store folder, a LeRobot v3.0 export, "
                                f"or synthetic:NAME?...)")
    if (root / "meta" / "info.json").is_file():
        from egoguide.workstation.policy.sources.lerobot import LeRobotSource

        return LeRobotSource(root, query)
    from egoguide.workstation.policy.sources.store import StoreSource, looks_like_store

    if looks_like_store(root):
        from urllib.parse import parse_qsl

        opts = dict(parse_qsl(query))
        unknown = set(opts) - {"status", "task", "fps", "fragments"}
        if unknown:
            raise ValueError(f"unknown store option(s) {sorted(unknown)} in {s!r} (status, task, fps, fragments)")
        return StoreSource(root, status=opts.get("status", "accepted"), task=opts.get("task"),
                           fps=float(opts["fps"]) if "fps" in opts else None,
                           fragments=opts.get("fragments", "0").lower() in ("1", "true", "yes"))
    raise ValueError(f"{root} is neither a LeRobot v3.0 dataset (meta/info.json) nor an EgoGuide store")
