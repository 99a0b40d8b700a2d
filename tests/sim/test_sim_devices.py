"""Sim-backed devices behind the hardware interfaces, over real UDP on loopback: the camera and the
rotary sensor from the registries, the sim headset emulator, the state link's bad-input handling, and
the live session's guided choice."""

from __future__ import annotations

import socket
import threading
import time

import msgpack
import numpy as np
import pytest

from egoguide.hw.camera import CameraError, CameraStream, open_camera
from egoguide.hw.headset import HeadsetEmulatorConfig
from egoguide.hw.rotary import GripperCalibration, RotaryError, RotarySampler, open_rotary
from egoguide.hw.testing import free_ports, free_udp_port, wait_until
from egoguide.protocol import Guidance, HeadsetPacket
from egoguide.protocol.transport import open_transport
from egoguide.sim.devices import SimHeadsetEmulator, SimRig
from egoguide.sim.link import SimStatePublisher, SimStateSubscriber
from egoguide.sim.live import LiveSession


@pytest.fixture
def rig():
    r = SimRig(LiveSession("pick_cube", "unguided", seed=2, idle_s=0.2, pre_s=0.1), publish=("127.0.0.1", 0))
    yield r
    r.stop()


def url(rig, kind_opts: str = "") -> str:
    return f"sim://127.0.0.1:{rig.publisher.addr[1]}{kind_opts}"


def open_while(dev, publish) -> None:
    """Open a device while the world keeps publishing (a subscriber hears the next state)."""
    t = threading.Thread(target=dev.open)
    t.start()
    while t.is_alive():
        publish()
        time.sleep(0.01)
    t.join()


def test_camera_renders_the_world_state_it_is_given(rig):
    cam = open_camera(url(rig, "?camera=wrist&width=96&height=72&fps=100"))
    open_while(cam, lambda: rig.step(0.05))
    for _ in range(5):
        rig.step(0.05)
        mono, state, _ = rig.latest()
        f = cam.read(timeout=1.0)
        assert f.t_ns == mono  # timestamped with the moment the world looked like this
        assert f.timestamp_source == "driver"
        expect = rig.world.render("wrist", (96, 72))[..., ::-1]  # BGR, as every camera backend
        assert f.image.shape == (72, 96, 3) and np.array_equal(f.image, expect)
    cam.close()
    half = open_camera(url(rig, "?camera=head&width=96&height=72&fps=100&scale=0.5"))
    open_while(half, lambda: rig.step(0.05))
    rig.step(0.05)
    f = half.read(timeout=1.0)
    full = rig.world.render("head", (96, 72))[..., ::-1].astype(int)
    assert f.image.shape == (72, 96, 3) and np.abs(f.image.astype(int) - full).mean() < 25
    half.close()


def test_camera_through_the_capture_thread_and_a_calibration_file(rig, tmp_path):
    from egoguide.common.camera_model import FisheyeCamera, save_calibration

    model = FisheyeCamera(np.array([[120.0, 0, 79.5], [0, 120.0, 59.5], [0, 0, 1]]), [0.01, 0, 0, 0], 160, 120)
    save_calibration(tmp_path / "wrist.json", model)
    rig.start()
    stream = CameraStream(open_camera(url(rig, f"?camera=wrist&width=160&height=120&fps=50"
                                           f"&calibration={tmp_path / 'wrist.json'}"))).start()
    try:
        frames = []
        deadline = time.monotonic() + 3
        while len(frames) < 10 and time.monotonic() < deadline:
            f = stream.get(timeout=0.5)
            if f is not None and (not frames or f.index != frames[-1].index):
                frames.append(f)
        assert len(frames) >= 10
        ages = [(time.monotonic_ns() - f.t_ns) / 1e6 for f in frames[-3:]]
        assert max(ages) < 500
        assert len({f.t_ns for f in frames}) == len(frames)  # new world states, not repeats
    finally:
        stream.stop()


