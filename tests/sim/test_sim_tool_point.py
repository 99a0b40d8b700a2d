"""The tool point from the hand-eye calibration, on a simulated rig whose controller sits on a
non-identity mount: the headset streams the controller pose, the edge pairs it, the workstation
applies handeye.json at ingest, and the stored T^W is the sim's tool point within the calibration's
error. The session log keeps the raw controller pose; the episode records which calibration made it."""

from __future__ import annotations

import threading

import numpy as np
from ws_support import daemon_thread, ws_config

from egoguide.common.geometry import make_pose, matrix_to_quat, pose_inv, quat_angle, slerp
from egoguide.common.transform_file import TransformFile, load_transform, save_transform
from egoguide.hw.headset import HeadsetEmulatorConfig
from egoguide.hw.rotary import GripperCalibration
from egoguide.hw.testing import free_ports, free_udp_port, wait_until
from egoguide.protocol import EdgeFrame, decode_envelope
from egoguide.protocol.channels import EDGE_FRAME
from egoguide.sim.devices import SimHeadsetEmulator, SimRig
from egoguide.sim.live import LiveSession
from egoguide.workstation.sessionlog import read_events, session_files
from egoguide.workstation.store import Store
from egoguide.workstation.toolpoint import ToolPoint, controller_poses


def _rot(axis, deg):
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    th = np.radians(deg)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


# The mount: the tool point 3 cm to the side, 2 cm down and 14 cm ahead of the controller's origin,
# turned 25° (a Quest 3 controller clamped above a UMI-style gripper is of this order).
MOUNT = _T(_rot([0.3, 1.0, 0.2], 25.0), [0.03, -0.02, 0.14])
# What the calibration found: the mount with an error of 0.8 mm and 0.15° (a good hand-eye result).
CAL_ERR = _T(_rot([1.0, -0.4, 0.7], 0.15), [0.0005, -0.0004, 0.0005])
CALIBRATED = MOUNT @ CAL_ERR
CAL_ERR_MM = float(np.linalg.norm(CAL_ERR[:3, 3]) * 1000)


class _TruthRig(SimRig):
    """Keeps every world state's tool pose (the ground truth) with its monotonic time."""

    def __init__(self, *a, **kw) -> None:
        self.truth: list[tuple[int, np.ndarray]] = []
        super().__init__(*a, **kw)

    def _snapshot(self, mono_ns: int) -> None:
        super()._snapshot(mono_ns)
        with self.lock:
            self.truth.append((mono_ns, self._latest[2].wrist_pose.copy()))

    def tool_at(self, t_ns: int) -> np.ndarray | None:
        ts = np.array([t for t, _ in self.truth])
        i = int(np.searchsorted(ts, t_ns))
        if i <= 0 or i >= len(ts):
            return None
        (t0, a), (t1, b) = self.truth[i - 1], self.truth[i]
        u = (t_ns - t0) / max(1, t1 - t0)
        q = slerp(matrix_to_quat(a[:3, :3]), matrix_to_quat(b[:3, :3]), u)
        return make_pose((1 - u) * a[:3, 3] + u * b[:3, 3], q)


