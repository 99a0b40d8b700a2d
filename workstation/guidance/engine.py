"""The guidance engine: encoders + per-task memories -> three novelty values per state (paper §3.2).

    engine = GuidanceEngine(GuidanceConfig(encoders=[EncoderSpec("builtin")], memory_dir="/var/lib/eg/mem"))
    scores = engine.score("pick", images={"wrist": rgb_w, "head": rgb_h}, wrist_pose=pose7)
    scores.wrist, scores.head, scores.pose          # 0..100 or None (then scores.status says why)
    engine.add_episode(episode)                     # an accepted episode, downsampled, enters the memories

Memories: for each view (wrist, head) and encoder one feature memory ("wrist.dinov2", "head.clip", ...)
and one wrist-pose memory ("pose"), grouped per task (``scope = "task"``, shared by every rig collecting
that task) or per task and collection session (``scope = "session"``: a new session starts empty, as the
paper resets its memory between sessions). Each view's novelty is the mean of its encoders' novelties.

Episodes are anything with ``id``, ``task``, ``session``, ``t_ns``, ``wrist_pose`` (N, 7, NaN where
absent), ``__len__`` and ``jpeg(view, i) -> bytes | None`` -- the store's ``Episode`` -- or an
``EpisodeData`` (below) built from arrays. Images are decoded here, the same way for stored episodes and
live frames, so a live state and its stored copy get identical features.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import shutil
import struct
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.workstation.guidance.config import GuidanceConfig
from egoguide.workstation.guidance.encoders import Encoder, create_encoders
from egoguide.workstation.guidance.knn import (
    KnnMemory,
    MemoryFormatError,
    MemoryScore,
    _atomic_json,
    feature_memory,
)
from egoguide.workstation.guidance.pose import PoseMemory

log = logging.getLogger(__name__)

MAX_STATUS = 240  # Guidance.status is a protocol string (limit 256)


# --- images -----------------------------------------------------------------------------------------
def jpeg_size(data: bytes | memoryview) -> tuple[int, int] | None:
    """(width, height) from a JPEG's SOF marker without decoding; None if not found."""
    b = bytes(data[:65536]) if len(data) > 65536 else bytes(data)
    if len(b) < 4 or b[0] != 0xFF or b[1] != 0xD8:
        return None
    i = 2
    while i + 9 < len(b):
        if b[i] != 0xFF:
            i += 1
            continue
        marker = b[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
            i += 1 if marker == 0xFF else 2
            continue
        seg = struct.unpack(">H", b[i + 2:i + 4])[0]
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            h, w = struct.unpack(">HH", b[i + 5:i + 9])
            return (w, h) if w and h else None
        i += 2 + seg
    return None


def _reduce_for(size: tuple[int, int] | None, min_side: int) -> int:
    """Largest libjpeg scale-down (1, 2, 4, 8) that keeps the short side >= what the encoder needs."""
    if size is None or min_side <= 0:
        return 1
    short = min(size)
    for r in (8, 4, 2):
        if short // r >= min_side:
            return r
    return 1


def decode_rgb(data: bytes | memoryview | None, reduce: int = 1) -> np.ndarray | None:
    if data is None or len(data) == 0:
        return None
    import cv2

    flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}[reduce]
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
    if img is None:
        return None
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class _ImageSource:
    """One view's image as the encoders need it: decoded once per libjpeg scale factor."""

    def __init__(self, src: bytes | memoryview | np.ndarray | None) -> None:
        self.src = src
        self._cache: dict[int, np.ndarray | None] = {}
        self.size = jpeg_size(src) if isinstance(src, (bytes, bytearray, memoryview)) else None

    @property
    def present(self) -> bool:
        return self.src is not None and (not isinstance(self.src, (bytes, bytearray, memoryview)) or len(self.src) > 0)

    def for_encoder(self, enc: Encoder) -> np.ndarray | None:
        if self.src is None:
            return None
        if isinstance(self.src, np.ndarray):
            return self.src
        r = _reduce_for(self.size, enc.min_side)
        if r not in self._cache:
            self._cache[r] = decode_rgb(self.src, r)
        return self._cache[r]


