"""Fisheye intrinsics from board images rendered through a known camera model: the calibration must
recover that model; outlier views are dropped; folder, live-camera and import paths of the CLI."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from egoguide.calibration.boards import BoardError, BoardSpec, BoardView
from egoguide.calibration.fisheye import Coverage, calibrate_fisheye, tilt_class
from egoguide.calibration.importers import import_any, import_opencv, import_umi, to_umi_dict, write_opencv
from egoguide.calibration.synthetic import BoardRenderer, calibration_views
from egoguide.cli.main import main
from egoguide.common.camera_model import CalibrationError, FisheyeCamera, load_calibration

W, H = 400, 300
TRUE = FisheyeCamera(np.array([[190.0, 0.0, 201.3], [0.0, 190.8, 148.2], [0.0, 0.0, 1.0]]),
                     np.array([0.04, -0.02, 0.005, -0.001]), W, H)
BOARD = BoardSpec.parse("charuco:7x5:30:22:DICT_5X5_100")


@pytest.fixture(scope="module")
def rendered():
    """12 noisy board images through TRUE (a fresh rng: module-scoped fixtures cannot use ``rng``)."""
    g = np.random.default_rng(7)
    r = BoardRenderer(TRUE, BOARD, supersample=2)
    poses = calibration_views(TRUE, BOARD, 12, g)
    return [(f"v{i:02d}.png", r.render(T, g), T) for i, T in enumerate(poses)]


@pytest.fixture(scope="module")
def views(rendered):
    det = BOARD.detector()
    out = [(n, det.detect(img)) for n, img, _ in rendered]
    assert all(v is not None for _, v in out), "every rendered view must show the board"
    return out


def _max_model_gap(a: FisheyeCamera, b: FisheyeCamera, max_deg: float = 60.0) -> float:
    """Largest pixel distance between the two models' projections of rays within ``max_deg``."""
    th = np.radians(np.linspace(0, max_deg, 25))
    ph = np.linspace(0, 2 * np.pi, 36, endpoint=False)
    T, P = np.meshgrid(th, ph)
    rays = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], axis=-1).reshape(-1, 3)
    ua, oka = a.project(rays)
    ub, okb = b.project(rays)
    ok = oka & okb & a.in_image(ua)
    return float(np.linalg.norm(ua[ok] - ub[ok], axis=1).max())


def test_detector_finds_rendered_corners_where_the_model_puts_them(rendered, views):
    r = BoardRenderer(TRUE, BOARD)
    errs = []
    for (_n, _img, T), (_, v) in zip(rendered, views, strict=True):
        true, ok = r.project(T, v.ids)
        assert ok.all()
        errs.append(np.linalg.norm(v.image_points - true, axis=1))
    e = np.concatenate(errs)
    assert np.median(e) < 0.15 and e.max() < 1.0  # sub-pixel corners on the fisheye's distorted squares


def test_recovers_the_fisheye_that_rendered_the_views(views):
    res = calibrate_fisheye(views, (W, H))
    k, kt = res.camera.K, TRUE.K
    assert abs(k[0, 0] / kt[0, 0] - 1) < 0.01 and abs(k[1, 1] / kt[1, 1] - 1) < 0.01  # focal within 1 %
    assert abs(k[0, 2] - kt[0, 2]) < 1.5 and abs(k[1, 2] - kt[1, 2]) < 1.5
    assert res.rms_px < 0.5 and not res.dropped
    assert len(res.per_view) == len(views) and all(v.rms_px < 0.5 for v in res.per_view)
    assert _max_model_gap(res.camera, TRUE) < 1.0  # the whole model, not just K, agrees within 1 px


def test_a_bad_view_is_dropped_and_named(views):
    bad = list(views)
    n, v = bad[4]
    uv = v.image_points.copy()
    uv[:6] += 4.0  # six corners 5.7 px off: a mis-detection
    bad[4] = (n, BoardView(v.ids, uv, v.object_points))
    res = calibrate_fisheye(bad, (W, H))
    assert [d[0] for d in res.dropped] == [n] and "RMS" in res.dropped[0][1]
    assert abs(res.camera.K[0, 0] / TRUE.K[0, 0] - 1) < 0.01 and res.rms_px < 0.5
    assert "dropped " + n in res.report()


def test_too_few_views_is_a_clear_error(views):
    from egoguide.calibration.fisheye import FisheyeCalibrationError

    with pytest.raises(FisheyeCalibrationError, match="at least 5"):
        calibrate_fisheye(views[:3], (W, H))


