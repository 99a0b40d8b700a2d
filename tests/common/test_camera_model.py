"""Camera models against OpenCV, and the calibration file format."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from egoguide.common.camera_model import (
    CalibrationError,
    CameraCalibration,
    FisheyeCamera,
    PinholeCamera,
    camera_from_dict,
    load_calibration,
    load_camera,
    look_at,
    save_calibration,
)


def _front_points(rng, n=2000, spread=1.5):
    p = rng.normal(size=(n, 3)) * [spread, spread, 1.0]
    p[:, 2] = np.abs(p[:, 2]) + 0.05
    return p


FISHEYES = [  # K, D, image size
    (np.array([[300.0, 0.0, 320.0], [0, 300.0, 240.0], [0, 0, 1]]), np.array([0.0, 0.0, 0.0, 0.0]), (640, 480)),
    (np.array([[287.3, 0.0, 321.7], [0, 289.1, 242.2], [0, 0, 1]]), np.array([0.05, -0.02, 0.01, -0.003]),
     (640, 480)),
    (np.array([[412.0, 2.06, 640.3], [0, 410.5, 361.8], [0, 0, 1]]), np.array([-0.013, 0.02, -0.011, 0.002]),
     (1280, 720)),
]


@pytest.mark.parametrize("K,D,size", FISHEYES)
def test_fisheye_projection_matches_cv2(K, D, size, rng):
    cam = FisheyeCamera(K, D, *size)
    pts = _front_points(rng)
    uv, ok = cam.project(pts)
    ref, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D,
                                       alpha=K[0, 1] / K[0, 0])
    ref = ref.reshape(-1, 2)
    assert ok.mean() > 0.99
    assert np.abs(uv[ok] - ref[ok]).max() < 1e-6


@pytest.mark.parametrize("K,D,size", FISHEYES)
def test_fisheye_unprojection_matches_cv2_and_round_trips(K, D, size, rng):
    cam = FisheyeCamera(K, D, *size)
    uv = rng.uniform([0, 0], size, size=(500, 2))
    rays, ok = cam.unproject(uv)
    assert ok.all()
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0)
    back, ok2 = cam.project(rays)
    assert ok2.all() and np.abs(back - uv).max() < 1e-6
    if K[0, 1] != 0:
        return  # cv2.fisheye.undistortPoints ignores skew (unlike its projectPoints): no reference
    und = cv2.fisheye.undistortPoints(uv.reshape(-1, 1, 2), K, D,
                                      criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12))
    und = und.reshape(-1, 2)
    front = rays[:, 2] > 0.05
    assert np.abs(rays[front, :2] / rays[front, 2:] - und[front]).max() < 1e-6


def test_fisheye_beyond_ninety_degrees_and_limit():
    # A very wide lens: pixels in the corners look more than 90° off-axis. atan2 keeps them right
    # (OpenCV's atan(r) would fold such a point to the front).
    cam = FisheyeCamera.from_fov(480, 480, 190.0)
    ray = np.array([math.sin(math.radians(95)), 0.0, math.cos(math.radians(95))])
    uv, ok = cam.project(ray)
    assert ok and uv[0] > 479  # 95° lies just outside the 190° lens' image edge (95°)... by design
    back, ok = cam.unproject(uv)
    assert ok and np.allclose(back, ray, atol=1e-9)
    # A lens whose polynomial turns over: beyond the turning point nothing is valid.
    bent = FisheyeCamera(np.array([[200.0, 0, 240], [0, 200, 240], [0, 0, 1]]), [-0.2, 0, 0, 0], 480, 480)
    limit = bent.ray_angle_limit()
    assert 0.5 < limit < 1.4
    _, ok = bent.project(np.array([[math.sin(limit + 0.05), 0, math.cos(limit + 0.05)]]))
    assert not ok[0]


@pytest.mark.parametrize("D", [
    np.zeros(0),
    np.array([-0.21, 0.05, 0.001, -0.0015]),
    np.array([-0.28, 0.09, -0.0007, 0.0012, -0.015]),
    np.array([0.12, -0.03, 0.0009, -0.0004, 0.002, 0.35, -0.02, 0.006]),
])
def test_pinhole_projection_matches_cv2(D, rng):
    K = np.array([[612.5, 0.0, 322.4], [0.0, 610.2, 238.9], [0.0, 0.0, 1.0]])
    cam = PinholeCamera(K, D, 640, 480)
    z = rng.uniform(0.2, 3.0, 2000)
    pts = np.stack([rng.uniform(-1.2, 1.2, 2000) * z, rng.uniform(-0.9, 0.9, 2000) * z, z], axis=1)
    uv, ok = cam.project(pts)
    ref, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D if D.size else None)
    ref = ref.reshape(-1, 2)
    assert ok.all()
    assert np.abs(uv - ref).max() < 1e-6
    # Unprojection: exact inverse over the whole image, and the same as cv2.undistortPointsIter.
    g = cam.pixel_grid()[::16, ::16].reshape(-1, 2)
    rays, okr = cam.unproject(g)
    assert okr.all()
    back, _ = cam.project(rays)
    assert np.abs(back - g).max() < 1e-6
    und = cv2.undistortPoints(g.reshape(-1, 1, 2), K, D if D.size else None, None, None, None,
                              (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)).reshape(-1, 2)
    assert np.abs(rays[:, :2] / rays[:, 2:] - und).max() < 1e-6


def test_pinhole_points_behind_are_invalid():
    cam = PinholeCamera.from_fov(640, 480, 90)
    _, ok = cam.project(np.array([[0.1, 0.1, -1.0], [0.1, 0.1, 1.0], [0, 0, 0]]))
    assert ok.tolist() == [False, True, False]


@pytest.mark.parametrize("cam", [
    FisheyeCamera(*FISHEYES[2][:2], 1280, 720),
    PinholeCamera(np.array([[612.5, 0.0, 322.4], [0.0, 610.2, 238.9], [0.0, 0.0, 1.0]]),
                  np.array([-0.2, 0.05, 0.001, -0.0015]), 640, 480),
])
def test_resized_and_cropped_follow_the_image(cam, rng):
    pts = _front_points(rng, 200, spread=0.3)
    uv, ok = cam.project(pts)
    small = cam.resized(96, 72)
    uvs, oks = small.project(pts)
    sx, sy = 96 / cam.width, 72 / cam.height
    # Resizing an image maps pixel centres as (u + 0.5)·s − 0.5.
    expect = np.stack([(uv[:, 0] + 0.5) * sx - 0.5, (uv[:, 1] + 0.5) * sy - 0.5], axis=1)
    assert np.abs(uvs[ok] - expect[ok]).max() < 1e-9
    crop = cam.cropped(10, 20, 300, 200)
    uvc, _ = crop.project(pts)
    assert np.allclose(uvc, uv - [10, 20])


def test_pixel_rays_are_the_unprojected_pixel_centres():
    cam = FisheyeCamera(*FISHEYES[1][:2], 640, 480).resized(64, 48)
    rays, ok = cam.pixel_rays()
    assert rays.shape == (48, 64, 3) and ok.all()
    uv, _ = cam.project(rays.reshape(-1, 3))
    assert np.abs(uv - cam.pixel_grid().reshape(-1, 2)).max() < 1e-6
    assert cam.pixel_rays()[0] is rays  # computed once


def test_look_at_points_the_optical_axis():
    T = look_at(np.array([0.0, -0.5, 0.7]), np.array([0.4, 0.1, 0.0]))
    cam = PinholeCamera.from_fov(101, 101, 60)
    uv, ok = cam.project_world(np.array([0.4, 0.1, 0.0]), T)
    assert ok and np.allclose(uv, [50, 50])
    # Image "up" is world up: a point above the target lands higher in the image (smaller v).
    uv2, _ = cam.project_world(np.array([0.4, 0.1, 0.1]), T)
    assert uv2[1] < 50


def test_calibration_round_trip(tmp_path):
    cam = FisheyeCamera(*FISHEYES[2][:2], 1280, 720)
    T = look_at(np.array([0.0, -0.04, -0.08]), np.array([0.0, 0.0, 0.1]))
    cal = CameraCalibration(cam, name="wrist", rms_px=0.23, T_ref_cam=T, ref="tool",
                            created="2025-01-31T12:00:00Z", meta={"views": 41})
    p = save_calibration(tmp_path / "wrist.json", cal)
    back = load_calibration(p)
    assert back.name == "wrist" and back.rms_px == 0.23 and back.ref == "tool" and back.meta == {"views": 41}
    assert np.array_equal(back.camera.K, cam.K) and np.array_equal(back.camera.D, cam.D)
    assert np.allclose(back.T_ref_cam, T)
    assert isinstance(load_camera(p), FisheyeCamera)
    # A pinhole file written by hand in the documented format loads too.
    (tmp_path / "head.json").write_text(json.dumps({
        "format": "egoguide-camera", "version": 1, "model": "pinhole", "width": 640, "height": 480,
        "K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]], "D": [-0.1, 0.01, 0, 0, 0], "future_key": 1}))
    head = load_camera(tmp_path / "head.json")
    assert isinstance(head, PinholeCamera) and head.D.size == 5


GOOD = {"format": "egoguide-camera", "version": 1, "model": "fisheye", "width": 640, "height": 480,
        "K": [[300, 0, 320], [0, 300, 240], [0, 0, 1]], "D": [0.01, 0, 0, 0]}


@pytest.mark.parametrize("change,field", [
    ({"format": "opencv"}, "format"),
    ({"version": 2}, "version"),
    ({"model": "orthographic"}, "model"),
    ({"K": [[300, 0, 320], [0, 300, 240]]}, "K"),
    ({"K": [[-300, 0, 320], [0, 300, 240], [0, 0, 1]]}, "focal"),
    ({"K": [[300, 0, 320], [0, 300, 240], [0, 0, 2]]}, "K"),
    ({"D": [0.1, 0.2]}, "D"),
    ({"D": [float("nan"), 0, 0, 0]}, "D"),
    ({"width": 0}, "size"),
    ({"width": "640"}, "width"),
    ({"T_ref_cam": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "T_ref_cam"),
    ({"model": "pinhole", "K": [[300, 1, 320], [0, 300, 240], [0, 0, 1]], "D": []}, "skew"),
])
def test_bad_calibration_files_name_the_field(tmp_path, change, field):
    d = dict(GOOD)
    d.update(change)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(d))
    with pytest.raises(CalibrationError) as e:
        load_calibration(p)
    assert field in str(e.value) and str(p) in str(e.value)


def test_unreadable_calibration_files(tmp_path):
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(tmp_path / "missing.json")
    p = tmp_path / "garbage.json"
    p.write_bytes(b"\xff\xfe{not json")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        load_calibration(p)
    big = tmp_path / "big.json"
    big.write_text(" " * (1 << 20) + json.dumps(GOOD))
    with pytest.raises(CalibrationError, match="bytes"):
        load_calibration(big)
    with pytest.raises(CalibrationError, match="missing"):
        camera_from_dict({k: v for k, v in GOOD.items() if k != "D"})
