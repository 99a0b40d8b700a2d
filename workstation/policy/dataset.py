"""Training samples: episode split, observation history, wrist-relative action chunks, statistics, loaders.

A sample at frame t holds
- the current wrist and head images (1 image frame), prepared to ``image_size`` (uint8, CHW);
- low-dim history of ``state_frames`` frames (t-1, t): ``state_wrist`` for the base policy and
  ``state_head`` (T^{H←W} per frame, widths) for the egocentric branch, plus the raw poses;
- the action chunk of K steps from t + offset, wrist-relative (``actions``, (K,10)), with
  ``action_mask`` false where the chunk runs past the episode end (padded with the last pose, as
  LeRobot's ``*_is_pad``) or where the wrist pose was missing.
Frames at 20 Hz are used as recorded (no downsampling). Frames whose own wrist pose, gripper width or
wrist image is missing are not used as sample frames, nor, for the policies that use the egocentric
view (direct, GERP), those missing the head pose or image.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

from egoguide.workstation.policy import actions as act
from egoguide.workstation.policy.config import DataConfig
from egoguide.workstation.policy.images import ImageAug, prepare_image
from egoguide.workstation.policy.normalize import FeatureStats, NormStats
from egoguide.workstation.policy.sources import EpisodeInfo, EpisodeSource

log = logging.getLogger(__name__)

# Missing bits (egoguide.protocol.messages.Missing); repeated here as plain ints to keep workers light.
_WRIST_IMAGE, _HEAD_IMAGE, _WRIST_POSE, _HEAD_POSE, _GRIPPER = 1, 2, 4, 8, 16
_NEEDED = _WRIST_IMAGE | _HEAD_IMAGE | _WRIST_POSE | _HEAD_POSE | _GRIPPER
WRIST_ONLY = _WRIST_IMAGE | _WRIST_POSE | _GRIPPER  # what the base policy needs: data without a headset train it


def needed_for(kind: str) -> int:
    """Missing bits that disqualify a sample frame for a policy kind."""
    return WRIST_ONLY if kind == "base" else _NEEDED


def split_episodes(ids: Sequence[str], val_fraction: float = 0.03, seed: int = 0) -> tuple[list[str], list[str]]:
    """Episode-level split (no frame of one episode in both). At least one validation episode once there
    are two or more; the same ids and seed give the same split on every machine and rank."""
    ids = sorted(ids)
    if len(ids) < 2 or val_fraction <= 0:
        return ids, []
    n_val = min(len(ids) - 1, max(1, int(round(val_fraction * len(ids)))))
    perm = np.random.default_rng(seed).permutation(len(ids))
    val = sorted(ids[i] for i in perm[:n_val])
    vs = set(val)
    return [i for i in ids if i not in vs], val


@dataclass
class EpisodeFrames:
    """One episode's low-dim streams as float64 matrices, and which frames may be used."""

    info: EpisodeInfo
    t_wrist: np.ndarray  # (N,4,4)
    t_head: np.ndarray  # (N,4,4)
    width: np.ndarray  # (N,)
    usable: np.ndarray  # (N,) bool: every modality present
    pose_fill: np.ndarray  # (N,) int: index of the last frame <= i with a wrist pose (for action targets)
    pose_ok: np.ndarray  # (N,) bool

    @classmethod
    def load(cls, source: EpisodeSource, info: EpisodeInfo, needed: int = _NEEDED) -> EpisodeFrames:
        a = source.arrays(info.id)
        n = len(a.t_ns)
        missing = np.asarray(a.missing, dtype=np.int64)
        wq = np.linalg.norm(np.nan_to_num(np.asarray(a.wrist_pose, float)[:, 3:]), axis=-1)
        hq = np.linalg.norm(np.nan_to_num(np.asarray(a.head_pose, float)[:, 3:]), axis=-1)
        # zero quaternions mark absent poses in some writers, NaN rows in the store
        pose_ok = ((missing & _WRIST_POSE) == 0) & np.isfinite(a.wrist_pose).all(-1) & (wq > 0.5)
        head_ok = ((missing & _HEAD_POSE) == 0) & np.isfinite(a.head_pose).all(-1) & (hq > 0.5)
        finite = pose_ok & np.isfinite(a.gripper_width)
        if needed & _HEAD_POSE:
            finite &= head_ok
        usable = ((missing & needed) == 0) & finite
        wp = np.where(pose_ok[:, None], a.wrist_pose, [0, 0, 0, 0, 0, 0, 1.0])
        hp = np.where(head_ok[:, None], a.head_pose, [0, 0, 0, 0, 0, 0, 1.0])
        fill = np.where(pose_ok, np.arange(n), -1)
        fill = np.maximum.accumulate(fill) if n else fill
        first = int(np.argmax(pose_ok)) if pose_ok.any() else 0
        fill = np.where(fill < 0, first, fill)
        width = np.where(np.isfinite(a.gripper_width), a.gripper_width, 0.0).astype(np.float64)
        return cls(info, act.pose7_to_matrix(wp), act.pose7_to_matrix(hp), width, usable, fill, pose_ok)

    def frames(self, cfg: DataConfig) -> np.ndarray:
        """Sample frames: every modality present, and at least the first chunk step inside the episode."""
        n = len(self.width)
        return np.flatnonzero(self.usable & (np.arange(n) + cfg.action_offset <= n - 1))

    def features(self, ts: np.ndarray, cfg: DataConfig) -> dict[str, np.ndarray]:
        """Vectorised over sample frames ``ts`` (T,): states, actions and masks (float64/bool)."""
        ts = np.asarray(ts, dtype=np.int64)
        n = len(self.width)
        f = cfg.state_frames
        # history t-(f-1) .. t, oldest first; an unusable or out-of-range frame falls back to t itself
        hist = ts[:, None] + np.arange(-(f - 1), 1)[None, :]
        ok = (hist >= 0) & self.usable[np.clip(hist, 0, n - 1)]
        hist = np.where(ok, hist, ts[:, None])
        tw, th, w = self.t_wrist[hist], self.t_head[hist], self.width[hist]
        steps = ts[:, None] + cfg.action_offset + np.arange(cfg.chunk)[None, :]
        inside = steps <= n - 1
        idx = np.clip(steps, 0, n - 1)
        mask = inside & self.pose_ok[idx]
        tgt = self.pose_fill[idx]
        actions = act.to_relative(self.t_wrist[ts], self.t_wrist[tgt], self.width[idx])
        return {
            "state_wrist": act.wrist_state(tw, w, cfg.world_pose_in_state),
            "state_head": act.head_state(th, tw, w),
            "actions": actions,
            "action_mask": mask,
            "wrist_pose": tw,
            "head_pose": th,
            "gripper": w,
        }


