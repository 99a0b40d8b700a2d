"""Camera models (pure numpy): OpenCV's fisheye model and the pinhole model with radial-tangential
distortion, plus the calibration file format that the calibration tools write and everything else
(edge, simulated world, policy) reads.

Conventions (identical to OpenCV's):
- Camera frame: x right, y down, z forward (the optical axis). A camera's pose ``T_ref_cam`` maps
  points from this frame into frame ``ref``.
- Pixel coordinates (u, v): u to the right, v down, and (0, 0) is the *centre* of the top-left pixel,
  so pixel centres sit at integer coordinates and the image spans [-0.5, W-0.5] × [-0.5, H-0.5].
- ``FisheyeCamera`` is ``cv2.fisheye``'s model (Kannala-Brandt with four coefficients):
  θ = angle between the ray and the optical axis, θd = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸),
  (x', y') = θd · (X, Y) / √(X² + Y²),  u = fx (x' + α y') + cx,  v = fy y' + cy,
  with the skew α = K[0,1] / fx (``alpha`` of ``cv2.fisheye.projectPoints``; usually 0). For points in
  front of the camera (Z > 0) this is exactly what ``cv2.fisheye.projectPoints`` computes. We take θ
  with atan2 so that rays beyond 90° (the corners of a very wide lens) work too, where OpenCV's
  atan(r) would mirror a point behind the camera to the front.
- ``PinholeCamera`` is ``cv2.projectPoints``' model: x' = X/Z, y' = Y/Z, r² = x'² + y'²,
  radial = (1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶),
  x'' = x' radial + 2 p1 x'y' + p2 (r² + 2x'²),  y'' = y' radial + p1 (r² + 2y'²) + 2 p2 x'y',
  u = fx x'' + cx, v = fy y'' + cy. D holds 0, 4 (k1 k2 p1 p2), 5 (… k3) or 8 (… k4 k5 k6) numbers,
  OpenCV's order. Skew is not part of OpenCV's pinhole model, so K[0,1] must be 0.

``project`` returns pixel coordinates and a validity mask: a point is valid when it lies inside the
range where the distortion polynomial is monotonic (outside it the model folds back on itself and a
point would land on a wrong pixel) and, for the pinhole model, in front of the camera. Pixels are not
clipped to the image; ``in_image`` does that. ``unproject`` returns unit rays (…, 3).

Calibration file format (JSON, UTF-8, one camera per file; ``save_calibration`` / ``load_calibration``)::

    {
      "format": "egoguide-camera",          # required, exactly this string
      "version": 1,                         # required; readers refuse versions they do not know
      "model": "fisheye",                   # required: "fisheye" or "pinhole"
      "width": 640, "height": 480,          # required: the image size the intrinsics refer to (px)
      "K": [[fx, s, cx], [0, fy, cy], [0, 0, 1]],  # required; s = α·fx for fisheye, 0 for pinhole
      "D": [k1, k2, k3, k4],                # required: fisheye 4 numbers; pinhole 0, 4, 5 or 8
      "name": "wrist",                      # optional: what the camera is ("wrist", "head", "ego")
      "rms_px": 0.21,                       # optional: RMS reprojection error of the calibration
      "T_ref_cam": [[...], [...], [...], [0, 0, 0, 1]],  # optional 4×4 extrinsics (metres), with
      "ref": "tool",                        #   the name of the frame they are expressed in
      "created": "2025-01-31T12:00:00Z",    # optional ISO-8601 time
      "meta": {}                            # optional free-form object (tool name, serial, views used…)
    }

Unknown keys are ignored (for forward compatibility); every required key is checked and a bad file
raises ``CalibrationError`` naming the file and the field. Files are limited to 1 MiB.
"""

from __future__ import annotations

import json
import math
import os
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "egoguide-camera"
VERSION = 1
MAX_FILE_BYTES = 1 << 20
MAX_IMAGE_SIDE = 65536

__all__ = [
    "CameraModel", "FisheyeCamera", "PinholeCamera", "CameraCalibration", "CalibrationError",
    "camera_from_dict", "camera_to_dict", "load_calibration", "save_calibration", "load_camera",
    "look_at", "FORMAT", "VERSION",
]