def test_rotary_reports_the_gripper_width_through_the_calibration(rig):
    cal = GripperCalibration.fit([(3900, 0.0), ((3900 + 1000) % 4096, 0.088)], 4096, source="test")
    sensor = open_rotary(url(rig))
    rig.start()
    sampler = RotarySampler(sensor, rate_hz=200, calibration=cal).start()
    try:
        time.sleep(0.6)
        mono, state, _ = rig.latest()
        s = sampler.width_at(mono)
        assert s is not None
        assert abs(s.width_m - state["width"]) < 0.002  # one count is 0.09 mm; allow for motion
        assert sampler.samples > 30
    finally:
        sampler.stop()


def test_no_world_is_a_clear_error():
    port = free_udp_port()
    cam = open_camera(f"sim://127.0.0.1:{port}?wait=0.2")
    with pytest.raises(CameraError) as e:
        cam.open()
    assert e.value.fatal and "egoguide sim headset" in str(e.value)
    with pytest.raises(RotaryError) as e2:
        open_rotary(f"sim://127.0.0.1:{port}?wait=0.2").open()
    assert e2.value.fatal
    with pytest.raises(CameraError):
        open_camera(f"sim://127.0.0.1:{port}?camera=kitchen")
    with pytest.raises(ValueError):  # a typo in an option is refused (the registry's rule)
        open_camera(f"sim://127.0.0.1:{port}?cmaera=wrist")


def test_a_silent_world_times_out_then_counts_as_unplugged(rig):
    cam = open_camera(url(rig, "?width=32&height=32&fps=100&stale=0.15&gone=0.4"))
    open_while(cam, lambda: rig.step(0.05))
    cam.read(timeout=0.5)
    time.sleep(0.2)
    with pytest.raises(CameraError) as e:
        cam.read(timeout=0.05)
    assert e.value.code == "timeout" and not e.value.fatal
    time.sleep(0.3)
    with pytest.raises(CameraError) as e:
        cam.read(timeout=0.05)
    assert e.value.fatal
    open_while(cam, lambda: rig.step(0.05))  # the world is back: reopening works
    assert cam.read(timeout=0.5).image.shape == (32, 32, 3)
    cam.close()


def test_bad_datagrams_are_counted_and_change_nothing():
    pub = SimStatePublisher(("127.0.0.1", 0))
    sub = SimStateSubscriber(pub.addr)
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        junk.sendto(b"\x00garbage", pub.addr)  # not a subscription
        junk.sendto(msgpack.packb({"v": 9, "sub": 1}), pub.addr)  # wrong version
        time.sleep(0.05)
        assert pub.publish({"task": "pick_cube", "width": 0.05}, mono_ns=10) == 1
        assert pub.stats.bad == 2 and pub.stats.subscribers == 1
        assert sub.poll(0.5).state["width"] == 0.05
        target = sub.sock.getsockname()
        junk.sendto(b"\xc1", target)
        junk.sendto(msgpack.packb({"v": 1, "seq": "x"}), target)
        junk.sendto(msgpack.packb({"v": 1, "seq": 1, "mono_ns": 11, "state": [1] * 100}), target)
        pub.publish({"task": "pick_cube", "width": 0.06}, mono_ns=5)  # older than what we have
        time.sleep(0.05)
        m = sub.poll(0.2)
        assert m.mono_ns == 10 and m.state["width"] == 0.05
        assert sub.stats.bad == 3 and sub.stats.stale == 1
        pub.publish({"task": "pick_cube", "width": 0.07}, mono_ns=20)
        assert sub.poll(0.5).state["width"] == 0.07
    finally:
        junk.close()
        sub.close()
        pub.close()


