"""The recorder state machine, fed in-process (no sockets): episodes, metadata, events, faults."""

from __future__ import annotations

import json
import random
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from egoguide.hw.testing import FRAME_NS, Scene, SceneConfig
from egoguide.protocol import Missing
from egoguide.workstation.filters import FilterConfig
from egoguide.workstation.recorder import Recorder, RecorderConfig, RigInfo
from egoguide.workstation.store import Store, StoreConfig

CFG = StoreConfig(reserve_mb=0.25, min_free_mb=1)


class Events:
    def __init__(self):
        self.items = []

    def __call__(self, rig, ev):
        self.items.append((rig, ev))

    def kinds(self, rig=None):
        return [e.event for r, e in self.items if rig is None or r == rig]


def _run(rec, rig, frames, on, t0=0, step=FRAME_NS, epoch=None):
    """Feed ``frames``; ``on(k)`` says whether frame k has the recording flag set."""
    for k, f in enumerate(frames):
        rec.feed(rig, replace(f, recording=on(k)), recv_t_ns=t0 + k * step, wall=1.7e9 + k * 0.05, epoch=epoch)


def test_button_presses_make_episodes_with_metadata(tmp_path):
    store, ev, accepted = Store(tmp_path, CFG), Events(), []
    cfg = RecorderConfig(session="lab-0601", scene="table-1", operator="ana", rigs={"edge-02": RigInfo("table-2")})
    rec = Recorder(store, cfg, on_event=ev, on_episode_accepted=[accepted.append], background=False)
    frames = list(Scene(SceneConfig(task="pick cube")).frames(120))
    _run(rec, "edge-01", frames, lambda k: 10 <= k < 60 or 80 <= k < 110)
    assert rec.state("edge-01") == ("idle", "lab-0601-edge-01-0002")
    assert ev.kinds() == ["started", "stopped", "accepted", "started", "stopped", "accepted"]
    rows = store.catalog.episodes()
    assert [(r.id, r.frames, r.task, r.scene, r.operator, r.status) for r in rows] == [
        ("lab-0601-edge-01-0001", 50, "pick cube", "table-1", "ana", "accepted"),
        ("lab-0601-edge-01-0002", 30, "pick cube", "table-1", "ana", "accepted"),
    ]
    with store.load_episode(rows[0].id) as ep:
        assert list(ep.index) == list(range(10, 60))
    # the memory hook gets the accepted episode downsampled to 2 Hz, full data stay at 20 Hz
    assert [len(a) for a in accepted] == [5, 3] and list(accepted[0].frame_indices) == [0, 10, 20, 30, 40]
    assert rows[0].memory_frames == 5
    stopped = [e for _, e in ev.items if e.event == "stopped"][0]
    assert stopped.frames == 50 and stopped.duration_s == pytest.approx(2.5)


def test_partial_demonstration_flag_and_task_come_from_the_headset(tmp_path):
    store = Store(tmp_path, CFG)
    rec = Recorder(store, RecorderConfig(session="s"), background=False)
    frames = list(Scene(SceneConfig(task="garlic storage", partial=True)).frames(40))
    _run(rec, "edge-01", frames, lambda k: k < 30)
    [row] = store.catalog.episodes()
    assert row.partial and row.task == "garlic storage"
    assert store.catalog.episodes(partial=True)[0].id == row.id


def test_two_rigs_record_at_once_into_one_catalog(tmp_path):
    store, ev = Store(tmp_path, CFG), Events()
    rec = Recorder(store, RecorderConfig(session="s", rigs={"b": RigInfo(scene="kitchen", operator="bo")}),
                   on_event=ev, background=True)
    a = list(Scene(SceneConfig(task="pick cube", seed=1)).frames(50))
    b = list(Scene(SceneConfig(task="sort peppers", seed=2)).frames(50, start_index=1000))
    for k in range(50):  # interleaved arrival
        rec.feed("a", replace(a[k], recording=5 <= k < 45), recv_t_ns=k * FRAME_NS)
        rec.feed("b", replace(b[k], recording=k < 30), recv_t_ns=k * FRAME_NS + 1)
    rec.close()
    rows = {r.rig: r for r in store.catalog.episodes()}
    assert rows["a"].frames == 40 and rows["a"].task == "pick cube"
    assert rows["b"].frames == 30 and rows["b"].scene == "kitchen" and rows["b"].operator == "bo"
    assert ev.kinds("a") == ["started", "stopped", "accepted"] and ev.kinds("b") == ["started", "stopped", "accepted"]