def load_frames(source: EpisodeSource, infos: Sequence[EpisodeInfo], needed: int = _NEEDED) -> list[EpisodeFrames]:
    return [EpisodeFrames.load(source, i, needed) for i in infos]


def compute_stats(episodes: Sequence[EpisodeFrames], cfg: DataConfig) -> NormStats:
    """Normalisation statistics over every training sample (actions: every valid chunk step)."""
    sw, sh, acts = [], [], []
    for ep in episodes:
        ts = ep.frames(cfg)
        if len(ts) == 0:
            continue
        f = ep.features(ts, cfg)
        sw.append(f["state_wrist"])
        sh.append(f["state_head"])
        acts.append(f["actions"][f["action_mask"]])
    if not sw:
        raise ValueError("no usable frames in the training split: every frame misses a modality")
    m = cfg.stats_max_rows
    return NormStats(state_wrist=FeatureStats.compute(np.concatenate(sw), m),
                     state_head=FeatureStats.compute(np.concatenate(sh), m),
                     actions=FeatureStats.compute(np.concatenate(acts), m))


def _aug_seed(seed: int, epoch: int, index: int) -> int:
    h = hashlib.blake2b(f"{seed}:{epoch}:{index}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") >> 1


class PolicyDataset(Dataset):
    """Map-style dataset over (episode, frame). Items are ints or (index, augmentation seed) pairs."""

    def __init__(self, source: EpisodeSource, episodes: Sequence[EpisodeFrames], cfg: DataConfig,
                 tasks: Sequence[str], views: Sequence[str] = ("wrist", "head"), train: bool = True,
                 features: Any = None):
        self.source, self.episodes, self.cfg = source, list(episodes), cfg
        self.features = features  # a features.FeatureCache: its views come as "<view>_feat", not images
        self.task_index = {t: i for i, t in enumerate(tasks)}
        self.views, self.train = tuple(views), train
        self.aug = ImageAug.from_data_config(cfg, train)
        if hasattr(source, "set_target_size"):  # lets a JPEG source decode at a reduced scale
            source.set_target_size(int(np.ceil(cfg.image_size / max(cfg.crop_frac, 1e-3))))
        idx = [(e, int(t)) for e, ep in enumerate(self.episodes) for t in ep.frames(cfg)]
        self.index = np.asarray(idx, dtype=np.int64).reshape(-1, 2)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, item) -> dict[str, torch.Tensor]:
        return self.__getitems__([item])[0]

    def __getitems__(self, items: Sequence) -> list[dict[str, torch.Tensor]]:
        """Batched fetch (the DataLoader calls this with a whole batch): the low-dim features of all
        samples of one episode are computed in one vectorised pass."""
        pairs = [(it if isinstance(it, tuple) else (it, None)) for it in items]
        rows = self.index[[i for i, _ in pairs]]
        out: list[dict[str, torch.Tensor]] = [{} for _ in pairs]
        for e in np.unique(rows[:, 0]):
            sel = np.flatnonzero(rows[:, 0] == e)
            ep = self.episodes[int(e)]
            f = ep.features(rows[sel, 1], self.cfg)
            arrays = {k: (v if k == "action_mask" else v.astype(np.float32)) for k, v in f.items()}
            task = self.task_index[ep.info.task]
            for j, row_i in enumerate(sel):  # (a numpy integer: not the int n below)
                d = out[row_i]
                for k, v in arrays.items():
                    d[k] = torch.from_numpy(np.ascontiguousarray(v[j]))
                d["task_index"] = torch.tensor(task, dtype=torch.int64)
                d["task"] = ep.info.task  # type: ignore[assignment]  # collates to a list (external bases)
                d["episode"] = torch.tensor(int(e), dtype=torch.int64)
                d["frame"] = torch.tensor(int(rows[row_i, 1]), dtype=torch.int64)
        for n, (_, seed) in enumerate(pairs):
            e, t = (int(x) for x in rows[n])
            rng = np.random.default_rng(seed) if (self.train and seed is not None) else None
            info = self.episodes[e].info
            for view in self.views:
                if self.features is not None and self.features.has(view):
                    out[n][f"{view}_feat"] = torch.from_numpy(self.features.get(info.id, view, t))
                    continue
                img = self.source.image(info.id, view, t)
                img = prepare_image(img, self.cfg.image_size, self.cfg.resize, self.aug, rng)
                out[n][f"{view}_image"] = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))
        return out