class CalibrationError(ValueError):
    """A calibration file or dictionary that cannot be used (the message names the field)."""


def _as_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-1] != 3:
        raise ValueError(f"expected points with a last axis of 3, got shape {p.shape}")
    return p


def _as_pixels(uv: np.ndarray) -> np.ndarray:
    p = np.asarray(uv, dtype=np.float64)
    if p.shape[-1] != 2:
        raise ValueError(f"expected pixels with a last axis of 2, got shape {p.shape}")
    return p


class CameraModel(ABC):
    """Intrinsics of one camera at one image size. Immutable; ``resized``/``cropped`` make new ones."""

    model: str = ""
    width: int
    height: int
    _theta_max: float  # each model's __init__ sets it: the widest projectable ray angle

    @property
    @abstractmethod
    def K(self) -> np.ndarray: ...

    @property
    @abstractmethod
    def D(self) -> np.ndarray: ...

    @abstractmethod
    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (…, 3) in the camera frame -> pixels (…, 2) and a validity mask (…)."""

    @abstractmethod
    def unproject(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (…, 2) -> unit rays (…, 3) in the camera frame and a validity mask (…)."""

    @abstractmethod
    def _with(self, K: np.ndarray, width: int, height: int) -> CameraModel: ...

    # Shared helpers ----------------------------------------------------------------------------
    def project_world(self, points_world: np.ndarray, T_world_cam: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
        """Project world points given the camera pose T_world_cam (camera -> world)."""
        p = _as_points(points_world)
        T = np.asarray(T_world_cam, dtype=np.float64)
        r, t = T[:3, :3], T[:3, 3]
        pc = (p - t) @ r  # R^T (p - t), batched
        return self.project(pc)

    def in_image(self, uv: np.ndarray) -> np.ndarray:
        uv = _as_pixels(uv)
        return ((uv[..., 0] >= -0.5) & (uv[..., 0] < self.width - 0.5)
                & (uv[..., 1] >= -0.5) & (uv[..., 1] < self.height - 0.5))

    def pixel_grid(self) -> np.ndarray:
        """(H, W, 2) pixel-centre coordinates (u, v)."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        return np.stack([u, v], axis=-1)

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit rays (H, W, 3) through every pixel centre and their validity mask (H, W).
        Cached: the renderer calls this once per camera."""
        cache = self.__dict__.get("_rays_cache")
        if cache is None:
            cache = self.unproject(self.pixel_grid())
            cache[0].setflags(write=False)
            cache[1].setflags(write=False)
            self._rays_cache = cache
        return cache

    def resized(self, width: int, height: int) -> CameraModel:
        """The same camera after resizing its image to width × height (pixel-centre convention)."""
        if width < 1 or height < 1:
            raise ValueError("image size must be positive")
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return self._with(K, int(width), int(height))

    def cropped(self, x0: int, y0: int, width: int, height: int) -> CameraModel:
        """The same camera after cropping the window [x0, x0+width) × [y0, y0+height)."""
        K = self.K.copy()
        K[0, 2] -= x0
        K[1, 2] -= y0
        return self._with(K, int(width), int(height))

    def ray_angle_limit(self) -> float:
        """Largest angle (radians) from the optical axis at which a ray can still be projected."""
        return float(self._theta_max)

    def to_dict(self) -> dict[str, Any]:
        return camera_to_dict(self)

    def __repr__(self) -> str:
        k = self.K
        return (f"{type(self).__name__}({self.width}x{self.height}, fx={k[0, 0]:.2f}, fy={k[1, 1]:.2f}, "
                f"cx={k[0, 2]:.2f}, cy={k[1, 2]:.2f}, D={np.round(self.D, 6).tolist()})")


def _check_K(K: np.ndarray, allow_skew: bool) -> np.ndarray:
    K = np.array(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise CalibrationError("K must be a finite 3×3 matrix")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CalibrationError("K: focal lengths fx, fy must be positive")
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise CalibrationError("K must have the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    if not allow_skew and K[0, 1] != 0:
        raise CalibrationError("K[0][1] (skew) must be 0 for the pinhole model (OpenCV ignores it)")
    return K


def _check_size(width: int, height: int) -> tuple[int, int]:
    if (not isinstance(width, int | np.integer) or not isinstance(height, int | np.integer)
            or isinstance(width, bool) or isinstance(height, bool)):
        raise CalibrationError("width and height must be integers")
    if not (1 <= width <= MAX_IMAGE_SIDE and 1 <= height <= MAX_IMAGE_SIDE):
        raise CalibrationError(f"image size {width}×{height} out of range 1..{MAX_IMAGE_SIDE}")
    return int(width), int(height)


def _monotonic_limit(f, lo: float, hi: float, n: int = 4096) -> float:
    """Largest x in [lo, hi] up to which f (vectorised) is strictly increasing from lo."""
    xs = np.linspace(lo, hi, n)
    ys = f(xs)
    bad = np.nonzero(np.diff(ys) <= 0)[0]
    if bad.size == 0:
        return hi
    return float(xs[bad[0]])


class FisheyeCamera(CameraModel):
    """OpenCV fisheye (``cv2.fisheye``) camera. ``K`` 3×3 (K[0,1] = α·fx), ``D`` = (k1, k2, k3, k4)."""

    model = "fisheye"

    def __init__(self, K: np.ndarray, D: np.ndarray, width: int, height: int) -> None:
        K = _check_K(K, allow_skew=True)
        D = np.array(D, dtype=np.float64).reshape(-1)
        if D.shape != (4,) or not np.all(np.isfinite(D)):
            raise CalibrationError("D must hold the four finite fisheye coefficients k1..k4")
        w, h = _check_size(width, height)
        K.setflags(write=False)
        D.setflags(write=False)
        self.K_ = K
        self.D_ = D
        self.width = w
        self.height = h
        # θd(θ) must increase; beyond its first turning point (or π) the model is meaningless.
        tmax = _monotonic_limit(self._theta_d, 0.0, math.pi)
        self._theta_max = tmax
        self._theta_d_max = float(self._theta_d(np.array([tmax]))[0])

    @property
    def K(self) -> np.ndarray:
        return self.K_

    @property
    def D(self) -> np.ndarray:
        return self.D_

    @property
    def alpha(self) -> float:
        return float(self.K_[0, 1] / self.K_[0, 0])

    def _theta_d(self, theta: np.ndarray) -> np.ndarray:
        k1, k2, k3, k4 = self.D_
        t2 = theta * theta
        return theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def _theta_d_prime(self, theta: np.ndarray) -> np.ndarray:
        k1, k2, k3, k4 = self.D_
        t2 = theta * theta
        return 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))

    @classmethod
    def from_fov(cls, width: int, height: int, fov_deg: float,
                 D: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)) -> FisheyeCamera:
        """A centred fisheye whose horizontal field of view is ``fov_deg`` (equidistant focal length)."""
        half = math.radians(fov_deg) / 2
        probe = cls(np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1]]), np.array(D), width, height)
        f = (width / 2) / float(probe._theta_d(np.array([half]))[0])
        K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
        return cls(K, np.array(D), width, height)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = _as_points(points)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        rho = np.hypot(x, y)
        theta = np.arctan2(rho, z)
        td = self._theta_d(theta)
        small = rho < 1e-12
        # cdist = θd / ρ with the ρ → 0 limit θd/ρ → 1/z handled separately (on the axis x = y = 0).
        scale = np.where(small, 1.0 / np.where(np.abs(z) > 1e-300, z, 1.0), td / np.where(small, 1.0, rho))
        xd = x * scale
        yd = y * scale
        K = self.K_
        u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
        v = K[1, 1] * yd + K[1, 2]
        valid = (theta <= self._theta_max) & np.isfinite(u) & np.isfinite(v) & ~(small & (z <= 0))
        return np.stack([u, v], axis=-1), valid

    def unproject(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        uv = _as_pixels(uv)
        K = self.K_
        yd = (uv[..., 1] - K[1, 2]) / K[1, 1]
        xd = (uv[..., 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
        td = np.hypot(xd, yd)
        valid = td <= self._theta_d_max
        tdc = np.minimum(td, self._theta_d_max)
        # Newton on θd(θ) = td, from θ = td (exact for an equidistant lens). θd is increasing on
        # [0, θmax] so the iteration is well behaved; clamp to stay inside that interval.
        theta = tdc.copy()
        for _ in range(30):
            f = self._theta_d(theta) - tdc
            step = f / self._theta_d_prime(theta)
            theta = np.clip(theta - step, 0.0, self._theta_max)
            if np.all(np.abs(step) < 1e-15):
                break
        s = np.sin(theta)
        small = td < 1e-15
        inv = np.where(small, 0.0, s / np.where(small, 1.0, td))
        rays = np.stack([xd * inv, yd * inv, np.cos(theta)], axis=-1)
        return rays, valid

    def _with(self, K: np.ndarray, width: int, height: int) -> FisheyeCamera:
        return FisheyeCamera(K, self.D_, width, height)


class PinholeCamera(CameraModel):
    """OpenCV pinhole camera (``cv2.projectPoints``): ``K`` 3×3 without skew, ``D`` of 0/4/5/8 numbers."""

    model = "pinhole"

    def __init__(self, K: np.ndarray, D: np.ndarray | None, width: int, height: int) -> None:
        K = _check_K(K, allow_skew=False)
        D = np.zeros(0) if D is None else np.array(D, dtype=np.float64).reshape(-1)
        if D.size not in (0, 4, 5, 8):
            raise CalibrationError(
                f"D must hold 0, 4 (k1 k2 p1 p2), 5 (+k3) or 8 (+k4 k5 k6) coefficients, got {D.size} "
                "(thin-prism and tilted models are not supported)")
        if not np.all(np.isfinite(D)):
            raise CalibrationError("D must be finite")
        w, h = _check_size(width, height)
        K.setflags(write=False)
        D.setflags(write=False)
        self.K_ = K
        self.D_ = D
        self.width = w
        self.height = h
        full = np.zeros(8)
        full[:D.size] = D
        self._d8 = full
        # Radial monotonic range: r·radial(r) must increase with r (tangential terms are tiny there).
        r_lim = _monotonic_limit(lambda r: r * self._radial(r * r), 0.0, 20.0, n=8192)
        self._r_max = r_lim
        self._theta_max = math.atan(r_lim)

    @property
    def K(self) -> np.ndarray:
        return self.K_

    @property
    def D(self) -> np.ndarray:
        return self.D_

    def _radial(self, r2: np.ndarray) -> np.ndarray:
        k1, k2, _p1, _p2, k3, k4, k5, k6 = self._d8
        num = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
        return num / den

    def _distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        _k1, _k2, p1, p2 = self._d8[:4]
        r2 = x * x + y * y
        rad = self._radial(r2)
        xy = x * y
        return (x * rad + 2 * p1 * xy + p2 * (r2 + 2 * x * x),
                y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * xy)

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float, D: tuple[float, ...] = ()) -> PinholeCamera:
        f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
        K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
        return cls(K, np.array(D, dtype=np.float64), width, height)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = _as_points(points)
        z = p[..., 2]
        front = z > 1e-12
        zs = np.where(front, z, 1.0)
        x = p[..., 0] / zs
        y = p[..., 1] / zs
        xd, yd = self._distort(x, y)
        K = self.K_
        u = K[0, 0] * xd + K[0, 2]
        v = K[1, 1] * yd + K[1, 2]
        valid = front & (x * x + y * y <= self._r_max ** 2) & np.isfinite(u) & np.isfinite(v)
        return np.stack([u, v], axis=-1), valid

    def unproject(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        uv = _as_pixels(uv)
        K = self.K_
        xd = (uv[..., 0] - K[0, 2]) / K[0, 0]
        yd = (uv[..., 1] - K[1, 2]) / K[1, 1]
        x, y = xd.copy(), yd.copy()
        if self.D_.size:
            # Newton with a numerical-free analytic Jacobian of the distortion map (2×2 per point).
            k1, k2, p1, p2, k3, k4, k5, k6 = self._d8
            for _ in range(40):
                r2 = x * x + y * y
                num = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
                den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
                rad = num / den
                dnum = k1 + r2 * (2 * k2 + r2 * 3 * k3)
                dden = k4 + r2 * (2 * k5 + r2 * 3 * k6)
                drad = (dnum * den - num * dden) / (den * den)  # d radial / d r²
                fx = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
                fy = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
                a = rad + x * drad * 2 * x + 2 * p1 * y + p2 * 6 * x
                b = x * drad * 2 * y + 2 * p1 * x + p2 * 2 * y
                c = y * drad * 2 * x + p1 * 2 * x + 2 * p2 * y
                d = rad + y * drad * 2 * y + p1 * 6 * y + 2 * p2 * x
                det = a * d - b * c
                det = np.where(np.abs(det) < 1e-12, 1e-12, det)
                dx = (d * fx - b * fy) / det
                dy = (a * fy - c * fx) / det
                x = x - dx
                y = y - dy
                if np.all(np.abs(dx) + np.abs(dy) < 1e-14):
                    break
        rays = np.stack([x, y, np.ones_like(x)], axis=-1)
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        # A pixel is valid when its solution is inside the monotonic range and really maps back.
        back_u, ok = self.project(rays)
        err = np.hypot(back_u[..., 0] - uv[..., 0], back_u[..., 1] - uv[..., 1])
        valid = ok & (err < 1e-3)
        return rays, valid

    def _with(self, K: np.ndarray, width: int, height: int) -> PinholeCamera:
        return PinholeCamera(K, self.D_, width, height)


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross costs ~20 µs of axis juggling for one pair of 3-vectors; this is ~1 µs.
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def look_at(eye: np.ndarray, target: np.ndarray,
            up: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_cam of a camera at ``eye`` whose optical axis points at ``target`` (OpenCV axes:
    image x to the right, image y towards -up)."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z = z / math.sqrt(float(z @ z))
    x = _cross3(z, np.asarray(up, dtype=np.float64))
    n = math.sqrt(float(x @ x))
    if n < 1e-9:  # looking straight along up: pick any right vector
        x = _cross3(z, np.array([1.0, 0.0, 0.0]))
        n = math.sqrt(float(x @ x))
    x = x / n
    y = _cross3(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


# Calibration files ----------------------------------------------------------------------------

@dataclass
class CameraCalibration:
    """One calibration file: the intrinsics plus optional extrinsics and bookkeeping."""

    camera: CameraModel
    name: str = ""
    rms_px: float | None = None
    T_ref_cam: np.ndarray | None = None
    ref: str = ""
    created: str = ""
    meta: dict[str, Any] = field(default_factory=dict)


def camera_to_dict(cam: CameraModel) -> dict[str, Any]:
    return {
        "format": FORMAT, "version": VERSION, "model": cam.model,
        "width": int(cam.width), "height": int(cam.height),
        "K": [[float(v) for v in row] for row in cam.K], "D": [float(v) for v in cam.D],
    }


def _num(v: Any, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise CalibrationError(f"{what}: expected a finite number, got {v!r:.40}")
    return float(v)


def _matrix(v: Any, rows: int, cols: int, what: str) -> np.ndarray:
    if not isinstance(v, list) or len(v) != rows or any(not isinstance(r, list) or len(r) != cols for r in v):
        raise CalibrationError(f"{what}: expected a {rows}×{cols} list of lists")
    return np.array([[_num(x, what) for x in r] for r in v])


def camera_from_dict(d: Any) -> CameraModel:
    """Build a camera from the file's dictionary; raises CalibrationError on anything unusable."""
    if not isinstance(d, dict):
        raise CalibrationError("expected a JSON object at the top level")
    if d.get("format") != FORMAT:
        raise CalibrationError(f"format: expected {FORMAT!r}, got {d.get('format')!r:.40}")
    version = d.get("version")
    if version != VERSION:
        raise CalibrationError(f"version: this reader knows version {VERSION}, the file says {version!r:.20}")
    model = d.get("model")
    for key in ("width", "height", "K", "D"):
        if key not in d:
            raise CalibrationError(f"{key}: missing")
    width, height = d["width"], d["height"]
    if isinstance(width, bool) or isinstance(height, bool) or not isinstance(width, int) \
            or not isinstance(height, int):
        raise CalibrationError("width/height: expected integers")
    K = _matrix(d["K"], 3, 3, "K")
    if not isinstance(d["D"], list) or len(d["D"]) > 16:
        raise CalibrationError("D: expected a list of at most 16 numbers")
    D = np.array([_num(x, "D") for x in d["D"]])
    if model == "fisheye":
        return FisheyeCamera(K, D, width, height)
    if model == "pinhole":
        return PinholeCamera(K, D, width, height)
    raise CalibrationError(f"model: expected 'fisheye' or 'pinhole', got {model!r:.40}")


def _rigid(T: np.ndarray, what: str) -> np.ndarray:
    R = T[:3, :3]
    if (np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(R) - 1) > 1e-6
            or np.abs(T[3] - [0, 0, 0, 1]).max() > 0):
        raise CalibrationError(f"{what}: not a rigid transform (rotation must be orthonormal, last row 0 0 0 1)")
    return T


def calibration_from_dict(d: Any) -> CameraCalibration:
    cam = camera_from_dict(d)
    cal = CameraCalibration(camera=cam)
    if "name" in d:
        if not isinstance(d["name"], str) or len(d["name"]) > 200:
            raise CalibrationError("name: expected a string of at most 200 characters")
        cal.name = d["name"]
    if d.get("rms_px") is not None:
        cal.rms_px = _num(d["rms_px"], "rms_px")
    if d.get("T_ref_cam") is not None:
        cal.T_ref_cam = _rigid(_matrix(d["T_ref_cam"], 4, 4, "T_ref_cam"), "T_ref_cam")
        ref = d.get("ref", "")
        if not isinstance(ref, str):
            raise CalibrationError("ref: expected a string")
        cal.ref = ref
    if "created" in d:
        if not isinstance(d["created"], str):
            raise CalibrationError("created: expected an ISO-8601 string")
        cal.created = d["created"]
    if "meta" in d:
        if not isinstance(d["meta"], dict):
            raise CalibrationError("meta: expected an object")
        cal.meta = d["meta"]
    return cal


def calibration_to_dict(cal: CameraCalibration) -> dict[str, Any]:
    d = camera_to_dict(cal.camera)
    if cal.name:
        d["name"] = cal.name
    if cal.rms_px is not None:
        d["rms_px"] = float(cal.rms_px)
    if cal.T_ref_cam is not None:
        d["T_ref_cam"] = [[float(v) for v in row] for row in np.asarray(cal.T_ref_cam)]
        d["ref"] = cal.ref
    if cal.created:
        d["created"] = cal.created
    if cal.meta:
        d["meta"] = cal.meta
    return d


def load_calibration(path: str | os.PathLike[str]) -> CameraCalibration:
    """Read and check a calibration file (see the module docstring for the format)."""
    p = Path(path)
    try:
        size = p.stat().st_size
        if size > MAX_FILE_BYTES:
            raise CalibrationError(f"{p}: file is {size} bytes, more than the {MAX_FILE_BYTES} allowed")
        with p.open("rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
        d = json.loads(raw.decode("utf-8"))
    except CalibrationError:
        raise
    except OSError as e:
        raise CalibrationError(f"{p}: cannot read: {e.strerror or e}") from e
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CalibrationError(f"{p}: not valid JSON: {e}") from e
    try:
        return calibration_from_dict(d)
    except CalibrationError as e:
        raise CalibrationError(f"{p}: {e}") from e


def load_camera(path: str | os.PathLike[str]) -> CameraModel:
    return load_calibration(path).camera


def save_calibration(path: str | os.PathLike[str], cal: CameraCalibration | CameraModel) -> Path:
    """Write atomically (temporary file + rename), so a reader never sees half a file."""
    if isinstance(cal, CameraModel):
        cal = CameraCalibration(camera=cal)
    p = Path(path)
    text = json.dumps(calibration_to_dict(cal), indent=2) + "\n"
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, p)
    return p