# --- episodes -----------------------------------------------------------------------------------------
@dataclass
class EpisodeData:
    """An episode from plain arrays: images per view as JPEG bytes or RGB arrays (None where absent)."""

    id: str
    task: str
    t_ns: np.ndarray
    wrist_pose: np.ndarray  # (N, 7), NaN rows where absent
    images: dict[str, Sequence[bytes | np.ndarray | None]] = field(default_factory=dict)
    session: str = ""
    rig: str = ""

    def __len__(self) -> int:
        return len(self.t_ns)

    def jpeg(self, view: str, i: int) -> bytes | None:
        v = self.images.get(view)
        x = None if v is None else v[i]
        return x if isinstance(x, (bytes, bytearray, memoryview)) else None

    def rgb(self, view: str, i: int) -> np.ndarray | None:
        v = self.images.get(view)
        x = None if v is None else v[i]
        return x if isinstance(x, np.ndarray) else None


def _episode_image(ep: Any, view: str, i: int) -> bytes | np.ndarray | None:
    rgb = getattr(ep, "rgb", None)
    if rgb is not None:
        x = rgb(view, i)
        if x is not None:
            return x
    return ep.jpeg(view, i)


def downsample_indices(t_ns: np.ndarray, rate_hz: float) -> np.ndarray:
    """First frame of every 1/rate window (all frames for rate <= 0): deterministic, robust to drops."""
    n = len(t_ns)
    if n == 0 or rate_hz <= 0:
        return np.arange(n, dtype=np.int64)
    t = np.asarray(t_ns, np.int64)
    slot = (t - int(t[0])) // int(round(1e9 / rate_hz))
    keep = np.ones(n, bool)
    keep[1:] = slot[1:] != slot[:-1]
    return np.nonzero(keep)[0]


@dataclass
class PreparedEpisode:
    """An episode encoded and ready to enter the memories (the slow part, done without any lock)."""

    id: str
    task: str
    session: str
    frames: int
    selected: int
    features: dict[str, np.ndarray]  # memory name -> (m, D)
    poses: np.ndarray  # (p, 7)
    encode_s: float
    undecodable: int = 0


@dataclass
class AddReport:
    id: str
    task: str
    added: dict[str, int]
    merged: dict[str, int]
    encode_s: float
    update_s: float
    save_s: float
    skipped: str = ""  # why nothing was added (already in memory, ...)


@dataclass(frozen=True)
class GuidanceScores:
    wrist: float | None
    head: float | None
    pose: float | None
    memories: dict[str, MemoryScore]
    sizes: dict[str, int]
    status: str
    encode_ms: float = 0.0
    search_ms: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {"wrist": self.wrist, "head": self.head, "pose": self.pose, "sizes": dict(self.sizes),
                "status": self.status, "encode_ms": self.encode_ms, "search_ms": self.search_ms,
                "memories": {k: m.__dict__ for k, m in self.memories.items()}}


def _slug(name: str) -> str:
    base = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._")[:48] or "untitled"
    return f"{base}-{hashlib.sha1(name.encode()).hexdigest()[:8]}"