def test_silent_edge_ends_the_episode_as_interrupted_and_keeps_it(tmp_path):
    store, ev = Store(tmp_path, CFG), Events()
    rec = Recorder(store, RecorderConfig(session="s", silence_timeout_s=1.0), on_event=ev, background=False)
    _run(rec, "edge-01", list(Scene().frames(30)), lambda k: True)
    last = 29 * FRAME_NS
    rec.tick(now_ns=last + 900_000_000)
    assert rec.state("edge-01")[0] == "recording"
    rec.tick(now_ns=last + 1_100_000_000)
    [row] = store.catalog.episodes()
    assert row.interrupted and row.end_reason == "interrupted" and row.frames == 30 and row.status == "accepted"
    assert ev.kinds() == ["started", "interrupted", "accepted"]
    assert "no frame from the edge for 1.1 s" in [e for _, e in ev.items if e.event == "interrupted"][0].detail


def test_edge_restart_mid_episode_ends_it(tmp_path):
    store, ev = Store(tmp_path, CFG), Events()
    rec = Recorder(store, RecorderConfig(session="s"), on_event=ev, background=False)
    frames = list(Scene().frames(60))
    _run(rec, "e", frames[:30], lambda k: True, epoch=111)
    _run(rec, "e", [replace(f, index=f.index - 30) for f in frames[30:]], lambda k: True, t0=30 * FRAME_NS,
         epoch=222)
    rec.close()
    rows = store.catalog.episodes()
    assert [(r.end_reason, r.frames) for r in rows] == [("edge_restart", 30), ("shutdown", 30)]
    assert all(r.interrupted for r in rows)


def test_out_of_order_duplicated_and_late_frames(tmp_path):
    store = Store(tmp_path, CFG)
    rec = Recorder(store, RecorderConfig(session="s"), background=False)
    frames = [replace(f, recording=True) for f in Scene().frames(40)]
    arrival = list(frames)
    rnd = random.Random(7)
    for i in range(0, 38, 4):  # swap neighbours: out of order
        arrival[i], arrival[i + 1] = arrival[i + 1], arrival[i]
    arrival += [frames[5], frames[17]]  # duplicates
    for k, f in enumerate(arrival):
        rec.feed("e", f, recv_t_ns=k * FRAME_NS)
    rec.feed("e", replace(frames[39], recording=False, index=40, t_ns=frames[39].t_ns + FRAME_NS))
    late = frames[rnd.randrange(40)]
    rec.feed("e", late)  # a late frame of the finished episode must not open a new one
    assert rec.stats.duplicates == 2 and rec.stats.reordered == 10 and rec.stats.stale == 1
    [row] = store.catalog.episodes()
    with store.load_episode(row.id) as ep:
        assert list(ep.index) == list(range(40))
        assert [ep.wrist_jpeg(i) for i in range(40)] == [f.wrist_image.data for f in frames]


def test_missing_modalities_and_undecodable_jpegs_are_recorded_then_rejected(tmp_path):
    store, ev = Store(tmp_path, CFG), Events()
    rec = Recorder(store, RecorderConfig(session="s"), on_event=ev, background=False)
    sc = Scene(SceneConfig(drop={k: Missing.HEAD_IMAGE | Missing.HEAD_POSE for k in range(5, 25)},
                           corrupt_jpeg_frames=set(range(30, 40))))
    _run(rec, "e", list(sc.frames(50)), lambda k: k < 49)
    [row] = store.catalog.episodes()
    assert row.frames == 49 and row.status == "rejected"
    assert set(row.reason_codes) == {"missing_head_image", "missing_head_pose", "missing_wrist_image"}
    rej = [e for _, e in ev.items if e.event == "rejected"][0]
    assert any(r.startswith("missing_wrist_image: ") and "10 undecodable" in r for r in rej.reasons)
    with store.load_episode(row.id) as ep:  # rejected episodes stay on disk, marked
        assert ep.accepted is False and ep.head_jpeg(6) is None and ep.wrist_image(31) is None


