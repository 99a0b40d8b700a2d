"""The edge service end to end in one process, over real sockets: a synthetic camera, the AS5600
driver on the emulated I²C bus, the headset emulator over UDP, and a stand-in workstation on a real
UDP transport. Faults (camera unplugged, headset silent, magnet gone, foreign packets) must leave
the stream running with the right Missing bits."""

from __future__ import annotations

import io
import math
import os
import socket
import threading
import time

import pytest

from egoguide.edge.config import config_from_dict
from egoguide.edge.service import EdgeService
from egoguide.hw.headset import HeadsetEmulator, HeadsetEmulatorConfig
from egoguide.hw.rotary import EncoderMotion, GripperCalibration
from egoguide.hw.rotary.i2c_emulator import EmulatedAS5600, emulated_i2c_bus, remove_emulated_i2c_bus
from egoguide.hw.testing import RigPorts, edge_config, wait_until
from egoguide.protocol import (
    DeviceStatus,
    EdgeFrame,
    Guidance,
    Missing,
    RecorderEvent,
    TimeSyncReply,
    TimeSyncRequest,
)
from egoguide.protocol.clocksync import TimeSyncClient
from egoguide.protocol.transport import open_transport


def names(fs):
    return [Missing(f.missing).names() for f in fs]


class Rig:
    def __init__(self, tmp, key=None):
        ports = RigPorts.free()
        hs, guid, ctrl, ws = ports.headset, ports.guidance, ports.control, ports.workstation
        self.node = tmp / "video0"
        self.node.touch()
        self.bus = f"edge{id(self)}"
        self.motion = EncoderMotion()
        self.motion.hold(3900 + 500)  # half open, across the wrap from closed
        emulated_i2c_bus(self.bus).attach(0x36, EmulatedAS5600(self.motion))
        cal = tmp / "gripper.json"
        GripperCalibration.fit([(3900, 0.0), (804, 0.1)]).save(cal)
        self.cfg = config_from_dict(edge_config(
            ports, camera=f"synthetic://?width=320&height=240&fps=20&device={self.node}",
            encoder={"device": f"emulated-i2c://{self.bus}/0x36", "calibration": str(cal)},
            edge={"status_interval_s": 0.5, "ready_timeout_s": 3.0, "key_file": str(tmp / "edge.key") if key else ""},
            merge={"state_hold_s": 0.5}))
        self.key = key
        self.ws = open_transport(f"udp://127.0.0.1:{ctrl}?bind=127.0.0.1:{ws}", sender="ws", clock="ws", key=key)
        self.out = io.StringIO()
        self.emu = HeadsetEmulator(HeadsetEmulatorConfig(edge=("127.0.0.1", hs), bind=("127.0.0.1", guid),
                                                         offset_ms=250, skew_ppm=50, jitter_ms=2,
                                                         recording="on", task="pick", head_image_hz=72,
                                                         key=key),
                                   out=self.out).start()
        self.edge = EdgeService(self.cfg, key).start()
        assert self.edge.wait_ready(3.0)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()
        self.frames: list[EdgeFrame] = []
        self.status: list[DeviceStatus] = []
        self.others: list = []
        self._rx = threading.Thread(target=self._recv, daemon=True)
        self._rx.start()

    def _loop(self):
        while not self._stop.is_set():
            self.edge.step()
            self.edge.maybe_send_status()

    def _recv(self):
        while not self._stop.is_set():
            r = self.ws.recv(timeout=0.05)
            if r is None:
                continue
            if isinstance(r.msg, EdgeFrame):
                self.frames.append(r.msg)
            elif isinstance(r.msg, DeviceStatus):
                self.status.append(r.msg)
            else:
                self.others.append(r)

    def frames_after(self, t_ns, n, timeout=4.0):
        assert wait_until(lambda: sum(1 for f in self.frames if f.t_ns > t_ns) >= n, timeout), \
            f"only {sum(1 for f in self.frames if f.t_ns > t_ns)} frames"
        return [f for f in self.frames if f.t_ns > t_ns][:n]

    def close(self):
        self._stop.set()
        self.thread.join(timeout=3)
        self._rx.join(timeout=3)
        self.edge.close()
        self.emu.stop()
        self.ws.close()
        remove_emulated_i2c_bus(self.bus)


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    r = Rig(tmp_path_factory.mktemp("edge"))
    assert wait_until(lambda: r.edge.headset.clock_synced, 4.0)
    yield r
    r.close()


