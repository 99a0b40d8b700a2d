"""Helpers shared by the tests/workstation/policy/test_policy_*.py files: tiny configurations, a real
store written from the synthetic episode source, one-batch collation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import default_collate

from egoguide.workstation.policy import DataConfig, ModelConfig, PolicyConfig, TrainConfig


def tiny_cfg(steps: int = 20, image: int = 16, **train) -> PolicyConfig:
    """A model small enough to train in seconds on one CPU core."""
    t = dict(steps=steps, batch_size=16, lr=2e-3, log_every=1, ema_decay=0.99, warmup_frac=0.03,
             weight_decay=0.0, save_every=steps, val_every=steps)
    t.update(train)
    return PolicyConfig(
        data=DataConfig(image_size=image, augment=False, num_workers=0),
        model=ModelConfig(conv_channels=(8, 16), head_channels=(8, 16), conv_refine=True, keypoints=16, feature_dim=32, hidden=64, blocks=2,
                          state_hidden=32, task_dim=8, time_dim=32, gate_hidden=32, residual_hidden=0,
                          residual_blocks=0),
        train=TrainConfig(**t))


def collate_all(ds, n: int | None = None) -> dict:
    idx = range(len(ds)) if n is None else range(min(n, len(ds)))
    return default_collate(ds.__getitems__(list(idx)))


def write_store(src, root: Path, accept: bool = True):
    """Record every episode of an EpisodeSource into a real Store (JPEGs as a rig would send them)."""
    import cv2

    from egoguide.protocol import EdgeFrame, Image, Pose
    from egoguide.workstation.store import Store, StoreConfig

    store = Store(root, StoreConfig(reserve_mb=0, min_free_mb=1))
    for info in src.episodes():
        a = src.arrays(info.id)
        w = store.open_episode({"id": info.id, "rig": "syn", "task": info.task, "session": "s1",
                                "scene": "table", "partial": False, "guided": False})
        for i in range(info.length):
            imgs = {}
            for view in ("wrist", "head"):
                rgb = src.image(info.id, view, i)
                ok, buf = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
                assert ok
                imgs[view] = Image(buf.tobytes(), rgb.shape[1], rgb.shape[0])
            f = EdgeFrame(index=i, t_ns=int(a.t_ns[i]), wrist_image=imgs["wrist"], head_image=imgs["head"],
                          wrist_pose=Pose(tuple(map(float, a.wrist_pose[i, :3])), tuple(map(float, a.wrist_pose[i, 3:]))),
                          head_pose=Pose(tuple(map(float, a.head_pose[i, :3])), tuple(map(float, a.head_pose[i, 3:]))),
                          gripper_width_m=float(a.gripper_width[i]), recording=True, task=info.task,
                          missing=int(a.missing[i]))
            w.append(f, int(a.t_ns[i]))
        row = store.finalize(w, {"reason": "stopped"})
        store.catalog.set_decision(row.id, accept, [], {})
    return store


def random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.concatenate([rng.normal(scale=0.5, size=(n, 3)), q], axis=-1)


class HoldStill:
    """An external base policy (the ``BasePolicy`` protocol, no nn.Module): keep the wrist where it is and
    the gripper as it is. Stands in for a LeRobot / openpi policy in the tests."""

    chunk = 16
    action_dim = 10

    def __init__(self, chunk: int = 16):
        self.chunk = chunk
        self.calls = 0

    def predict_chunk(self, batch: dict, generator=None) -> torch.Tensor:
        self.calls += 1
        w = batch["gripper"][:, -1]
        b = w.shape[0]
        out = torch.zeros(b, self.chunk, 10, device=w.device)
        out[..., 3] = 1.0  # rotation identity: first column (1,0,0), second (0,1,0)
        out[..., 7] = 1.0
        out[..., 9] = w[:, None]
        return out


def make_hold_still(chunk: int = 16) -> HoldStill:
    return HoldStill(chunk)
