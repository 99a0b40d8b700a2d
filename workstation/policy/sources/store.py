"""The native episode store (``egoguide.workstation.store``) as an EpisodeSource.

``Store(root, readonly=True)`` is opened lazily in each process (DataLoader workers included), episode
files are memory-mapped through ``Store.load_episode`` and kept open in a small per-process LRU, and the
JPEGs are decoded in the worker with cv2 (``decode_jpeg``), at a reduced DCT scale when the model input
is much smaller than the recorded image.

By default only accepted episodes are used (the static filters' verdict); ``status`` picks others:
``accepted`` | ``pending`` | ``rejected`` | ``usable`` (accepted + pending) | ``all``. A folder spec can
carry it: ``/data/store?status=usable&task=pick%20cube``.

Fragments (episodes whose start the recorder did not see: ``EpisodeRow.fragment``, e.g. a daemon that
restarted mid-demonstration) are left out whatever ``status`` says: they begin at an arbitrary point
of a demonstration, not at a start the person chose, so they are neither whole demonstrations nor
partial ones, and training on them teaches the policy to act from states it was never shown how to
reach. ``fragments=1`` (``?fragments=1``) takes them in, flagged ``partial`` (they do start
mid-task) and ``meta["fragment"]``. A deliberate partial demonstration (the headset's partial start)
is a whole demonstration of the rest of the task and is used as usual.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.workstation.policy.sources import EpisodeArrays, EpisodeInfo

STATUSES = ("accepted", "pending", "rejected", "usable", "all")


def looks_like_store(root: Path) -> bool:
    return (Path(root) / "catalog.sqlite").is_file()


class StoreSource:
    def __init__(self, root: str | Path, status: str = "accepted", task: str | None = None,
                 max_open: int = 16, fps: float | None = None, fragments: bool = False):
        if status not in STATUSES:
            raise ValueError(f"status must be one of {', '.join(STATUSES)}")
        self.root, self.status, self.task = Path(root), status, task
        self.fragments = bool(fragments)
        self.max_open, self.fps = max_open, fps
        self.target_size: int | None = None
        self._pid = -1
        self._store: Any = None
        self._open: OrderedDict[str, Any] = OrderedDict()

    def __getstate__(self) -> dict:  # workers reopen the store themselves
        d = dict(self.__dict__)
        d["_store"], d["_open"], d["_pid"] = None, OrderedDict(), -1
        return d

    def _s(self):
        if self._pid != os.getpid() or self._store is None:
            from egoguide.workstation.store import Store

            self._store = Store(self.root, readonly=True)
            self._open = OrderedDict()
            self._pid = os.getpid()
        return self._store

    def set_target_size(self, size: int) -> None:
        self.target_size = int(size)

    def _rows(self) -> list:
        cat = self._s().catalog
        st = self.status
        if st == "accepted":
            rows = cat.episodes(accepted=True, task=self.task)
        elif st in ("pending", "rejected"):
            rows = cat.episodes(status=st, task=self.task)
        elif st == "usable":
            rows = [r for r in cat.episodes(task=self.task) if r.status in ("accepted", "pending")]
        else:
            rows = cat.episodes(task=self.task)
        return [r for r in rows if r.frames and r.frames > 0 and (self.fragments or not r.fragment)]

    def episodes(self) -> list[EpisodeInfo]:
        out = []
        for r in self._rows():
            if self.fps:
                fps = self.fps
            elif r.frames > 1 and r.first_t_ns and r.last_t_ns and r.last_t_ns > r.first_t_ns:
                # the edge's nominal rate (whole Hz) from the capture times
                fps = float(round((r.frames - 1) / ((r.last_t_ns - r.first_t_ns) / 1e9)))
            else:
                fps = 20.0
            out.append(EpisodeInfo(id=r.id, task=r.task, length=int(r.frames), fps=fps,
                                   partial=bool(r.partial) or r.fragment,
                                   meta={"session": r.session, "scene": r.scene, "guided": r.guided,
                                         "fragment": r.fragment}))
        if not out:
            rows = self._s().catalog.episodes()
            n, frag = len(rows), sum(1 for r in rows if r.fragment)
            hint = (f" ({frag} of {n} are fragments, left out: add fragments=1 to use them)" if frag and not
                    self.fragments else f" ({n} episodes in other states: try '{self.root}?status=usable')" if n
                    else "")
            raise ValueError(f"the store at {self.root} has no {self.status} episodes"
                             + (f" for task {self.task!r}" if self.task else "") + hint)
        return out

    def _episode(self, episode_id: str):
        ep = self._open.get(episode_id)
        if ep is None:
            ep = self._s().load_episode(episode_id)
            self._open[episode_id] = ep
            while len(self._open) > self.max_open:
                _, old = self._open.popitem(last=False)
                old.close()
        else:
            self._open.move_to_end(episode_id)
        return ep

    def arrays(self, episode_id: str) -> EpisodeArrays:
        ep = self._episode(episode_id)
        return EpisodeArrays(t_ns=np.array(ep.t_ns, dtype=np.int64), wrist_pose=np.array(ep.wrist_pose, np.float64),
                             head_pose=np.array(ep.head_pose, np.float64),
                             gripper_width=np.array(ep.gripper_width, np.float64),
                             missing=np.array(ep.missing, dtype=np.int64))

    def image(self, episode_id: str, view: str, index: int) -> np.ndarray:
        from egoguide.workstation.store import decode_jpeg

        ep = self._episode(episode_id)
        data = ep.jpeg(view, int(index))
        if data is None:
            raise ValueError(f"episode {episode_id} frame {index} has no {view} image")
        reduce = 1
        wh = ep.arrays.get(f"{view}_wh")
        if self.target_size and wh is not None:
            short = int(min(wh[int(index)]))
            # libjpeg's DCT scaling: decode at 1/2, 1/4, 1/8 while the short side stays >= the input size
            while reduce < 8 and short // (reduce * 2) >= self.target_size:
                reduce *= 2
        img = decode_jpeg(bytes(data), "rgb", reduce)
        if img is None:
            raise ValueError(f"episode {episode_id} frame {index}: undecodable {view} JPEG")
        return img

    def close(self) -> None:
        for ep in self._open.values():
            ep.close()
        self._open.clear()
