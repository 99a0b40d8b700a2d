"""``egoguide calibrate``: gripper (calibration/gripper.py), fisheye, handeye, ego-camera, latency.

Only argparse is imported at module level, so ``egoguide --help`` stays fast on a Pi; each handler
imports OpenCV and the maths it needs.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)
Out = Callable[[str], None]

DEFAULT_BOARD = "charuco:7x5:30:22:DICT_5X5_100"
BOARD_HELP = ("calibration board: charuco:SXxSY:SQUARE_MM:MARKER_MM[:DICT] or checkerboard:SXxSY:SQUARE_MM "
              f"(default {DEFAULT_BOARD}; `--print-board FILE.png` writes it for printing)")


def _size(text: str) -> tuple[int, int]:
    w, sep, h = text.lower().partition("x")
    if not sep or not w.isdigit() or not h.isdigit():
        raise argparse.ArgumentTypeError(f"expected WxH, got {text!r}")
    return int(w), int(h)


def _add_source(p: argparse.ArgumentParser, what: str) -> None:
    g = p.add_argument_group("recording (one of)")
    g.add_argument("--frames", metavar="DIR", help=f"a folder of images with frames.csv/poses.csv ({what}); "
                   "see docs/calibration.md")
    g.add_argument("--log", metavar="FILE", help="a workstation session log (.lcmlog): its EdgeFrames")
    g.add_argument("--listen", metavar="URL", help="receive EdgeFrames live, e.g. udp://?bind=0.0.0.0:7720 "
                   "(the workstation's port: stop the daemon first)")
    g.add_argument("--duration", type=float, default=30.0, help="with --listen: seconds to record (default 30)")
    g.add_argument("--rig", help="only EdgeFrames from this edge (sender id)")
    g.add_argument("--key-file", help="HMAC key of the links (for --log/--listen with authentication)")
    g.add_argument("--save", metavar="DIR", help="also write the frames used to DIR (folder layout)")


def _frames(args: argparse.Namespace, view: str = "wrist") -> list[Any]:
    from egoguide.calibration.sources import frames_from_dir, frames_from_listen, frames_from_log
    from egoguide.protocol import load_key

    key = load_key(args.key_file) if getattr(args, "key_file", None) else None
    chosen = [x for x in ("frames", "log", "listen") if getattr(args, x, None)]
    if len(chosen) != 1:
        raise SystemExit("give exactly one of --frames, --log, --listen")
    if args.frames:
        return frames_from_dir(args.frames)
    if args.log:
        return list(frames_from_log(args.log, view=view, rig=args.rig, key=key))
    return frames_from_listen(args.listen, args.duration, view=view, key=key, rig=args.rig)


def _intrinsics(path: str, out: Out) -> Any:
    from egoguide.calibration.importers import import_any
    from egoguide.common.camera_model import CameraCalibration

    cal: CameraCalibration = import_any(path)
    out(f"intrinsics: {cal.camera!r} from {path}")
    return cal


def _board(text: str) -> Any:
    from egoguide.calibration.boards import BoardError, BoardSpec

    try:
        return BoardSpec.parse(text)
    except BoardError as e:
        raise SystemExit(f"error: {e}") from None


def _print_board(board: Any, path: str, out: Out) -> None:
    import cv2

    dpi = 300
    px_per_square = int(round(board.square_m / 0.0254 * dpi))
    img = board.image(px_per_square, margin_px=px_per_square // 2)
    cv2.imwrite(path, img)
    w, h = board.size_m
    out(f"wrote {path}: {board} — print at {dpi} dpi without scaling (board {w * 1000:.0f} × {h * 1000:.0f} mm); "
        "measure a square after printing and give its real size if it differs")


# =================================================================================================
# fisheye
# =================================================================================================
def add_fisheye(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "fisheye", help="wrist camera intrinsics (OpenCV fisheye model) from board views",
        description="Intrinsics of a fisheye camera from ChArUco or checkerboard views: a folder of images "
                    "(--images), or the live camera (--camera, with coverage feedback while you move the "
                    "board), or an existing file from UMI or OpenCV (--import). Writes the calibration file the "
                    "edge and the policy load (egoguide-camera JSON).")
    src = p.add_argument_group("source (one of)")
    src.add_argument("--images", metavar="DIR", help="a folder of board images")
    src.add_argument("--camera", metavar="URL", help="the live camera, e.g. v4l2:///dev/video0?width=640&height=480")
    src.add_argument("--import", dest="import_file", metavar="FILE",
                     help="UMI intrinsics JSON, or an OpenCV FileStorage / ROS camera_info YAML or XML")
    p.add_argument("--out", "-o", metavar="FILE", help="calibration file to write (JSON)")
    p.add_argument("--name", default="wrist", help="camera name stored in the file (default wrist)")
    p.add_argument("--board", default=DEFAULT_BOARD, help=BOARD_HELP)
    p.add_argument("--print-board", metavar="PNG", help="write the board as a printable image and exit")
    p.add_argument("--views", type=int, default=20, help="live: views to collect (default 20)")
    p.add_argument("--until-covered", action="store_true",
                   help="live: after --views, keep collecting (up to 3×) until every image region and both tilt "
                        "directions are covered")
    p.add_argument("--timeout", type=float, default=300.0, help="live: stop collecting after this many seconds")
    p.add_argument("--min-shift", type=float, default=25.0,
                   help="live: a view is new when its corners moved this many pixels from every kept view")
    p.add_argument("--min-sharpness", type=float, default=20.0, help="live: skip blurred frames (Laplacian variance)")
    p.add_argument("--fov", type=float, default=150.0,
                   help="live: rough horizontal field of view (degrees) for tilt feedback before calibrating")
    p.add_argument("--save", metavar="DIR", help="live: keep the captured views as PNGs in DIR")
    p.add_argument("--min-views", type=int, default=5, help="fewest views to keep when dropping outliers")
    p.add_argument("--max-view-rms", type=float, default=1.0, help="views above this RMS (px) may be dropped")
    p.add_argument("--outlier-factor", type=float, default=3.0,
                   help="... and above this multiple of the median view RMS (default 3)")
    p.add_argument("--model", choices=("fisheye", "pinhole"), help="--import: the model, where the file is silent")
    p.add_argument("--size", type=_size, help="--import: image size WxH, where the file is silent")
    p.add_argument("--aspect", choices=("file", "umi"), default="file",
                   help="--import of UMI JSON: 'file' honours its aspect_ratio (fy = f·aspect), 'umi' reads it "
                        "as UMI's parser does (fy = fx)")
    p.add_argument("--export-umi", metavar="FILE", help="also write the result in UMI's intrinsics JSON")
    p.add_argument("--export-opencv", metavar="FILE", help="also write it as OpenCV FileStorage (.yml/.xml)")
    p.set_defaults(func=cmd_fisheye)


def cmd_fisheye(args: argparse.Namespace, out: Out = print) -> int:
    from egoguide.calibration.fisheye import FisheyeCalibrationError
    from egoguide.common.camera_model import CalibrationError, save_calibration

    board = _board(args.board)
    if args.print_board:
        _print_board(board, args.print_board, out)
        return 0
    chosen = [x for x in ("images", "camera", "import_file") if getattr(args, x)]
    if len(chosen) != 1:
        out("error: give exactly one of --images, --camera, --import")
        return 2
    if not args.out:
        out("error: --out FILE is required")
        return 2
    try:
        if args.import_file:
            from egoguide.calibration.importers import import_any

            cal = import_any(args.import_file, model=args.model, size=args.size, aspect=args.aspect)
            cal.name = cal.name or args.name
            cal.created = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
            out(f"imported {cal.camera!r}" + (f", RMS {cal.rms_px:.3f} px" if cal.rms_px is not None else ""))
        else:
            views, size = (_fisheye_images(args, board, out) if args.images else _fisheye_live(args, board, out))
            res = _fisheye_solve(args, views, size, out)
            cal = res.calibration(args.name, {"board": str(board), "source": args.images or args.camera})
        save_calibration(args.out, cal)
        out(f"written to {args.out}")
        _exports(args, cal, out)
    except (CalibrationError, FisheyeCalibrationError) as e:
        out(f"error: {e}")
        return 1
    return 0


def _exports(args: argparse.Namespace, cal: Any, out: Out) -> None:
    import json

    from egoguide.calibration.importers import to_umi_dict, write_opencv

    if args.export_umi:
        Path(args.export_umi).write_text(json.dumps(to_umi_dict(cal), indent=4) + "\n")
        out(f"UMI intrinsics written to {args.export_umi}")
    if args.export_opencv:
        write_opencv(args.export_opencv, cal)
        out(f"OpenCV FileStorage written to {args.export_opencv}")


def _fisheye_images(args: argparse.Namespace, board: Any, out: Out) -> tuple[list[Any], tuple[int, int]]:
    from egoguide.calibration.sources import frames_from_dir
    from egoguide.common.camera_model import CalibrationError

    frames = frames_from_dir(args.images)
    if not frames:
        raise CalibrationError(f"{args.images}: no images")
    det = board.detector()
    views = []
    size = None
    for f in frames:
        img = f.load(grey=True)
        if img is None:
            out(f"  {f.name}: cannot read, skipped")
            continue
        s = (img.shape[1], img.shape[0])
        if size is None:
            size = s
        elif s != size:
            raise CalibrationError(f"{f.name} is {s[0]}x{s[1]}, the others {size[0]}x{size[1]}: one size per calibration")
        v = det.detect(img)
        if v is None:
            out(f"  {f.name}: no board")
            continue
        views.append((f.name, v))
    out(f"{len(views)} of {len(frames)} images show the board")
    assert size is not None
    return views, size


def _fisheye_live(args: argparse.Namespace, board: Any, out: Out) -> tuple[list[Any], tuple[int, int]]:
    import cv2

    from egoguide.calibration.fisheye import Coverage, accept_view, guess_camera, rough_pose, sharpness
    from egoguide.common.camera_model import CalibrationError
    from egoguide.common.registry import DeviceError
    from egoguide.hw.camera import CameraStream, open_camera

    try:
        stream = CameraStream(open_camera(args.camera)).start()
    except DeviceError as e:
        raise CalibrationError(f"cannot use the camera: {e}") from None
    det = board.detector()
    views: list[tuple[str, Any]] = []
    kept: list[Any] = []
    size = None
    cov = guess = None
    save = Path(args.save) if args.save else None
    if save:
        save.mkdir(parents=True, exist_ok=True)
    out(f"move the board slowly through the whole image, at different tilts; collecting {args.views} views "
        "(Ctrl-C to stop early)")
    end = time.monotonic() + args.timeout
    last_hint = 0.0
    try:
        while time.monotonic() < end:
            fr = stream.get(timeout=0.5)
            if fr is None:
                continue
            grey = cv2.cvtColor(fr.image, cv2.COLOR_BGR2GRAY) if fr.image.ndim == 3 else fr.image
            if size is None:
                size = (grey.shape[1], grey.shape[0])
                cov = Coverage(*size)
                guess = guess_camera(size[0], size[1], args.fov)
            assert cov is not None and guess is not None
            if (grey.shape[1], grey.shape[0]) != size:
                continue
            v = det.detect(grey)
            if v is None or sharpness(grey) < args.min_sharpness or not accept_view(v, kept, args.min_shift):
                if time.monotonic() - last_hint > 5.0 and views:
                    last_hint = time.monotonic()
                    out("  still needed: " + ("; ".join(cov.missing()) or "more views anywhere"))
                continue
            name = f"view{len(views):03d}.png"
            kept.append(v)
            views.append((name, v))
            added = cov.add(v, rough_pose(guess, v))
            if save:
                cv2.imwrite(str(save / name), fr.image)
            out(f"  {name}: {len(v)} corners" + (f", {', '.join(added)}" if added else "")
                + f" | {cov.summary()}")
            if len(views) >= args.views and (not args.until_covered or cov.good_enough(min_views=args.views)):
                break
            if len(views) >= 3 * args.views:
                break
    except KeyboardInterrupt:
        out("stopped")
    finally:
        stream.stop()
    if size is None:
        raise CalibrationError("the camera delivered no frame")
    if cov is not None:
        out(cov.grid())
        miss = cov.missing()
        if miss:
            out("coverage is incomplete (" + "; ".join(miss) + "): the edges of the image may be poorly calibrated")
    return views, size


def _fisheye_solve(args: argparse.Namespace, views: list[Any], size: tuple[int, int], out: Out) -> Any:
    from egoguide.calibration.fisheye import Coverage, calibrate_fisheye, fov_deg

    res = calibrate_fisheye(views, size, min_views=args.min_views, max_view_rms_px=args.max_view_rms,
                            outlier_factor=args.outlier_factor)
    cov = Coverage(*size)
    for name, v in views:
        if name in res.poses:
            cov.add(v, res.poses[name])
    res.coverage = cov
    out(res.report())
    h, v = fov_deg(res.camera)
    out(f"field of view {h:.1f}° × {v:.1f}° (through the centre lines)")
    if res.rms_px > 1.0:
        out("warning: RMS above 1 px: check the board's printed size, focus and motion blur")
    return res


# =================================================================================================
# hand-eye
# =================================================================================================
def _floats(text: str, n: tuple[int, ...]) -> list[float]:
    try:
        v = [float(x) for x in text.replace(" ", "").split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if len(v) not in n:
        raise argparse.ArgumentTypeError(f"expected {' or '.join(map(str, n))} numbers, got {len(v)}")
    return v


def _offset(text: str) -> list[float]:
    return _floats(text, (3, 6))


def add_handeye(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "handeye", help="controller -> gripper tool point, from the controller's pose against a board",
        description="Lay the board flat and still; record 15-30 s in which you hold the gripper still at 10-20 "
                    "different poses (turn it about different axes by 30° or more), each for a second, with the "
                    "board in view. The controller's pose (T^W) and the board seen by the wrist camera give the "
                    "camera in the controller's frame (OpenCV's hand-eye solvers, the best kept and refined); the "
                    "tool point follows from the camera -> tool offset of the gripper's design.")
    p.add_argument("--intrinsics", required=True, help="the wrist camera's calibration file (or UMI/OpenCV file)")
    _add_source(p, "poses.csv: the controller pose per image or as a timed stream")
    p.add_argument("--board", default=DEFAULT_BOARD, help=BOARD_HELP)
    p.add_argument("--camera-to-tool", type=_offset, metavar="X,Y,Z[,RX,RY,RZ]",
                   help="tool point in the camera frame: metres, and a rotation vector in radians (default: "
                        "the inverse of T_ref_cam in the intrinsics file when its ref is 'tool')")
    p.add_argument("--out", "-o", required=True, metavar="FILE", help="transform file to write (T_controller_tool)")
    p.add_argument("--max-views", type=int, default=60, help="use at most this many views (spread evenly)")
    p.add_argument("--still-deg-s", type=float, default=15.0, help="use frames turning slower than this")
    p.add_argument("--still-m-s", type=float, default=0.05, help="... and moving slower than this")
    p.add_argument("--max-view-rms", type=float, default=1.5, help="skip views whose board fit is worse (px)")
    p.add_argument("--sigma-mm", type=float, default=1.0, help="the controller's tracking noise, translation (mm)")
    p.add_argument("--sigma-deg", type=float, default=0.1, help="the controller's tracking noise, rotation (°)")
    p.add_argument("--sigma-px", type=float, default=0.3, help="the corner detector's noise (px)")
    p.set_defaults(func=cmd_handeye)


def _board_views(frames: list[Any], cal: Any, board: Any, args: argparse.Namespace, out: Out,
                 need_pose: bool = True, still: bool = True) -> list[tuple[Any, Any, Any]]:
    """(frame, view, BoardPose) for frames showing the board (still, with a pose)."""
    from egoguide.calibration.pose import PoseError, board_pose
    from egoguide.calibration.sources import is_still

    cand = [i for i, f in enumerate(frames) if (f.pose is not None or not need_pose)
            and (not still or is_still(frames, i, args.still_deg_s, args.still_m_s))]
    if len(cand) > args.max_views * 4:  # detection costs: look at a generous even subset
        step = len(cand) / (args.max_views * 4)
        cand = [cand[int(k * step)] for k in range(args.max_views * 4)]
    det = board.detector()
    got = []
    for i in cand:
        f = frames[i]
        img = f.load(grey=True)
        if img is None:
            continue
        if (img.shape[1], img.shape[0]) != (cal.camera.width, cal.camera.height):
            raise SystemExit(f"error: {f.name} is {img.shape[1]}x{img.shape[0]}, the intrinsics are for "
                             f"{cal.camera.width}x{cal.camera.height}")
        v = det.detect(img)
        if v is None or len(v) < 8:
            continue
        try:
            bp = board_pose(cal.camera, v)
        except PoseError:
            continue
        if bp.rms_px > args.max_view_rms:
            out(f"  {f.name}: board fit {bp.rms_px:.2f} px, skipped")
            continue
        got.append((f, v, bp))
    if len(got) > args.max_views:
        step = len(got) / args.max_views
        got = [got[int(k * step)] for k in range(args.max_views)]
    out(f"{len(got)} usable views (of {len(frames)} frames, {len(cand)} candidates)")
    return got


def _pose_pairs(got: list, out: Out, hint: str = "") -> tuple[Any, Any]:
    """The (mover pose, camera-to-board) pairs of the usable views, with a warning when the poses
    rotate too little for hand-eye / robot-world solvers to be well determined."""
    import numpy as np

    from egoguide.calibration.extrinsics import rotation_spread_deg

    A = np.array([f.pose for f, _, _ in got])
    C = np.array([bp.T_cam_board for _, _, bp in got])
    biggest, second = rotation_spread_deg(A)
    out(f"rotation between poses: up to {biggest:.0f}°, second axis spread {second:.1f}°")
    if biggest < 30 or second < 5:
        out("warning: too little rotation (or all about one axis): the result is poorly determined" + hint)
    return A, C


def cmd_handeye(args: argparse.Namespace, out: Out = print) -> int:
    import numpy as np

    from egoguide.calibration.extrinsics import (
        ExtrinsicsError,
        TransformFile,
        describe,
        hand_eye,
        save_transform,
    )
    from egoguide.calibration.pose import inv, make_T, so3_exp
    from egoguide.calibration.sources import save_frames
    from egoguide.common.camera_model import CalibrationError

    board = _board(args.board)
    if board.kind != "charuco":
        out("error: hand-eye calibration needs a ChArUco board (a checkerboard's pose can flip by 180°)")
        return 2
    try:
        cal = _intrinsics(args.intrinsics, out)
        frames = _frames(args)
        got = _board_views(frames, cal, board, args, out)
        if len(got) < 3:
            out("error: fewer than 3 views with the board and a controller pose")
            return 1
        A, C = _pose_pairs(got, out, "; turn the gripper about different axes by 30° or more")
        res = hand_eye(A, C, sigma_t_m=args.sigma_mm / 1000, sigma_r_deg=args.sigma_deg, camera=cal.camera,
                       views=[v for _, v, _ in got], sigma_px=args.sigma_px)
    except (CalibrationError, ExtrinsicsError) as e:
        out(f"error: {e}")
        return 1
    out(res.table())
    worst = sorted(enumerate(res.per_pose), key=lambda x: -x[1][0])[:5]
    if res.rms_px is not None:
        out(f"corners through the chain: RMS {res.rms_px:.3f} px")
    out("worst poses: " + ", ".join(f"{got[i][0].name} {mm:.2f} mm/{deg:.3f}°" for i, (mm, deg) in worst))
    out(f"T_controller_camera: {describe(res.X)}")
    T_cam_tool = None
    if args.camera_to_tool:
        v = args.camera_to_tool + [0.0] * (6 - len(args.camera_to_tool))
        T_cam_tool = make_T(so3_exp(np.array(v[3:])), np.array(v[:3]))
    elif cal.T_ref_cam is not None and cal.ref == "tool":
        T_cam_tool = inv(cal.T_ref_cam)
    meta = {"tool": "egoguide calibrate handeye", "method": res.method, "views": len(got),
            "rms_mm": round(res.rms_t_mm, 4), "rms_deg": round(res.rms_r_deg, 5),
            "rms_px": round(res.rms_px, 4) if res.rms_px is not None else None,
            "T_controller_camera": res.X.tolist(), "T_world_board": res.Z.tolist(), "board": str(board),
            "methods": [{"method": m.method, "rms_mm": m.rms_t_mm, "rms_deg": m.rms_r_deg, "ok": m.ok}
                        for m in res.methods]}
    if T_cam_tool is not None:
        T = res.X @ T_cam_tool
        tf = TransformFile("controller", "tool", T, meta=meta)
        out(f"T_controller_tool: {describe(T)}")
    else:
        tf = TransformFile("controller", "wrist_camera", res.X, meta=meta)
        out("no camera -> tool offset known (--camera-to-tool): writing T_controller_wrist_camera")
    save_transform(args.out, tf)
    out(f"written to {args.out}")
    if args.save:
        save_frames([f for f, _, _ in got], args.save)
    return 0


# =================================================================================================
# ego-camera
# =================================================================================================
def add_ego_camera(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "ego-camera", help="pose of the fixed egocentric camera in the robot base frame",
        description="Fix the board to the robot's flange or gripper; move the robot to 10-20 poses the "
                    "egocentric camera sees the board from (turn the tool by 30° or more about different axes); "
                    "at each pose record the tool pose (base frame) and an image. Solves the robot-world/hand-eye "
                    "problem (OpenCV's solvers, the best refined on the corners' pixel error) and writes the "
                    "camera's calibration with T_ref_cam = T_base_camera (ref 'base').")
    p.add_argument("--intrinsics", required=True, help="the egocentric camera's calibration file")
    _add_source(p, "poses.csv: the robot's tool pose in the base frame per image")
    live = p.add_argument_group("live capture (instead of a recording)")
    live.add_argument("--robot", help="robot backend (sim, flexiv, ur): read its tool pose at each capture")
    live.add_argument("--config", "-c", dest="robot_config", metavar="FILE",
                      help="TOML file with the robot's settings: a [robot.NAME] table, as in robot-bridge.toml")
    live.add_argument("--camera", help="camera URL of the egocentric camera")
    live.add_argument("--poses", type=int, default=15, help="live: poses to capture (default 15)")
    p.add_argument("--board", default=DEFAULT_BOARD, help=BOARD_HELP)
    p.add_argument("--out", "-o", required=True, metavar="FILE",
                   help="calibration file to write (intrinsics + T_base_camera)")
    p.add_argument("--max-views", type=int, default=60)
    p.add_argument("--max-view-rms", type=float, default=1.5)
    p.set_defaults(func=cmd_ego_camera, still_deg_s=1e9, still_m_s=1e9)


def _ego_live(args: argparse.Namespace, out: Out, ask: Callable[[str], str] = input, robot: Any = None,
              camera: Any = None) -> list[Any]:
    """Interactive capture: the person moves the robot, we read its tool pose and take an image.
    ``robot``/``camera``: objects to use instead of those named by --robot/--camera (not connected yet)."""
    import cv2

    from egoguide.calibration.pose import pose_diff
    from egoguide.calibration.sources import CalibFrame
    from egoguide.common.config import read_toml
    from egoguide.hw.camera import CameraStream, open_camera
    from egoguide.hw.robot import make_robot

    if camera is None and not args.camera:
        raise SystemExit("error: --robot needs --camera")
    if robot is None:
        cfg = {}
        if args.robot_config:
            d = read_toml(args.robot_config)
            cfg = d.get("robot", {}).get(args.robot, d.get("robot", d))
        robot = make_robot(args.robot, cfg)
    stream = CameraStream(camera if camera is not None else open_camera(args.camera)).start()
    frames = []
    try:
        robot.connect()
        for k in range(args.poses):
            ask(f"pose {k + 1}/{args.poses}: move the robot (teach pendant or hand guiding), let it settle, "
                "then press Enter ")
            s1 = robot.get_state()
            fr = None
            end = time.monotonic() + 2.0
            while fr is None or fr.t_ns < s1.t_ns:  # an image taken after the robot stopped
                fr = stream.get(timeout=0.5)
                if time.monotonic() > end:
                    break
            s2 = robot.get_state()
            if fr is None or fr.t_ns < s1.t_ns:
                out("  no fresh image from the camera; skipped")
                continue
            mm, deg = pose_diff(s1.tcp_matrix, s2.tcp_matrix)
            if mm > 0.5 or deg > 0.05:
                out(f"  the robot moved during the capture ({mm:.2f} mm, {deg:.3f}°): skipped")
                continue
            img = fr.image if fr.image.ndim == 2 else cv2.cvtColor(fr.image, cv2.COLOR_BGR2GRAY)
            frames.append(CalibFrame(f"{k:06d}.png", fr.t_ns, image=img, pose=s2.tcp_matrix))
            out(f"  pose {k + 1}: captured")
    finally:
        stream.stop()
        robot.disconnect()
    return frames


def cmd_ego_camera(args: argparse.Namespace, out: Out = print, ask: Callable[[str], str] = input,
                   robot: Any = None, camera: Any = None) -> int:
    from egoguide.calibration.extrinsics import ExtrinsicsError, describe, robot_world
    from egoguide.calibration.sources import save_frames
    from egoguide.common.camera_model import CalibrationError, save_calibration

    board = _board(args.board)
    if board.kind != "charuco":
        out("error: the ego-camera calibration needs a ChArUco board (a checkerboard's pose can flip by 180°)")
        return 2
    try:
        cal = _intrinsics(args.intrinsics, out)
        live = bool(args.robot) or robot is not None
        frames = _ego_live(args, out, ask, robot, camera) if live else _frames(args, view="head")
        got = _board_views(frames, cal, board, args, out, still=False)
        if len(got) < 3:
            out("error: fewer than 3 views with the board and a robot pose")
            return 1
        A, C = _pose_pairs(got, out)
        res = robot_world(A, C, camera=cal.camera, views=[v for _, v, _ in got])
    except (CalibrationError, ExtrinsicsError) as e:
        out(f"error: {e}")
        return 1
    out(res.table())
    out(f"T_base_camera: {describe(res.Z)}")
    out(f"board mount T_tool_board: {describe(res.X)}")
    out(f"RMS: {res.rms_t_mm:.2f} mm, {res.rms_r_deg:.3f}° per pose; corners {res.rms_px:.3f} px")
    cal.T_ref_cam = res.Z
    cal.ref = "base"
    cal.created = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    cal.meta = {**cal.meta, "extrinsics": {
        "tool": "egoguide calibrate ego-camera", "method": res.method, "views": len(got),
        "rms_mm": round(res.rms_t_mm, 4), "rms_deg": round(res.rms_r_deg, 5),
        "rms_px": round(res.rms_px, 4) if res.rms_px is not None else None,
        "T_tool_board": res.X.tolist(), "board": str(board)}}
    save_calibration(args.out, cal)
    out(f"written to {args.out}")
    if args.save:
        save_frames([f for f, _, _ in got], args.save)
    return 0


# =================================================================================================
# latency
# =================================================================================================
def _peer(text: str) -> tuple[str, tuple[str, int]]:
    name, sep, hp = text.partition("=")
    if not sep:
        name, hp = text, text
    host, sep, port = hp.rpartition(":")
    if not sep or not port.isdigit():
        raise argparse.ArgumentTypeError(f"expected NAME=HOST:PORT, got {text!r}")
    return name, (host or "127.0.0.1", int(port))


def add_latency(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "latency", help="clock offsets and round trips; the camera-to-pose delay the edge applies",
        description="Clock statistics: live NTP-style exchanges with each peer that answers TimeSyncRequests "
                    "(--peer edge=HOST:7721, headset=HOST:PORT), or recorded four-timestamp exchanges (--stamps). "
                    "Camera-to-pose delay: swing the gripper irregularly for 10-30 s in front of a textured "
                    "scene (a board is best) and record it (--log/--frames/--listen); the motion seen by the "
                    "camera is cross-correlated with the controller's angular speed. The result goes to the "
                    "latency file the edge loads ([camera] latency_file in edge.toml).")
    p.add_argument("--peer", type=_peer, action="append", default=[], metavar="NAME=HOST:PORT",
                   help="measure the clock offset and RTT to this peer (repeatable)")
    p.add_argument("--count", type=int, default=100, help="exchanges per peer (default 100)")
    p.add_argument("--rate", type=float, default=20.0, help="exchanges per second (default 20)")
    p.add_argument("--stamps", metavar="CSV", help="recorded exchanges: t1_ns,t2_ns,t3_ns,t4_ns[,peer]")
    _add_source(p, "frames.csv: capture times; poses.csv: the controller pose (a timed stream is best)")
    p.add_argument("--intrinsics", help="the wrist camera's calibration: turns image motion into angular speed "
                                        "(recommended; without it a fisheye of --fov is assumed)")
    p.add_argument("--fov", type=float, default=150.0,
                   help="without --intrinsics: the lens's horizontal field of view in degrees (default 150)")
    p.add_argument("--signal", choices=("flow", "board"), default="flow",
                   help="camera motion from optical flow (any texture) or from board poses (needs --intrinsics)")
    p.add_argument("--board", default=DEFAULT_BOARD, help=BOARD_HELP)
    p.add_argument("--pose-stream", metavar="CSV", help="a separate timed pose stream (t_ns,x,y,z,qx,qy,qz,qw) "
                                                        "on the frames' clock, instead of the frames' own poses")
    p.add_argument("--max-lag-ms", type=float, default=500.0, help="search the delay within ±this (default 500)")
    p.add_argument("--applied-ms", type=float,
                   help="the delay the edge applied while recording (default: the value in --out if it exists, "
                        "for EdgeFrame recordings; 0 for folders)")
    p.add_argument("--out", "-o", metavar="FILE", help="latency file to write (JSON)")
    p.set_defaults(func=cmd_latency)


def cmd_latency(args: argparse.Namespace, out: Out = print) -> int:
    from egoguide.calibration.latency import (
        LatencyCalibration,
        clock_stats,
        measure_clock,
        pairwise_offsets,
        read_stamps,
        save_latency,
    )
    from egoguide.common.camera_model import CalibrationError

    stats = []
    clock: dict[str, Any] = {}
    try:
        for name, addr in args.peer:
            try:
                st, _ = measure_clock(name, addr, args.count, args.rate)
            except TimeoutError as e:
                out(f"error: {e}")
                return 1
            stats.append(st)
        if args.stamps:
            for name, rows in read_stamps(args.stamps).items():
                stats.append(clock_stats(name, rows))
    except (CalibrationError, ValueError) as e:
        out(f"error: {e}")
        return 1
    if stats:
        out("clocks (peer − this host):")
        for st in stats:
            out("  " + st.line())
            clock[st.peer] = st.as_dict()
        if len(stats) > 1:
            for a, b, d in pairwise_offsets(stats, "this host"):
                out(f"  {b} − {a}: {d:+.3f} ms")
    have_rec = any(getattr(args, x, None) for x in ("frames", "log", "listen"))
    if not have_rec:
        if not stats:
            out("error: nothing to measure: give --peer/--stamps and/or a recording (--frames/--log/--listen)")
            return 2
        if args.out:
            prev = _previous(args.out)
            cal = LatencyCalibration(prev.camera_delay_ms if prev else 0.0, clock=clock,
                                     meta=prev.meta if prev else {})
            save_latency(args.out, cal)
            out(f"clock statistics written to {args.out}" + (" (camera delay kept)" if prev else ""))
        return 0
    try:
        est, info = _camera_delay(args, out)
    except (CalibrationError, ValueError) as e:
        out(f"error: {e}")
        return 1
    out(est.describe())
    applied = args.applied_ms
    if applied is None:
        prev = _previous(args.out) if args.out and not args.frames else None
        applied = prev.camera_delay_ms if prev else 0.0
    total = applied + est.delay_ms
    out(f"camera delay: {total:.2f} ms (measured {est.delay_ms:+.2f} ms on top of {applied:.2f} ms applied while "
        "recording)")
    if not est.confident:
        out("warning: the correlation is weak or ambiguous; record again with faster, irregular swings")
    if args.out:
        cal = LatencyCalibration(total, est.delay_ms, applied, est.peak_correlation, info["signal"], clock,
                                 meta={"tool": "egoguide calibrate latency", "samples": est.samples,
                                       "second_peak": round(est.second_peak, 4), **info})
        try:
            save_latency(args.out, cal)
        except CalibrationError as e:
            out(f"error: {e}")
            return 1
        out(f"written to {args.out}; set [camera] latency_file = \"{args.out}\" in edge.toml")
    return 0 if est.confident else 3


def _previous(path: str | None) -> Any:
    from egoguide.calibration.latency import load_latency
    from egoguide.common.camera_model import CalibrationError

    if not path or not Path(path).exists():
        return None
    try:
        return load_latency(path)
    except CalibrationError:
        return None


def _camera_delay(args: argparse.Namespace, out: Out) -> tuple[Any, dict[str, Any]]:
    import numpy as np

    from egoguide.calibration.latency import (
        board_angular_speed,
        estimate_delay,
        image_motion,
        pose_angular_speed,
    )
    from egoguide.calibration.pose import PoseError, board_pose
    from egoguide.calibration.sources import read_pose_stream
    from egoguide.common.camera_model import CalibrationError

    frames = [f for f in _frames(args) if f.t_ns is not None]
    frames.sort(key=lambda f: f.t_ns)
    if len(frames) < 20:
        raise CalibrationError(f"{len(frames)} timed frames: record at least 10 s of motion")
    cam = None
    if args.intrinsics:
        cam = _intrinsics(args.intrinsics, out).camera
    if args.pose_stream:
        ps = read_pose_stream(args.pose_stream)
        tp, Rp = ps.t, ps.T[:, :3, :3]
    else:
        posed = [f for f in frames if f.pose is not None]
        if len(posed) < 20:
            raise CalibrationError("the recording has too few poses (give --pose-stream)")
        tp = np.array([f.t_ns for f in posed], dtype=np.int64)
        Rp = np.array([f.pose[:3, :3] for f in posed])
    mp, sp = pose_angular_speed(tp, Rp)
    if args.signal == "board":
        if cam is None:
            raise CalibrationError("--signal board needs --intrinsics")
        det = _board(args.board).detector()
        ts, Ts = [], []
        for f in frames:
            img = f.load(grey=True)
            v = det.detect(img) if img is not None else None
            if v is None or len(v) < 8:
                continue
            try:
                Ts.append(board_pose(cam, v).T_cam_board)
                ts.append(f.t_ns)
            except PoseError:
                continue
        if len(ts) < 20:
            raise CalibrationError(f"the board was found in only {len(ts)} frames")
        mc, sc = board_angular_speed(np.array(ts), np.array(Ts))
        signal = "board"
    else:
        first = next((img for f in frames if (img := f.load(grey=True)) is not None), None)
        if first is None:
            raise CalibrationError("no frame could be decoded")
        if cam is None:
            from egoguide.calibration.fisheye import guess_camera

            # A guessed equidistant fisheye still turns tracks into rotations; its time structure is
            # what matters, and it is far less biased than raw image speed (docs/calibration.md).
            cam = guess_camera(first.shape[1], first.shape[0], args.fov)
            out(f"no --intrinsics: assuming an equidistant fisheye of {args.fov:g}° (less accurate)")
            signal = f"flow-rotation (guessed {args.fov:g}° fisheye)"
        else:
            signal = "flow-rotation"
        pairs = ((f.t_ns, img) for f in frames if (img := f.load(grey=True)) is not None)
        mc, sc = image_motion(pairs, camera=cam)
    if args.save:
        from egoguide.calibration.sources import save_frames

        save_frames(frames, args.save)
    est = estimate_delay(mc, sc, mp, sp, max_lag_s=args.max_lag_ms / 1000)
    span = (frames[-1].t_ns - frames[0].t_ns) / 1e9
    return est, {"signal": signal, "frames": len(frames), "span_s": round(span, 2),
                 "pose_samples": int(len(tp))}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="calibration tools (gripper encoder, ...)",
                       description="Calibration tools: gripper encoder, wrist-camera intrinsics, controller-to-tool "
                                   "hand-eye, egocentric-camera extrinsics, clocks and latency. Each writes a file "
                                   "the services load (docs/calibration.md).")
    cs = p.add_subparsers(dest="calibrate_command", metavar="WHAT")
    from egoguide.calibration.gripper import add_gripper

    for add in (add_gripper, add_fisheye, add_handeye, add_ego_camera, add_latency):
        add(cs)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])
