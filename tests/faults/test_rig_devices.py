"""Issue 17: devices that go away and come back in the middle of an episode, in a whole rig (daemon
and edge as processes, the headset emulator as the person, the serial encoder emulator on a pty, the
synthetic camera behind a device node).

tests/edge/test_edge_service.py checks the edge's frames through these faults in one process; here
the question is what the person and the user end up with:

- kept: one episode, not split, every frame the edge sent (no hole in the edge's index);
- marked: the frames of the fault window carry the Missing bit of the device, the others do not;
- seen: the dashboard shows the device down during the fault and ok after it, the edge's STATUS=
  line names it; the person gets started / stopped / a decision, whose reasons name the device when
  the filters reject the episode for it;
- serving: the rig records the next episode normally (checked by the next case on the same rig)."""

from __future__ import annotations

import pytest
from rig_support import Rig, settle

from egoguide.hw.emulate import rig_calibration
from egoguide.hw.rotary import EncoderMotion
from egoguide.hw.rotary.serial_emulator import SerialEncoderEmulator
from egoguide.hw.testing import wait_until
from egoguide.protocol import Missing

pytestmark = pytest.mark.faults


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rig")
    node = tmp / "video0"
    node.touch()
    motion = EncoderMotion()
    motion.hold(3900 + 500)
    enc = SerialEncoderEmulator(motion, rate_hz=200, link=str(tmp / "encoder.tty")).start()
    rig_calibration().save(tmp / "gripper.json")  # the emulated gripper's, as `calibrate gripper` would write
    r = Rig(tmp, camera=f"synthetic://?width=160&height=120&fps=20&device={node}",
            encoder={"device": f"serial://{tmp / 'encoder.tty'}?baud=115200", "calibration": str(tmp / "gripper.json")})
    r.node, r.enc = node, enc
    try:
        r.start()
        assert wait_until(lambda: r.dash_devices().get("encoder") == "ok" and r.dash_devices().get("camera") == "ok",
                          60), r.dash_devices()
        yield r
    finally:
        r.close()
        enc.stop()


def episode_with_fault(rig: Rig, device: str, unplug, replug, fault_s: float = 1.0) -> tuple[list, dict, list]:
    """Record; mid-demonstration the fault comes and goes; stop. (events, the stored episode, what
    the dashboard showed for the device during the fault)."""
    m = rig.mark()
    rig.record(True)
    rig.wait_event("started", m)
    settle(1.0)
    unplug()
    seen = []
    try:
        assert wait_until(lambda: (seen.append(rig.dash_devices().get(device)) or seen[-1]) in ("down", "degraded"),
                          30), seen[-5:]
        assert device in rig.edge_status() or wait_until(lambda: device in rig.edge_status(), 10)
        settle(fault_s)
    finally:
        replug()
    assert wait_until(lambda: rig.dash_devices().get(device) == "ok", 30), rig.dash_devices()
    settle(1.0)
    rig.record(False)
    rig.wait_event(("accepted", "rejected"), m, timeout=90)
    events = rig.events(m)
    eid = events[0].episode_id
    return events, rig.load(eid), seen


def check_kept_and_marked(events: list, ep: dict, bit: Missing, name: str) -> None:
    kinds = [e.event for e in events]
    assert kinds[:2] == ["started", "stopped"] and len(kinds) == 3, kinds  # one episode, not split
    assert ep["verified"], ep["why"]
    idx = ep["index"]
    assert idx == list(range(idx[0], idx[0] + len(idx))), "a frame the edge sent is missing"
    marked = [bool(m & bit) for m in ep["missing"]]
    assert any(marked) and not marked[0] and not marked[-1], marked
    first, last = marked.index(True), len(marked) - 1 - marked[::-1].index(True)
    assert all(marked[first:last + 1]), "the fault window is one run of marked frames"
    assert (last - first + 1) >= 10, "about a second of frames is marked"
    decision = events[-1]
    if decision.event == "rejected":
        assert any(name in r for r in decision.reasons), decision.reasons


