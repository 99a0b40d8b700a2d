"""Synthetic EdgeFrame streams: a textured scene seen by a wrist and a head camera on smooth paths.

For benchmarks and tests of the store, filters and exporter where no rig (real or emulated) is
involved. The JPEGs are real (OpenCV-encoded) and differ per frame; poses move smoothly at hand
speed, so the static filters accept a clean stream, and each fault (a pose jump, a blurred or dark
image, a dropped modality) can be injected where a test wants it.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import numpy as np

from egoguide.protocol import EdgeFrame, Image, Missing, Pose

FRAME_NS = 50_000_000  # 20 Hz


def texture(h: int, w: int, seed: int) -> np.ndarray:
    """A sharp, moderately lit BGR texture (blocks + edges), the kind of scene the blur check passes."""
    g = np.random.default_rng(seed)
    cells = g.integers(40, 215, size=(max(h // 16, 2), max(w // 16, 2), 3), dtype=np.uint8)
    import cv2

    img = cv2.resize(cells, (w, h), interpolation=cv2.INTER_NEAREST)
    noise = g.integers(-12, 13, size=img.shape, dtype=np.int16)
    return np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)


def encode_jpeg(img: np.ndarray, quality: int = 85) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


@dataclass
class SceneConfig:
    width: int = 160
    height: int = 120
    pool: int = 8  # distinct JPEGs per view, cycled (encoding every frame would dominate a benchmark)
    quality: int = 85
    seed: int = 0
    task: str = "pick cube"
    partial: bool = False
    blur_frames: set[int] = field(default_factory=set)  # frame numbers given a blurred wrist image
    dark_frames: set[int] = field(default_factory=set)  # frame numbers given a black wrist image
    jump_frames: set[int] = field(default_factory=set)  # frame numbers where the wrist pose teleports
    drop: dict[int, int] = field(default_factory=dict)  # frame number -> Missing bits to drop
    corrupt_jpeg_frames: set[int] = field(default_factory=set)  # wrist JPEG cut in half (undecodable)


class Scene:
    """Makes frames; ``frames(n, start_index, t0_ns, recording)`` yields EdgeFrames at 20 Hz."""

    def __init__(self, cfg: SceneConfig | None = None) -> None:
        import cv2

        self.cfg = c = cfg or SceneConfig()
        self._wrist = [encode_jpeg(texture(c.height, c.width, c.seed * 1000 + i), c.quality) for i in range(c.pool)]
        self._head = [encode_jpeg(texture(c.height, c.width, c.seed * 1000 + 500 + i), c.quality)
                      for i in range(c.pool)]
        base = texture(c.height, c.width, c.seed * 1000 + 999)
        self._blurred = encode_jpeg(cv2.GaussianBlur(base, (0, 0), 6.0), c.quality)
        self._dark = encode_jpeg(np.zeros((c.height, c.width, 3), np.uint8), c.quality)

    def wrist_pose(self, k: int) -> Pose:
        t = k * FRAME_NS / 1e9
        p = (0.4 + 0.1 * math.sin(0.8 * t), 0.1 * math.cos(0.6 * t), 0.2 + 0.05 * math.sin(1.1 * t))
        yaw = 0.3 * math.sin(0.5 * t)
        if k in self.cfg.jump_frames:
            p = (p[0] + 0.8, p[1], p[2])  # 0.8 m in one frame = 16 m/s: a tracking glitch
        return Pose(p, (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)))

    def head_pose(self, k: int) -> Pose:
        t = k * FRAME_NS / 1e9
        pitch = 0.2 + 0.05 * math.sin(0.3 * t)
        return Pose((0.0, 0.02 * math.sin(0.4 * t), 1.5), (math.sin(pitch / 2), 0.0, 0.0, math.cos(pitch / 2)))

    def frame(self, k: int, index: int, t_ns: int, recording: bool = True) -> EdgeFrame:
        c = self.cfg
        w = self._wrist[k % c.pool]
        if k in c.blur_frames:
            w = self._blurred
        if k in c.dark_frames:
            w = self._dark
        if k in c.corrupt_jpeg_frames:
            w = w[: len(w) // 2]  # the header (and its size) survives, the scan data does not
        drop = c.drop.get(k, 0)
        f = EdgeFrame(
            index=index, t_ns=t_ns,
            wrist_image=None if drop & Missing.WRIST_IMAGE else Image(w, c.width, c.height),
            head_image=None if drop & Missing.HEAD_IMAGE else Image(self._head[k % c.pool], c.width, c.height),
            head_image_t_ns=t_ns - 7_000_000,
            wrist_pose=None if drop & Missing.WRIST_POSE else self.wrist_pose(k),
            head_pose=None if drop & Missing.HEAD_POSE else self.head_pose(k),
            pose_t_ns=t_ns + 2_000_000, pairing_error_ns=2_000_000,
            gripper_width_m=None if drop & Missing.GRIPPER else 0.04 + 0.03 * math.sin(k / 10),
            encoder_raw=1000 + k, recording=recording, partial=c.partial, task=c.task,
            missing=int(drop),
        )
        return f

    def frames(self, n: int, start_index: int = 0, t0_ns: int = 1_000_000_000_000,
               recording: bool = True) -> Iterator[EdgeFrame]:
        for k in range(n):
            yield self.frame(k, start_index + k, t0_ns + k * FRAME_NS, recording)


def with_recording(f: EdgeFrame, recording: bool) -> EdgeFrame:
    return replace(f, recording=recording)
