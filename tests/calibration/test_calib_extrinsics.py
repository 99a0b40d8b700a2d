"""Hand-eye (controller -> wrist camera -> tool point) and robot-world (fixed egocentric camera in the
robot base frame) on synthetic poses with a known transform plus noise, through the solvers and the CLI."""

from __future__ import annotations

import csv
import time

import numpy as np
import pytest

from egoguide.calibration.boards import BoardSpec
from egoguide.calibration.extrinsics import (
    HAND_EYE_METHODS,
    TransformFile,
    hand_eye,
    load_transform,
    robot_world,
    rotation_spread_deg,
    save_transform,
)
from egoguide.calibration.pose import board_pose, inv, make_T, pose_diff
from egoguide.calibration.synthetic import (
    BoardRenderer,
    board_poses_in_view,
    corner_view,
    noisy_pose,
    rotation,
    views_of_still_board,
)
from egoguide.cli.main import main
from egoguide.common.camera_model import (
    CalibrationError,
    CameraCalibration,
    FisheyeCamera,
    PinholeCamera,
    load_calibration,
    look_at,
    save_calibration,
)
from egoguide.common.geometry import matrix_to_quat

TOL_MM, TOL_DEG = 2.0, 0.2  # the tolerances the solvers must reach on these noisy synthetic sets

WRIST = FisheyeCamera(np.array([[190.0, 0.0, 200.0], [0.0, 190.0, 150.0], [0.0, 0.0, 1.0]]),
                      np.array([0.04, -0.02, 0.005, -0.001]), 400, 300)
EGO = PinholeCamera.from_fov(480, 360, 70.0, D=(-0.05, 0.01, 0.0, 0.0, 0.0))
X_CTRL_CAM = make_T(rotation([0.3, 1.0, 0.2], 2.0), np.array([0.02, -0.05, 0.09]))  # T_controller_camera
T_WORLD_BOARD = make_T(rotation([0, 0, 1], 0.4), np.array([0.5, 0.1, 0.0]))
T_BASE_CAM = make_T(rotation([1.0, 0.2, 0.1], 2.3), np.array([0.8, 0.3, 0.6]))
T_TOOL_BOARD = make_T(rotation([0, 1, 0], 0.3), np.array([0.0, 0.05, 0.08]))


def _wrist_poses(board, g, n):
    return views_of_still_board(T_WORLD_BOARD, board, n, g)


def test_hand_eye_recovers_the_controller_to_camera_transform_with_noisy_poses(rng):
    board = BoardSpec.parse("charuco:7x5:30:22")
    A, C, V = [], [], []
    for T_wc in _wrist_poses(board, rng, 15):
        v = corner_view(WRIST, board, inv(T_wc) @ T_WORLD_BOARD, rng, 0.2)  # 0.2 px corner noise
        V.append(v)
        C.append(board_pose(WRIST, v).T_cam_board)
        A.append(noisy_pose(T_wc @ inv(X_CTRL_CAM), rng, 0.5, 0.05))  # Quest-like tracking noise
    res = hand_eye(A, C, camera=WRIST, views=V, sigma_t_m=0.5e-3, sigma_r_deg=0.05, sigma_px=0.2)
    mm, deg = pose_diff(res.X, X_CTRL_CAM)
    assert mm * 1000 < TOL_MM and deg < TOL_DEG, (mm * 1000, deg, res.table())
    zm, zd = pose_diff(res.Z, T_WORLD_BOARD)
    assert zm * 1000 < TOL_MM and zd < TOL_DEG
    names = {m.method for m in res.methods}
    assert set(HAND_EYE_METHODS) <= names and any(n.startswith("refined") for n in names)
    assert res.method.startswith("bundle adjustment") and res.rms_px < 0.35 and len(res.per_pose) == 15
    assert "<- chosen" in res.table()
    # The closed-form answer alone (no images: pose consistency) is within a few tenths of a degree.
    plain = hand_eye(A, C)
    best = min((m for m in plain.methods if m.ok), key=lambda m: m.score)
    assert plain.method == best.method and pose_diff(plain.X, X_CTRL_CAM)[1] < 1.0


def test_robot_world_recovers_the_ego_camera_in_the_base_frame(rng):
    board = BoardSpec.parse("charuco:6x4:60:45")
    A, C, V = [], [], []
    for T_cb in board_poses_in_view(board, 12, rng):
        v = corner_view(EGO, board, T_cb, rng, 0.2)
        V.append(v)
        C.append(board_pose(EGO, v).T_cam_board)
        A.append(noisy_pose(T_BASE_CAM @ T_cb @ inv(T_TOOL_BOARD), rng, 0.05, 0.005))  # arm repeatability
    res = robot_world(A, C, camera=EGO, views=V)
    mm, deg = pose_diff(res.Z, T_BASE_CAM)
    assert mm * 1000 < TOL_MM and deg < TOL_DEG, (mm * 1000, deg, res.table())
    xm, xd = pose_diff(res.X, T_TOOL_BOARD)
    assert xm * 1000 < TOL_MM and xd < 2 * TOL_DEG
    assert res.rms_px is not None and res.rms_px < 0.5
    names = {m.method for m in res.methods}
    assert {"robot-world shah", "robot-world li", "eye-to-hand tsai"} <= names
    # Without images the pose-consistency solution is still close.
    res2 = robot_world(A, C)
    assert pose_diff(res2.Z, T_BASE_CAM)[0] < 0.01