def test_coverage_counts_regions_and_tilts(rendered, views):
    cov = Coverage(W, H)
    assert "show the board in" in cov.missing()[0]
    for (_, _, T), (_, v) in zip(rendered, views, strict=True):
        cov.add(v, T)
    assert cov.fraction > 0.8 and cov.views == len(views)
    assert sum(cov.tilts.values()) == len(views) and cov.tilts["frontal"] >= 1
    from egoguide.calibration.synthetic import pose_from, rotation

    ahead = np.array([0.0, 0.0, 0.3])
    assert tilt_class(pose_from(np.eye(3), ahead)) == "frontal"
    assert tilt_class(pose_from(rotation([0, 1, 0], np.radians(35)), ahead)) == "left/right"
    assert tilt_class(pose_from(rotation([1, 0, 0], np.radians(35)), ahead)) == "up/down"
    assert tilt_class(pose_from(rotation([1, 1, 0], np.radians(60)), ahead)) == "steep"


def test_board_strings():
    assert str(BoardSpec.parse("charuco:7x5:30:22")) == "charuco:7x5:30:22:DICT_5X5_100"
    assert BoardSpec.parse("checkerboard:9x6:25").inner == (8, 5)
    for bad in ("charuco:7x5:30", "charuco:7x5:20:22", "checkerboard:9:25", "charuco:20x20:30:22:DICT_4X4_50",
                "charuco:7x5:30:22:DICT_NOPE"):
        with pytest.raises(BoardError):
            BoardSpec.parse(bad)


def test_cli_images_folder_writes_the_file_the_edge_loads_and_exports(tmp_path, rendered, capsys):
    d = tmp_path / "imgs"
    d.mkdir()
    for n, img, _ in rendered:
        cv2.imwrite(str(d / n), img)
    cv2.imwrite(str(d / "zz_blank.png"), np.full((H, W), 120, np.uint8))  # no board: reported, skipped
    out = tmp_path / "wrist.json"
    rc = main(["calibrate", "fisheye", "--images", str(d), "--out", str(out), "--board", str(BOARD),
               "--export-umi", str(tmp_path / "umi.json"), "--export-opencv", str(tmp_path / "cv.yml")])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "zz_blank.png: no board" in text and "RMS reprojection error" in text and "per view" in text
    cal = load_calibration(out)
    assert cal.camera.model == "fisheye" and cal.name == "wrist" and cal.rms_px < 0.5
    assert abs(cal.camera.K[0, 0] / TRUE.K[0, 0] - 1) < 0.01
    assert len(cal.meta["per_view_rms_px"]) == len(rendered) and cal.meta["board"] == str(BOARD)
    # The exports read back to the same camera.
    for other in (import_umi(tmp_path / "umi.json"), import_opencv(tmp_path / "cv.yml")):
        assert np.allclose(other.camera.K, cal.camera.K, atol=1e-6) and np.allclose(other.camera.D, cal.camera.D)


def test_cli_live_camera_collects_distinct_views_with_coverage_feedback(tmp_path, rendered, capsys):
    """Through the camera registry: a video file (every view twice, so duplicates must be refused)."""
    path = tmp_path / "sweep.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (W, H), True)
    vw.set(cv2.VIDEOWRITER_PROP_QUALITY, 100)
    for _n, img, _ in rendered:
        for _ in range(2):
            vw.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    vw.release()
    out = tmp_path / "live.json"
    rc = main(["calibrate", "fisheye", "--camera", f"video://{path}?fps=60&loop=0", "--views", str(len(rendered)),
               "--timeout", "20", "--out", str(out), "--save", str(tmp_path / "kept")])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "new image region" in text and "coverage:" in text
    kept = sorted((tmp_path / "kept").glob("*.png"))
    assert len(kept) == len(rendered)  # each pose once, its duplicate refused
    cal = load_calibration(out)
    assert abs(cal.camera.K[0, 0] / TRUE.K[0, 0] - 1) < 0.01 and cal.rms_px < 0.5


UMI_GOPRO = {
    "final_reproj_error": 0.2916398582648, "fps": 59.94005994005994, "image_height": 2028, "image_width": 2704,
    "intrinsic_type": "FISHEYE",
    "intrinsics": {"aspect_ratio": 1.0029788958491257, "focal_length": 796.8544625226342,
                   "principal_pt_x": 1354.4265245977356, "principal_pt_y": 1011.4847310011687,
                   "radial_distortion_1": -0.02196117964405394, "radial_distortion_2": -0.018959717016668237,
                   "radial_distortion_3": 0.001693880829392453, "radial_distortion_4": -0.00016807228608000285,
                   "skew": 0.0},
    "nr_calib_images": 59, "stabelized": False,
}