# --- one task's memories --------------------------------------------------------------------------------
class TaskMemories:
    """The memories of one task (and session, with ``scope = "session"``)."""

    def __init__(self, task: str, session: str, config: GuidanceConfig, encoders: Sequence[Encoder],
                 folder: Path | None) -> None:
        self.task, self.session, self.config, self.folder = task, session, config, folder
        self.encoders = list(encoders)
        self.features: dict[str, KnnMemory] = {}
        self.episodes: dict[str, dict[str, int]] = {}  # episode id -> items it gave each memory
        self.problems: list[str] = []
        self.lock = threading.Lock()  # one writer at a time (readers never take it)
        c = config
        for view in c.views:
            for enc in self.encoders:
                name = f"{view}.{enc.label}"
                self.features[name] = self._new_feature(name, enc)
        self.pose = self._new_pose()

    def _new_feature(self, name: str, enc: Encoder) -> KnnMemory:
        c = self.config
        mem = feature_memory(enc.dim, k=c.k, min_items=c.min_items, loo=c.loo, name=name,
                             storage_dtype=c.storage_dtype, device=c.memory_device,
                             params={"encoder": enc.fingerprint, "encoder_name": enc.name})
        if c.approx:
            from egoguide.workstation.guidance.ann import ApproxIndex

            mem.approx = ApproxIndex(c.approx, enc.dim, c.approx_min_items)
        return mem

    def _new_pose(self) -> PoseMemory:
        c = self.config
        sr = None if c.pose_rotation_scale_deg is None else float(np.radians(c.pose_rotation_scale_deg))
        return PoseMemory(k=c.pose_k, min_items=c.min_items, loo=c.loo, name="pose",
                          scale_t=c.pose_translation_scale_m, scale_r=sr)

    def sizes(self) -> dict[str, int]:
        out = {n: m.size for n, m in self.features.items()}
        out["pose"] = self.pose.size
        return out

    def all_memories(self) -> dict[str, Any]:
        return {**self.features, "pose": self.pose}

    # -- writing -------------------------------------------------------------------------------
    def add(self, prep: PreparedEpisode) -> tuple[dict[str, int], dict[str, int]]:
        added: dict[str, int] = {}
        merged: dict[str, int] = {}
        for name, feats in prep.features.items():
            if name in self.features and len(feats):
                st = self.features[name].add(feats, prep.id)
                added[name], merged[name] = st.added, st.merged
        if len(prep.poses):
            st = self.pose.add(prep.poses, prep.id)
            added["pose"], merged["pose"] = len(prep.poses), st.merged
        self.episodes[prep.id] = {n: int(len(f)) for n, f in prep.features.items()} | {"pose": int(len(prep.poses))}
        return added, merged

    def clear(self) -> None:
        for m in self.features.values():
            m.clear()
        self.pose.clear()
        self.episodes = {}
        self.problems = []

    def save(self) -> None:
        if self.folder is None:
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        for name, m in self.features.items():
            m.save(self.folder / name)
        self.pose.save(self.folder / "pose")
        _atomic_json(self.folder / "task.json", {"format": 1, "task": self.task, "session": self.session,
                                                 "episodes": self.episodes,
                                                 "encoders": {e.label: e.describe() for e in self.encoders}})

    def load(self) -> None:
        """Load what is saved in ``folder``. A memory saved with another encoder or configuration is
        moved aside (never deleted) and started empty, and ``problems`` says so."""
        if self.folder is None or not (self.folder / "task.json").exists():
            return
        try:
            meta = json.loads((self.folder / "task.json").read_text())
            self.episodes = {str(k): dict(v) for k, v in meta.get("episodes", {}).items()}
        except (OSError, ValueError) as e:
            self.problems.append(f"task.json unreadable ({e}); rebuild the memory")
        c = self.config
        encs = {e.label: e for e in self.encoders}
        for name in list(self.features):
            folder = self.folder / name
            if not (folder / "meta.json").exists():
                continue
            enc = encs[name.split(".", 1)[1]]
            rows = self._new_feature(name, enc)
            try:
                mem = KnnMemory.load(folder, rows.rows, expect={"k": c.k, "loo": c.loo,
                                                                "params": {"encoder": enc.fingerprint}})
                mem.min_items, mem.name, mem.approx = c.min_items, name, rows.approx
                if mem.approx is not None:
                    mem.approx.sync(mem)
                self.features[name] = mem
            except MemoryFormatError as e:
                self._set_aside(folder, f"{name}: {e}")
        pf = self.folder / "pose"
        if pf.exists():
            sr = None if c.pose_rotation_scale_deg is None else float(np.radians(c.pose_rotation_scale_deg))
            try:
                self.pose = PoseMemory.load(pf, k=c.pose_k, min_items=c.min_items, loo=c.loo,
                                            scale_t=c.pose_translation_scale_m, scale_r=sr)
            except (MemoryFormatError, KeyError, OSError, ValueError) as e:
                self._set_aside(pf, f"pose: {e}")
        self._check_consistency()

    def _set_aside(self, folder: Path, why: str) -> None:
        dest = folder.with_name(f"{folder.name}.stale-{time.strftime('%Y%m%d-%H%M%S')}")
        shutil.move(str(folder), str(dest))
        self.problems.append(f"{why}; moved to {dest.name}, starting empty (rebuild from the store)")
        log.warning("guidance memory %s", self.problems[-1])

    def _check_consistency(self) -> None:
        for name, mem in self.all_memories().items():
            have = set(mem.groups())
            want = {ep for ep, counts in self.episodes.items() if counts.get(name, 0) > 0}
            if have != want:
                extra, missing = sorted(have - want)[:3], sorted(want - have)[:3]
                self.problems.append(f"{name}: saved episodes disagree with task.json (extra {extra}, "
                                     f"missing {missing}); rebuild the memory")
                log.warning("guidance memory %s/%s: %s", self.task, name, self.problems[-1])


