"""Latency: the camera-to-pose delay recovered from rendered swings with a known injected delay; clock
statistics from live exchanges over real UDP; the latency file and the edge applying it."""

from __future__ import annotations

import csv
import json
import re
import socket
import threading
import time

import cv2
import numpy as np
import pytest

from egoguide.calibration.boards import BoardSpec
from egoguide.calibration.latency import (
    LatencyCalibration,
    board_angular_speed,
    camera_delay_ns,
    clock_stats,
    estimate_delay,
    image_motion,
    load_latency,
    measure_clock,
    pairwise_offsets,
    pose_angular_speed,
    read_stamps,
    save_latency,
)
from egoguide.calibration.pose import board_pose, inv
from egoguide.calibration.synthetic import BoardRenderer, pose_from, rig_motion, rotation
from egoguide.cli.main import main
from egoguide.common.camera_model import CalibrationError, CameraCalibration, FisheyeCamera, save_calibration
from egoguide.common.geometry import matrix_to_quat
from egoguide.hw.testing import RigPorts, edge_config, free_udp_port
from egoguide.protocol.clocksync import TimeSyncServer
from egoguide.protocol.transport import open_transport

TOL_MS = 2.0
W, H = 320, 240
CAM = FisheyeCamera.from_fov(W, H, 150, D=(0.03, -0.01, 0.002, 0.0))
BOARD = BoardSpec.parse("charuco:5x4:60:45:DICT_5X5_100")
T_WORLD_BOARD = pose_from(np.eye(3), np.array([-0.15, -0.12, 0.3]))  # 30 cm in front of the rest pose
X_CTRL_CAM = pose_from(rotation([1, 2, 3], 0.7), np.array([0.01, 0.02, 0.03]))


def _swing(delay_s: float, seed: int, duration_s: float = 6.0, fps: float = 30.0):
    """Frames whose timestamps are late by ``delay_s`` (plus 0.3 ms jitter), and the controller's
    72 Hz pose stream on the true time: the camera is turned by hand, irregularly."""
    g = np.random.default_rng(seed)
    r = BoardRenderer(CAM, BOARD, supersample=2)
    t_true, cam_poses = rig_motion(duration_s, fps, seed=seed, amplitude_deg=30)
    frames = [(int((t + delay_s + g.normal(0, 3e-4)) * 1e9), r.render(inv(T) @ T_WORLD_BOARD, g))
              for t, T in zip(t_true, cam_poses, strict=True)]
    tp, pp = rig_motion(duration_s, 72.0, seed=seed, amplitude_deg=30)
    ctrl = np.array([T @ inv(X_CTRL_CAM) for T in pp])
    return frames, (tp * 1e9).astype(np.int64), ctrl


@pytest.fixture(scope="module")
def late():
    return 0.0373, *_swing(0.0373, seed=2)  # 37.3 ms: not a multiple of the 33 ms frame or the 1 ms grid


@pytest.fixture(scope="module")
def early():
    return -0.0126, *_swing(-0.0126, seed=3)


@pytest.mark.parametrize("case", ["late", "early"])
def test_delay_from_optical_flow_rotation_within_2_ms(case, request):
    delay, frames, tp, ctrl = request.getfixturevalue(case)
    mp, sp = pose_angular_speed(tp, ctrl[:, :3, :3])  # the controller turns as the camera does
    est = estimate_delay(*image_motion(frames, camera=CAM), mp, sp)
    assert abs(est.delay_ms - delay * 1e3) < TOL_MS, est.describe()
    assert est.confident and est.peak_correlation > 0.95


def test_delay_from_board_poses_and_from_a_guessed_lens(late):
    from egoguide.calibration.fisheye import guess_camera

    delay, frames, tp, ctrl = late
    mp, sp = pose_angular_speed(tp, ctrl[:, :3, :3])
    det = BOARD.detector()
    ts, Ts = [], []
    for t, img in frames:
        v = det.detect(img)
        if v is not None and len(v) >= 8:
            ts.append(t)
            Ts.append(board_pose(CAM, v).T_cam_board)
    est = estimate_delay(*board_angular_speed(np.array(ts), np.array(Ts)), mp, sp)
    assert abs(est.delay_ms - delay * 1e3) < 2 * TOL_MS, est.describe()  # noisier: per-frame PnP rotations
    guessed = estimate_delay(*image_motion(frames, camera=guess_camera(W, H, 150)), mp, sp)
    assert abs(guessed.delay_ms - delay * 1e3) < TOL_MS, guessed.describe()


def test_no_motion_gives_no_confident_delay(rng):
    t = np.arange(0, 10, 1 / 30)
    tc = (t * 1e9).astype(np.int64)
    est = estimate_delay(tc, rng.normal(size=t.size), tc, rng.normal(size=t.size))
    assert not est.confident and "LOW CONFIDENCE" in est.describe()
    with pytest.raises(ValueError, match="too few"):
        estimate_delay(tc[:5], np.ones(5), tc, np.ones(tc.size))