class SeededSampler(Sampler):
    """Wraps a DistributedSampler: yields (index, augmentation seed) and can skip into an epoch.

    The seed is a hash of (seed, epoch, index), so augmentations depend on neither the worker count nor
    the process, and a resumed run replays exactly what the uninterrupted one would have seen.
    """

    def __init__(self, inner: DistributedSampler, seed: int):
        self.inner, self.seed = inner, seed
        self.epoch, self.skip = 0, 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        self.epoch, self.skip = epoch, skip
        self.inner.set_epoch(epoch)

    def __iter__(self) -> Iterator[tuple[int, int]]:
        for n, i in enumerate(self.inner):
            if n >= self.skip:
                yield int(i), _aug_seed(self.seed, self.epoch, int(i))

    def __len__(self) -> int:
        return len(self.inner) - self.skip


def _worker_init(_: int) -> None:
    import cv2

    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def make_loader(dataset: PolicyDataset, batch_size: int, sampler: Sampler | None, num_workers: int,
                pin_memory: bool = False, drop_last: bool = True) -> DataLoader:
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, shuffle=False,
                      num_workers=num_workers, pin_memory=pin_memory, drop_last=drop_last,
                      worker_init_fn=_worker_init if num_workers else None,
                      # Workers start from a clean forkserver, not a fork of this process: a fork of a
                      # process that has used OpenCV's or OpenMP's thread pools (any trainer that
                      # decoded an image, a daemon with live threads) can deadlock in the child.
                      multiprocessing_context="forkserver" if num_workers else None,
                      persistent_workers=num_workers > 0, prefetch_factor=4 if num_workers else None)