def test_frames_carry_every_modality_when_all_is_well(rig):
    fs = rig.frames_after(time.monotonic_ns(), 20)
    # on a loaded test machine a stalled process can cost one pairing; everything else must be there
    assert sum(1 for f in fs if f.missing == 0) >= 18, names(fs)
    fs = [f for f in fs if f.missing == 0]
    for f in fs:
        assert (f.wrist_image.width, f.wrist_image.height) == (320, 240)
        assert f.head_image is not None and abs(f.head_image_t_ns - f.t_ns) <= 20e6
        assert abs(f.pairing_error_ns) <= 20e6 and f.pose_t_ns == f.t_ns + f.pairing_error_ns
        assert f.gripper_width_m == pytest.approx(0.05, abs=1e-4) and f.encoder_raw == (3900 + 500) % 4096
        assert f.recording and f.task == "pick"
        assert abs(f.clock_offset_ns - 250e6) < 2e6 and 0 < f.clock_uncertainty_ns < 10e6
    assert [f.index for f in fs] == sorted(f.index for f in fs)
    errs = sorted(abs(f.pairing_error_ns) for f in fs)
    assert errs[len(errs) // 2] < 7.5e6  # the nearest of a 72 Hz stream is within half a period


def test_device_status_at_the_configured_rate(rig):
    n = len(rig.status)
    assert wait_until(lambda: len(rig.status) >= n + 2, 2.0)
    st = rig.status[-1]
    names = {d.name: d for d in st.devices}
    assert set(names) == {"camera", "encoder", "headset", "merge", "uplink"}
    assert names["camera"].state == "ok" and names["encoder"].state == "ok" and names["headset"].state == "ok"
    assert names["encoder"].rate_hz >= 100 and st.frames_sent > 0 and "frames sent" in st.status
    merge = names["merge"]  # the merge queue: its output rate, no frame merged early
    assert merge.state == "ok" and merge.drops == 0 and 15 <= merge.rate_hz <= 25
    assert merge.backend.startswith("delay 60 ms, early release")
    assert "merge" not in st.status  # STATUS= names the queue only when it is in trouble


def test_the_merge_delay_keeps_the_rate_and_the_order(rig):
    t0 = time.monotonic_ns()
    fs = rig.frames_after(t0, 30)
    idx = [f.index for f in fs]
    assert idx == list(range(idx[0], idx[0] + len(idx)))  # nothing lost or reordered by the queue
    assert all(b.t_ns > a.t_ns for a, b in zip(fs, fs[1:], strict=False))
    gaps = sorted((b.t_ns - a.t_ns) / 1e6 for a, b in zip(fs, fs[1:], strict=False))
    assert 45 < gaps[len(gaps) // 2] < 55  # still the camera's 20 Hz
    qs = rig.edge.queue_stats
    # The emulator's samples and images arrive within a few ms: most frames go before the full delay.
    assert qs["early"] > qs["due"] and qs["overflow"] == 0


def test_camera_unplugged_and_back(rig):
    os.unlink(rig.node)
    try:
        t0 = time.monotonic_ns()
        time.sleep(0.3)
        fs = rig.frames_after(t0 + 300_000_000, 10)
        assert all(f.missing & Missing.WRIST_IMAGE and f.wrist_image is None for f in fs), names(fs)
        assert all(not f.missing & Missing.WRIST_POSE for f in fs), names(fs)  # everything else still there
        gaps = [(b.t_ns - a.t_ns) / 1e6 for a, b in zip(fs, fs[1:], strict=False)]
        assert max(gaps) < 80  # still about 20 Hz
        assert wait_until(lambda: any(d.name == "camera" and d.state == "down" for d in rig.status[-1].devices))
    finally:
        rig.node.touch()
    t1 = time.monotonic_ns()
    assert wait_until(lambda: any(f.t_ns > t1 and f.wrist_image is not None for f in rig.frames), 4.0)
    assert rig.edge.camera.reconnects >= 1


def test_headset_silent_for_seconds(rig):
    rig.emu.silent = True
    try:
        t0 = time.monotonic_ns()
        time.sleep(1.2)
        fs = rig.frames_after(t0 + 100_000_000, 15)
        unsync = Missing.HEADSET_UNSYNCED | Missing.WRIST_POSE | Missing.HEAD_POSE | Missing.HEAD_IMAGE
        assert all(f.missing & unsync == unsync for f in fs), names(fs)
        assert all(not f.missing & Missing.GRIPPER and f.wrist_image is not None for f in fs), names(fs)
        held = [f.recording for f in fs if f.t_ns < t0 + 400_000_000]
        late = [f.recording for f in fs if f.t_ns > t0 + 700_000_000]
        assert all(held) and late and not any(late)  # the state is held for state_hold_s, then dropped
        assert any(d.name == "headset" and d.state == "down" for d in rig.edge.devices())
    finally:
        rig.emu.silent = False
    t1 = time.monotonic_ns()
    assert wait_until(lambda: any(f.t_ns > t1 and f.missing == 0 for f in rig.frames), 4.0)


def test_magnet_lost_flags_the_gripper(rig):
    rig.motion.magnet = "absent"
    try:
        time.sleep(0.2)
        fs = rig.frames_after(time.monotonic_ns(), 5)
        assert all(f.missing & Missing.GRIPPER and f.gripper_width_m is None for f in fs)
        assert all(f.wrist_image is not None for f in fs)
        assert rig.edge.gripper.errors.get("magnet") > 10
    finally:
        rig.motion.magnet = "ok"
    t1 = time.monotonic_ns()
    assert wait_until(lambda: any(f.t_ns > t1 and not f.missing & Missing.GRIPPER for f in rig.frames))


def test_guidance_and_recorder_events_reach_the_headset(rig):
    rig.ws.send(Guidance(frame_index=3, frame_t_ns=0, wrist_novelty=12.5, head_novelty=50.0, pose_novelty=77.0,
                         recorder_state="recording", episode_id="ep1"))
    rig.ws.send(RecorderEvent(event="accepted", episode_id="ep1", frames=120))
    assert wait_until(lambda: rig.emu.stats.guidance >= 1 and rig.emu.stats.recorder_events >= 1)
    assert "guidance frame=3 wrist=12.5" in rig.out.getvalue()
    assert "recorder accepted episode=ep1 frames=120" in rig.out.getvalue()


def test_the_workstation_can_sync_its_clock_to_the_edge(rig):
    client = TimeSyncClient(rig.ws, fast_hz=50)
    end = time.monotonic() + 3
    n0 = len(rig.others)
    while time.monotonic() < end and not client.est.synced:
        client.poll()
        time.sleep(0.02)
        for r in rig.others[n0:]:
            client.on_message(r)
        n0 = len(rig.others)
    assert any(isinstance(r.msg, TimeSyncReply) for r in rig.others)
    assert client.est.synced and abs(client.est.offset_ns) < 1e6  # same machine, same clock


def test_garbage_on_every_port_is_counted_and_streaming_goes_on(rig):
    cfg = rig.cfg
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    hs = int(cfg.headset.bind.rsplit(":", 1)[1])
    ctrl = int(cfg.workstation.url.rsplit(":", 1)[1])
    ex = int(cfg.headset.exumi_bind.rsplit(":", 1)[1])
    for _ in range(20):
        s.sendto(os.urandom(64), ("127.0.0.1", hs))
        s.sendto(os.urandom(64), ("127.0.0.1", ctrl))
        s.sendto(b"EE,Y,not,numbers", ("127.0.0.1", ex))
    s.close()
    t0 = time.monotonic_ns()
    fs = rig.frames_after(t0, 10)
    assert sum(1 for f in fs if f.missing == 0) >= 8
    link = rig.edge.headset
    assert wait_until(lambda: link.transport.stats.malformed >= 20 and link.stats.exumi_bad >= 20)
    assert rig.edge.uplink.stats.malformed >= 20


def test_a_headset_clock_jump_while_streaming(rig):
    rig.emu.jump(5000.0)  # the headset's clock steps 5 s forward
    t0 = time.monotonic_ns()
    assert wait_until(lambda: rig.edge.headset.stats.clock_jumps == 1, 3.0)
    assert wait_until(lambda: sum(1 for f in rig.frames if f.t_ns > t0 and f.missing == 0) >= 10, 6.0)
    fs = [f for f in rig.frames if f.t_ns > t0]
    # frames kept coming at 20 Hz through the jump; those paired before the new sync say so
    assert (fs[-1].t_ns - fs[0].t_ns) / 1e6 / max(1, len(fs) - 1) < 70
    assert any(f.missing & Missing.CLOCK_UNSYNCED for f in fs)
    good = [f for f in fs if f.missing == 0]
    assert abs(good[-1].clock_offset_ns - 5250e6) < 3e6  # the new offset, estimated again
    assert abs(good[-1].pairing_error_ns) <= 20e6


def test_with_a_key_links_are_authenticated_and_forgeries_counted(tmp_path):
    from egoguide.protocol import HeadsetPacket, Pose, encode, generate_key

    key = generate_key(tmp_path / "edge.key")
    r = Rig(tmp_path, key=key)
    try:
        assert wait_until(lambda: r.edge.headset.clock_synced, 4.0)
        fs = r.frames_after(time.monotonic_ns(), 10)
        assert sum(1 for f in fs if f.missing == 0) >= 8
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        hs = int(r.cfg.headset.bind.rsplit(":", 1)[1])
        ctrl = int(r.cfg.workstation.url.rsplit(":", 1)[1])
        forged = HeadsetPacket(t_ns=r.emu.clock.now(), head=Pose(), wrist=Pose((5.0, 5.0, 5.0)))
        for i in range(10):
            s.sendto(encode(forged, sender="evil", seq=i + 1), ("127.0.0.1", hs))
            s.sendto(encode(Guidance(frame_index=666, frame_t_ns=0), sender="evil", seq=i + 1), ("127.0.0.1", ctrl))
        s.close()
        assert wait_until(lambda: r.edge.headset.transport.stats.unauthenticated >= 10
                          and r.edge.uplink.stats.unauthenticated >= 10)
        t1 = time.monotonic_ns()
        fs = r.frames_after(t1, 10)
        assert all(f.wrist_pose is None or f.wrist_pose.position != (5.0, 5.0, 5.0) for f in fs)
        assert sum(1 for f in fs if f.missing == 0) >= 8
        assert "frame=666" not in r.out.getvalue()  # the forged guidance never reached the headset
        assert wait_until(lambda: any(d.name == "headset" and d.errors >= 10 for d in r.status[-1].devices))
    finally:
        r.close()


# -- the merge queue -------------------------------------------------------------------------------
class LateImageHeadset:
    """A headset over real UDP whose poses arrive at once (72 Hz) but whose head images arrive
    ``image_delay_ms`` after their capture (30 Hz), as the Quest page's do: each image rides in a
    later packet with its own capture time. Same clock as the edge; answers clock sync."""

    def __init__(self, edge_port, port, jpeg_bytes, image_delay_ms=40.0):
        from egoguide.protocol import Image

        self.t = open_transport(f"udp://127.0.0.1:{edge_port}?bind=127.0.0.1:{port}", sender="late-hs",
                                clock="headset")
        self.image = Image(jpeg_bytes, 160, 120)
        self.delay_ns = int(image_delay_ms * 1e6)
        self.captured: list[int] = []  # image capture times
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=f, daemon=True) for f in (self._send, self._sync)]
        for th in self._threads:
            th.start()

    def _send(self):
        from egoguide.protocol import HeadsetPacket, Pose

        head, wrist = Pose((0.0, 1.6, 0.0)), Pose((0.3, 0.9, -0.4))
        period, img_period = 1e9 / 72, 1e9 / 30
        t0 = time.monotonic_ns()
        k, j, pending = 0, 0, []
        while not self._stop.is_set():
            now = time.monotonic_ns()
            while t0 + j * img_period <= now:  # an image taken (on the camera's own 30 Hz grid) ...
                pending.append(int(t0 + j * img_period))
                self.captured.append(pending[-1])
                j += 1
            while pending and now - pending[0] >= self.delay_ns:  # ... reaches the edge this much later
                self.t.send(HeadsetPacket(t_ns=time.monotonic_ns(), head=head, wrist=wrist, head_image=self.image,
                                          head_image_t_ns=pending.pop(0)))
            if now >= t0 + k * period:
                self.t.send(HeadsetPacket(t_ns=now, head=head, wrist=wrist))
                k += 1
            nxt = min(t0 + k * period, t0 + j * img_period, pending[0] + self.delay_ns if pending else math.inf)
            self._stop.wait(max(0.0, (nxt - time.monotonic_ns()) / 1e9))

    def _sync(self):
        from egoguide.protocol.clocksync import make_reply

        while not self._stop.is_set():
            r = self.t.recv(timeout=0.05)
            if r is not None and isinstance(r.msg, TimeSyncRequest):
                self.t.send(make_reply(r.msg, r.recv_t_ns, time.monotonic_ns()), addr=r.addr)

    def close(self):
        self._stop.set()
        for th in self._threads:
            th.join(timeout=2)
        self.t.close()


