"""Calibration accuracy against synthetic ground truth (issue 9), and the dashboard's cost on the
ingest path.

    .venv/bin/python benchmarks/calibration.py            # 5 seeds per scene
    .venv/bin/python benchmarks/calibration.py --seeds 2  # quicker

Each scene is generated with a known answer (calibration/synthetic.py), solved by the same code the
CLI runs, and the error reported as median and worst over the seeds:

- ``fisheye``: 12 board views rendered through a known fisheye (400×300, ChArUco 7×5, 1.5 grey-level
  noise, 0.5 px blur), detected and calibrated: focal-length error (%), principal-point error (px),
  RMS reprojection error (px), and the largest pixel gap between the true and the fitted model over
  rays up to 60° off axis.
- ``handeye``: 15 poses of a wrist fisheye looking at a still board, corners with 0.2 px noise,
  controller poses with 0.5 mm / 0.05° noise: error of T_controller_camera for OpenCV's best
  closed-form method and after the bundle adjustment (what the CLI writes).
- ``ego_camera``: 12 poses of a board held by a robot (0.05 mm / 0.005° repeatability) before a fixed
  pinhole camera (480×360, 70°), corners with 0.2 px noise: error of T_base_camera.
- ``latency``: 6 s of rendered hand swing at 30 fps (320×240 fisheye), timestamps late by a known
  delay (+0.3 ms jitter), the controller's 72 Hz pose stream: error of the recovered delay from
  optical-flow rotation with the true intrinsics, with a guessed 150° lens, from board poses, and
  from raw image speed.
- ``dashboard``: cost of ``offer_frame`` (on the ingest thread) and of one snapshot for 4 rigs.

Results go to benchmarks/results/calibration.json.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from egoguide.calibration.boards import BoardSpec  # noqa: E402
from egoguide.calibration.extrinsics import hand_eye, robot_world  # noqa: E402
from egoguide.calibration.fisheye import calibrate_fisheye, guess_camera  # noqa: E402
from egoguide.calibration.latency import (  # noqa: E402
    board_angular_speed,
    estimate_delay,
    image_motion,
    pose_angular_speed,
)
from egoguide.calibration.pose import board_pose, inv, pose_diff  # noqa: E402
from egoguide.calibration.synthetic import (  # noqa: E402
    BoardRenderer,
    board_poses_in_view,
    calibration_views,
    corner_view,
    noisy_pose,
    pose_from,
    rig_motion,
    rotation,
    views_of_still_board,
)
from egoguide.common.camera_model import FisheyeCamera, PinholeCamera  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "calibration.json"


def _model_gap(a: FisheyeCamera, b: FisheyeCamera, max_deg: float = 60.0) -> float:
    th = np.radians(np.linspace(0, max_deg, 25))
    ph = np.linspace(0, 2 * np.pi, 36, endpoint=False)
    T, P = np.meshgrid(th, ph)
    rays = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], axis=-1).reshape(-1, 3)
    ua, oka = a.project(rays)
    ub, okb = b.project(rays)
    ok = oka & okb & a.in_image(ua)
    return float(np.linalg.norm(ua[ok] - ub[ok], axis=1).max())


def fisheye(seed: int) -> dict[str, float]:
    true = FisheyeCamera(np.array([[190.0, 0.0, 201.3], [0.0, 190.8, 148.2], [0.0, 0.0, 1.0]]),
                         np.array([0.04, -0.02, 0.005, -0.001]), 400, 300)
    board = BoardSpec.parse("charuco:7x5:30:22")
    g = np.random.default_rng(seed)
    r = BoardRenderer(true, board, supersample=2)
    det = board.detector()
    views = []
    for i, T in enumerate(calibration_views(true, board, 12, g)):
        v = det.detect(r.render(T, g))
        if v is not None:
            views.append((f"v{i}", v))
    t0 = time.perf_counter()
    res = calibrate_fisheye(views, (400, 300))
    dt = time.perf_counter() - t0
    k, kt = res.camera.K, true.K
    return {"focal_err_pct": 100 * max(abs(k[0, 0] / kt[0, 0] - 1), abs(k[1, 1] / kt[1, 1] - 1)),
            "pp_err_px": float(np.hypot(k[0, 2] - kt[0, 2], k[1, 2] - kt[1, 2])), "rms_px": res.rms_px,
            "model_gap_px": _model_gap(res.camera, true), "views": len(views), "solve_s": dt}


def handeye(seed: int) -> dict[str, float]:
    g = np.random.default_rng(seed)
    cam = FisheyeCamera(np.array([[190.0, 0.0, 200.0], [0.0, 190.0, 150.0], [0.0, 0.0, 1.0]]),
                        np.array([0.04, -0.02, 0.005, -0.001]), 400, 300)
    board = BoardSpec.parse("charuco:7x5:30:22")
    X = pose_from(rotation([0.3, 1.0, 0.2], 2.0), np.array([0.02, -0.05, 0.09]))
    Zb = pose_from(rotation([0, 0, 1], 0.4), np.array([0.5, 0.1, 0.0]))
    A, C, V = [], [], []
    for T_wc in views_of_still_board(Zb, board, 15, g):
        v = corner_view(cam, board, inv(T_wc) @ Zb, g, 0.2)
        V.append(v)
        C.append(board_pose(cam, v).T_cam_board)
        A.append(noisy_pose(T_wc @ inv(X), g, 0.5, 0.05))
    t0 = time.perf_counter()
    plain = hand_eye(A, C)
    full = hand_eye(A, C, camera=cam, views=V, sigma_t_m=0.5e-3, sigma_r_deg=0.05, sigma_px=0.2)
    dt = time.perf_counter() - t0
    pm, pd = pose_diff(plain.X, X)
    fm, fd = pose_diff(full.X, X)
    return {"closed_form_mm": pm * 1000, "closed_form_deg": pd, "bundle_mm": fm * 1000, "bundle_deg": fd,
            "solve_s": dt}


def ego_camera(seed: int) -> dict[str, float]:
    g = np.random.default_rng(seed)
    cam = PinholeCamera.from_fov(480, 360, 70.0, D=(-0.05, 0.01, 0.0, 0.0, 0.0))
    board = BoardSpec.parse("charuco:6x4:60:45")
    Z = pose_from(rotation([1.0, 0.2, 0.1], 2.3), np.array([0.8, 0.3, 0.6]))
    X = pose_from(rotation([0, 1, 0], 0.3), np.array([0.0, 0.05, 0.08]))
    A, C, V = [], [], []
    for T_cb in board_poses_in_view(board, 12, g):
        v = corner_view(cam, board, T_cb, g, 0.2)
        V.append(v)
        C.append(board_pose(cam, v).T_cam_board)
        A.append(noisy_pose(Z @ T_cb @ inv(X), g, 0.05, 0.005))
    t0 = time.perf_counter()
    res = robot_world(A, C, camera=cam, views=V)
    dt = time.perf_counter() - t0
    m, d = pose_diff(res.Z, Z)
    return {"base_camera_mm": m * 1000, "base_camera_deg": d, "rms_px": res.rms_px or 0.0, "solve_s": dt}


def latency(seed: int, delay_s: float) -> dict[str, float]:
    g = np.random.default_rng(seed)
    cam = FisheyeCamera.from_fov(320, 240, 150, D=(0.03, -0.01, 0.002, 0.0))
    board = BoardSpec.parse("charuco:5x4:60:45")
    Twb = pose_from(np.eye(3), np.array([-0.15, -0.12, 0.3]))
    r = BoardRenderer(cam, board, supersample=2)
    t_true, cams = rig_motion(6.0, 30.0, seed=seed, amplitude_deg=30)
    frames = [(int((t + delay_s + g.normal(0, 3e-4)) * 1e9), r.render(inv(T) @ Twb, g))
              for t, T in zip(t_true, cams, strict=True)]
    tp, pp = rig_motion(6.0, 72.0, seed=seed, amplitude_deg=30)
    mp, sp = pose_angular_speed((tp * 1e9).astype(np.int64), pp[:, :3, :3])
    t0 = time.perf_counter()
    rot = estimate_delay(*image_motion(frames, camera=cam), mp, sp)
    dt = time.perf_counter() - t0
    guessed = estimate_delay(*image_motion(frames, camera=guess_camera(320, 240, 150)), mp, sp)
    speed = estimate_delay(*image_motion(frames), mp, sp)
    det = board.detector()
    ts, Ts = [], []
    for t, img in frames:
        v = det.detect(img)
        if v is not None and len(v) >= 8:
            ts.append(t)
            Ts.append(board_pose(cam, v).T_cam_board)
    board_est = estimate_delay(*board_angular_speed(np.array(ts), np.array(Ts)), mp, sp)
    ms = delay_s * 1e3
    return {"flow_rotation_err_ms": abs(rot.delay_ms - ms), "guessed_lens_err_ms": abs(guessed.delay_ms - ms),
            "board_err_ms": abs(board_est.delay_ms - ms), "image_speed_err_ms": abs(speed.delay_ms - ms),
            "estimate_s": dt}


def dashboard() -> dict[str, float]:
    from egoguide.hw.testing import Scene
    from egoguide.workstation.dashboard import DashboardConfig
    from egoguide.workstation.dashboard.service import DashboardService

    svc = DashboardService(DashboardConfig(enabled=True))
    frames = list(Scene().frames(200))
    n = 0
    t0 = time.perf_counter()
    for _ in range(50):
        for k, f in enumerate(frames):
            svc.offer_frame(f"edge-{k % 4}", f)
            n += 1
    offer_us = (time.perf_counter() - t0) / n * 1e6
    t0 = time.perf_counter()
    for _ in range(50):
        svc.snapshot()
    snap_ms = (time.perf_counter() - t0) / 50 * 1e3
    return {"offer_frame_us": offer_us, "snapshot_4_rigs_ms": snap_ms}


def _agg(rows: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    return {k: {"median": float(np.median([r[k] for r in rows])), "max": float(np.max([r[k] for r in rows]))}
            for k in rows[0]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args()
    seeds = list(range(args.seeds))
    res: dict[str, Any] = {"machine": platform.platform(), "python": platform.python_version(), "seeds": len(seeds)}
    res["fisheye"] = _agg([fisheye(s) for s in seeds])
    res["handeye"] = _agg([handeye(s) for s in seeds])
    res["ego_camera"] = _agg([ego_camera(s) for s in seeds])
    res["latency"] = _agg([latency(s, d) for s in seeds for d in (0.0373, -0.0126)])
    res["dashboard"] = dashboard()
    print(f"{'scene':<12} {'quantity':<24} {'median':>10} {'worst':>10}")
    print("-" * 60)
    for scene in ("fisheye", "handeye", "ego_camera", "latency"):
        for k, v in res[scene].items():
            print(f"{scene:<12} {k:<24} {v['median']:10.4f} {v['max']:10.4f}")
    for k, v in res["dashboard"].items():
        print(f"{'dashboard':<12} {k:<24} {v:10.3f}")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(res, indent=2) + "\n")
    print(f"written to {OUT}")


if __name__ == "__main__":
    main()
