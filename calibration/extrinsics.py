"""Hand-eye and robot-world extrinsics: the wrist camera (and from it the gripper's tool point) in the
Quest controller's frame, and the fixed egocentric camera in the robot base frame.

Both are the equation A_i X = Z B_i over a set of poses i:

- ``hand_eye`` (eye-in-hand): the controller pose T_world_ctrl (A_i, from the headset's T^W stream)
  and the board seen by the wrist camera T_cam_board. X = T_ctrl_cam (wanted), Z = T_world_board
  (the board lies still on the table), B_i = T_board_cam = (T_cam_board)^-1.
- ``robot_world`` (eye-to-hand): the robot's tool pose T_base_tool (A_i) holding a board seen by a
  fixed camera, T_cam_board (B_i). X = T_tool_board (how the board is mounted), Z = T_base_cam (wanted).

Solvers: every closed-form method OpenCV has for the problem (``cv2.calibrateHandEye``: Tsai, Park,
Horaud, Andreff, Daniilidis; for the robot-world case also ``cv2.calibrateRobotWorldHandEye``: Shah,
Li, and the hand-eye methods on inverted robot poses), each scored on the same residual, then a
Gauss-Newton refinement of X and Z together from the best of them. Without images the result with the
smallest score wins, where score = RMS translation residual / ``sigma_t_m`` + RMS rotation residual /
``sigma_r_deg`` (the expected noise of one pose: defaults 1 mm and 0.1°). With the camera model and
the board views, the candidates are compared on the corners' pixel error instead and the best is
bundle-adjusted: X, Z and a correction of every tracked pose, weighed by the pixel noise and the
tracker's noise (``bundle_adjust``), which is the maximum-likelihood answer for both cases.

Residual of pose i: E_i = (Z B_i)^-1 A_i X, which is the identity when everything agrees; its
translation (mm) and rotation angle (degrees) are reported per pose and as RMS. For the robot-world
case E_i is the board's pose error in the board frame; for the hand-eye case the camera's pose error
in the camera frame.

Observability: rotations between poses must be about at least two non-parallel axes, and large
(tens of degrees); ``rotation_spread_deg`` says how well a set of poses does this, and the CLI warns
below 30°.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from egoguide.calibration.pose import inv, make_T, mean_pose, one_blas_thread, perturb, so3_log
from egoguide.common.transform_file import (  # noqa: F401  (re-exported: the suite's callers use them)
    TRANSFORM_FORMAT,
    TRANSFORM_VERSION,
    TransformFile,
    load_transform,
    save_transform,
)


class ExtrinsicsError(RuntimeError):
    pass


@dataclass
class MethodScore:
    method: str
    rms_t_mm: float
    rms_r_deg: float
    score: float
    ok: bool = True
    error: str = ""
    rms_px: float | None = None  # board corners through the chain (robot-world with images only)


@dataclass
class AXZBResult:
    X: np.ndarray
    Z: np.ndarray
    method: str
    rms_t_mm: float
    rms_r_deg: float
    per_pose: list[tuple[float, float]]  # (mm, deg) per pose
    methods: list[MethodScore] = field(default_factory=list)
    rms_px: float | None = None

    def table(self) -> str:
        px = any(m.rms_px is not None for m in self.methods)
        rows = [f"{'method':<34} {'RMS mm':>8} {'RMS deg':>8} {'score':>8}" + (f" {'RMS px':>8}" if px else "")]
        key = (lambda m: (m.rms_px if m.rms_px is not None else math.inf, m.score)) if px else (lambda m: m.score)
        for m in sorted(self.methods, key=key):
            if m.ok:
                mark = "  <- chosen" if m.method == self.method else ""
                extra = (f" {m.rms_px:8.3f}" if m.rms_px is not None else f" {'':>8}") if px else ""
                rows.append(f"{m.method:<34} {m.rms_t_mm:8.3f} {m.rms_r_deg:8.4f} {m.score:8.3f}{extra}{mark}")
            else:
                rows.append(f"{m.method:<34} {'failed':>8}  {m.error[:60]}")
        return "\n".join(rows)


def residuals(A: np.ndarray, B: np.ndarray, X: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """(N, 6): per pose the rotation vector (rad) and translation (m) of E_i = (Z B_i)^-1 A_i X."""
    out = np.empty((len(A), 6))
    for i in range(len(A)):
        E = inv(Z @ B[i]) @ A[i] @ X
        out[i, :3] = so3_log(E[:3, :3])
        out[i, 3:] = E[:3, 3]
    return out


def _summary(A, B, X, Z) -> tuple[float, float, list[tuple[float, float]]]:
    r = residuals(A, B, X, Z)
    t_mm = np.linalg.norm(r[:, 3:], axis=1) * 1000
    r_deg = np.degrees(np.linalg.norm(r[:, :3], axis=1))
    return (float(np.sqrt(np.mean(t_mm ** 2))), float(np.sqrt(np.mean(r_deg ** 2))),
            [(float(a), float(b)) for a, b in zip(t_mm, r_deg, strict=True)])


def refine_axzb(A: np.ndarray, B: np.ndarray, X: np.ndarray, Z: np.ndarray, sigma_t_m: float = 1e-3,
                sigma_r_deg: float = 0.1, iterations: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton with step halving on the weighted residuals of every pose; X and Z together."""
    w = np.array([1 / math.radians(sigma_r_deg)] * 3 + [1 / sigma_t_m] * 3)

    def res(Xc: np.ndarray, Zc: np.ndarray) -> np.ndarray:
        return (residuals(A, B, Xc, Zc) * w).reshape(-1)

    r = res(X, Z)
    cost = float(r @ r)
    h = 1e-7
    for _ in range(iterations):
        J = np.empty((r.size, 12))
        for k in range(12):
            d = np.zeros(6)
            d[k % 6] = h
            rk = res(perturb(X, d), Z) if k < 6 else res(X, perturb(Z, d))
            J[:, k] = (rk - r) / h
        JtJ = J.T @ J
        try:
            step = -np.linalg.solve(JtJ + 1e-10 * np.trace(JtJ) * np.eye(12), J.T @ r)
        except np.linalg.LinAlgError:
            break
        for _half in range(10):
            Xn, Zn = perturb(X, step[:6]), perturb(Z, step[6:])
            rn = res(Xn, Zn)
            cn = float(rn @ rn)
            if cn < cost:
                break
            step = step / 2
        else:
            break
        gain = cost - cn
        X, Z, r, cost = Xn, Zn, rn, cn
        if gain < 1e-12 * max(cost, 1e-12):
            break
    return X, Z


