"""The headset link against the headset emulator over real UDP on 127.0.0.1: clock sync through
offset, skew and jitter; duplicated, reordered and lost packets; authentication; exUMI text
datagrams; a clock that jumps; a headset that goes silent; guidance forwarded back."""

from __future__ import annotations

import io
import socket
import time

import pytest

from egoguide.hw.headset import HeadsetEmulator, HeadsetEmulatorConfig, HeadsetLink, HeadsetLinkConfig
from egoguide.hw.testing import free_udp_port, wait_until
from egoguide.protocol import Guidance, HeadsetPacket, Pose, TaskList, encode, generate_key


@pytest.fixture
def pair(request):
    """(link, emulator) wired to each other; parametrise through the test's own call."""
    made = []

    def make(key=None, emu_key=None, **emu_kw):
        port = free_udp_port()
        link = HeadsetLink(HeadsetLinkConfig(bind=("127.0.0.1", 0), exumi_bind=("127.0.0.1", 0),
                                             guidance_port=port, jump_confirm=3), key=key).start()
        out = io.StringIO()
        cfg = HeadsetEmulatorConfig(edge=link.local_addr, bind=("127.0.0.1", port),
                                    exumi_port=link.exumi_addr[1], key=emu_key if emu_key is not None else key,
                                    **emu_kw)
        emu = HeadsetEmulator(cfg, out=out).start()
        made.append((link, emu))
        return link, emu, out

    yield make
    for link, emu in made:
        emu.stop()
        link.stop()


def offset_error_ns(link, emu) -> float:
    t = time.monotonic_ns()
    return link.offset_ns(t) - (emu.clock.at(t) - t)


def test_clock_sync_through_offset_skew_and_jitter(pair):
    link, emu, _ = pair(offset_ms=250.0, skew_ppm=50.0, jitter_ms=3.0, head_image_hz=0)
    assert wait_until(lambda: link.clock_synced, 4.0)
    time.sleep(1.0)
    assert abs(offset_error_ns(link, emu)) < 1.0e6  # under a millisecond through 3 ms of jitter
    # every stored sample maps back onto the edge clock where it was taken
    for t_h, _p in link.samples.snapshot()[-50:]:
        true_mono = emu.clock.smooth_to_mono(t_h)
        assert abs(link.to_local(t_h) - true_mono) < 1.0e6
    assert link.info().state == "ok" and link.info().rate_hz > 60


def test_duplicates_reordering_and_loss_are_counted_and_absorbed(pair):
    link, emu, _ = pair(duplicate=0.2, reorder=0.1, loss=0.05, jitter_ms=1.0, head_image_hz=0, seed=4)
    assert wait_until(lambda: link.stats.packets > 150, 4.0)
    assert link.stats.duplicates > 5 and link.stats.reordered > 3
    snap = link.samples.snapshot()
    ts = [t for t, _ in snap]
    assert ts == sorted(ts) and len(ts) == len(set(ts))  # each sample once, in time order
    assert len(ts) >= 0.8 * emu.stats.generated - 10  # only the lost ones are missing
    assert emu.stats.lost > 0


def test_head_images_are_kept_by_capture_time(pair):
    link, emu, _ = pair(head_image_hz=24)
    assert wait_until(lambda: len(link.images) >= 10, 3.0)
    t_img, img = link.images.latest()
    assert img.width == 160 and img.height == 120 and img.data[:2] == b"\xff\xd8"
    assert link.samples.nearest(t_img)[0] == t_img