def test_import_umi_intrinsics(tmp_path, capsys):
    p = tmp_path / "gopro_intrinsics_2_7k.json"
    p.write_text(json.dumps(UMI_GOPRO))
    cal = import_umi(p)
    f = UMI_GOPRO["intrinsics"]["focal_length"]
    assert cal.camera.model == "fisheye" and (cal.camera.width, cal.camera.height) == (2704, 2028)
    assert cal.camera.K[0, 0] == f and cal.camera.K[1, 1] == pytest.approx(f * 1.0029788958491257)
    assert cal.camera.D[0] == UMI_GOPRO["intrinsics"]["radial_distortion_1"] and cal.rms_px == pytest.approx(0.29164)
    assert import_umi(p, aspect="umi").camera.K[1, 1] == f  # as UMI's own parser reads it
    assert to_umi_dict(cal)["intrinsics"]["aspect_ratio"] == pytest.approx(1.0029788958491257)
    out = tmp_path / "wrist.json"
    assert main(["calibrate", "fisheye", "--import", str(p), "--out", str(out)]) == 0
    assert np.allclose(load_calibration(out).camera.K, cal.camera.K)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**UMI_GOPRO, "intrinsic_type": "PINHOLE_RADIAL_TANGENTIAL"}))
    assert main(["calibrate", "fisheye", "--import", str(bad), "--out", str(tmp_path / "x.json")]) == 1
    assert "only FISHEYE" in capsys.readouterr().out
    with pytest.raises(CalibrationError, match="focal_length"):
        import_umi(_write(tmp_path / "nof.json", {**UMI_GOPRO, "intrinsics": {"aspect_ratio": 1}}))


def _write(p, d):
    p.write_text(json.dumps(d))
    return p


def test_import_opencv_filestorage_yaml_xml_and_ros_camera_info(tmp_path):
    K = np.array([[301.5, 0, 322.1], [0, 300.9, 241.7], [0, 0, 1]])
    for ext in ("yml", "xml"):
        p = tmp_path / f"cam.{ext}"
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", 640)
        fs.write("image_height", 480)
        fs.write("camera_matrix", K)
        fs.write("distortion_coefficients", np.array([[0.1, -0.02, 0.001, 0.0005, 0.01]]))
        fs.write("avg_reprojection_error", 0.31)
        fs.release()
        cal = import_opencv(p)
        assert cal.camera.model == "pinhole" and np.allclose(cal.camera.K, K) and cal.camera.D.size == 5
        assert cal.rms_px == pytest.approx(0.31)
    # A fisheye written by OpenCV's sample: four coefficients are ambiguous until the model is given.
    p = tmp_path / "fe.yml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", K)
    fs.write("D", np.array([[0.05, -0.01, 0.002, 0.0]]))
    fs.release()
    with pytest.raises(CalibrationError, match="--size"):
        import_opencv(p)
    with pytest.raises(CalibrationError, match="could be fisheye"):
        import_opencv(p, size=(640, 480))
    assert import_opencv(p, model="fisheye", size=(640, 480)).camera.model == "fisheye"
    ros = tmp_path / "ost.yaml"
    ros.write_text("image_width: 640\nimage_height: 480\ncamera_name: wrist\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
                   "  data: [300.0, 0, 320, 0, 301, 240, 0, 0, 1]\ndistortion_model: equidistant\n"
                   "distortion_coefficients:\n  rows: 1\n  cols: 4\n  data: [0.1, -0.01, 0.001, 0]\n")
    cal = import_any(ros)
    assert cal.camera.model == "fisheye" and cal.name == "wrist" and cal.camera.K[1, 1] == 301
    round_trip = tmp_path / "rt.xml"
    write_opencv(round_trip, cal)
    assert np.allclose(import_opencv(round_trip).camera.D, cal.camera.D)


def test_checkerboard_views_calibrate_too():
    """A plain checkerboard (seen whole; its corner order may start from either end, which
    intrinsics do not care about)."""
    board = BoardSpec.parse("checkerboard:9x6:25")
    g = np.random.default_rng(3)
    r = BoardRenderer(TRUE, board, supersample=2)
    det = board.detector()
    views = []
    for i, T in enumerate(calibration_views(TRUE, board, 10, g, max_tilt_deg=40)):
        v = det.detect(r.render(T, g))
        if v is not None:
            assert len(v) == 40
            views.append((f"c{i}", v))
    assert len(views) >= 7
    res = calibrate_fisheye(views, (W, H))
    assert abs(res.camera.K[0, 0] / TRUE.K[0, 0] - 1) < 0.01 and res.rms_px < 0.5