def small_edge(merge=None, edge=None):
    p = RigPorts.free()
    cfg = config_from_dict(edge_config(p, exumi=False, edge={"sender": "edge-q", "status_interval_s": 0.3, **(edge or {})},
                                       merge=merge or {}))
    return cfg, (p.headset, p.guidance, p.control, p.workstation)


@pytest.mark.parametrize("delay_ms", [None, 0.0])
def test_a_head_image_that_arrives_40_ms_after_capture_is_paired(jpeg, delay_ms):
    """The default merge delay (60 ms) waits for it; merging at once (0) misses nearly all of them."""
    cfg, (hs, guid, ctrl, ws) = small_edge({} if delay_ms is None else {"merge_delay_ms": delay_ms})
    headset = LateImageHeadset(hs, guid, jpeg(160, 120))
    listener = open_transport(f"udp://127.0.0.1:{ctrl}?bind=127.0.0.1:{ws}", sender="ws", clock="ws")
    edge = EdgeService(cfg).start()
    try:
        assert wait_until(lambda: edge.headset.clock_synced and len(edge.headset.images) >= 3, 5.0)
        frames = []
        while len(frames) < 30:
            frames.append(edge.step())
        got = [r.msg for r in listener.drain(0.3) if isinstance(r.msg, EdgeFrame)]
        assert [f.index for f in got] == [f.index for f in frames]  # what step() returned is what was sent
        with_img = [f for f in frames if f.head_image is not None]
        if delay_ms is None:
            # 30 Hz images: the nearest one is at most 17 ms away, in by 57 ms after the frame
            assert len(with_img) >= 27, names(frames)
            assert all(abs(f.head_image_t_ns - f.t_ns) <= 20e6 for f in with_img)  # the window is still 20 ms
            # the nearest one, after the frame or before it (a stalled sender thread may cost one)
            # (capture times come back through the clock estimate: equal within a fraction of a ms)
            nearest = [f for f in with_img
                       if abs(f.head_image_t_ns - min(headset.captured, key=lambda c: abs(c - f.t_ns))) < 2e6]
            assert len(nearest) >= len(with_img) - 3
            assert any(f.head_image_t_ns > f.t_ns for f in nearest)
            assert all(not f.missing & Missing.HEAD_POSE for f in frames)
        else:
            assert len(with_img) <= 3, [(f.head_image_t_ns - f.t_ns) / 1e6 for f in with_img]
            assert all(f.missing & Missing.HEAD_IMAGE for f in frames if f.head_image is None)
    finally:
        edge.close()
        headset.close()
        listener.close()


