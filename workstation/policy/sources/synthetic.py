"""Procedural episodes for tests and benchmarks: reach a red target, seen by the wrist or the head camera.

Each episode draws a target on the table and a wrist start above it; a scripted hand moves the wrist
toward the target at constant speed while yawing, then closes the gripper. Two pinhole cameras render
the scene: the wrist camera (looking down the gripper) and the head camera (a person's view of the table,
which also shows the gripper as a blue dot). Which camera sees the target is set per episode:

- ``gate``: even episodes show the target only to the wrist camera (the wrist view suffices; the head
  view holds no target), odd episodes only to the head camera (the wrist view is occluded). The data set
  the gate test needs: a good gate opens on odd episodes and stays closed on even ones.
- ``wrist`` / ``ego`` / ``both``: every episode like the even / odd ones, or both cameras see it.

Options: ``start=fixed`` starts every episode from one wrist pose (only the target varies, so a view
without the target leaves the chunk unknown), ``rotate=0`` turns off the wrist's yaw, ``dwell=N`` makes
the first N frames a lead-in that is the same in every episode (lifting slowly), so during it neither
the pose nor its history tells where the hand will go next — only a camera that sees the target does.
Rendering is deterministic per (seed, episode, frame). With ``jpeg=1`` every frame goes through JPEG
encode/decode (cv2), as frames from the store do.
"""

from __future__ import annotations

import math
from functools import lru_cache
from urllib.parse import parse_qsl

import cv2
import numpy as np

from egoguide.common.geometry import matrix_to_quat
from egoguide.workstation.policy.sources import EpisodeArrays, EpisodeInfo

MODES = ("gate", "wrist", "ego", "both")
FPS = 20.0
HEAD_POS = np.array([0.0, -0.5, 0.55])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