def test_bad_world_state_is_a_read_error_not_a_crash(rig):
    pub = SimStatePublisher(("127.0.0.1", 0))
    cam = open_camera(f"sim://127.0.0.1:{pub.addr[1]}?width=32&height=32&fps=100&wait=0.5")
    good = rig.world.render_state()
    bad = dict(good, tool=[float("nan")] * 16)
    try:
        open_while(cam, lambda: pub.publish(good))
        pub.publish(bad)
        with pytest.raises(CameraError) as e:
            cam.read(timeout=0.2)
        assert e.value.code == "read" and not e.value.fatal
        pub.publish(good)
        assert cam.read(timeout=0.2).image.shape == (32, 32, 3)
    finally:
        cam.close()
        pub.close()


def test_sim_headset_streams_the_world_and_takes_guidance_back():
    rx = open_transport("udp://127.0.0.1:0?bind=127.0.0.1:0", sender="edge-test", clock="edge")
    session = LiveSession("sort", "unguided", seed=3, idle_s=0.1, pre_s=0.1, partial=1.0)
    rig = SimRig(session, publish=None)
    cfg = HeadsetEmulatorConfig(edge=("127.0.0.1", rx.local_addr[1]), bind=("127.0.0.1", 0), offset_ms=250.0,
                                head_image_hz=18.0, head_image_size=(96, 72), quiet=True)
    emu = SimHeadsetEmulator(cfg, rig).start()
    try:
        pkts: list[tuple[HeadsetPacket, object]] = []
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and (len(pkts) < 60 or not any(p.recording for p, _ in pkts)):
            r = rx.recv(timeout=0.1)
            if r is not None and isinstance(r.msg, HeadsetPacket):
                pkts.append((r.msg, r.addr))
        assert len(pkts) >= 40  # about 72 Hz
        p = pkts[-1][0]
        assert p.task == "sort"
        rec = [q for q, _ in pkts if q.recording]
        assert rec and all(q.partial for q in rec)  # partial=1.0: every episode starts mid-task
        assert any(q.head_image is not None and q.head_image.width == 96 for q, _ in pkts)
        # The poses are the world's (z up, the hand above the table), stamped on the headset clock.
        assert all(0.0 < q.wrist.position[2] < 0.6 for q, _ in pkts)
        ahead = (pkts[-1][0].t_ns - time.monotonic_ns()) / 1e6
        assert 200 < ahead < 300  # the 250 ms clock offset
        rx.send(Guidance(frame_index=1, frame_t_ns=0, wrist_novelty=81.0, head_novelty=12.5, pose_novelty=40.0),
                addr=pkts[-1][1])
        assert wait_until(lambda: session.guidance, 1.0) and session.guidance[-1][1] == (81.0, 12.5, 40.0)
    finally:
        emu.stop()
        rx.close()


def test_live_guided_session_keeps_the_start_with_the_most_novel_guidance():
    """The person tries starts and keeps the one whose live Guidance was most novel (here the novelty
    is a function of where the hand is, fed back as the workstation would, with a delay)."""
    s = LiveSession("pick_cube", "guided", seed=5, dwell_s=0.5, settle_s=0.25, budget_s=2.0, idle_s=0.1,
                    pre_s=0.1, episodes=2)
    pending: list[tuple[float, float]] = []
    tried: list[float] = []
    while not s.done and s.t < 60:
        smp = s.step(0.02)
        if smp.phase == "trying":
            x = float(smp.wrist_pose[0, 3])
            if not tried or abs(tried[-1] - x) > 1e-9:
                tried.append(x)
            pending.append((s.t + 0.12, x))  # the guidance of this frame comes back 120 ms later
        while pending and pending[0][0] <= s.t:
            _, x = pending.pop(0)
            s.on_guidance(Guidance(frame_index=0, frame_t_ns=0, wrist_novelty=100 * x, head_novelty=None,
                                   pose_novelty=100 * x))
    assert s.done and len(s.summaries) == 2
    for ep in s.summaries:
        assert len(ep.scores) == 4 and all(v[0] is not None for v in ep.scores)
        assert ep.choice == int(np.argmax([v[0] for v in ep.scores]))
        assert ep.success