def test_a_full_merge_queue_merges_early_counts_and_flags_it_and_drops_nothing():
    # a 300 ms delay with room for one frame: each new frame pushes the previous one out early
    cfg, (hs, guid, ctrl, ws) = small_edge({"merge_delay_ms": 300.0, "early_release": False, "max_queue": 1})
    listener = open_transport(f"udp://127.0.0.1:{ctrl}?bind=127.0.0.1:{ws}", sender="ws", clock="ws")
    edge = EdgeService(cfg).start()
    try:
        frames = [edge.step() for _ in range(12)]
        assert [f.index for f in frames] == list(range(12))
        assert all(b.t_ns > a.t_ns for a, b in zip(frames, frames[1:], strict=False))
        qs = edge.queue_stats
        assert qs["overflow"] == 12 and qs["due"] == 0  # each one merged when the next came, none lost
        (merge,) = [d for d in edge.devices() if d.name == "merge"]
        assert merge.state == "degraded" and merge.drops == 12 and "queue full" in merge.last_error
        assert "merge degraded" in edge.status_line()
        assert edge.errors.get("merge_queue") == 12
        assert len(edge.queue) == 1
    finally:
        edge.close()  # sends the frame still queued
    try:
        got = [r.msg for r in listener.drain(0.3) if isinstance(r.msg, EdgeFrame)]
        assert [f.index for f in got] == list(range(13)) and edge.queue_stats["flushed"] == 1
        assert edge.frames_sent == 13
    finally:
        listener.close()


