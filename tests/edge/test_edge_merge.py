"""Pairing and interpolation of headset samples at a wrist frame's time (edge.merge.pair_headset):
nearest sample within the window, linear + SLERP between the bracketing samples, extrapolation
from the last two, invalid poses never used."""

from __future__ import annotations

import numpy as np
import pytest

from egoguide.common.geometry import quat_angle
from egoguide.common.ringbuffer import TimeRing
from egoguide.edge.merge import MergeConfig, pair_headset
from egoguide.hw.headset import Trajectory
from egoguide.hw.testing import free_udp_port, wait_until
from egoguide.protocol import HeadsetPacket

MS = 1_000_000
PERIOD = 13_888_889  # 72 Hz


def ring_from(traj: Trajectory, times_ns: list[int], **kw) -> TimeRing[HeadsetPacket]:
    r: TimeRing[HeadsetPacket] = TimeRing(1024)
    for t in times_ns:
        r.push(t, HeadsetPacket(t_ns=t, head=traj.pose(traj.head(t / 1e9)), wrist=traj.pose(traj.wrist(t / 1e9)),
                                **kw))
    return r


def pos_err(pose, p):
    return float(np.linalg.norm(np.asarray(pose.position) - p))


@pytest.fixture
def traj():
    return Trajectory(seed=3)


def test_nearest_sample_is_the_pairing_and_poses_are_interpolated(traj, rng):
    t0 = 10_000 * MS
    times = [t0 + k * PERIOD for k in range(100)]
    ring = ring_from(traj, times)
    cfg = MergeConfig()
    for t in rng.integers(times[1], times[-2], 200):
        t = int(t)
        pr = pair_headset(ring, t, cfg)
        assert pr is not None and pr.method == "interpolated"
        nearest = min(times, key=lambda s: abs(s - t))
        assert pr.nearest[0] == nearest and abs(nearest - t) <= PERIOD / 2 + 1
        p, q = traj.wrist(t / 1e9)
        # linear interpolation over one 72 Hz period of a hand motion: well under a millimetre
        assert pos_err(pr.wrist, p) < 2e-4
        assert quat_angle(np.asarray(pr.wrist.orientation), q) < 2e-3
        hp, hq = traj.head(t / 1e9)
        assert pos_err(pr.head, hp) < 1e-4 and quat_angle(np.asarray(pr.head.orientation), hq) < 1e-3


def test_interpolation_is_exact_at_the_samples_and_between_them(traj):
    ring = ring_from(traj, [0, 10 * MS])
    a, b = ring.snapshot()
    pr = pair_headset(ring, 5 * MS, MergeConfig())
    mid = (np.asarray(a[1].wrist.position) + np.asarray(b[1].wrist.position)) / 2
    assert np.allclose(pr.wrist.position, mid)
    at_a = pair_headset(ring, 0, MergeConfig())
    assert np.allclose(at_a.wrist.position, a[1].wrist.position)
    assert quat_angle(np.asarray(at_a.wrist.orientation), np.asarray(a[1].wrist.orientation)) < 1e-6


def test_outside_the_window_there_is_no_pairing(traj):
    ring = ring_from(traj, [0, 100 * MS])  # a 100 ms hole in the stream
    cfg = MergeConfig(pair_window_ms=20)
    assert pair_headset(ring, 50 * MS, cfg) is None
    assert pair_headset(ring, 19 * MS, cfg).nearest[0] == 0
    # the bracket is too wide to interpolate across: the nearest pose is used as it is
    pr = pair_headset(ring, 19 * MS, cfg)
    assert pr.method == "nearest"
    assert pair_headset(ring, 121 * MS, cfg) is None
    assert pair_headset(TimeRing(8), 0, cfg) is None


def test_extrapolation_from_the_last_two_samples(traj):
    times = [k * PERIOD for k in range(10)]
    ring = ring_from(traj, times)
    t = times[-1] + 5 * MS
    pr = pair_headset(ring, t, MergeConfig())
    assert pr.method == "extrapolated" and pr.nearest[0] == times[-1]
    p, _ = traj.wrist(t / 1e9)
    held = ring.latest()[1].wrist
    assert pos_err(pr.wrist, p) < pos_err(held, p)  # better than holding the last pose
    assert pos_err(pr.wrist, p) < 3e-4
    far = pair_headset(ring, times[-1] + 19 * MS, MergeConfig(max_extrapolation_ms=10))
    assert far.method == "nearest"


