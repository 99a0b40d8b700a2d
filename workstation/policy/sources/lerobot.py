"""A LeRobotDataset v3.0 folder (our ``egoguide dataset export --format lerobot``) as an EpisodeSource.

Read with pyarrow (``meta/info.json`` features, ``meta/episodes/…parquet``, ``data/…parquet``) and PyAV
(``videos/<key>/…mp4``, many episodes per file, each starting at its ``from_timestamp``). Columns are
found by their feature *names* (``wrist.x … wrist.qw``, ``gripper.width_m``, ``head.x … head.qw``), so a
dataset with the same names under other keys reads too. Frames are decoded by seeking to the frame's
time (exports use a GOP of 2, so a seek decodes at most a couple of frames); each process keeps a few
containers open.

Fragments (``egoguide/fragment`` in an episode's metadata: the recorder did not see that episode
start, see ``sources/store.py``) are left out unless ``?fragments=1``; taken in, they are flagged
``partial``.
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl

import numpy as np

from egoguide.workstation.policy.sources import EpisodeArrays, EpisodeInfo

POSE = ("x", "y", "z", "qx", "qy", "qz", "qw")
VIEW_KEYS = {"wrist": "observation.images.wrist", "head": "observation.images.head"}


def _find(features: dict, names: list[str]) -> tuple[str, list[int]]:
    for key, f in features.items():
        fn = f.get("names")
        if isinstance(fn, list) and all(n in fn for n in names):
            return key, [fn.index(n) for n in names]
    raise ValueError(f"no feature in meta/info.json has the columns {names}")


class LeRobotSource:
    def __init__(self, root: str | Path, query: str = "", max_open: int = 4):
        self.root = Path(root)
        opts = dict(parse_qsl(query))
        unknown = set(opts) - {"task", "fragments"}
        if unknown:
            raise ValueError(f"unknown LeRobot option(s) {sorted(unknown)} (task, fragments)")
        self.fragments = opts.get("fragments", "0").lower() in ("1", "true", "yes")
        info = json.loads((self.root / "meta" / "info.json").read_text())
        version = info.get("codebase_version")
        if version != "v3.0":
            raise ValueError(f"{self.root} is a LeRobot {version} dataset; this reader needs v3.0 (convert it with "
                             f"lerobot's convert_dataset_v21_to_v30)")
        self.fps = float(info["fps"])
        self.video_path = info.get("video_path")
        feats = info["features"]
        self.state_key, self.wrist_cols = _find(feats, [f"wrist.{a}" for a in POSE])
        self.width_key, (self.width_col,) = _find(feats, ["gripper.width_m"])
        self.head_key, self.head_cols = _find(feats, [f"head.{a}" for a in POSE])
        # egoguide.* since the export keeps them out of the policy's observation.* inputs; the old
        # names are read too (exports made before).
        self.missing_key = next((k for k in ("egoguide.missing", "observation.missing") if k in feats), None)
        self.t_key = next((k for k in ("egoguide.capture_t_ns", "observation.capture_t_ns") if k in feats), None)
        for view, key in VIEW_KEYS.items():
            if key not in feats:
                raise ValueError(f"{self.root}: no {key} feature (the {view} camera)")
            if feats[key].get("dtype") != "video" or not self.video_path:
                raise ValueError(f"{key} is stored as {feats[key].get('dtype')}; only video features are read")
        import pyarrow.parquet as pq

        eps = []
        for p in sorted((self.root / "meta" / "episodes").rglob("*.parquet")):
            eps.extend(pq.read_table(p).to_pylist())
        eps.sort(key=lambda e: e["episode_index"])
        if opts.get("task"):
            eps = [e for e in eps if opts["task"] in e["tasks"]]
        if not self.fragments:
            eps = [e for e in eps if not e.get("egoguide/fragment")]
        self._eps = {self._id(e): e for e in eps}
        cols = sorted({"index", "episode_index", "frame_index", self.state_key, self.width_key, self.head_key}
                      | ({self.missing_key} if self.missing_key else set()) | ({self.t_key} if self.t_key else set()))
        tables = [pq.read_table(p, columns=cols) for p in sorted((self.root / "data").rglob("*.parquet"))]
        import pyarrow as pa

        data = pa.concat_tables(tables).sort_by("index") if tables else None
        if data is None:
            raise ValueError(f"{self.root}: no data/*.parquet files")
        self._index = np.asarray(data.column("index").to_numpy())
        self._state = np.asarray(data.column(self.state_key).to_pylist(), dtype=np.float64)
        self._width = (self._state if self.width_key == self.state_key
                       else np.asarray(data.column(self.width_key).to_pylist(), dtype=np.float64))
        self._head = np.asarray(data.column(self.head_key).to_pylist(), dtype=np.float64)
        self._missing = (np.asarray(data.column(self.missing_key).to_pylist(), dtype=np.int64).reshape(-1)
                         if self.missing_key else np.zeros(len(self._index), np.int64))
        self._t = (np.asarray(data.column(self.t_key).to_pylist(), dtype=np.int64).reshape(-1)
                   if self.t_key else None)
        self._pid = -1
        self._containers: OrderedDict[str, Any] = OrderedDict()  # av containers (av is imported on use)
        self.max_open = max_open

    def __getstate__(self) -> dict:
        d = dict(self.__dict__)
        d["_containers"], d["_pid"] = OrderedDict(), -1
        return d

    @staticmethod
    def _id(e: dict) -> str:
        return str(e.get("egoguide/episode_id") or f"episode_{int(e['episode_index']):06d}")

    # --- EpisodeSource -----------------------------------------------------------------------------
    def episodes(self) -> list[EpisodeInfo]:
        return [EpisodeInfo(id=i, task=(e["tasks"] or [""])[0], length=int(e["length"]), fps=self.fps,
                            partial=bool(e.get("egoguide/partial", False)) or bool(e.get("egoguide/fragment")),
                            meta={"episode_index": int(e["episode_index"])}) for i, e in self._eps.items()]

    def _rows(self, episode_id: str) -> slice:
        e = self._eps[episode_id]
        lo = int(np.searchsorted(self._index, e["dataset_from_index"]))
        return slice(lo, lo + int(e["dataset_to_index"]) - int(e["dataset_from_index"]))

    def arrays(self, episode_id: str) -> EpisodeArrays:
        r = self._rows(episode_id)
        n = r.stop - r.start
        t = self._t[r].copy() if self._t is not None else np.round(np.arange(n) * 1e9 / self.fps).astype(np.int64)
        return EpisodeArrays(t_ns=t, wrist_pose=self._state[r][:, self.wrist_cols].copy(),
                             head_pose=self._head[r][:, self.head_cols].copy(),
                             gripper_width=self._width[r][:, self.width_col].copy(), missing=self._missing[r].copy())

    def _container(self, path: Path):
        if self._pid != os.getpid():
            self._containers, self._pid = OrderedDict(), os.getpid()
        key = str(path)
        c = self._containers.get(key)
        if c is None:
            import av

            c = av.open(key)
            self._containers[key] = c
            while len(self._containers) > self.max_open:
                _, old = self._containers.popitem(last=False)
                old.close()
        else:
            self._containers.move_to_end(key)
        return c

    def image(self, episode_id: str, view: str, index: int) -> np.ndarray:
        key = VIEW_KEYS[view]
        e = self._eps[episode_id]
        path = self.root / self.video_path.format(video_key=key, chunk_index=int(e[f"videos/{key}/chunk_index"]),
                                                  file_index=int(e[f"videos/{key}/file_index"]))
        t = float(e[f"videos/{key}/from_timestamp"]) + int(index) / self.fps
        c = self._container(path)
        st = c.streams.video[0]
        c.seek(int(max(t - 0.5 / self.fps, 0.0) / st.time_base), stream=st, backward=True,
               any_frame=False)
        tol = 0.5 / self.fps
        for fr in c.decode(st):
            if fr.time is not None and fr.time >= t - tol:
                if fr.time > t + tol:
                    break
                return fr.to_ndarray(format="rgb24")
        raise ValueError(f"{path}: no video frame at {t:.3f} s (episode {episode_id} frame {index})")
