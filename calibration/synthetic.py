"""Synthetic calibration data with a known ground truth: board images rendered through a camera model,
board poses around a camera, smooth camera motion for latency tests.

The renderer is exact for any ``CameraModel``: every (super-sampled) pixel's ray comes from the model's
own ``unproject``, is intersected with the board plane and looks the board picture up bilinearly; the
super-samples are then averaged (box filter), so edges are anti-aliased the way a real sensor
integrates light. What a calibration recovers from these images is therefore the model that made
them, to the accuracy of corner detection.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from egoguide.calibration.boards import BoardSpec, BoardView
from egoguide.common.camera_model import CameraModel, look_at


@dataclass
class BoardRenderer:
    camera: CameraModel
    board: BoardSpec
    supersample: int = 3
    px_per_square: int = 96
    background: int = 110  # grey level around the board
    blur_px: float = 0.5  # optical blur (Gaussian sigma, output pixels)
    noise: float = 1.5  # sensor noise (grey-level sigma)

    def __post_init__(self) -> None:
        s = self.supersample
        self._hi = self.camera.resized(self.camera.width * s, self.camera.height * s)
        rays, valid = self._hi.pixel_rays()
        r32 = rays.reshape(-1, 3).astype(np.float32)
        self._cols = tuple(np.ascontiguousarray(r32[:, k]) for k in range(3))
        self._valid = valid.reshape(-1)
        # A white margin of one square around the board, as printed boards have (the detectors
        # need the quiet zone).
        self._margin = self.px_per_square
        self._tex = self.board.image(self.px_per_square, self._margin).astype(np.float32)
        self._ppm = self.px_per_square / self.board.square_m

    def render(self, T_cam_board: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """A grey uint8 image of the board at pose ``T_cam_board`` (board -> camera)."""
        import cv2

        T = np.asarray(T_cam_board, dtype=np.float64)
        R, t = T[:3, :3], T[:3, 3]
        # Per ray d: d·n (n = board normal) and d·x̂, d·ŷ (board axes); the hit is at λd with
        # λ = (n·t)/(d·n), and its board coordinates are λ(d·x̂, d·ŷ) − (t·x̂, t·ŷ).
        # Column by column: a (N,3)@(3,3) matmul goes through BLAS, which is slow and thread-hungry
        # for such a thin product.
        rx, ry, rz = self._cols

        def dot(v: np.ndarray) -> np.ndarray:
            return rx * np.float32(v[0]) + ry * np.float32(v[1]) + rz * np.float32(v[2])

        denom, px, py = dot(R[:, 2]), dot(R[:, 0]), dot(R[:, 1])
        nt = float(R[:, 2] @ t)
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = nt / denom
        hit = self._valid & (lam > 0) & np.isfinite(lam)
        lam = np.where(hit, lam, 0.0).astype(np.float32)
        off = self._margin - 0.5
        mx = (lam * px - np.float32(R[:, 0] @ t)) * np.float32(self._ppm) + np.float32(off)
        my = (lam * py - np.float32(R[:, 1] @ t)) * np.float32(self._ppm) + np.float32(off)
        mx[~hit] = -10.0
        my[~hit] = -10.0
        hw = (self._hi.height, self._hi.width)
        hi = cv2.remap(self._tex, mx.reshape(hw), my.reshape(hw), cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=float(self.background))
        s = self.supersample
        # INTER_AREA with an integer factor is the exact box average of each s × s block.
        lo = hi if s == 1 else cv2.resize(hi, (self.camera.width, self.camera.height), interpolation=cv2.INTER_AREA)
        if self.blur_px > 0:
            lo = cv2.GaussianBlur(lo, (0, 0), self.blur_px)
        if self.noise > 0:
            g = rng if rng is not None else np.random.default_rng(0)
            lo = lo + g.normal(0.0, self.noise, lo.shape)
        return np.clip(np.rint(lo), 0, 255).astype(np.uint8)

    def project(self, T_cam_board: np.ndarray, ids: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The true pixel positions of the board's corners (all, or ``ids``) and their validity."""
        obj = self.board.object_points() if ids is None else self.board.object_points()[ids]
        T = np.asarray(T_cam_board, dtype=np.float64)
        pc = obj @ T[:3, :3].T + T[:3, 3]
        uv, ok = self.camera.project(pc)
        return uv, ok & self.camera.in_image(uv)


