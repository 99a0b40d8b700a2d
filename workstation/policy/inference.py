"""Inference: a checkpoint in, absolute target poses + gripper widths + α out, for one observation.

    from egoguide.workstation.policy import load_policy
    policy = load_policy("runs/gerp")                 # a run folder or a checkpoint folder
    chunk = policy.predict(Observation(
        wrist_image=rgb_uint8,                        # H×W×3 RGB (or JPEG bytes)
        wrist_pose=[T_prev, T_now],                   # T^W history, oldest first: Pose, 4×4 or (7,)
        gripper_width=[w_prev, w_now],                # metres
        head_image=ego_rgb, head_pose=T_head,         # the (fixed) egocentric camera and its pose T^H
        task="pick_cube"))
    chunk.poses      # (K,4,4) absolute wrist targets in the frame of the wrist poses
    chunk.widths     # (K,) gripper widths (m)
    chunk.alpha      # GERP's gate: a float (scalar gate) or (K,) (per-step gate); None otherwise
    chunk.dt_s       # (K,) when each target is due, seconds after the observation

Batch-1 latency is what matters at 10 Hz: everything runs under ``torch.inference_mode``, the noise
lives in a preallocated buffer refilled from the policy's own generator (so a seed reproduces a chunk),
and GERP's base and egocentric experts are stacked into one module so both flows integrate together.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from egoguide.protocol.types import Pose
from egoguide.workstation.policy import actions as act
from egoguide.workstation.policy.checkpoint import load_model
from egoguide.workstation.policy.config import ACTION_DIM, PolicyConfig
from egoguide.workstation.policy.images import ImageAug, decode_jpeg, prepare_image
from egoguide.workstation.policy.models.policy import GERP, FlowPolicy, euler_sample


@dataclass
class Observation:
    wrist_image: np.ndarray | bytes
    wrist_pose: Any  # one pose or a history (oldest first): Pose, (4,4), (7,) xyz+qxyzw
    gripper_width: float | Sequence[float]
    head_image: np.ndarray | bytes | None = None
    head_pose: Any = None  # T^H: one pose (a fixed camera) or a history like wrist_pose
    task: str | None = None
    t_ns: int | None = None  # observation time; fills ActionChunk.t_ns


@dataclass
class ActionChunk:
    poses: np.ndarray  # (K,4,4) absolute
    widths: np.ndarray  # (K,)
    relative: np.ndarray  # (K,10) wrist-relative, as the policy predicted it
    dt_s: np.ndarray  # (K,) seconds after the observation
    alpha: float | np.ndarray | None = None
    t_ns: np.ndarray | None = None  # (K,) due times, when the observation had t_ns
    base_relative: np.ndarray | None = None  # GERP: A^b (K,10)
    residual_relative: np.ndarray | None = None  # GERP: A^r (K,10)

    def pose(self, k: int) -> Pose:
        return Pose.from_matrix(self.poses[k])

    def as_poses(self) -> list[Pose]:
        return [self.pose(k) for k in range(len(self.poses))]


def _as_matrix(p: Any) -> np.ndarray:
    if isinstance(p, Pose):
        return p.as_matrix()
    a = np.asarray(p, dtype=np.float64)
    if a.shape == (4, 4):
        return a
    if a.shape == (7,):
        return act.pose7_to_matrix(a)
    raise ValueError(f"a pose is a Pose, a 4x4 matrix or 7 numbers xyz+qxyzw; got shape {a.shape}")


def _history(p: Any, frames: int, name: str) -> np.ndarray:
    """One pose or a list of them -> (frames,4,4), oldest first; a short history repeats its oldest
    entry (as the data pipeline does at an episode's first frame)."""
    if isinstance(p, Pose) or (np.ndim(p) in (1, 2) and np.shape(p) in ((7,), (4, 4))):
        items = [p]
    else:
        items = list(p)
    if not items:
        raise ValueError(f"{name}: no pose given")
    mats = [_as_matrix(x) for x in items][-frames:]
    while len(mats) < frames:
        mats.insert(0, mats[0])
    return np.stack(mats)


def _widths(w: Any, frames: int) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(w, dtype=np.float64))[-frames:]
    if arr.size == 0 or not np.isfinite(arr).all():
        raise ValueError("gripper_width: need finite widths")
    return np.concatenate([np.full(frames - len(arr), arr[0]), arr])


