"""Rendered tabletop states for the guidance tests: a layout (wall, table, objects) and a gripper that
reaches from a start point to the first object, seen by a head camera (whole scene) and a wrist camera
(close-up around the gripper), with smooth wrist/head poses. Real JPEGs, 20 Hz EdgeFrames that the
workstation's static filters accept."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from egoguide.protocol import EdgeFrame, Image, Pose

W, H = 160, 120
FRAME_NS = 50_000_000


@dataclass(frozen=True)
class Layout:
    wall: tuple[int, int, int]
    table: tuple[int, int, int]
    objects: tuple[tuple[float, float, float, tuple[int, int, int]], ...]  # x, y (0..1), radius, RGB


def habitual_layout(rng: np.random.Generator) -> Layout:
    """What an unguided demonstrator sets up: the same colours, objects near the middle."""
    j = rng.uniform(-0.08, 0.08, size=4)
    return Layout(wall=(205, 195, 170), table=(140, 100, 60),
                  objects=((0.45 + j[0], 0.5 + j[1], 0.07, (200, 40, 40)),
                           (0.62 + j[2], 0.55 + j[3], 0.09, (40, 160, 60))))


def novel_layout(rng: np.random.Generator) -> Layout:
    j = rng.uniform(-0.03, 0.03, size=2)
    return Layout(wall=(60, 90, 170), table=(90, 90, 95),
                  objects=((0.12 + j[0], 0.85 + j[1], 0.12, (230, 220, 30)), (0.85, 0.15, 0.06, (150, 40, 170))))


def _render(layout: Layout, grip: tuple[float, float], seed: int) -> np.ndarray:
    S = 2
    img = np.empty((H * S, W * S, 3), np.uint8)
    horizon = int(H * S * 0.4)
    img[:horizon] = layout.wall
    img[horizon:] = layout.table
    for k in range(6):  # table texture: fixed grain lines
        y = horizon + 12 + k * 22
        cv2.line(img, (0, y), (W * S, y + 8), tuple(max(0, c - 25) for c in layout.table), 2)
    for x, y, r, col in layout.objects:
        c = (int(x * W * S), int(horizon + y * (H * S - horizon)))
        cv2.circle(img, c, int(r * W * S), col, -1)
        cv2.circle(img, c, int(r * W * S), (20, 20, 20), 2)
    gx, gy = int(grip[0] * W * S), int(horizon + grip[1] * (H * S - horizon))
    cv2.rectangle(img, (gx - 14, gy - 40), (gx + 14, gy), (50, 50, 55), -1)
    cv2.rectangle(img, (gx - 22, gy - 6), (gx - 14, gy + 12), (70, 70, 75), -1)
    cv2.rectangle(img, (gx + 14, gy - 6), (gx + 22, gy + 12), (70, 70, 75), -1)
    noise = np.random.default_rng(seed).integers(-3, 4, img.shape, dtype=np.int16)
    return np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)


def views(layout: Layout, grip: tuple[float, float], seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(wrist RGB, head RGB) for the gripper at ``grip`` (table coordinates 0..1)."""
    big = _render(layout, grip, seed)
    head = cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA)
    horizon = int(H * 2 * 0.4)
    cx = int(np.clip(grip[0] * W * 2, W // 2, W * 2 - W // 2))
    cy = int(np.clip(horizon + grip[1] * (H * 2 - horizon), H // 2, H * 2 - H // 2))
    wrist = big[cy - H // 2:cy + H // 2, cx - W // 2:cx + W // 2].copy()
    return wrist, head


def jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def wrist_pose(grip: tuple[float, float], u: float, yaw: float) -> Pose:
    p = (0.3 + 0.4 * grip[0], -0.2 + 0.4 * grip[1], 0.25 - 0.12 * u)
    return Pose(p, (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)))


def episode_frames(layout: Layout, start: tuple[float, float], *, n: int = 30, index0: int = 0,
                   t0_ns: int = 10**12, task: str = "pick", recording: bool = True, yaw: float = 0.0,
                   seed: int = 0) -> list[EdgeFrame]:
    tx, ty = layout.objects[0][0], layout.objects[0][1]
    out = []
    for i in range(n):
        u = i / max(n - 1, 1)
        s = u * u * (3 - 2 * u)  # smooth reach
        grip = (start[0] + s * (tx - start[0]), start[1] + s * (ty - start[1]))
        w, h = views(layout, grip, seed * 1000 + i)
        t = t0_ns + i * FRAME_NS
        out.append(EdgeFrame(
            index=index0 + i, t_ns=t, wrist_image=Image(jpeg(w), W, H), head_image=Image(jpeg(h), W, H),
            head_image_t_ns=t - 5_000_000, wrist_pose=wrist_pose(grip, u, yaw + 0.2 * u),
            head_pose=Pose((0.0, 0.0, 1.5), (0.1, 0.0, 0.0, math.sqrt(1 - 0.01))), pose_t_ns=t + 1_000_000,
            pairing_error_ns=1_000_000, gripper_width_m=0.08 - 0.05 * s, recording=recording, task=task))
    return out