# --- the engine ------------------------------------------------------------------------------------------
class GuidanceEngine:
    def __init__(self, config: GuidanceConfig | None = None, encoders: Sequence[Encoder] | None = None) -> None:
        self.config = config or GuidanceConfig()
        self.encoders = list(encoders) if encoders is not None else create_encoders(self.config.encoders)
        labels = [e.label or e.name for e in self.encoders]
        for e, lab in zip(self.encoders, labels, strict=True):
            e.label = lab
        if len(set(labels)) != len(labels):
            raise ValueError(f"encoder labels must be unique: {labels}")
        self.memory_dir = (Path(self.config.memory_dir) if self.config.memory_dir and self.config.persist
                           else None)
        self._tasks: dict[tuple[str, str], TaskMemories] = {}
        self._lock = threading.Lock()
        self.undecodable = 0

    # -- memories ------------------------------------------------------------------------------
    def _key(self, task: str, session: str) -> tuple[str, str]:
        return (task, session if self.config.scope == "session" else "")

    def _folder(self, key: tuple[str, str]) -> Path | None:
        if self.memory_dir is None:
            return None
        f = self.memory_dir / _slug(key[0])
        return f / "sessions" / _slug(key[1]) if key[1] else f

    def memories(self, task: str, session: str = "") -> TaskMemories:
        key = self._key(task, session)
        tm = self._tasks.get(key)
        if tm is not None:
            return tm
        with self._lock:
            tm = self._tasks.get(key)
            if tm is None:
                tm = TaskMemories(key[0], key[1], self.config, self.encoders, self._folder(key))
                tm.load()
                self._tasks[key] = tm
        return tm

    def loaded(self) -> list[TaskMemories]:
        return list(self._tasks.values())

    def has_episode(self, task: str, episode_id: str, session: str = "") -> bool:
        return episode_id in self.memories(task, session).episodes

    def reset(self, task: str | None = None, session: str | None = None) -> int:
        """Empty the memories of ``task`` (all loaded tasks when None) and save the empty state."""
        n = 0
        for (t, s), tm in list(self._tasks.items()):
            if (task is None or t == task) and (session is None or s == session or not s):
                with tm.lock:
                    tm.clear()
                    tm.save()
                n += 1
        if task is not None and n == 0:
            tm = self.memories(task, session or "")
            with tm.lock:
                tm.clear()
                tm.save()
            n = 1
        return n

    # -- encoding ------------------------------------------------------------------------------
    def describe_encoders(self) -> str:
        return "; ".join(e.describe() for e in self.encoders)

    def _encode_views(self, sources: dict[str, _ImageSource]) -> dict[str, np.ndarray]:
        """One encoder call per encoder with every present view -> {"view.label": (D,)}."""
        out: dict[str, np.ndarray] = {}
        for enc in self.encoders:
            views, imgs = [], []
            for view, src in sources.items():
                img = src.for_encoder(enc)
                if img is not None:
                    views.append(view)
                    imgs.append(img)
            if imgs:
                feats = enc.encode(imgs)
                for v, f in zip(views, feats, strict=True):
                    out[f"{v}.{enc.label}"] = f
        return out

    # -- scoring -------------------------------------------------------------------------------
    def score(self, task: str, *, images: dict[str, bytes | memoryview | np.ndarray | None] | None = None,
              wrist_pose: np.ndarray | Sequence[float] | None = None, session: str = "") -> GuidanceScores:
        """Novelty of one state. ``images`` maps view -> JPEG bytes or RGB uint8 array (None = absent)."""
        tm = self.memories(task, session)
        images = images or {}
        problems: list[str] = list(tm.problems[:1])
        sources = {v: _ImageSource(images.get(v)) for v in self.config.views}
        t0 = time.perf_counter()
        feats = self._encode_views({v: s for v, s in sources.items() if s.present})
        t1 = time.perf_counter()
        scores: dict[str, MemoryScore] = {}
        per_view: dict[str, float | None] = {}
        for view in self.config.views:
            if not sources[view].present:
                problems.append(f"{view} image missing")
                per_view[view] = None
                continue
            vals = []
            for enc in self.encoders:
                name = f"{view}.{enc.label}"
                f = feats.get(name)
                if f is None:
                    problems.append(f"{view} image undecodable")
                    self.undecodable += 1
                    break
                ms = tm.features[name].score(f)
                scores[name] = ms
                if ms.novelty is None:
                    problems.append(ms.status)
                else:
                    vals.append(ms.novelty)
            per_view[view] = float(np.mean(vals)) if vals else None
        pose_nov: float | None = None
        if wrist_pose is None:
            problems.append("wrist pose missing")
        else:
            try:
                ms = tm.pose.score(np.asarray(wrist_pose, dtype=float))
                scores["pose"] = ms
                pose_nov = ms.novelty
                if ms.novelty is None:
                    problems.append(ms.status)
            except ValueError as e:
                problems.append(f"wrist pose unusable: {e}")
        t2 = time.perf_counter()
        status = "ok" if not problems else "; ".join(dict.fromkeys(problems))
        return GuidanceScores(per_view.get("wrist"), per_view.get("head"), pose_nov, scores, tm.sizes(),
                              status[:MAX_STATUS], (t1 - t0) * 1e3, (t2 - t1) * 1e3)

    def score_frame(self, frame: Any, session: str = "") -> GuidanceScores:
        """Score an ``EdgeFrame`` (JPEG images and poses as they arrived)."""
        from egoguide.protocol import Missing

        imgs: dict[str, Any] = {}
        if frame.wrist_image is not None and not frame.missing & Missing.WRIST_IMAGE:
            imgs["wrist"] = frame.wrist_image.data
        if frame.head_image is not None and not frame.missing & Missing.HEAD_IMAGE:
            imgs["head"] = frame.head_image.data
        pose = None
        if frame.wrist_pose is not None and not frame.missing & Missing.WRIST_POSE:
            pose = np.array(frame.wrist_pose.to_list())
        return self.score(frame.task, images=imgs, wrist_pose=pose, session=session)

    # -- adding episodes -------------------------------------------------------------------------
    def prepare_episode(self, ep: Any, *, rate_hz: float | None = None, chunk: int = 32) -> PreparedEpisode:
        """Downsample (to ``rate_hz``, default ``memory_rate_hz``; 0 keeps every frame) and encode an
        accepted episode. The slow part: encoders run here and no lock is held."""
        t0 = time.perf_counter()
        n = len(ep)
        rate = self.config.memory_rate_hz if rate_hz is None else rate_hz
        idx = downsample_indices(np.asarray(ep.t_ns), rate)
        feats: dict[str, list[np.ndarray]] = {}
        undecodable = 0
        for view in self.config.views:
            for s in range(0, len(idx), chunk):
                srcs = [_ImageSource(_episode_image(ep, view, int(i))) for i in idx[s:s + chunk]]
                srcs = [x for x in srcs if x.present]
                for enc in self.encoders:
                    imgs = [x.for_encoder(enc) for x in srcs]
                    ok = [im for im in imgs if im is not None]
                    undecodable += len(imgs) - len(ok)
                    if ok:
                        feats.setdefault(f"{view}.{enc.label}", []).append(enc.encode(ok))
        poses = np.asarray(ep.wrist_pose, dtype=float)[idx] if n else np.zeros((0, 7))
        poses = poses[np.all(np.isfinite(poses), axis=1)] if len(poses) else np.zeros((0, 7))
        if len(poses):
            qn = np.linalg.norm(poses[:, 3:], axis=1)
            poses = poses[qn > 1e-6]
        self.undecodable += undecodable
        return PreparedEpisode(str(ep.id), str(ep.task), str(getattr(ep, "session", "") or ""), n, len(idx),
                               {k: np.concatenate(v) for k, v in feats.items()}, poses,
                               time.perf_counter() - t0, undecodable // max(len(self.encoders), 1))

    def commit(self, prep: PreparedEpisode, *, save: bool = True) -> AddReport:
        """Add a prepared episode to its task's memories (fast) and save them."""
        tm = self.memories(prep.task, prep.session)
        with tm.lock:
            if prep.id in tm.episodes:
                return AddReport(prep.id, prep.task, {}, {}, prep.encode_s, 0.0, 0.0, "already in memory")
            t0 = time.perf_counter()
            added, merged = tm.add(prep)
            t1 = time.perf_counter()
            if save:
                tm.save()
            t2 = time.perf_counter()
        return AddReport(prep.id, prep.task, added, merged, prep.encode_s, t1 - t0, t2 - t1)

    def add_episode(self, ep: Any, *, save: bool = True) -> AddReport:
        tm = self.memories(str(ep.task), str(getattr(ep, "session", "") or ""))
        if str(ep.id) in tm.episodes:
            return AddReport(str(ep.id), str(ep.task), {}, {}, 0.0, 0.0, 0.0, "already in memory")
        return self.commit(self.prepare_episode(ep), save=save)

    def rebuild(self, episodes: Iterable[Any], *, task: str | None = None, session: str | None = None,
                progress: Callable[[int, AddReport], None] | None = None) -> int:
        """Empty the memories of the tasks met (or only ``task``) and add ``episodes`` again."""
        cleared: set[tuple[str, str]] = set()
        n = 0
        touched: list[TaskMemories] = []
        for ep in episodes:
            if task is not None and ep.task != task:
                continue
            s = str(getattr(ep, "session", "") or "")
            if session is not None and s != session:
                continue
            key = self._key(str(ep.task), s)
            tm = self.memories(*key)
            if key not in cleared:
                with tm.lock:
                    tm.clear()
                cleared.add(key)
                touched.append(tm)
            rep = self.commit(self.prepare_episode(ep), save=False)
            n += 1
            if progress:
                progress(n, rep)
        for tm in touched:
            with tm.lock:
                tm.save()
        return n

    def save_all(self) -> None:
        for tm in self.loaded():
            with tm.lock:
                tm.save()

    def close(self) -> None:
        for e in self.encoders:
            e.close()

    # -- status ----------------------------------------------------------------------------------
    def status_line(self) -> str:
        parts = [f"encoders: {self.describe_encoders()}"]
        for tm in self.loaded():
            sizes = ", ".join(f"{k} {v}" for k, v in tm.sizes().items())
            label = tm.task + (f"@{tm.session}" if tm.session else "")
            parts.append(f"task {label!r}: {len(tm.episodes)} episodes ({sizes})")
            parts.extend(tm.problems[:2])
        return " | ".join(parts)
