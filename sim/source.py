"""Episodes collected in the simulated world (``egoguide.sim``), in memory: ``sim:TASK?episodes=N``.

Runs the world's scripted demonstrator (``Collector``) once, when the source is opened, and keeps the
recorded frames (images rendered at ``size``). Options: ``episodes`` (default 20), ``size`` (96),
``mode`` (unguided; guided collection needs the live guidance loop, so record it through the rig and
train from the store instead), ``partial`` (probability of a mid-task start), ``seed``. The same spec
gives the same episodes. For data sets bigger than memory, collect into a store and use that.
"""

from __future__ import annotations

from urllib.parse import parse_qsl

import numpy as np

from egoguide.common.geometry import matrix_to_quat
from egoguide.workstation.policy.sources import EpisodeArrays, EpisodeInfo


class SimSource:
    def __init__(self, task: str = "pick_cube", episodes: int = 20, size: int = 96, mode: str = "unguided",
                 partial: float = 0.0, seed: int = 0):
        from egoguide.sim import TASKS, Collector

        if task not in TASKS:
            raise ValueError(f"unknown simulated task {task!r} (one of {', '.join(TASKS)})")
        if mode != "unguided":
            raise ValueError("sim: sources collect unguided demonstrations; record guided ones through the rig "
                             "(egoguide demo) and train from the store")
        col = Collector(task, mode, seed=seed, partial=partial, image_size=int(size))
        self._eps: dict[str, dict] = {}
        for ep in col.episodes(int(episodes)):
            rec = ep.recorded
            if len(rec) < 2:
                continue
            wp = np.array([s.wrist_pose for s in rec])
            hp = np.array([s.head_pose for s in rec])
            eid = f"sim-{task}-{seed}-{ep.index:05d}"
            self._eps[eid] = {
                "info": EpisodeInfo(id=eid, task=ep.task, length=len(rec), fps=20.0, partial=bool(ep.partial),
                                    meta={"success": bool(ep.success), "progress": float(ep.progress)}),
                "arrays": EpisodeArrays(
                    t_ns=np.round(np.array([s.t for s in rec]) * 1e9).astype(np.int64),
                    wrist_pose=np.concatenate([wp[:, :3, 3], matrix_to_quat(wp[:, :3, :3])], -1),
                    head_pose=np.concatenate([hp[:, :3, 3], matrix_to_quat(hp[:, :3, :3])], -1),
                    gripper_width=np.array([s.gripper_width for s in rec], dtype=np.float64),
                    missing=np.array([(0 if s.wrist_image is not None else 1) | (0 if s.head_image is not None else 2)
                                      for s in rec], dtype=np.int64)),
                "wrist": [s.wrist_image for s in rec], "head": [s.head_image for s in rec],
            }

    @classmethod
    def from_spec(cls, spec: str) -> SimSource:
        task, _, query = spec.split(":", 1)[1].partition("?")
        kw: dict = {}
        for k, v in parse_qsl(query, strict_parsing=bool(query)):
            if k in ("episodes", "size", "seed"):
                kw[k] = int(v)
            elif k == "partial":
                kw[k] = float(v)
            elif k == "mode":
                kw[k] = v
            else:
                raise ValueError(f"unknown sim option {k!r} in {spec!r} (episodes, size, mode, partial, seed)")
        return cls(task or "pick_cube", **kw)

    def episodes(self) -> list[EpisodeInfo]:
        return [e["info"] for e in self._eps.values()]

    def arrays(self, episode_id: str) -> EpisodeArrays:
        a = self._eps[episode_id]["arrays"]
        return EpisodeArrays(a.t_ns.copy(), a.wrist_pose.copy(), a.head_pose.copy(), a.gripper_width.copy(),
                             a.missing.copy())

    def image(self, episode_id: str, view: str, index: int) -> np.ndarray:
        img = self._eps[episode_id][view][int(index)]
        if img is None:
            raise ValueError(f"{episode_id} frame {index} has no {view} image")
        return img
