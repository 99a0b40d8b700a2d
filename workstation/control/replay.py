"""Replaying a recorded episode's action labels through the runner, bridge and safety layer.

    egoguide deploy replay --store ~/egoguide/store --episode ID --robot ur --config runner.toml

The first bring-up step on a real arm (LeRobot's ``lerobot-replay`` exists for the same reason): no
learning, only the deployment path. Each tick the "policy" is the episode's own training label at the
frame the elapsed time has reached: the wrist-relative action chunk exactly as ``dataset.py`` builds it
for training (same offset, chunk length, padding past the end, missing-pose fill), passed through the
training normalisation and back in float32 as the model's targets are (``normalize.Normalizer`` with
statistics over the store's training split), then anchored on the *measured* wrist pose as a learned
policy's chunk is (``actions.to_absolute``). A replay that fails where the demonstration succeeded
points at the execution path (the bridge's timing, the limits, calibration, latency, the action
convention), not at learning; one that succeeds sets the ceiling a policy that reproduced its labels
would reach.

The chunk for tick time ``t`` is the label of frame ``round((t - t_first) · fps)``, where ``t_first``
is the first observation after ``reset``: the recording's first frame is where the demonstrator starts
moving, so the replay starts moving with the first tick. After the last sample frame the last chunk is
repeated (its steps past the episode end hold the final pose, as the training padding does).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from egoguide.workstation.policy import actions as act
from egoguide.workstation.policy.config import DataConfig


@dataclass
class EpisodeLabels:
    """One episode's action chunks as training sees them."""

    episode_id: str
    task: str
    fps: float
    frames: np.ndarray  # (T,) sample frame indices, increasing
    actions: np.ndarray  # (T,K,10) wrist-relative, after the normalise/denormalise round trip
    mask: np.ndarray  # (T,K) training's action_mask (False: padding past the end or a missing pose)
    start_pose: np.ndarray  # (4,4) the recorded wrist pose at the first sample frame

    def at(self, frame: int) -> np.ndarray:
        """The chunk of the last sample frame at or before ``frame`` (the first one before it)."""
        i = int(np.searchsorted(self.frames, frame, side="right")) - 1
        return self.actions[min(max(i, 0), len(self.frames) - 1)]


def episode_labels(source: Any, episode_ids: Sequence[str] | None = None, data: DataConfig | None = None,
                   kind: str = "base", stats_source: Any = None) -> dict[str, EpisodeLabels]:
    """Labels of ``episode_ids`` (default: every episode of ``source``), normalised with statistics over
    the training split of ``stats_source`` (default ``source``), as ``egoguide train`` would compute them
    for a policy of ``kind`` trained on it."""
    import torch

    from egoguide.workstation.policy.dataset import (
        EpisodeFrames,
        compute_stats,
        load_frames,
        needed_for,
        split_episodes,
    )
    from egoguide.workstation.policy.normalize import Normalizer

    cfg = data or DataConfig()
    need = needed_for(kind)
    ref = stats_source if stats_source is not None else source
    ref_infos = {i.id: i for i in ref.episodes()}
    train_ids, _ = split_episodes(list(ref_infos), cfg.val_fraction, cfg.split_seed)
    stats = compute_stats(load_frames(ref, [ref_infos[i] for i in train_ids], need), cfg)
    norm = Normalizer(stats["actions"], cfg.norm_mode, cfg.min_std)
    infos = {i.id: i for i in source.episodes()}
    wanted = list(infos) if episode_ids is None else list(episode_ids)
    out: dict[str, EpisodeLabels] = {}
    for eid in wanted:
        if eid not in infos:
            raise ValueError(f"no episode {eid!r} in the replay source")
        ep = EpisodeFrames.load(source, infos[eid], need)
        ts = ep.frames(cfg)
        if len(ts) == 0:
            raise ValueError(f"episode {eid} has no usable frame (every frame misses a modality)")
        f = ep.features(ts, cfg)
        with torch.no_grad():  # what the model is trained towards: float32 normalised targets
            a = torch.as_tensor(f["actions"], dtype=torch.float32)
            back = norm.inverse(norm(a)).double().numpy()
        out[eid] = EpisodeLabels(eid, infos[eid].task, float(infos[eid].fps), ts.astype(np.int64), back,
                                 f["action_mask"], ep.t_wrist[ts[0]].copy())
    return out