def _write_recording(d, frames, tp, ctrl):
    d.mkdir()
    with (d / "frames.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["name", "t_ns"])
        for k, (t, img) in enumerate(frames):
            cv2.imwrite(str(d / f"{k:05d}.png"), img)
            w.writerow([f"{k:05d}.png", t])
    with (d / "poses.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_ns", "x", "y", "z", "qx", "qy", "qz", "qw"])
        for t, T in zip(tp, ctrl, strict=True):
            w.writerow([t, *T[:3, 3], *matrix_to_quat(T[:3, :3])])


def test_cli_writes_the_latency_file_the_edge_loads(tmp_path, late, capsys):
    delay, frames, tp, ctrl = late
    _write_recording(tmp_path / "swing", frames, tp, ctrl)
    save_calibration(tmp_path / "wrist.json", CameraCalibration(CAM, name="wrist"))
    out = tmp_path / "latency.json"
    rc = main(["calibrate", "latency", "--frames", str(tmp_path / "swing"), "--intrinsics",
               str(tmp_path / "wrist.json"), "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    cal = load_latency(out)
    assert abs(cal.camera_delay_ms - delay * 1e3) < TOL_MS and cal.applied_ms == 0.0
    assert cal.signal == "flow-rotation" and "set [camera] latency_file" in text
    assert camera_delay_ns(out) == int(round(cal.camera_delay_ms * 1e6))
    # A second recording made while the edge applied that delay measures the residual on top of it.
    rc = main(["calibrate", "latency", "--frames", str(tmp_path / "swing"), "--intrinsics",
               str(tmp_path / "wrist.json"), "--applied-ms", "10", "--out", str(tmp_path / "l2.json")])
    assert rc == 0
    assert load_latency(tmp_path / "l2.json").camera_delay_ms == pytest.approx(10 + cal.camera_delay_ms, abs=0.01)


def test_latency_file_round_trip_and_refusals(tmp_path):
    assert camera_delay_ns("") == 0 and camera_delay_ns(tmp_path / "absent.json") == 0
    p = save_latency(tmp_path / "l.json", LatencyCalibration(12.5, 2.5, 10.0, 0.97, "flow", {"edge": {"x": 1}}))
    d = json.loads(p.read_text())
    assert d["format"] == "egoguide-latency" and d["camera_delay_ms"] == 12.5 and d["clock"]["edge"] == {"x": 1}
    assert camera_delay_ns(p) == 12_500_000
    for bad in ({**d, "format": "x"}, {**d, "version": 2}, {**d, "camera_delay_ms": 5000},
                {**d, "camera_delay_ms": "12"}):
        p.write_text(json.dumps(bad))
        with pytest.raises(CalibrationError):
            camera_delay_ns(p)
    p.write_text("{not json")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        load_latency(p)
    with pytest.raises(CalibrationError):
        save_latency(tmp_path / "x.json", LatencyCalibration(float("nan")))


class _Peer:
    """A machine whose clock runs ``offset_ms`` ahead, answering TimeSyncRequests on real UDP."""

    def __init__(self, offset_ms: float) -> None:
        self.t = open_transport("udp://?bind=127.0.0.1:0", sender="peer", clock="peer")
        self.port = self.t.local_addr[1]
        off = int(offset_ms * 1e6)
        self.server = TimeSyncServer(self.t, clock_ns=lambda: time.monotonic_ns() + off)
        self._stop = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            r = self.t.recv(timeout=0.05)
            if r is not None:
                self.server.on_message(r)

    def close(self) -> None:
        self._stop.set()
        self.th.join(2)
        self.t.close()


def test_clock_offsets_and_round_trips_over_udp(tmp_path, capsys):
    edge, headset = _Peer(250.0), _Peer(-1234.5)
    try:
        st, stamps = measure_clock("edge", ("127.0.0.1", edge.port), count=40, rate_hz=200)
        assert abs(st.offset_ms - 250.0) < 1.0 and st.samples == 40 and len(stamps) == 40
        assert 0 < st.rtt_min_ms <= st.rtt_median_ms <= st.rtt_p95_ms <= st.rtt_max_ms < 100
        assert "offset" in st.line() and st.uncertainty_ms < 5
        out = tmp_path / "latency.json"
        rc = main(["calibrate", "latency", "--peer", f"edge=127.0.0.1:{edge.port}", "--peer",
                   f"headset=127.0.0.1:{headset.port}", "--count", "30", "--rate", "200", "--out", str(out)])
        text = capsys.readouterr().out
        assert rc == 0, text
        assert re.search(r"headset − edge: -148[45]\.\d+ ms", text), text
        cal = load_latency(out)
        assert cal.camera_delay_ms == 0.0 and abs(cal.clock["headset"]["offset_ms"] + 1234.5) < 1.0
    finally:
        edge.close()
        headset.close()
    pair = dict(((a, b), d) for a, b, d in pairwise_offsets([st], "workstation"))
    assert pair[("workstation", "edge")] == st.offset_ms


def test_clock_from_recorded_stamps_and_a_silent_peer(tmp_path, capsys):
    p = tmp_path / "stamps.csv"
    # peer clock 5 ms ahead, 0.1 ms each way, 0.05 ms to answer
    rows = [(t, t + 5_100_000, t + 5_150_000, t + 250_000) for t in range(0, 10**9, 10**7)]
    with p.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["peer", "t1_ns", "t2_ns", "t3_ns", "t4_ns"])
        for r in rows:
            w.writerow(["edge", *r])
    st = clock_stats("edge", read_stamps(p)["edge"])
    assert st.offset_ms == pytest.approx(5.0, abs=0.01) and st.rtt_min_ms == pytest.approx(0.2)
    with pytest.raises(ValueError, match="refused"):
        clock_stats("x", [(10, 0, 0, 5)])
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    try:  # bound but never answering
        rc = main(["calibrate", "latency", "--peer", f"edge=127.0.0.1:{port}", "--count", "3", "--rate", "100"])
    finally:
        s.close()
    assert rc == 1 and "answered none" in capsys.readouterr().out


def test_the_edge_subtracts_the_camera_delay_from_frame_times(tmp_path):
    from egoguide.edge.config import config_from_dict
    from egoguide.edge.service import EdgeService

    save_latency(tmp_path / "latency.json", LatencyCalibration(23.5))
    cfg = config_from_dict(edge_config(
        RigPorts.free(), exumi=False,
        camera={"device": "synthetic://?width=160&height=120&fps=20", "latency_file": str(tmp_path / "latency.json")},
        merge={"merge_delay_ms": 0.0}))
    svc = EdgeService(cfg).start()
    try:
        assert svc.wait_ready(3.0) and svc.camera_delay_ns == 23_500_000
        for _ in range(10):
            f = svc.step()
            if svc.camera is not None and f.wrist_image is not None:
                break
        assert f.wrist_image is not None and f.t_ns == svc._last_frame_t - 23_500_000
    finally:
        svc.close()


def _edge_frames(frames, tp, ctrl):
    """What the edge sends for that swing: each wrist JPEG with the controller pose interpolated to
    the frame's (late) timestamp, as the edge pairs them."""
    from egoguide.calibration.sources import PoseStream
    from egoguide.common.geometry import matrix_to_pose
    from egoguide.protocol import EdgeFrame, Image

    stream = PoseStream(tp, ctrl)
    out = []
    for k, (t, img) in enumerate(frames):
        T = stream.at(t)
        if T is None:
            continue
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
        out.append(EdgeFrame(index=k, t_ns=t, wrist_image=Image(buf.tobytes(), W, H), wrist_pose=matrix_to_pose(T),
                             recording=True, task="latency"))
    return out


def test_cli_reads_a_session_log_and_adds_the_delay_already_applied(tmp_path, late, capsys):
    """EdgeFrames in a workstation session log (an LCM log, written by the daemon's own writer): the
    poses are the edge's pairing at 30 Hz. The edge applied 10 ms while recording; the file gets the total."""
    from egoguide.protocol import encode
    from egoguide.protocol.channels import EDGE_FRAME
    from egoguide.workstation.sessionlog import SessionLog

    delay, frames, tp, ctrl = late
    # the edge had already been correcting by 10 ms: its frame times are 10 ms earlier than raw
    efs = _edge_frames([(t - 10_000_000, img) for t, img in frames], tp, ctrl)
    log = SessionLog(tmp_path / "sessions", "swing")
    for f in efs:
        log.write(EDGE_FRAME, encode(f, sender="edge-01", clock="edge"))
    log.close()
    save_latency(tmp_path / "latency.json", LatencyCalibration(10.0))
    save_calibration(tmp_path / "wrist.json", CameraCalibration(CAM, name="wrist"))
    rc = main(["calibrate", "latency", "--log", str(log.path), "--intrinsics", str(tmp_path / "wrist.json"),
               "--out", str(tmp_path / "latency.json")])
    text = capsys.readouterr().out
    assert rc == 0, text
    cal = load_latency(tmp_path / "latency.json")
    assert cal.applied_ms == 10.0 and abs(cal.camera_delay_ms - delay * 1e3) < TOL_MS, text
    assert abs(cal.measured_ms - (delay * 1e3 - 10.0)) < TOL_MS


def test_frames_received_live_over_udp(late):
    from egoguide.calibration.sources import frames_from_listen

    _delay, frames, tp, ctrl = late
    efs = _edge_frames(frames[:30], tp, ctrl)
    port = free_udp_port()
    got: list = []
    th = threading.Thread(target=lambda: got.extend(frames_from_listen(f"udp://?bind=127.0.0.1:{port}", 1.5)))
    th.start()
    time.sleep(0.3)
    tx = open_transport(f"udp://127.0.0.1:{port}?bind=127.0.0.1:0", sender="edge-01", clock="edge")
    for f in efs:
        tx.send(f)
        time.sleep(0.005)
    tx.close()
    th.join(5)
    assert [g.t_ns for g in got] == [f.t_ns for f in efs]
    assert got[0].load(grey=True).shape == (H, W) and got[0].pose is not None
