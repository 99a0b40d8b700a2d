"""Board pose from one view through any camera model, and small rigid-body helpers (SO(3) log/exp,
pose averaging, residuals) shared by the hand-eye and extrinsics solvers.

``board_pose`` starts from OpenCV's PnP on the undistorted (normalised) corners and then refines the
six pose parameters by Gauss-Newton on the *pixel* reprojection error of the project's own camera
model, so fisheye corners far from the axis are weighted as the detector measured them.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from egoguide.calibration.boards import BoardView
from egoguide.common.camera_model import CameraModel


class PoseError(ValueError):
    """No pose could be estimated from a view."""


_POOLS: Any = None


def one_blas_thread() -> Any:
    """The small dense products of these solvers (Jacobians of a few hundred rows) on one BLAS thread:
    a multi-threaded BLAS gains nothing on them and, on busy cores, its spinning workers make them
    several times slower. Uses threadpoolctl where installed (the workstation extra), else nothing."""
    global _POOLS
    if _POOLS is None:
        try:
            from threadpoolctl import ThreadpoolController

            _POOLS = ThreadpoolController()
        except Exception:  # noqa: BLE001 - optional
            _POOLS = False
    return _POOLS.limit(limits=1, user_api="blas") if _POOLS else contextlib.nullcontext()


# -- SO(3) / SE(3) --------------------------------------------------------------------------------
def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def so3_exp(w: np.ndarray) -> np.ndarray:
    w = np.asarray(w, dtype=np.float64)
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3) + skew(w)
    k = skew(w / th)
    return np.eye(3) + math.sin(th) * k + (1 - math.cos(th)) * (k @ k)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis × angle) of R, robust near 0 and π."""
    R = np.asarray(R, dtype=np.float64)
    c = (np.trace(R) - 1.0) / 2.0
    c = min(1.0, max(-1.0, c))
    th = math.acos(c)
    if th < 1e-7:
        return np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    if math.pi - th < 1e-4:
        # Near π the antisymmetric part vanishes: take the axis from the symmetric part.
        M = (R + np.eye(3)) / 2.0
        axis = M[:, int(np.argmax(np.diag(M)))]
        axis = axis / np.linalg.norm(axis)
        w = axis * th
        if np.linalg.norm(so3_exp(w) - R) > np.linalg.norm(so3_exp(-w) - R):
            w = -w
        return w
    return th / (2 * math.sin(th)) * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])


def rot_angle(R: np.ndarray) -> float:
    """Angle (radians) of a rotation matrix."""
    return float(np.linalg.norm(so3_log(R)))


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def inv(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def perturb(T: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """T ⊕ ξ: rotation vector ξ[:3] applied on the left of R, translation ξ[3:] added."""
    return make_T(so3_exp(xi[:3]) @ T[:3, :3], T[:3, 3] + xi[3:])


def mean_pose(Ts: list[np.ndarray] | np.ndarray) -> np.ndarray:
    """Chordal mean of the rotations (SVD projection of the summed matrices) and mean translation."""
    Ts = np.asarray(Ts)
    M = Ts[:, :3, :3].sum(axis=0)
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return make_T(R, Ts[:, :3, 3].mean(axis=0))


def pose_diff(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """(translation distance in metres, rotation angle in degrees) between two poses."""
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3])), math.degrees(rot_angle(A[:3, :3].T @ B[:3, :3]))


def rvec_tvec_to_T(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    return make_T(so3_exp(np.asarray(rvec, dtype=np.float64).reshape(3)), np.asarray(tvec, dtype=np.float64).reshape(3))


# -- board pose -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class BoardPose:
    T_cam_board: np.ndarray
    rms_px: float
    max_px: float
    n: int


def reprojection(camera: CameraModel, T_cam_board: np.ndarray, obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pc = obj @ T_cam_board[:3, :3].T + T_cam_board[:3, 3]
    return camera.project(pc)


def board_pose(camera: CameraModel, view: BoardView, iterations: int = 15) -> BoardPose:
    """The board's pose in the camera frame from its detected corners (raises PoseError)."""
    import cv2

    obj = view.object_points
    uv = view.image_points
    rays, ok = camera.unproject(uv)
    ok = ok & (rays[:, 2] > 0.05)  # PnP on the normalised plane needs points in front, off the horizon
    if ok.sum() < 4:
        raise PoseError("fewer than 4 corners can be undistorted")
    norm = rays[ok, :2] / rays[ok, 2:3]
    good, rvec, tvec = cv2.solvePnP(obj[ok].astype(np.float64), norm.astype(np.float64), np.eye(3), None,
                                    flags=cv2.SOLVEPNP_ITERATIVE)
    if not good:
        raise PoseError("PnP failed")
    T = rvec_tvec_to_T(rvec, tvec)
    if (obj @ T[:3, :3].T + T[:3, 3])[:, 2].min() <= 0:
        raise PoseError("PnP put the board behind the camera")
    with one_blas_thread():
        T = refine_pose(camera, T, obj, uv, iterations)
    proj, valid = reprojection(camera, T, obj)
    if not valid.all():
        raise PoseError("the refined pose puts corners outside the camera model")
    e = np.linalg.norm(proj - uv, axis=1)
    return BoardPose(T, float(np.sqrt(np.mean(e * e))), float(e.max()), int(len(e)))


def refine_pose(camera: CameraModel, T: np.ndarray, obj: np.ndarray, uv: np.ndarray, iterations: int = 15
                ) -> np.ndarray:
    """Gauss-Newton (with step halving) on the pixel reprojection error; numeric Jacobian."""

    def residual(Tx: np.ndarray) -> np.ndarray:
        p, v = reprojection(camera, Tx, obj)
        r = (p - uv).reshape(-1)
        if not v.all():
            return np.full_like(r, 1e6)
        return r

    r = residual(T)
    cost = float(r @ r)
    h = 1e-6
    for _ in range(iterations):
        J = np.empty((r.size, 6))
        for k in range(6):
            d = np.zeros(6)
            d[k] = h
            J[:, k] = (residual(perturb(T, d)) - r) / h
        JtJ = J.T @ J
        g = J.T @ r
        try:
            step = -np.linalg.solve(JtJ + 1e-9 * np.eye(6) * max(np.trace(JtJ), 1e-12), g)
        except np.linalg.LinAlgError:
            break
        for _half in range(8):
            Tn = perturb(T, step)
            rn = residual(Tn)
            cn = float(rn @ rn)
            if cn < cost:
                break
            step = step / 2
        else:
            break
        improved = cost - cn
        T, r, cost = Tn, rn, cn
        if improved < 1e-12 * max(cost, 1e-12) or np.linalg.norm(step) < 1e-12:
            break
    return T