def test_with_a_key_unauthenticated_and_forged_packets_are_dropped_and_counted(pair, tmp_path):
    key = generate_key(tmp_path / "k")
    link, emu, _ = pair(key=key, head_image_hz=0)
    assert wait_until(lambda: link.stats.packets > 20)
    p = HeadsetPacket(t_ns=emu.clock.now(), head=Pose(), wrist=Pose((9.0, 9.0, 9.0)))
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for i in range(5):
        s.sendto(encode(p, sender="intruder", seq=i + 1), link.local_addr)  # no tag
        s.sendto(encode(p, key=b"x" * 32, sender="intruder", seq=i + 1), link.local_addr)  # wrong key
        s.sendto(b"\x93garbage" * 3, link.local_addr)
    s.close()
    st = link.transport.stats
    assert wait_until(lambda: st.unauthenticated >= 10 and st.unauthenticated + st.malformed >= 15)
    n = link.stats.packets
    assert wait_until(lambda: link.stats.packets > n + 20)  # the real headset keeps coming through
    assert all(pk.wrist.position != (9.0, 9.0, 9.0) for _, pk in link.samples.snapshot())
    assert link.info().errors >= 15


def test_exumi_text_datagrams(pair):
    link, emu, _ = pair(exumi=True)
    assert wait_until(lambda: link.stats.exumi > 30, 5.0)
    t, p = link.exumi_samples.latest()
    assert not p.head_valid and p.wrist_valid and abs(t - time.monotonic_ns()) < 1e9  # stamped on arrival
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for bad in (b"EE,Y,1,2,3", b"EE,Q,0,0,0,0,0,0,1", b"\x00\x01bin", b"EE,Y,nan,0,0,0,0,0,1", b"\xff" * 300):
        s.sendto(bad, link.exumi_addr)
    s.sendto(b"Start", link.exumi_addr)  # the app's session lines are not errors
    s.close()
    assert wait_until(lambda: link.stats.exumi_bad == 5 and link.stats.exumi_other == 1)
    n = link.stats.exumi
    assert wait_until(lambda: link.stats.exumi > n + 10)


def test_a_headset_clock_jump_is_detected_and_resynchronised(pair):
    link, emu, _ = pair(offset_ms=100.0, jumps=[(1.5, 3000.0)], head_image_hz=0)
    assert wait_until(lambda: link.clock_synced, 3.0)
    assert abs(offset_error_ns(link, emu)) < 1e6
    assert wait_until(lambda: link.stats.clock_jumps == 1, 3.0)
    assert wait_until(lambda: link.clock_synced and abs(offset_error_ns(link, emu)) < 1e6, 4.0)
    # nothing from before the jump is left to pair with
    assert all(t > emu.clock.steps[0][0] + 3.0e9 for t, _ in link.samples.snapshot())
    assert link.errors.get("clock_jump") == 1


def test_a_silent_headset_is_reported_down_then_back(pair):
    link, emu, _ = pair(silences=[(0.5, 1.6)], head_image_hz=0)
    assert wait_until(lambda: link.info().state == "ok", 3.0)
    assert wait_until(lambda: link.info().state == "down", 3.0)
    assert "no headset packet" in link.info().last_error
    assert wait_until(lambda: link.info().state == "ok", 3.0)


def test_guidance_and_task_lists_are_forwarded_to_the_headset(pair):
    link, emu, out = pair(head_image_hz=0)
    assert wait_until(lambda: link.headset_addr is not None)
    g = Guidance(frame_index=7, frame_t_ns=1, wrist_novelty=42.5, head_novelty=10.0, pose_novelty=99.0,
                 recorder_state="recording")
    assert link.forward(g) and link.forward(TaskList(tasks=["pick", "sort"], current="pick"))
    assert wait_until(lambda: emu.stats.guidance == 1 and emu.stats.task_lists == 1)
    text = out.getvalue()
    assert "guidance frame=7 wrist=42.5 head=10.0 pose=99.0" in text and "recorder=recording" in text
    assert "tasks pick, sort (current: pick)" in text
    assert link.stats.forwarded == 2


def test_forwarding_before_any_headset_is_counted_not_raised():
    link = HeadsetLink(HeadsetLinkConfig(bind=("127.0.0.1", 0), exumi_bind=None))
    try:
        assert link.forward(Guidance(frame_index=1, frame_t_ns=0)) is False
        assert link.stats.forward_dropped == 1
    finally:
        link.stop()