def _errors(T_rec: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    mm = float(np.linalg.norm(T_rec[:3, 3] - T_true[:3, 3]) * 1000)
    deg = float(np.degrees(quat_angle(matrix_to_quat(T_rec[:3, :3]), matrix_to_quat(T_true[:3, :3]))))
    return mm, deg


def test_tool_point_identity_and_round_trip(tmp_path):
    p = save_transform(tmp_path / "handeye.json", TransformFile("controller", "tool", CALIBRATED, meta={"x": 1}))
    tf = load_transform(p, "controller", "tool")
    ident = tf.identity()
    assert len(ident["sha256"]) == 64 and ident["created"] and np.allclose(ident["T"], CALIBRATED)
    tp = ToolPoint.from_files(str(p))
    assert tp.episode_meta("any")["tool_calibration"]["sha256"] == ident["sha256"]
    assert ToolPoint().episode_meta("any") == {"tool_calibration": {}}
    # Stored tool poses give back the raw controller poses through the recorded calibration.
    ctrl = _T(_rot([0, 0, 1], 40), [0.1, 0.2, 0.3])
    tool = ctrl @ CALIBRATED
    row = np.array([[*tool[:3, 3], *matrix_to_quat(tool[:3, :3])]])
    back = controller_poses(row, ident)[0]
    assert np.allclose(back[:3], ctrl[:3, 3], atol=1e-9)
    assert float(quat_angle(back[3:], matrix_to_quat(ctrl[:3, :3]))) < 1e-6


def test_recorded_wrist_pose_is_the_tool_point_on_a_mounted_controller(tmp_path):
    from egoguide.edge.config import config_from_dict
    from egoguide.edge.service import EdgeService

    cal_path = save_transform(tmp_path / "handeye.json", TransformFile("controller", "tool", CALIBRATED))
    ident = load_transform(cal_path, "controller", "tool").identity()
    session = LiveSession("pick_cube", "unguided", seed=8, idle_s=0.3, pre_s=0.3, episodes=1)
    rig = _TruthRig(session, publish=("127.0.0.1", 0))
    state_port = rig.publisher.addr[1]
    guidance_port, ctrl_port = free_ports(2)
    ws_port = free_udp_port()
    grip = tmp_path / "gripper.json"
    GripperCalibration.fit([(3900, 0.0), ((3900 + 1000) % 4096, 0.088)], 4096, source="sim").save(grip)
    ecfg = config_from_dict({
        "edge": {"sender": "edge-mounted", "ready_timeout_s": 5.0},
        "camera": {"device": f"sim://127.0.0.1:{state_port}?camera=wrist&width=96&height=72&fps=20"},
        "encoder": {"device": f"sim://127.0.0.1:{state_port}", "rate_hz": 100, "calibration": str(grip)},
        "headset": {"bind": "127.0.0.1:0", "exumi_bind": "", "guidance_port": guidance_port},
        "workstation": {"url": f"udp://127.0.0.1:{ws_port}?bind=127.0.0.1:{ctrl_port}"},
    })
    wcfg = ws_config(tmp_path, ws_port, session="mount", ingest={"tool_calibration": str(cal_path)},
                     recorder={"silence_timeout_s": 3.0, "scene": "bench"})
    with daemon_thread(wcfg) as d:
        rig.start()
        edge = EdgeService(ecfg).start()
        emu = SimHeadsetEmulator(HeadsetEmulatorConfig(
            edge=("127.0.0.1", edge.headset.local_addr[1]), bind=("127.0.0.1", guidance_port), offset_ms=80.0,
            head_image_hz=0.0, quiet=True), rig, controller_mount=MOUNT)
        emu.start()
        stop = threading.Event()

        def pump():
            while not stop.is_set():
                edge.step()

        th = threading.Thread(target=pump, daemon=True)
        th.start()
        try:
            assert wait_until(lambda: any(r.status in ("accepted", "rejected")
                                          for r in d.store.catalog.episodes()), 90), "no episode finalised"
        finally:
            stop.set()
            th.join(timeout=5)
            emu.stop()
            edge.close()
    store = Store(tmp_path / "state" / "store", readonly=True)
    row = store.catalog.episodes()[0]
    assert row.tool_calibration["sha256"] == ident["sha256"] and row.tool_calibration["created"] == ident["created"]
    ep = store.load_episode(row.id)
    assert ep.meta["tool_calibration"]["sha256"] == ident["sha256"]
    W = np.asarray(ep.wrist_pose, dtype=float)
    t_ns = np.asarray(ep.t_ns)
    tool_err, raw_err = [], []
    ctrl = controller_poses(W, row.tool_calibration)
    for k in range(len(W)):
        if not np.all(np.isfinite(W[k])):
            continue
        truth = rig.tool_at(int(t_ns[k]))
        if truth is None:
            continue
        tool_err.append(_errors(make_pose(W[k, :3], W[k, 3:]), truth))
        raw_err.append(_errors(make_pose(ctrl[k, :3], ctrl[k, 3:]), truth))
    assert len(tool_err) >= 20
    mm = np.array([e[0] for e in tool_err])
    deg = np.array([e[1] for e in tool_err])
    raw_mm = np.median([e[0] for e in raw_err])
    print(f"tool point error over {len(mm)} frames: median {np.median(mm):.2f} mm / {np.median(deg):.3f}°, "
          f"p95 {np.percentile(mm, 95):.2f} mm / {np.percentile(deg, 95):.3f}° (calibration error "
          f"{CAL_ERR_MM:.2f} mm / 0.15°); the raw controller pose is off by {raw_mm:.1f} mm")
    # The calibration's own error plus what the pairing adds (the hand moves between samples): the
    # median is within a couple of millimetres of the truth, where the controller is 14 cm away.
    assert np.median(mm) < CAL_ERR_MM + 3.0 and np.median(deg) < 0.15 + 1.0
    assert raw_mm > 100
    # The session log keeps the raw controller pose as it came over the wire.
    log_frames = {}
    for _ts, ch, data in read_events(session_files(tmp_path / "state" / "sessions" / "mount.000.lcmlog")):
        if ch == EDGE_FRAME:
            f = decode_envelope(data).msg
            assert isinstance(f, EdgeFrame)
            log_frames[(int(f.index), int(f.t_ns))] = f
    idx = np.asarray(ep.index)
    k = len(W) // 2
    f = log_frames[(int(idx[k]), int(t_ns[k]))]
    raw = make_pose(np.array(f.wrist_pose.position), np.array(f.wrist_pose.orientation))
    stored = make_pose(W[k, :3], W[k, 3:])
    assert np.allclose(raw @ CALIBRATED, stored, atol=1e-6)
    assert np.allclose(pose_inv(raw) @ stored, CALIBRATED, atol=1e-6)
    store.close()