def test_rotation_spread_flags_motion_about_one_axis(rng):
    one_axis = [make_T(rotation([0, 0, 1], a), rng.normal(size=3)) for a in np.linspace(0, 1.2, 8)]
    biggest, second = rotation_spread_deg(one_axis)
    assert biggest > 60 and second < 1.0
    varied = [make_T(rotation(rng.normal(size=3), rng.uniform(0.3, 1.0)), np.zeros(3)) for _ in range(8)]
    assert rotation_spread_deg(varied)[1] > 10


def test_transform_files_round_trip_and_refuse_bad_ones(tmp_path):
    p = save_transform(tmp_path / "t.json", TransformFile("controller", "tool", X_CTRL_CAM, meta={"a": 1}))
    tf = load_transform(p, "controller", "tool")
    assert np.allclose(tf.T, X_CTRL_CAM) and tf.meta == {"a": 1}
    assert np.allclose(load_transform(p, "tool", "controller").T, inv(X_CTRL_CAM))
    with pytest.raises(CalibrationError, match="not T_base_camera"):
        load_transform(p, "base", "camera")
    bad = tmp_path / "bad.json"
    bad.write_text(p.read_text().replace('"T": [', '"T": [[2, 0, 0, 0], '))
    with pytest.raises(CalibrationError):
        load_transform(bad)