class ReplayPolicy:
    """A policy (``predict`` / ``reset``, the runner's interface) that replays recorded labels.

    ``select(seed)`` picks the episode at every ``reset`` (evaluation: the trial layout's own
    demonstration); without it, ``episode`` (or the only one) is replayed every time."""

    kind = "replay"
    needs_head = False

    def __init__(self, labels: dict[str, EpisodeLabels], data: DataConfig | None = None,
                 episode: str | None = None, select: Callable[[int], str] | None = None,
                 image_size: int = 32) -> None:
        if not labels:
            raise ValueError("nothing to replay")
        fps = {round(lb.fps, 3) for lb in labels.values()}
        if len(fps) != 1:
            raise ValueError(f"episodes recorded at different rates {sorted(fps)}")
        self.labels = labels
        self.cfg = data or DataConfig()
        self.fps = float(fps.pop())
        self.frames = self.cfg.state_frames
        self.chunk = self.cfg.chunk
        self.image_size = int(image_size)  # the runner's cameras; the replay never looks at them
        self.dt_s = (self.cfg.action_offset + np.arange(self.chunk)) / self.fps
        self.tasks = sorted({lb.task for lb in labels.values()})
        self.select = select
        if episode is None and select is None and len(labels) > 1:
            raise ValueError(f"several episodes ({len(labels)}): say which to replay")
        self.episode = episode or next(iter(labels))
        if self.episode not in labels:
            raise ValueError(f"no episode {self.episode!r} to replay")
        self._t0: int | None = None
        self.meta: dict[str, Any] = {"kind": "replay", "fps": self.fps}

    @property
    def current(self) -> EpisodeLabels:
        return self.labels[self.episode]

    def reset(self, seed: int) -> None:
        if self.select is not None:
            self.episode = self.select(int(seed))
        self._t0 = None

    def predict(self, obs: Any, seed: int | None = None) -> Any:
        from egoguide.workstation.policy.inference import ActionChunk, _history

        if obs.t_ns is None:
            raise ValueError("a replay needs the observation time (Observation.t_ns)")
        if self._t0 is None:
            self._t0 = int(obs.t_ns)
        lb = self.current
        frame = int(round((int(obs.t_ns) - self._t0) * lb.fps / 1e9))
        rel = lb.at(frame)
        t_cur = _history(obs.wrist_pose, 1, "wrist_pose")[-1]
        poses, widths = act.to_absolute(t_cur, rel)
        t_ns = int(obs.t_ns) + np.round(self.dt_s * 1e9).astype(np.int64)
        return ActionChunk(poses=poses, widths=widths, relative=rel.copy(), dt_s=self.dt_s.copy(), alpha=None,
                           t_ns=t_ns)


def open_store_replay(store: str, episode: str | None = None, data: DataConfig | None = None,
                      image_size: int = 32) -> ReplayPolicy:
    """One episode of a store (any status: a replay replays what was recorded), normalised with the
    store's accepted episodes' training split (all episodes where none is accepted yet)."""
    from egoguide.workstation.policy.sources.store import StoreSource

    src = StoreSource(store, status="all")
    try:
        ref: Any = StoreSource(store, status="accepted")
        ref.episodes()
    except ValueError:
        ref = src
    ids = [episode] if episode else None
    if ids is None and len(src.episodes()) > 1:
        raise ValueError(f"{store} holds {len(src.episodes())} episodes: say which to replay (--episode)")
    labels = episode_labels(src, ids, data, stats_source=ref)
    return ReplayPolicy(labels, data, episode=episode, image_size=image_size)


def open_episode_spec(spec: str, **_: Any) -> tuple[ReplayPolicy, str]:
    """``episode:STORE?id=ID`` (``POLICY_LOADERS``; ``egoguide deploy replay``): one recorded episode."""
    from urllib.parse import parse_qs

    store, _sep, query = spec.split(":", 1)[1].partition("?")
    ids = parse_qs(query).get("id", [])
    policy = open_store_replay(store, ids[0] if ids else None)
    return policy, policy.current.task


__all__ = ["EpisodeLabels", "episode_labels", "ReplayPolicy", "open_store_replay", "open_episode_spec"]