def test_world_to_edge_to_workstation_and_guidance_back(tmp_path):
    """The real path: sim headset emulator (poses, head images, recording) + sim camera + sim encoder
    -> the edge service -> EdgeFrames over UDP -> a stand-in workstation, whose Guidance goes back
    through the edge to the headset and reaches the demonstrator."""
    from egoguide.edge.config import config_from_dict
    from egoguide.edge.service import EdgeService
    from egoguide.protocol import EdgeFrame, Missing

    session = LiveSession("pick_cube", "unguided", seed=8, idle_s=0.2, pre_s=0.2)
    rig = SimRig(session, publish=("127.0.0.1", 0))
    state_port = rig.publisher.addr[1]
    guidance_port, ctrl_port = free_ports(2)
    ws = open_transport(f"udp://127.0.0.1:{ctrl_port}?bind=127.0.0.1:0", sender="ws-test", clock="ws")
    cal = tmp_path / "gripper.json"
    GripperCalibration.fit([(3900, 0.0), ((3900 + 1000) % 4096, 0.088)], 4096, source="sim").save(cal)
    cfg = config_from_dict({
        "edge": {"sender": "edge-sim", "ready_timeout_s": 3.0},
        "camera": {"device": f"sim://127.0.0.1:{state_port}?camera=wrist&width=160&height=120&fps=20"},
        "encoder": {"device": f"sim://127.0.0.1:{state_port}", "rate_hz": 200, "calibration": str(cal)},
        "headset": {"bind": "127.0.0.1:0", "exumi_bind": "", "guidance_port": guidance_port},
        "workstation": {"url": f"udp://127.0.0.1:{ws.local_addr[1]}?bind=127.0.0.1:{ctrl_port}"},
    })
    rig.start()
    edge = EdgeService(cfg).start()
    emu = SimHeadsetEmulator(HeadsetEmulatorConfig(
        edge=("127.0.0.1", edge.headset.local_addr[1]), bind=("127.0.0.1", guidance_port), offset_ms=120.0,
        head_image_hz=36.0, head_image_size=(96, 72), quiet=True), rig)
    emu.start()
    stop = threading.Event()

    def pump():
        while not stop.is_set():
            edge.step()

    th = threading.Thread(target=pump, daemon=True)
    th.start()
    try:
        frames: list[EdgeFrame] = []
        deadline = time.monotonic() + 6.0
        while time.monotonic() < deadline and (len(frames) < 40 or not any(f.recording for f in frames)):
            r = ws.recv(timeout=0.1)
            if r is not None and isinstance(r.msg, EdgeFrame):
                frames.append(r.msg)
                if len(frames) % 5 == 0:
                    ws.send(Guidance(frame_index=r.msg.index, frame_t_ns=r.msg.t_ns, wrist_novelty=55.0,
                                     head_novelty=44.0, pose_novelty=33.0, recorder_state="recording"))
        late = frames[15:]  # after clock sync and warm-up
        assert len(late) >= 20
        # Head images come at 36 Hz and pair within ±20 ms: on a loaded machine a few frames miss one.
        complete = [f for f in late if f.missing & ~Missing.HEAD_IMAGE == 0]
        assert len(complete) >= 0.8 * len(late), [Missing(f.missing).names() for f in late if f.missing][:5]
        assert sum(f.head_image is not None for f in late) >= 0.5 * len(late)
        f = complete[-1]
        assert f.wrist_image is not None and (f.wrist_image.width, f.wrist_image.height) == (160, 120)
        assert f.task == "pick_cube" and f.gripper_width_m is not None and 0 <= f.gripper_width_m <= 0.09
        assert any(x.recording for x in frames)
        assert all(abs(x.pairing_error_ns) < 20e6 for x in complete)
        assert all(0.0 < x.wrist_pose.position[2] < 0.6 for x in complete)
        assert wait_until(lambda: session.guidance, 1.0) and session.guidance[-1][1] == (55.0, 44.0, 33.0)
    finally:
        stop.set()
        th.join(timeout=3)
        emu.stop()
        edge.close()
        ws.close()