def test_filter_thresholds_come_from_the_config(tmp_path):
    store = Store(tmp_path, CFG)
    rec = Recorder(store, RecorderConfig(session="s"), FilterConfig(min_frames=100), background=False)
    _run(rec, "e", list(Scene().frames(60)), lambda k: k < 59)
    assert store.catalog.episodes()[0].reason_codes == ["too_short"]


def test_hook_failure_does_not_lose_the_episode(tmp_path):
    store = Store(tmp_path, CFG)

    def broken(ep):
        raise RuntimeError("memory is broken")

    rec = Recorder(store, RecorderConfig(session="s"), on_episode_accepted=[broken], background=False)
    _run(rec, "e", list(Scene().frames(30)), lambda k: k < 29)
    assert store.catalog.episodes()[0].status == "accepted" and rec.stats.errors == 1


def test_full_disk_stops_recording_cleanly_and_corrupts_nothing(tmp_path):
    """On a real 3 MiB filesystem (a tmpfs in a private mount namespace, so it needs no root outside
    and vanishes with the process), the disk fills mid-episode. The scenario and its checks run in
    that namespace: tests/workstation/ws_diskfull.py."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    script = Path(__file__).resolve().with_name("ws_diskfull.py")
    inner = f"mount -t tmpfs -o size=3m tmpfs '{mnt}' && exec '{sys.executable}' '{script}' '{mnt}'"
    if shutil.which("unshare") is None:
        pytest.skip("needs unshare(1) to mount a size-limited tmpfs in a private mount namespace")
    r = subprocess.run(["unshare", "-rm", "sh", "-c", inner], capture_output=True, text=True, timeout=120)
    if r.returncode != 0 and "mount" in r.stderr and "ws_diskfull" not in r.stderr:
        pytest.skip(f"cannot mount a tmpfs in a private namespace here: {r.stderr.strip()[:200]}")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["end_reasons"] == ["stopped", "disk_full"] and res["disk_full"]
    assert 10 < res["frames_when_full"] < 278 and res["all_verified"] and res["refused_event"]


def test_a_flood_of_sender_ids_is_bounded(tmp_path):
    store = Store(tmp_path, CFG)
    rec = Recorder(store, RecorderConfig(session="s", max_rigs=2), background=False)
    f = replace(next(Scene().frames(1)), recording=True)
    rec.feed("a", f)
    rec.feed("b", f)
    for k in range(50):  # forged senders while both rigs record
        rec.feed(f"forged-{k}", f)
    assert set(rec.rigs) == {"a", "b"} and rec.stats.unknown_rig_dropped == 50
    rec.feed("a", replace(f, recording=False, index=1, t_ns=f.t_ns + FRAME_NS))
    rec.wait_idle()
    rec.feed("c", f)  # the idle rig makes room for a new one
    assert set(rec.rigs) == {"b", "c"}
    rec.close()


def test_a_frame_from_the_far_future_does_not_block_the_next_episode(tmp_path):
    store = Store(tmp_path, CFG)
    rec = Recorder(store, RecorderConfig(session="s"), background=False)
    frames = [replace(f, recording=True) for f in Scene().frames(60)]
    for f in frames[:25]:
        rec.feed("e", f)
    rec.feed("e", replace(frames[25], t_ns=2**62))  # a corrupt timestamp inside the episode
    rec.feed("e", replace(frames[26], recording=False))
    for f in frames[30:]:
        rec.feed("e", f)  # the next button press
    rec.close()
    assert [r.frames for r in store.catalog.episodes()] == [26, 30]