def rotation(axis: npt.ArrayLike, angle: float) -> np.ndarray:
    """Rodrigues: rotation matrix about ``axis`` by ``angle`` radians."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def pose_from(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def calibration_views(camera: CameraModel, board: BoardSpec, n: int, rng: np.random.Generator,
                      distance: tuple[float, float] = (0.12, 0.25), max_tilt_deg: float = 50.0,
                      margin: float = 0.18) -> list[np.ndarray]:
    """``n`` board poses T_cam_board that spread the board over the image at varied tilts, as a person
    sweeping a board in front of the camera would: the first straight ahead, then its centre aimed at
    the cells of a 3 × 3 grid over the image (corners and edges included) in a shuffled order."""
    cells = [(i, j) for j in range(3) for i in range(3) if (i, j) != (1, 1)]
    order = [cells[k] for k in rng.permutation(len(cells))]
    poses = []
    centre = board.centre
    for k in range(n):
        if k == 0:
            u, v = 0.5, 0.5
        else:
            i, j = order[(k - 1) % len(order)] if k % 3 else (1, 1)
            u = (i + rng.uniform(0.15, 0.85)) / 3
            v = (j + rng.uniform(0.15, 0.85)) / 3
        px = np.array([margin + (1 - 2 * margin) * u, margin + (1 - 2 * margin) * v]) \
            * [camera.width - 1, camera.height - 1]
        ray, _ok = camera.unproject(px)
        target = ray * rng.uniform(*distance)
        # The board faces the camera (its +z points away from it), then is tilted about a random
        # in-plane axis and spun in its plane.
        R = look_at(np.zeros(3), target, up=(0.0, -1.0, 0.0))[:3, :3]
        tilt = math.radians(rng.uniform(0.25, 1.0) * max_tilt_deg) if k else math.radians(rng.uniform(0, 10))
        phi = rng.uniform(0, 2 * math.pi)
        R = rotation(R @ np.array([math.cos(phi), math.sin(phi), 0.0]), tilt) @ R
        R = rotation(R[:, 2], rng.uniform(-0.5, 0.5)) @ R
        poses.append(pose_from(R, target - R @ centre))
    return poses


def rig_motion(duration_s: float, rate_hz: float, seed: int = 0, amplitude_deg: float = 25.0
               ) -> tuple[np.ndarray, np.ndarray]:
    """Times (s) and 4×4 poses of a hand swinging a gripper: sums of sines with incommensurate
    frequencies about all three axes (so the angular speed is not periodic), small translations."""
    g = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    freqs = g.uniform(0.4, 1.6, size=(3, 3))
    phases = g.uniform(0, 2 * math.pi, size=(3, 3))
    amps = np.radians(amplitude_deg) * g.uniform(0.3, 1.0, size=(3, 3)) / 3
    poses = np.empty((t.size, 4, 4))
    for i, ti in enumerate(t):
        ang = (amps * np.sin(2 * math.pi * freqs * ti + phases)).sum(axis=1)
        R = rotation([1, 0, 0], ang[0]) @ rotation([0, 1, 0], ang[1]) @ rotation([0, 0, 1], ang[2])
        p = 0.02 * np.sin(2 * math.pi * np.array([0.3, 0.23, 0.37]) * ti)
        poses[i] = pose_from(R, p)
    return t, poses


# -- extrinsics scenes ------------------------------------------------------------------------------
def views_of_still_board(T_world_board: np.ndarray, board: BoardSpec, n: int, rng: np.random.Generator,
                         depth: tuple[float, float] = (0.20, 0.28), lateral: tuple[float, float] = (0.13, 0.11),
                         roll: float = 0.9) -> list[np.ndarray]:
    """Camera poses T_world_cam looking at a board lying still, from different sides and rolled about
    the line of sight (what a hand-eye recording with a wrist camera looks like)."""
    Rb, tb = T_world_board[:3, :3], T_world_board[:3, 3]
    centre = Rb @ board.centre + tb
    out = []
    for _ in range(n):
        off = Rb @ np.array([rng.uniform(-lateral[0], lateral[0]), rng.uniform(-lateral[1], lateral[1]),
                             -rng.uniform(*depth)])
        T = look_at(centre + off, centre + rng.normal(0, 0.02, 3), up=Rb @ np.array([0, -1.0, 0]))
        T[:3, :3] = T[:3, :3] @ rotation([0, 0, 1], rng.uniform(-roll, roll))
        out.append(T)
    return out


def board_poses_in_view(board: BoardSpec, n: int, rng: np.random.Generator,
                        depth: tuple[float, float] = (0.5, 0.8), lateral: tuple[float, float] = (0.12, 0.08),
                        tilt_deg: tuple[float, float] = (10.0, 35.0)) -> list[np.ndarray]:
    """Board poses T_cam_board in front of a fixed camera, tilted towards it by varied amounts (a
    board held by a robot for the egocentric camera's extrinsics)."""
    out = []
    for _ in range(n):
        p = np.array([rng.uniform(-lateral[0], lateral[0]), rng.uniform(-lateral[1], lateral[1]), rng.uniform(*depth)])
        R = look_at(np.zeros(3), p, up=(0, -1.0, 0))[:3, :3]
        R = rotation(rng.normal(size=3), math.radians(rng.uniform(*tilt_deg))) @ R
        out.append(pose_from(R, p - R @ board.centre))
    return out


def noisy_pose(T: np.ndarray, rng: np.random.Generator, mm: float, deg: float) -> np.ndarray:
    """T with Gaussian noise: ``mm`` per axis of translation, ``deg`` per axis of rotation."""
    from egoguide.calibration.pose import so3_exp

    return pose_from(so3_exp(rng.normal(0, math.radians(deg), 3)) @ T[:3, :3], T[:3, 3] + rng.normal(0, mm / 1000, 3))


def corner_view(camera: CameraModel, board: BoardSpec, T_cam_board: np.ndarray, rng: np.random.Generator,
                px: float) -> BoardView:
    """The board's corners as a detector would report them: projected, inside the image, plus
    Gaussian pixel noise ``px`` per coordinate."""
    obj = board.object_points()
    uv, ok = camera.project(obj @ T_cam_board[:3, :3].T + T_cam_board[:3, 3])
    ok &= camera.in_image(uv)
    return BoardView(np.nonzero(ok)[0], uv[ok] + rng.normal(0, px, (int(ok.sum()), 2)), obj[ok].copy())