def test_without_early_release_every_frame_waits_the_full_delay():
    cfg, (hs, guid, ctrl, ws) = small_edge({"merge_delay_ms": 80.0, "early_release": False})
    edge = EdgeService(cfg).start()
    try:
        frames = [edge.step() for _ in range(8)]
        assert [f.index for f in frames] == list(range(8))
        assert edge.queue_stats["due"] == 8 and edge.queue_stats["early"] == 0
        assert all(x >= 80.0 for x in edge.metrics["latency_ms"])  # sent no sooner than t + delay
        assert len(edge.queue) <= 3  # the frames captured meanwhile wait their turn
    finally:
        edge.close()


def test_a_task_list_sent_before_any_headset_is_known_reaches_it_when_it_appears(tmp_path):
    from egoguide.protocol import TaskList

    cfg, (hs, guid, ctrl, ws) = small_edge()
    wsock = open_transport(f"udp://127.0.0.1:{ctrl}?bind=127.0.0.1:{ws}", sender="ws", clock="ws")
    edge = EdgeService(cfg).start()
    out = io.StringIO()
    emu = None
    try:
        wsock.send(TaskList(tasks=["pour", "wipe"], current="wipe"))
        assert wait_until(lambda: edge.forwarded["TaskList"] == 1)
        assert edge.headset.headset_addr is None and edge.task_list.current == "wipe"
        time.sleep(0.3)
        emu = HeadsetEmulator(HeadsetEmulatorConfig(edge=("127.0.0.1", hs), bind=("127.0.0.1", guid)), out=out).start()
        assert wait_until(lambda: emu.stats.task_lists == 1, 3.0)
        assert "tasks pour, wipe (current: wipe)" in out.getvalue()
        time.sleep(0.5)
        assert emu.stats.task_lists == 1  # once, not at every turn of the control loop
        # a newer list goes straight to the known headset, and replaces the cached one
        wsock.send(TaskList(tasks=["stack"], current="stack"))
        assert wait_until(lambda: emu.stats.task_lists == 2, 3.0)
        time.sleep(0.3)
        assert emu.stats.task_lists == 2 and edge.task_list.tasks == ["stack"]
    finally:
        if emu is not None:
            emu.stop()
        edge.close()
        wsock.close()