_RX_PI = np.diag([1.0, -1.0, -1.0])  # camera z (optical axis) points down at the table


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(N,3) eyes looking at one point -> (N,3,3) rotations, OpenCV camera axes (z forward, x right,
    y down)."""
    z = target - eye
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)


@lru_cache(maxsize=8)
def _background(size: int, kind: str) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / max(size - 1, 1)
    if kind == "wrist":
        img = np.stack([90 + 40 * xx, 100 + 30 * yy, 80 + 20 * (xx + yy)], -1)
    else:
        img = np.stack([120 + 30 * yy, 110 + 20 * xx, 95 + 25 * yy], -1)
    img = img.astype(np.uint8)
    step = max(size // 6, 2)
    img[::step, :, :] = (img[::step, :, :] * 0.85).astype(np.uint8)  # table grid lines
    img[:, ::step, :] = (img[:, ::step, :] * 0.85).astype(np.uint8)
    return img


class SyntheticSource:
    def __init__(self, mode: str = "gate", episodes: int = 16, length: int = 40, size: int = 32,
                 seed: int = 0, jpeg: bool = False, task: str = "reach the red target", drop: float = 0.0,
                 start: str = "random", rotate: bool = True, dwell: int = 0):
        if mode not in MODES:
            raise ValueError(f"unknown synthetic data set {mode!r} (one of {', '.join(MODES)})")
        if episodes < 1 or length < 2 or size < 8:
            raise ValueError("synthetic data needs episodes >= 1, length >= 2, size >= 8")
        self.mode, self.n, self.length, self.size = mode, int(episodes), int(length), int(size)
        self.seed, self.jpeg, self.task, self.drop = int(seed), bool(jpeg), task, float(drop)
        if start not in ("random", "fixed"):
            raise ValueError("start must be random or fixed")
        self.start, self.rotate, self.dwell = start, bool(rotate), int(dwell)
        self._cache: dict[int, dict] = {}

    @classmethod
    def from_spec(cls, spec: str) -> SyntheticSource:
        body = spec.split(":", 1)[1]
        name, _, query = body.partition("?")
        kw: dict = {}
        for k, v in parse_qsl(query, strict_parsing=bool(query)):
            if k in ("episodes", "length", "size", "seed", "dwell"):
                kw[k] = int(v)
            elif k in ("jpeg", "rotate"):
                kw[k] = v not in ("0", "false", "no")
            elif k == "start":
                kw[k] = v
            elif k == "drop":
                kw[k] = float(v)
            elif k == "task":
                kw[k] = v
            else:
                raise ValueError(f"unknown synthetic option {k!r} in {spec!r}")
        return cls(mode=name or "gate", **kw)

    # --- EpisodeSource -----------------------------------------------------------------------------
    def episodes(self) -> list[EpisodeInfo]:
        return [EpisodeInfo(id=f"syn{e:05d}", task=self.task, length=self.length, fps=FPS,
                            meta={"sees": self._sees(e)}) for e in range(self.n)]

    def arrays(self, episode_id: str) -> EpisodeArrays:
        ep = self._episode(self._index(episode_id))
        return EpisodeArrays(t_ns=ep["t_ns"].copy(), wrist_pose=ep["wrist7"].copy(), head_pose=ep["head7"].copy(),
                             gripper_width=ep["width"].copy(), missing=ep["missing"].copy())

    def image(self, episode_id: str, view: str, index: int) -> np.ndarray:
        e = self._index(episode_id)
        ep = self._episode(e)
        if view == "wrist":
            img = self._render_wrist(ep, index, "wrist" in self._sees(e))
        elif view == "head":
            img = self._render_head(ep, index, "head" in self._sees(e))
        else:
            raise ValueError(f"unknown view {view!r}")
        if self.jpeg:
            ok, buf = cv2.imencode(".jpg", img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
            dec = cv2.imdecode(buf, cv2.IMREAD_COLOR)
            assert dec is not None  # the JPEG just encoded
            img = dec[:, :, ::-1]
        return np.ascontiguousarray(img)

    # --- internals ---------------------------------------------------------------------------------
    def _sees(self, e: int) -> tuple[str, ...]:
        if self.mode == "gate":
            return ("wrist",) if e % 2 == 0 else ("head",)
        return {"wrist": ("wrist",), "ego": ("head",), "both": ("wrist", "head")}[self.mode]

    def _index(self, episode_id: str) -> int:
        try:
            e = int(episode_id.removeprefix("syn"))
        except ValueError:
            raise KeyError(f"no synthetic episode {episode_id!r}") from None
        if not 0 <= e < self.n:
            raise KeyError(f"no synthetic episode {episode_id!r}")
        return e

    def _episode(self, e: int) -> dict:
        if e in self._cache:
            return self._cache[e]
        g = np.random.default_rng([self.seed, e])
        target = np.array([g.uniform(-0.15, 0.15), g.uniform(-0.12, 0.12), 0.0])
        goal = target + np.array([0.0, 0.0, 0.03])
        p = np.array([g.uniform(-0.2, 0.2), g.uniform(-0.18, 0.18), g.uniform(0.18, 0.26)])
        yaw = g.uniform(-0.3, 0.3)
        if self.start == "fixed":  # every episode starts from the same wrist pose: only the target varies
            p, yaw = np.array([0.0, -0.15, 0.22]), 0.0
        head_off = g.uniform(-0.02, 0.02, size=3)
        phase = g.uniform(0, 2 * math.pi)
        n, dt, speed, yaw_rate = self.length, 1.0 / FPS, 0.4, (0.4 if self.rotate else 0.0)
        wrist_p, wrist_r, head_p, width = [], [], [], []
        w, arrived = 0.08, False
        for i in range(n):
            wrist_p.append(p.copy())
            wrist_r.append(_rz(yaw) @ _RX_PI)
            width.append(w)
            hp = HEAD_POS + head_off + 0.005 * np.array([math.sin(0.9 * i * dt * 6 + phase),
                                                         math.cos(0.7 * i * dt * 6 + phase), 0.0])
            head_p.append(hp)
            d = goal - p
            dist = float(np.linalg.norm(d))
            if i < self.dwell - 1:  # a common lead-in (lifting slowly), the same in every episode
                p = p + np.array([0.0, 0.0, 0.1 * dt])
                continue
            if dist > 1e-9 and not arrived:
                p = p + d / dist * min(speed * dt, dist)
                yaw += yaw_rate * dt
            arrived = arrived or dist <= speed * dt
            if arrived:
                w = max(0.02, w - 0.015)
        wp, wr = np.array(wrist_p), np.array(wrist_r)
        hpa = np.array(head_p)
        hra = _look_at(hpa, np.zeros(3))
        missing = np.zeros(n, dtype=np.int64)
        if self.drop > 0:
            missing[g.random(n) < self.drop] = 4  # Missing.WRIST_POSE
        ep = {
            "target": target, "wrist_p": wp, "wrist_r": wr, "head_p": hpa, "head_r": hra,
            "wrist7": np.concatenate([wp, matrix_to_quat(wr)], -1),
            "head7": np.concatenate([hpa, matrix_to_quat(hra)], -1),
            "width": np.array(width), "missing": missing,
            "t_ns": (np.arange(n, dtype=np.int64) * int(1e9 / FPS)) + 1_000_000_000,
        }
        self._cache[e] = ep
        return ep

    def _project(self, p_cam: np.ndarray, f: float) -> tuple[float, float, float] | None:
        if p_cam[2] <= 1e-3:
            return None
        c = self.size / 2.0
        return c + f * p_cam[0] / p_cam[2], c + f * p_cam[1] / p_cam[2], p_cam[2]

    def _render_wrist(self, ep: dict, i: int, visible: bool) -> np.ndarray:
        img = _background(self.size, "wrist").copy()
        if visible:
            f = 0.25 * self.size
            q = ep["wrist_r"][i].T @ (ep["target"] - ep["wrist_p"][i])
            uv = self._project(q, f)
            if uv is not None:
                r = int(np.clip(0.08 / uv[2] * f, 2, self.size / 4))
                cv2.circle(img, (int(round(uv[0])), int(round(uv[1]))), r, (220, 30, 30), -1, cv2.LINE_AA)
        return img

    def _render_head(self, ep: dict, i: int, visible: bool) -> np.ndarray:
        img = _background(self.size, "head").copy()
        f = 1.2 * self.size
        r_h, p_h = ep["head_r"][i], ep["head_p"][i]
        pts = [(ep["wrist_p"][i], (40, 60, 220))]
        if visible:
            pts.insert(0, (ep["target"], (220, 30, 30)))
        for pw, col in pts:
            uv = self._project(r_h.T @ (pw - p_h), f)
            if uv is not None:
                r = int(np.clip(0.025 / uv[2] * f, 2, self.size / 6))
                cv2.circle(img, (int(round(uv[0])), int(round(uv[1]))), r, col, -1, cv2.LINE_AA)
        return img