def _chain(kind: str, X: np.ndarray, Z: np.ndarray, A: np.ndarray) -> np.ndarray:
    """The board pose in the camera predicted from one robot/controller pose."""
    if kind == "robot_world":  # A X = Z T_cam_board
        return inv(Z) @ A @ X
    return inv(X) @ inv(A) @ Z  # hand-eye: A X T_cam_board = Z


def bundle_adjust(kind: str, camera: Any, A: np.ndarray, views: list[Any], X: np.ndarray, Z: np.ndarray, *,
                  sigma_px: float = 0.3, sigma_t_m: float = 1e-3, sigma_r_deg: float = 0.1,
                  iterations: int = 20) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Maximum-likelihood X and Z from what was measured: every board corner's pixel (noise
    ``sigma_px``) and every tracked pose A_i (noise ``sigma_t_m``, ``sigma_r_deg``), each A_i given a
    correction δ_i that is estimated too. The predicted board pose in the camera is the chain through
    A_i ⊕ δ_i; the residuals are the corners' pixel errors / sigma_px and δ_i / sigma.

    Gauss-Newton with step halving; the Jacobian is numeric but block-sparse (δ_i touches only view i).
    Returns X, Z, the RMS pixel error and the corrections (N, 6)."""
    n = len(A)
    w_prior = np.array([1 / math.radians(sigma_r_deg)] * 3 + [1 / sigma_t_m] * 3)

    def view_res(i: int, Xc: np.ndarray, Zc: np.ndarray, d: np.ndarray) -> np.ndarray:
        T = _chain(kind, Xc, Zc, perturb(A[i], d))
        v = views[i]
        uv, ok = camera.project(v.object_points @ T[:3, :3].T + T[:3, 3])
        r = (uv - v.image_points).reshape(-1)
        return np.where(np.repeat(ok, 2), r, 1e3) / sigma_px

    def all_res(Xc, Zc, D) -> np.ndarray:
        return np.concatenate([*(view_res(i, Xc, Zc, D[i]) for i in range(n)), (D * w_prior).reshape(-1)])

    sizes = [2 * len(v) for v in views]
    offs = np.concatenate([[0], np.cumsum(sizes)])
    m_pix = int(offs[-1])
    D = np.zeros((n, 6))
    r = all_res(X, Z, D)
    cost = float(r @ r)
    h = 1e-7
    npar = 12 + 6 * n
    for _ in range(iterations):
        J = np.zeros((r.size, npar))
        for k in range(12):
            e = np.zeros(6)
            e[k % 6] = h
            Xk, Zk = (perturb(X, e), Z) if k < 6 else (X, perturb(Z, e))
            J[:m_pix, k] = (np.concatenate([view_res(i, Xk, Zk, D[i]) for i in range(n)]) - r[:m_pix]) / h
        for i in range(n):
            base = r[offs[i]:offs[i + 1]]
            for k in range(6):
                d = D[i].copy()
                d[k] += h
                J[offs[i]:offs[i + 1], 12 + 6 * i + k] = (view_res(i, X, Z, d) - base) / h
                J[m_pix + 6 * i + k, 12 + 6 * i + k] = w_prior[k]
        JtJ = J.T @ J
        try:
            step = -np.linalg.solve(JtJ + 1e-9 * np.diag(np.diag(JtJ) + 1e-12), J.T @ r)
        except np.linalg.LinAlgError:
            break
        for _half in range(10):
            Xn, Zn = perturb(X, step[:6]), perturb(Z, step[6:12])
            Dn = D + step[12:].reshape(n, 6)
            rn = all_res(Xn, Zn, Dn)
            cn = float(rn @ rn)
            if cn < cost:
                break
            step = step / 2
        else:
            break
        gain = cost - cn
        X, Z, D, r, cost = Xn, Zn, Dn, rn, cn
        if gain < 1e-10 * max(cost, 1e-12):
            break
    e = np.linalg.norm(r[:m_pix].reshape(-1, 2) * sigma_px, axis=1)
    return X, Z, float(np.sqrt(np.mean(e * e))), D


def reprojection_rms(kind: str, camera: Any, A: np.ndarray, views: list[Any], X: np.ndarray, Z: np.ndarray
                     ) -> float:
    sq, n = 0.0, 0
    for Ai, v in zip(A, views, strict=True):
        T = _chain(kind, X, Z, Ai)
        uv, ok = camera.project(v.object_points @ T[:3, :3].T + T[:3, 3])
        e = np.where(ok, np.linalg.norm(uv - v.image_points, axis=1), 1e3)
        sq += float(e @ e)
        n += e.size
    return math.sqrt(sq / max(n, 1))


def _with_images(kind: str, res: AXZBResult, cands: list[Any], A: np.ndarray, B: np.ndarray, camera: Any,
                 views: list[Any], sigma_t_m: float, sigma_r_deg: float, sigma_px: float) -> AXZBResult:
    """Score every candidate on the corners' pixels, bundle-adjust the best, keep it if it fits better."""
    if len(views) != len(A):
        raise ExtrinsicsError("one board view per pose is needed")
    sols = {name: (X, Z) for name, X, Z, _ in cands if X is not None and Z is not None}
    sols[res.method] = (res.X, res.Z)
    for m in res.methods:
        if m.ok and m.method in sols:
            m.rms_px = reprojection_rms(kind, camera, A, views, *sols[m.method])
    start = min((m for m in res.methods if m.ok and m.rms_px is not None), key=lambda m: m.rms_px or 0.0)
    assert start.rms_px is not None  # picked among the scored ones
    with one_blas_thread():
        X, Z, px, _D = bundle_adjust(kind, camera, A, views, *sols[start.method], sigma_px=sigma_px,
                                     sigma_t_m=sigma_t_m, sigma_r_deg=sigma_r_deg)
    t, r, per = _summary(A, B, X, Z)
    name = f"bundle adjustment (from {start.method.replace('refined (from ', '').rstrip(')')})"
    res.methods.append(MethodScore(name, t, r, t / (sigma_t_m * 1000) + r / sigma_r_deg, rms_px=px))
    if px <= start.rms_px * 1.001:
        return AXZBResult(X, Z, name, t, r, per, res.methods, px)
    X, Z = sols[start.method]
    t, r, per = _summary(A, B, X, Z)
    return AXZBResult(X, Z, start.method, t, r, per, res.methods, start.rms_px)


