"""Fisheye intrinsics (OpenCV's ``cv2.fisheye`` model) from board views, with per-view errors,
iterative rejection of bad views, and coverage bookkeeping for guided capture.

    views = [(name, detector.detect(img)) for name, img in images]
    res = calibrate_fisheye([v for v in views if v[1] is not None], (640, 480))
    res.camera, res.rms_px, res.per_view, res.dropped

Outliers: after each fit, the view with the largest RMS error is dropped while it exceeds
``max(max_view_rms_px, outlier_factor × median view RMS)`` (a mis-detected corner, a motion-blurred
frame, a view with rolling-shutter skew), and the fit is repeated; views that make OpenCV's
conditioning check fail are dropped the same way. At least ``min_views`` are kept.

The RMS error reported is over corners (Euclidean pixel distance), recomputed with the project's own
``FisheyeCamera`` from the final parameters, so the number matches what the edge and policy will see.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from egoguide.calibration.boards import BoardView
from egoguide.calibration.pose import board_pose, rvec_tvec_to_T
from egoguide.common.camera_model import CameraCalibration, FisheyeCamera

log = logging.getLogger(__name__)


class FisheyeCalibrationError(RuntimeError):
    pass


@dataclass(frozen=True)
class ViewError:
    name: str
    rms_px: float
    max_px: float
    corners: int


@dataclass
class FisheyeResult:
    camera: FisheyeCamera
    rms_px: float
    per_view: list[ViewError]
    dropped: list[tuple[str, str]]  # (view, why)
    poses: dict[str, np.ndarray]  # view -> T_cam_board
    iterations: int = 0
    coverage: Coverage | None = None

    def calibration(self, name: str = "wrist", meta: dict[str, Any] | None = None) -> CameraCalibration:
        import time

        m = {"tool": "egoguide calibrate fisheye", "views_used": len(self.per_view),
             "views_dropped": [{"view": v, "why": w} for v, w in self.dropped],
             "per_view_rms_px": {v.name: round(v.rms_px, 4) for v in self.per_view}}
        if self.coverage is not None:
            m["coverage"] = self.coverage.as_dict()
        m.update(meta or {})
        return CameraCalibration(camera=self.camera, name=name, rms_px=float(self.rms_px),
                                 created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), meta=m)

    def report(self) -> str:
        k = self.camera.K
        lines = [f"fisheye {self.camera.width}x{self.camera.height}: fx {k[0, 0]:.3f}  fy {k[1, 1]:.3f}  "
                 f"cx {k[0, 2]:.3f}  cy {k[1, 2]:.3f}  D {np.array2string(self.camera.D, precision=6)}",
                 f"RMS reprojection error {self.rms_px:.3f} px over {len(self.per_view)} views "
                 f"({sum(v.corners for v in self.per_view)} corners)"]
        worst = sorted(self.per_view, key=lambda v: -v.rms_px)
        lines.append("per view (worst first): " + ", ".join(f"{v.name} {v.rms_px:.3f}" for v in worst[:12])
                     + (" ..." if len(worst) > 12 else ""))
        for v, why in self.dropped:
            lines.append(f"dropped {v}: {why}")
        if self.coverage is not None:
            lines.append(self.coverage.summary())
        return "\n".join(lines)


def _view_errors(cam: FisheyeCamera, obj: np.ndarray, uv: np.ndarray, T: np.ndarray) -> np.ndarray:
    pc = obj @ T[:3, :3].T + T[:3, 3]
    p, ok = cam.project(pc)
    e = np.linalg.norm(p - uv, axis=1)
    e[~ok] = 1e3
    return e


def calibrate_fisheye(views: list[tuple[str, BoardView]], image_size: tuple[int, int], *,
                      min_views: int = 5, max_view_rms_px: float = 1.0, outlier_factor: float = 3.0,
                      max_drops: int | None = None, fix_skew: bool = True,
                      initial: FisheyeCamera | None = None) -> FisheyeResult:
    """Calibrate from named board views of one camera at ``image_size`` (width, height)."""
    import cv2

    w, h = int(image_size[0]), int(image_size[1])
    active = [(n, v) for n, v in views if v is not None and len(v) >= 4]
    if len(active) < min_views:
        raise FisheyeCalibrationError(f"{len(active)} usable views; at least {min_views} are needed")
    dropped: list[tuple[str, str]] = []
    max_drops = len(active) - min_views if max_drops is None else max_drops
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_CHECK_COND
    if fix_skew:
        flags |= cv2.fisheye.CALIB_FIX_SKEW
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    iterations = 0
    while True:
        iterations += 1
        obj = [v.object_points.reshape(1, -1, 3).astype(np.float64) for _, v in active]
        img = [v.image_points.reshape(1, -1, 2).astype(np.float64) for _, v in active]
        K0 = np.eye(3)
        use_flags = flags
        if initial is not None:
            K0 = initial.K.copy()
            use_flags |= cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
        D0 = np.zeros((4, 1)) if initial is None else initial.D.reshape(4, 1).copy()
        try:
            _rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(obj, img, (w, h), K0, D0, flags=use_flags,
                                                             criteria=criteria)
        except cv2.error as e:
            m = re.search(r"input array (\d+)", str(e))
            if m and int(m.group(1)) < len(active) and len(dropped) < max_drops and len(active) > min_views:
                bad = active.pop(int(m.group(1)))
                dropped.append((bad[0], "ill-conditioned (board too small, too far or too oblique)"))
                continue
            if flags & cv2.fisheye.CALIB_CHECK_COND:
                flags &= ~cv2.fisheye.CALIB_CHECK_COND  # cannot tell which view: fit without the check
                continue
            raise FisheyeCalibrationError(f"OpenCV's fisheye calibration failed: {e}") from None
        K = np.array(K, dtype=np.float64)
        K[1, 0] = K[2, 0] = K[2, 1] = 0.0
        K[2, 2] = 1.0
        if fix_skew:
            K[0, 1] = 0.0
        try:
            cam = FisheyeCamera(K, np.array(D, dtype=np.float64).reshape(4), w, h)
        except ValueError as e:
            raise FisheyeCalibrationError(f"the fit gave an unusable camera: {e}") from None
        poses = {n: rvec_tvec_to_T(r, t) for (n, _), r, t in zip(active, rvecs, tvecs, strict=True)}
        errs = {n: _view_errors(cam, v.object_points, v.image_points, poses[n]) for n, v in active}
        per_view = [ViewError(n, float(np.sqrt(np.mean(e * e))), float(e.max()), int(e.size)) for n, e in errs.items()]
        med = float(np.median([v.rms_px for v in per_view]))
        limit = max(max_view_rms_px, outlier_factor * med)
        worst = max(per_view, key=lambda v: v.rms_px)
        if worst.rms_px > limit and len(active) > min_views and len(dropped) < max_drops:
            active = [(n, v) for n, v in active if n != worst.name]
            dropped.append((worst.name, f"RMS {worst.rms_px:.2f} px > {limit:.2f} px (median view {med:.2f} px)"))
            continue
        allerr = np.concatenate(list(errs.values()))
        rms = float(np.sqrt(np.mean(allerr * allerr)))
        return FisheyeResult(cam, rms, per_view, dropped, poses, iterations)


# -- coverage ---------------------------------------------------------------------------------------
TILT_BINS = (15.0, 30.0, 45.0)  # degrees: frontal < 15 <= slight < 30 <= strong < 45 <= steep


@dataclass
class Coverage:
    """Which parts of the image have corners, and at which board tilts, over the views so far."""

    width: int
    height: int
    cols: int = 4
    rows: int = 3
    cells: np.ndarray = field(init=False)
    tilts: dict[str, int] = field(init=False)
    views: int = 0

    def __post_init__(self) -> None:
        self.cells = np.zeros((self.rows, self.cols), dtype=np.int64)
        self.tilts = {"frontal": 0, "left/right": 0, "up/down": 0, "steep": 0}

    def add(self, view: BoardView, T_cam_board: np.ndarray | None = None) -> list[str]:
        """Count a view; returns what it added (new cells, a new tilt class)."""
        added = []
        uv = view.image_points
        c = np.clip((uv[:, 0] + 0.5) / self.width * self.cols, 0, self.cols - 1e-9).astype(int)
        r = np.clip((uv[:, 1] + 0.5) / self.height * self.rows, 0, self.rows - 1e-9).astype(int)
        before = self.cells > 0
        np.add.at(self.cells, (r, c), 1)
        new = (self.cells > 0) & ~before
        if new.any():
            added.append(f"{int(new.sum())} new image region(s)")
        if T_cam_board is not None:
            cls = tilt_class(T_cam_board)
            if self.tilts[cls] == 0:
                added.append(f"first {cls} tilt")
            self.tilts[cls] += 1
        self.views += 1
        return added

    @property
    def fraction(self) -> float:
        return float((self.cells > 0).mean())

    def missing(self) -> list[str]:
        """Hints for the person holding the board."""
        names_r = ["top", "middle", "bottom"] if self.rows == 3 else [f"row {i + 1}" for i in range(self.rows)]
        names_c = (["left", "centre-left", "centre-right", "right"] if self.cols == 4
                   else [f"column {i + 1}" for i in range(self.cols)])
        out = [f"{names_r[i]} {names_c[j]}" for i in range(self.rows) for j in range(self.cols) if self.cells[i, j] == 0]
        hints = []
        if out:
            hints.append("show the board in: " + ", ".join(out))
        for cls, what in (("left/right", "turn the board about its vertical axis (30-45°)"),
                          ("up/down", "tilt the board forwards/backwards (30-45°)"), ("frontal", "hold it square on")):
            if self.tilts[cls] == 0:
                hints.append(what)
        return hints

    def good_enough(self, min_views: int = 12, min_fraction: float = 0.9) -> bool:
        return (self.views >= min_views and self.fraction >= min_fraction
                and self.tilts["left/right"] > 0 and self.tilts["up/down"] > 0)

    def grid(self) -> str:
        """The cell counts as a small text map (rows top to bottom)."""
        return "\n".join(" ".join(f"{int(n):4d}" if n else "   ." for n in row) for row in self.cells)

    def summary(self) -> str:
        t = ", ".join(f"{k} {v}" for k, v in self.tilts.items())
        return (f"coverage: {int((self.cells > 0).sum())}/{self.cells.size} image regions, {self.views} views; "
                f"tilts: {t}")

    def as_dict(self) -> dict[str, Any]:
        return {"cells": self.cells.tolist(), "tilts": dict(self.tilts), "views": self.views,
                "fraction": round(self.fraction, 3)}


def tilt_class(T_cam_board: np.ndarray) -> str:
    """How the board is turned relative to the line of sight to its centre."""
    R, t = T_cam_board[:3, :3], T_cam_board[:3, 3]
    n = R[:, 2]  # board normal (pointing away from the camera)
    los = t / max(np.linalg.norm(t), 1e-9)
    ang = math.degrees(math.acos(min(1.0, abs(float(n @ los)))))
    if ang < TILT_BINS[0]:
        return "frontal"
    if ang >= TILT_BINS[2]:
        return "steep"
    # Which way: the normal's deviation from the line of sight, in the camera's x (left/right) or y.
    d = n - (n @ los) * los
    return "left/right" if abs(d[0]) >= abs(d[1]) else "up/down"


def rough_pose(camera: FisheyeCamera, view: BoardView) -> np.ndarray | None:
    """The board pose through a guessed camera (for coverage feedback before any calibration)."""
    try:
        return board_pose(camera, view, iterations=3).T_cam_board
    except Exception:  # noqa: BLE001 - a rough pose is only feedback
        return None


def guess_camera(width: int, height: int, hfov_deg: float = 150.0) -> FisheyeCamera:
    return FisheyeCamera.from_fov(width, height, hfov_deg)


def accept_view(view: BoardView, previous: list[BoardView], min_shift_px: float) -> bool:
    """A new live view is kept only if its corners moved by more than ``min_shift_px`` on average
    against every kept view that shares them (near-duplicates add no information, only weight)."""
    for p in previous:
        common, ia, ib = np.intersect1d(view.ids, p.ids, return_indices=True)
        if common.size < 4:
            continue
        shift = float(np.linalg.norm(view.image_points[ia] - p.image_points[ib], axis=1).mean())
        if shift < min_shift_px:
            return False
    return True


def sharpness(grey: np.ndarray) -> float:
    """Variance of the Laplacian (a blurred frame gives poor corners)."""
    import cv2

    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def fov_deg(cam: FisheyeCamera) -> tuple[float, float]:
    """Horizontal and vertical field of view through the image centre lines (degrees)."""
    k = cam.K
    rays, ok = cam.unproject(np.array([[-0.5, k[1, 2]], [cam.width - 0.5, k[1, 2]],
                                       [k[0, 2], -0.5], [k[0, 2], cam.height - 0.5]]))

    def ang(a: np.ndarray, b: np.ndarray) -> float:
        return math.degrees(math.acos(float(np.clip(a @ b, -1, 1))))

    return ang(rays[0], rays[1]), ang(rays[2], rays[3])