def _write_folder(d, images, poses):
    import cv2

    d.mkdir()
    with (d / "poses.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["name", "x", "y", "z", "qx", "qy", "qz", "qw"])
        for k, (img, T) in enumerate(zip(images, poses, strict=True)):
            name = f"{k:04d}.png"
            cv2.imwrite(str(d / name), img)
            w.writerow([name, *T[:3, 3], *matrix_to_quat(T[:3, :3])])


def test_cli_handeye_on_rendered_views_writes_the_controller_to_tool_transform(tmp_path, rng, capsys):
    board = BoardSpec.parse("charuco:7x5:30:22")
    r = BoardRenderer(WRIST, board, supersample=2)
    images, poses = [], []
    for T_wc in _wrist_poses(board, rng, 14):
        images.append(r.render(inv(T_wc) @ T_WORLD_BOARD, rng))
        poses.append(noisy_pose(T_wc @ inv(X_CTRL_CAM), rng, 0.5, 0.05))
    _write_folder(tmp_path / "rec", images, poses)
    save_calibration(tmp_path / "wrist.json", CameraCalibration(WRIST, name="wrist"))
    cam_to_tool = make_T(np.eye(3), np.array([0.0, 0.03, 0.16]))
    out = tmp_path / "handeye.json"
    rc = main(["calibrate", "handeye", "--intrinsics", str(tmp_path / "wrist.json"), "--frames", str(tmp_path / "rec"),
               "--board", str(board), "--camera-to-tool", "0,0.03,0.16", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "14 usable views" in text and "<- chosen" in text and "T_controller_tool" in text
    tf = load_transform(out, "controller", "tool")
    mm, deg = pose_diff(tf.T, X_CTRL_CAM @ cam_to_tool)
    assert mm * 1000 < TOL_MM and deg < TOL_DEG, (mm * 1000, deg)
    assert np.allclose(tf.meta["T_controller_camera"], tf.T @ inv(cam_to_tool), atol=1e-9)


def test_cli_ego_camera_writes_the_camera_pose_in_the_base_frame(tmp_path, rng, capsys):
    board = BoardSpec.parse("charuco:6x4:60:45")
    r = BoardRenderer(EGO, board, supersample=2)
    images, poses = [], []
    for T_cb in board_poses_in_view(board, 12, rng):
        images.append(r.render(T_cb, rng))
        poses.append(noisy_pose(T_BASE_CAM @ T_cb @ inv(T_TOOL_BOARD), rng, 0.05, 0.005))
    _write_folder(tmp_path / "rec", images, poses)
    save_calibration(tmp_path / "ego.json", CameraCalibration(EGO, name="ego"))
    out = tmp_path / "ego_extrinsics.json"
    rc = main(["calibrate", "ego-camera", "--intrinsics", str(tmp_path / "ego.json"), "--frames",
               str(tmp_path / "rec"), "--board", str(board), "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    cal = load_calibration(out)
    assert cal.ref == "base" and cal.name == "ego" and np.allclose(cal.camera.K, EGO.K)
    mm, deg = pose_diff(cal.T_ref_cam, T_BASE_CAM)
    assert mm * 1000 < TOL_MM and deg < TOL_DEG, (mm * 1000, deg, text)
    assert cal.meta["extrinsics"]["rms_px"] < 0.6 and "bundle" in cal.meta["extrinsics"]["method"]


def test_cli_refuses_a_checkerboard_for_extrinsics(tmp_path, capsys):
    save_calibration(tmp_path / "w.json", CameraCalibration(WRIST))
    (tmp_path / "rec").mkdir()
    rc = main(["calibrate", "handeye", "--intrinsics", str(tmp_path / "w.json"), "--frames", str(tmp_path / "rec"),
               "--board", "checkerboard:9x6:25", "--out", str(tmp_path / "o.json")])
    assert rc == 2 and "ChArUco" in capsys.readouterr().out


class _BoardOnRobotCamera:
    """Emulates the fixed egocentric camera looking at a board on the simulated robot's tool: each
    frame renders the board where the robot holds it now (the physical camera is what it stands in for)."""

    backend = "emulated-ego"
    url = "emulated-ego://"
    width, height, fps = EGO.width, EGO.height, 20.0

    def __init__(self, robot, board, T_base_cam, T_tool_board) -> None:
        self.robot, self.board = robot, board
        self.T_cam_base, self.T_tool_board = inv(T_base_cam), T_tool_board
        self.r = BoardRenderer(EGO, board, supersample=2)
        self.g = np.random.default_rng(5)
        self.n = 0

    def open(self) -> None:
        self._next = time.monotonic()

    def read(self, timeout: float = 1.0):
        import cv2

        from egoguide.hw.camera import CameraFrame

        time.sleep(max(0.0, self._next - time.monotonic()))
        self._next = time.monotonic() + 1 / self.fps
        s = self.robot.get_state()  # the "exposure": the frame is stamped with this moment
        img = self.r.render(self.T_cam_base @ s.tcp_matrix @ self.T_tool_board, self.g)
        self.n += 1
        return CameraFrame(s.t_ns, cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), self.n)

    def close(self) -> None:
        pass


def test_cli_ego_camera_live_capture_with_the_simulated_robot(tmp_path, rng, capsys):
    """The person moves the robot between prompts (here: the prompt callback streams setpoints to the
    simulated arm until it arrives); the tool reads the robot's pose and takes a fresh image each time."""
    from argparse import Namespace

    from egoguide.calibration.cli import cmd_ego_camera
    from egoguide.hw.robot import make_robot
    from egoguide.sim.world import ROBOT_HOME, tool_rotation

    board = BoardSpec.parse("charuco:6x4:60:45")
    home = make_T(tool_rotation(np.pi / 2, 0.0), np.array(ROBOT_HOME) + [0.1, 0.0, 0.1])
    # A camera 0.7 m from the home pose, looking at it; the board mounted facing the camera there.
    T_base_cam = look_at(home[:3, 3] + [-0.35, -0.55, 0.3], home[:3, 3], up=(0, 0, 1.0))
    R_face = T_base_cam[:3, :3]
    T_tool_board = inv(home) @ make_T(R_face, home[:3, 3] - R_face @ board.centre)
    robot = make_robot("sim", {"max_speed_m_s": 2.0, "max_speed_rad_s": 6.0})
    cam = _BoardOnRobotCamera(robot, board, T_base_cam, T_tool_board)
    targets = [home] + [make_T(rotation(rng.normal(size=3), np.radians(rng.uniform(12, 25))) @ home[:3, :3],
                               home[:3, 3] + rng.uniform(-0.05, 0.05, 3)) for _ in range(9)]

    def move(prompt: str) -> str:
        T = targets[len(asked)]
        asked.append(prompt)
        end = time.monotonic() + 5
        while time.monotonic() < end:
            robot.send_target(T, 0.05)
            mm, deg = pose_diff(robot.get_state().tcp_matrix, T)
            if mm < 1e-5 and deg < 1e-3:
                break
            time.sleep(0.01)
        time.sleep(0.1)  # settle, as a person would
        return ""

    asked: list[str] = []
    save_calibration(tmp_path / "ego.json", CameraCalibration(EGO, name="ego"))
    args = Namespace(intrinsics=str(tmp_path / "ego.json"), board=str(board), out=str(tmp_path / "out.json"),
                     robot=None, robot_config=None, camera=None, poses=len(targets), max_views=60,
                     max_view_rms=1.5, save=None, frames=None, log=None, listen=None, still_deg_s=1e9,
                     still_m_s=1e9)
    rc = cmd_ego_camera(args, ask=move, robot=robot, camera=cam)
    text = capsys.readouterr().out
    assert rc == 0, text
    assert len(asked) == len(targets) and text.count("captured") == len(targets), text
    cal = load_calibration(tmp_path / "out.json")
    mm, deg = pose_diff(cal.T_ref_cam, T_base_cam)
    assert mm * 1000 < TOL_MM and deg < TOL_DEG, (mm * 1000, deg, text)