class Policy:
    """A loaded policy of any kind (base / direct / gerp) behind one ``predict``."""

    def __init__(self, model: torch.nn.Module, meta: dict, device: str | torch.device = "cpu", seed: int = 0):
        self.model = model.eval()
        self.meta = meta
        self.cfg = PolicyConfig.from_dict(meta["config"])
        self.kind = self.cfg.kind
        self.device = torch.device(device)
        d = self.cfg.data
        self.chunk, self.frames, self.image_size = d.chunk, d.state_frames, d.image_size
        self.fps = float(meta.get("fps", 20.0))
        self.tasks: list[str] = list(meta["tasks"])
        self.needs_head = self.kind in ("direct", "gerp")
        self.dt_s = (d.action_offset + np.arange(d.chunk)) / self.fps
        self._aug = ImageAug(crop_frac=d.crop_frac)
        self._gen = torch.Generator(device=self.device)
        self._gen.manual_seed(seed)
        members = 2 if self.kind == "gerp" else 1
        self._noise = torch.empty(members, 1, d.chunk, ACTION_DIM, device=self.device)
        self._stacked = model.stacked_expert() if isinstance(model, GERP) else None
        self._task_cache: dict[str, torch.Tensor] = {}

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device = "cpu", seed: int = 0, use_ema: bool = True
             ) -> Policy:
        model, meta, _ = load_model(path, device, use_ema)
        return cls(model, meta, device, seed)

    def reset(self, seed: int) -> None:
        self._gen.manual_seed(seed)

    # --- observation -> batch ----------------------------------------------------------------------
    def _image(self, img: np.ndarray | bytes | None, name: str) -> torch.Tensor:
        if img is None:
            raise ValueError(f"this {self.kind} policy needs {name}")
        if isinstance(img, (bytes, bytearray, memoryview)):
            img = decode_jpeg(bytes(img))
        out = prepare_image(np.asarray(img), self.image_size, self.cfg.data.resize, self._aug, None)
        return torch.from_numpy(np.ascontiguousarray(out.transpose(2, 0, 1)))[None].to(self.device)

    def _task_index(self, task: str | None) -> torch.Tensor:
        if task is None:
            if len(self.tasks) != 1:
                raise ValueError(f"this policy knows several tasks {self.tasks}: say which (Observation.task)")
            task = self.tasks[0]
        t = self._task_cache.get(task)
        if t is None:
            if task not in self.tasks:
                raise ValueError(f"unknown task {task!r}; this policy was trained on {self.tasks}")
            t = torch.tensor([self.tasks.index(task)], device=self.device)
            self._task_cache[task] = t
        return t

    def batch(self, obs: Observation) -> tuple[dict[str, Any], np.ndarray]:
        f = self.frames
        tw = _history(obs.wrist_pose, f, "wrist_pose")
        w = _widths(obs.gripper_width, f)
        d = self.cfg.data
        b: dict[str, Any] = {
            "wrist_image": self._image(obs.wrist_image, "a wrist image"),
            "state_wrist": torch.as_tensor(act.wrist_state(tw, w, d.world_pose_in_state), dtype=torch.float32,
                                           device=self.device)[None],
            "wrist_pose": torch.as_tensor(tw, dtype=torch.float32, device=self.device)[None],
            "gripper": torch.as_tensor(w, dtype=torch.float32, device=self.device)[None],
            "task_index": self._task_index(obs.task),
            "task": [obs.task or self.tasks[0]],
        }
        if self.needs_head:
            if obs.head_pose is None:
                raise ValueError(f"this {self.kind} policy needs head_pose (T^H of the egocentric camera)")
            th = _history(obs.head_pose, f, "head_pose")
            b["head_image"] = self._image(obs.head_image, "a head (egocentric) image")
            b["state_head"] = torch.as_tensor(act.head_state(th, tw, w), dtype=torch.float32, device=self.device)[None]
            b["head_pose"] = torch.as_tensor(th, dtype=torch.float32, device=self.device)[None]
        return b, tw[-1]

    # --- prediction --------------------------------------------------------------------------------
    @torch.inference_mode()
    def predict(self, obs: Observation, seed: int | None = None) -> ActionChunk:
        if seed is not None:
            self._gen.manual_seed(seed)
        batch, t_cur = self.batch(obs)
        self._noise.normal_(generator=self._gen)
        m = self.model
        alpha = base_rel = res_rel = None
        if isinstance(m, GERP):
            out = m.sample(batch, self._noise[0], self._noise[1], stacked=self._stacked)
            rel_n = out["fused"]
            a = out["alpha"][0, :, 0].float().cpu().numpy()
            alpha = float(a[0]) if a.size == 1 else a.astype(np.float64)
            base_rel = m.action_norm.inverse(out["base"])[0].double().cpu().numpy()
            res_rel = m.action_norm.inverse(out["residual"])[0].double().cpu().numpy()
        else:
            assert isinstance(m, FlowPolicy)
            rel_n = euler_sample([m], [m.obs(batch)], self._noise, m.mcfg.flow_steps)[0]
        rel = m.action_norm.inverse(rel_n)[0].double().cpu().numpy()
        poses, widths = act.to_absolute(t_cur, rel)
        t_ns = None
        if obs.t_ns is not None:
            t_ns = np.asarray(obs.t_ns, dtype=np.int64) + np.round(self.dt_s * 1e9).astype(np.int64)
        return ActionChunk(poses=poses, widths=widths, relative=rel, dt_s=self.dt_s.copy(), alpha=alpha,
                           t_ns=t_ns, base_relative=base_rel, residual_relative=res_rel)