def _split(Ts: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    return [T[:3, :3].copy() for T in Ts], [T[:3, 3].reshape(3, 1).copy() for T in Ts]


HAND_EYE_METHODS = ("tsai", "park", "horaud", "andreff", "daniilidis")
ROBOT_WORLD_METHODS = ("shah", "li")
_Candidate = tuple[str, np.ndarray | None, np.ndarray | None, str]  # (method, X, Z, error): X, Z None if it failed


def _cv_hand_eye_method(name: str) -> int:
    import cv2

    return int(getattr(cv2, f"CALIB_HAND_EYE_{name.upper()}"))


def _choose(A, B, candidates: list[_Candidate], sigma_t_m: float,
            sigma_r_deg: float, refine: bool) -> AXZBResult:
    scores: list[MethodScore] = []
    best: tuple[float, str, np.ndarray, np.ndarray] | None = None
    for name, X, Z, err in candidates:
        if X is None or Z is None or not (np.all(np.isfinite(X)) and np.all(np.isfinite(Z))):
            scores.append(MethodScore(name, math.nan, math.nan, math.inf, False, err or "no solution"))
            continue
        t, r, _ = _summary(A, B, X, Z)
        s = t / (sigma_t_m * 1000) + r / sigma_r_deg
        scores.append(MethodScore(name, t, r, s))
        if best is None or s < best[0]:
            best = (s, name, X, Z)
    if best is None:
        raise ExtrinsicsError("every solver failed: " + "; ".join(f"{m.method}: {m.error}" for m in scores))
    if refine:
        with one_blas_thread():
            X, Z = refine_axzb(A, B, best[2], best[3], sigma_t_m, sigma_r_deg)
        t, r, _ = _summary(A, B, X, Z)
        s = t / (sigma_t_m * 1000) + r / sigma_r_deg
        name = f"refined (from {best[1]})"
        scores.append(MethodScore(name, t, r, s))
        if s < best[0]:
            best = (s, name, X, Z)
    _, name, X, Z = best
    t, r, per = _summary(A, B, X, Z)
    return AXZBResult(X, Z, name, t, r, per, scores)


def _check(A: np.ndarray, B: np.ndarray, min_poses: int = 3) -> None:
    if len(A) != len(B):
        raise ExtrinsicsError(f"{len(A)} robot/controller poses but {len(B)} board poses")
    if len(A) < min_poses:
        raise ExtrinsicsError(f"{len(A)} poses; at least {min_poses} (better 10-20, well spread) are needed")


def hand_eye(T_world_ctrl: list[np.ndarray] | np.ndarray, T_cam_board: list[np.ndarray] | np.ndarray, *,
             sigma_t_m: float = 1e-3, sigma_r_deg: float = 0.1, refine: bool = True,
             methods: tuple[str, ...] = HAND_EYE_METHODS, camera: Any = None, views: list[Any] | None = None,
             sigma_px: float = 0.3) -> AXZBResult:
    """X = T_ctrl_cam and Z = T_world_board from controller poses and board poses (eye-in-hand).

    With the ``camera`` model and the board ``views`` the best candidate is bundle-adjusted on the
    corners' pixels and the controller poses (noise ``sigma_t_m``/``sigma_r_deg``) together."""
    import cv2

    A = np.asarray(T_world_ctrl, dtype=np.float64)
    C = np.asarray(T_cam_board, dtype=np.float64)
    _check(A, C)
    B = np.array([inv(T) for T in C])
    Rg, tg = _split(A)
    Rt, tt = _split(C)
    cands: list[_Candidate] = []
    for m in methods:
        try:
            R, t = cv2.calibrateHandEye(Rg, tg, Rt, tt, method=_cv_hand_eye_method(m))
            X = make_T(np.asarray(R), np.asarray(t).reshape(3))
            Z = mean_pose([A[i] @ X @ C[i] for i in range(len(A))])
            cands.append((m, X, Z, ""))
        except cv2.error as e:
            cands.append((m, None, None, str(e).strip().splitlines()[-1][:200]))
    res = _choose(A, B, cands, sigma_t_m, sigma_r_deg, refine)
    if camera is None or views is None:
        return res
    return _with_images("hand_eye", res, cands, A, B, camera, views, sigma_t_m, sigma_r_deg, sigma_px)


def robot_world(T_base_tool: list[np.ndarray] | np.ndarray, T_cam_board: list[np.ndarray] | np.ndarray, *,
                sigma_t_m: float = 1e-3, sigma_r_deg: float = 0.1, refine: bool = True,
                camera: Any = None, views: list[Any] | None = None, sigma_px: float = 0.3,
                robot_sigma_t_m: float = 5e-5, robot_sigma_r_deg: float = 0.005) -> AXZBResult:
    """X = T_tool_board and Z = T_base_cam from robot tool poses and the board seen by a fixed camera.

    With the ``camera`` model and the board ``views`` (one per pose) the candidates are also compared
    on the corners' pixel error and the best is bundle-adjusted (robot poses trusted to
    ``robot_sigma_*``: an arm repeats to a few hundredths of a millimetre)."""
    import cv2

    A = np.asarray(T_base_tool, dtype=np.float64)
    B = np.asarray(T_cam_board, dtype=np.float64)
    _check(A, B)
    cands: list[_Candidate] = []
    # OpenCV's robot-world/hand-eye: cTw_i · wTb = cTg · gTb_i with the pattern as its "world" and
    # the roles of base and gripper swapped (the camera is fixed, the board moves):
    # (T_cam_board_i) · (T_board_tool) = (T_cam_base) · (T_base_tool_i).
    Rw, tw = _split(B)
    Rb, tb = _split(A)
    for m in ROBOT_WORLD_METHODS:
        try:
            R_bw, t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(
                Rw, tw, Rb, tb, method=int(getattr(cv2, f"CALIB_ROBOT_WORLD_HAND_EYE_{m.upper()}")))
            T_board_tool = make_T(np.asarray(R_bw), np.asarray(t_bw).reshape(3))
            T_cam_base = make_T(np.asarray(R_gc), np.asarray(t_gc).reshape(3))
            cands.append((f"robot-world {m}", inv(T_board_tool), inv(T_cam_base), ""))
        except cv2.error as e:
            cands.append((f"robot-world {m}", None, None, str(e).strip().splitlines()[-1][:200]))
    # Eye-to-hand with the hand-eye solvers: feed the inverted robot poses; the answer is T_base_cam.
    Ai = np.array([inv(T) for T in A])
    Rg, tg = _split(Ai)
    for m in HAND_EYE_METHODS:
        try:
            R, t = cv2.calibrateHandEye(Rg, tg, Rw, tw, method=_cv_hand_eye_method(m))
            Z = make_T(np.asarray(R), np.asarray(t).reshape(3))
            X = mean_pose([inv(A[i]) @ Z @ B[i] for i in range(len(A))])
            cands.append((f"eye-to-hand {m}", X, Z, ""))
        except cv2.error as e:
            cands.append((f"eye-to-hand {m}", None, None, str(e).strip().splitlines()[-1][:200]))
    res = _choose(A, B, cands, sigma_t_m, sigma_r_deg, refine)
    if camera is None or views is None:
        return res
    return _with_images("robot_world", res, cands, A, B, camera, views, robot_sigma_t_m, robot_sigma_r_deg,
                        sigma_px)


def rotation_spread_deg(Ts: list[np.ndarray] | np.ndarray) -> tuple[float, float]:
    """(largest relative rotation between two poses, smallest of the two largest principal spreads of
    the relative rotation axes weighted by angle): the second number is near 0 when every motion
    turns about one axis, which leaves the transform unobservable."""
    Ts = np.asarray(Ts)
    vecs = []
    biggest = 0.0
    for i in range(len(Ts)):
        for j in range(i + 1, len(Ts)):
            w = so3_log(Ts[i][:3, :3].T @ Ts[j][:3, :3])
            biggest = max(biggest, math.degrees(float(np.linalg.norm(w))))
            vecs.append(w)
    if len(vecs) < 2:
        return biggest, 0.0
    s = np.linalg.svd(np.asarray(vecs), compute_uv=False) / math.sqrt(len(vecs))
    return biggest, math.degrees(float(s[1])) if s.size > 1 else 0.0


# -- transform files: the format is read by services (the workstation applies handeye.json at
# ingest), so it lives in common/transform_file.py; imported above and re-exported for the suite.


def describe(T: np.ndarray) -> str:
    w = so3_log(T[:3, :3])
    ang = math.degrees(float(np.linalg.norm(w)))
    axis = w / np.linalg.norm(w) if ang > 1e-9 else np.array([0.0, 0.0, 1.0])
    x, y, z = T[:3, 3] * 1000
    return (f"translation ({x:.2f}, {y:.2f}, {z:.2f}) mm, rotation {ang:.3f}° about "
            f"({axis[0]:.3f}, {axis[1]:.3f}, {axis[2]:.3f})")