def test_invalid_poses_are_never_used(traj):
    ring = ring_from(traj, [0, PERIOD], wrist_valid=False)
    pr = pair_headset(ring, PERIOD // 2, MergeConfig())
    assert pr is not None and pr.wrist is None and pr.head is not None
    # one side invalid: the nearest valid one stands in, never a blend with garbage
    ring2 = ring_from(traj, [0])
    ring2.push(PERIOD, HeadsetPacket(t_ns=PERIOD, head=ring2.latest()[1].head, wrist=ring2.latest()[1].wrist,
                                     wrist_valid=False))
    pr = pair_headset(ring2, PERIOD // 4, MergeConfig())
    assert pr.wrist == ring2.snapshot()[0][1].wrist
    pr = pair_headset(ring2, 3 * PERIOD // 4, MergeConfig())
    assert pr.wrist is None


def test_slerp_takes_the_short_way_across_the_double_cover(traj):
    r: TimeRing[HeadsetPacket] = TimeRing(8)
    base = traj.pose(traj.wrist(0.0))
    q = np.asarray(base.orientation)
    from egoguide.protocol import Pose

    flipped = Pose(base.position, tuple(float(x) for x in -q))  # the same rotation
    r.push(0, HeadsetPacket(t_ns=0, head=base, wrist=base))
    r.push(PERIOD, HeadsetPacket(t_ns=PERIOD, head=base, wrist=flipped))
    pr = pair_headset(r, PERIOD // 2, MergeConfig())
    assert quat_angle(np.asarray(pr.wrist.orientation), q) < 1e-6


def test_exumi_stream_pairs_on_receive_time_without_clock_sync():
    import time

    from egoguide.edge.merge import Merger
    from egoguide.hw.headset import HeadsetEmulator, HeadsetEmulatorConfig, HeadsetLink, HeadsetLinkConfig
    from egoguide.protocol import Missing

    link = HeadsetLink(HeadsetLinkConfig(bind=("127.0.0.1", 0), exumi_bind=("127.0.0.1", 0))).start()
    emu = HeadsetEmulator(HeadsetEmulatorConfig(edge=link.local_addr, bind=("127.0.0.1", free_udp_port()), exumi=True,
                                                exumi_port=link.exumi_addr[1])).start()
    try:
        wait_until(lambda: link.stats.exumi >= 40, 5)
        m = Merger(MergeConfig(), link, None)
        t = time.monotonic_ns() - 30_000_000  # a frame from 30 ms ago: samples on both sides
        f = m.merge(1, t, None)
        want = Missing.WRIST_IMAGE | Missing.HEAD_POSE | Missing.HEAD_IMAGE | Missing.GRIPPER
        assert Missing(f.missing) == want  # exUMI has no head; its time is ours, so no clock to sync
        assert f.wrist_pose is not None and abs(f.pairing_error_ns) <= 8e6
        assert m.counts["interpolated"] == 1
    finally:
        emu.stop()
        link.stop()


def test_a_frame_is_ready_once_the_sample_after_it_and_its_nearest_image_are_in(jpeg):
    """Merger.ready, the early-release test of the merge queue, on a real headset link over UDP."""
    import time

    from egoguide.edge.merge import Merger
    from egoguide.hw.headset import HeadsetLink, HeadsetLinkConfig
    from egoguide.protocol import Image, Pose
    from egoguide.protocol.transport import open_transport

    link = HeadsetLink(HeadsetLinkConfig(bind=("127.0.0.1", 0), exumi_bind=None)).start()
    tx = open_transport(f"udp://127.0.0.1:{link.local_addr[1]}", sender="hs", clock="headset")
    img = Image(jpeg(32, 32), 32, 32)

    def send(t, with_image=False):
        """A packet stamped t, sent no sooner than t (the headset clock is the edge's here, so the link's
        one-way clock estimate is within the loopback latency)."""
        while time.monotonic_ns() < t:
            time.sleep(0.0005)
        n = link.stats.packets
        tx.send(HeadsetPacket(t_ns=t, head=Pose(), wrist=Pose(), head_image=img if with_image else None,
                              head_image_t_ns=t if with_image else None))
        assert wait_until(lambda: link.stats.packets != n, 2, step=0.0005)
        assert link.stats.packets == n + 1

    try:
        # a wide gap limit, so a stalled test machine does not make the headset look silent
        m = Merger(MergeConfig(interp_max_gap_ms=300), link, None)
        assert m.ready(time.monotonic_ns())  # nothing heard yet: nothing to wait for
        base = time.monotonic_ns()
        for k in range(11):  # samples every 5 ms, images every 20 ms (at +0, +20, +40)
            send(base + k * 5 * MS, k % 4 == 0)
        t = base + 52 * MS
        assert not m.ready(t)  # the sample after the frame is still to come
        assert m.ready(base + 41 * MS)  # the sample after it is in; the image at +40 is nearer than any later one
        send(base + 55 * MS)
        assert not m.ready(t)  # the newest image is 12 ms off; the next (due at +60) may be nearer
        send(base + 59 * MS, True)
        assert m.ready(t)
        f = m.merge(0, t, None)
        assert abs(f.head_image_t_ns - (base + 59 * MS)) < MS  # the nearest image, which came after the frame
        # a headset that has gone silent is not waited for
        t = time.monotonic_ns() + 5 * MS
        assert not m.ready(t)
        time.sleep(0.4)
        assert m.ready(t)
    finally:
        tx.close()
        link.stop()