def test_camera_unplugged_and_replugged_mid_episode(rig):
    events, ep, seen = episode_with_fault(rig, "camera", lambda: rig.node.unlink(), lambda: rig.node.touch())
    check_kept_and_marked(events, ep, Missing.WRIST_IMAGE, "wrist_image")
    # the gap (over a second) is longer than the filters' 0.5 s: rejected, and the person is told why
    assert events[-1].event == "rejected", events[-1]


def test_encoder_unplugged_and_replugged_mid_episode(rig):
    events, ep, seen = episode_with_fault(rig, "encoder", rig.enc.disconnect, rig.enc.reconnect)
    check_kept_and_marked(events, ep, Missing.GRIPPER, "gripper")
    assert all(not m & Missing.WRIST_IMAGE for m in ep["missing"])  # the camera was fine


def test_headset_clock_step_mid_episode(rig):
    """The headset's clock steps 5 s forward while recording (an NTP step on the Quest): the edge
    detects it and re-synchronises; the episode goes on, one episode, every frame kept, the frames
    paired before the new estimate marked CLOCK_UNSYNCED at most."""
    m = rig.mark()
    rig.record(True)
    rig.wait_event("started", m)
    settle(1.0)
    rig.emu.jump(5000.0)
    settle(2.0)
    rig.record(False)
    rig.wait_event(("accepted", "rejected"), m, timeout=90)
    events = rig.events(m)
    assert [e.event for e in events] == ["started", "stopped", "accepted"], [(e.event, e.reasons) for e in events]
    ep = rig.load(events[0].episode_id)
    idx = ep["index"]
    assert idx == list(range(idx[0], idx[0] + len(idx)))
    # capture times are the edge's clock: no step in them
    gaps = [(b - a) / 1e6 for a, b in zip(ep["t_ns"], ep["t_ns"][1:], strict=False)]
    assert max(gaps) < 500 and min(gaps) > 0, (min(gaps), max(gaps))
    assert wait_until(lambda: "clock" in rig.edge_status(), 30), rig.edge_status()


def test_headset_silent_mid_episode_then_back(rig):
    """The headset goes silent for over 3 s while the person records (Wi-Fi gone, headset taken off), then
    comes back still recording. The edge holds the recording state for ``merge.state_hold_s``, then
    sends frames without it (HEADSET_UNSYNCED, no poses).

    What a user expects: the part before the silence is kept and ends as interrupted (the person did
    not release the button), and the recording that resumes is kept as a fragment (its start was not
    seen), not as a new whole demonstration the person started."""
    m = rig.mark()
    rig.record(True)
    rig.wait_event("started", m)
    settle(1.0)
    rig.emu.silent = True
    try:
        assert wait_until(lambda: rig.dash_devices().get("headset") == "down", 30), rig.dash_devices()
        # longer than the edge's hold of the recording state (merge.state_hold_s = 2 s, counted from the
        # last paired frame, which a loaded machine merges late): a shorter silence is, rightly, no gap
        settle(3.0)
    finally:
        rig.emu.silent = False
    assert wait_until(lambda: rig.dash_devices().get("headset") == "ok", 30), rig.dash_devices()
    settle(1.0)
    rig.record(False)
    rig.wait_event(("accepted", "rejected"), m, n=2, timeout=90)
    events = rig.events(m)
    kinds = [e.event for e in events]
    # kept: both parts, every frame the edge sent while recording
    assert kinds.count("started") == 2, kinds
    for eid in dict.fromkeys(e.episode_id for e in events if e.event == "started"):
        ep = rig.load(eid)
        assert ep["verified"] and ep["index"] == list(range(ep["index"][0], ep["index"][0] + len(ep["index"])))
    # marked and seen
    first_end = next(e for e in events if e.event in ("stopped", "interrupted"))
    second = [e for e in events if e.event == "started"][1]
    assert first_end.event == "interrupted", f"the person sees {first_end.event!r} ({first_end.detail!r})"
    assert second.detail.startswith("fragment:"), f"the resumed recording starts as {second.detail!r}"
