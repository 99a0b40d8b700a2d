"""The workstation daemon over real UDP: recording, replies to the edge, the LCM session log, replay,
systemd notifications, bad input."""

from __future__ import annotations

import socket
import subprocess
import sys
import time

import pytest
from ws_support import EdgeSender, daemon_process, daemon_thread, episode_digest, ws_config

from egoguide.hw.testing import Scene, free_udp_port, wait_until, write_toml
from egoguide.protocol import DeviceInfo, DeviceStatus, decode_envelope
from egoguide.protocol.channels import DEVICE_STATUS, EDGE_FRAME, RECORDER_EVENT
from egoguide.workstation.config import from_dict
from egoguide.workstation.replay import replay
from egoguide.workstation.sessionlog import read_events, session_files
from egoguide.workstation.store import Store


def test_daemon_records_answers_the_edge_and_logs_the_session(tmp_path):
    port = free_udp_port()
    with daemon_thread(ws_config(tmp_path, port, session="lab1")) as d:
        edge = EdgeSender(port)
        bad = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        frames = list(Scene().frames(60))
        edge.t.send(DeviceStatus(devices=[DeviceInfo("camera", rate_hz=20.0)], uptime_s=3.0))
        for k, f in enumerate(frames):
            if k % 10 == 5:  # garbage and truncated datagrams in between: counted, nothing else lost
                bad.sendto(b"\x92\x00garbage", ("127.0.0.1", port))
                bad.sendto(edge.t.encoder.encode(f)[:300], ("127.0.0.1", port))
            edge.send([f], on=lambda _k, k=k: 5 <= k < 50)
        evs = edge.events(timeout=10, until="accepted")
        assert [e.event for e in evs] == ["started", "stopped", "accepted"]
        assert evs[0].episode_id == "lab1-edge-01-0001" and evs[2].frames == 45 and evs[0].rig == "edge-01"
        assert wait_until(lambda: "bad packets" in d.status_line())
        assert d.ingest.links["edge-01"].status.devices[0].name == "camera"
        assert d.ingest.links["edge-01"].frames == 60
        bad.close()
        edge.close()
    store = Store(tmp_path / "state" / "store", readonly=True)
    [row] = store.catalog.episodes()
    assert row.frames == 45 and row.status == "accepted" and row.session == "lab1"
    # The session log is an LCM log: every ingested message (and our replies) on its channel.
    [log] = session_files(tmp_path / "state" / "sessions" / "lab1.000.lcmlog")
    chans: dict[str, int] = {}
    indices = []
    for _ts, ch, data in read_events([log]):
        chans[ch] = chans.get(ch, 0) + 1
        if ch == EDGE_FRAME:
            indices.append(decode_envelope(data).msg.index)
    assert chans[EDGE_FRAME] == 60 and chans[DEVICE_STATUS] == 1 and chans[RECORDER_EVENT] == 3
    assert indices == list(range(60))


def test_session_log_rotates_and_replay_reads_every_part(tmp_path):
    port = free_udp_port()
    cfg = ws_config(tmp_path, port, session="rot", session_log={"max_file_mb": 0.2})
    with daemon_thread(cfg):
        edge = EdgeSender(port)
        edge.send(Scene().frames(70), on=lambda k: 5 <= k < 65, period_s=0.002)
        assert edge.events(timeout=10, until="accepted")
        edge.close()
    parts = session_files(tmp_path / "state" / "sessions" / "rot.000.lcmlog")
    assert len(parts) >= 3 and all(p.stat().st_size < 0.25 * 1024 * 1024 for p in parts)
    cfg2 = from_dict(ws_config(tmp_path / "r", port, session="rot"))
    res = replay(parts[1], cfg2, fast=True)  # any part names the whole session
    assert res.files == parts and res.by_type["EdgeFrame"] == 70
    live = Store(tmp_path / "state" / "store", readonly=True)
    again = Store(cfg2.store_path, readonly=True)
    assert [episode_digest(live, r) for r in live.catalog.episodes()] == \
        [episode_digest(again, r) for r in again.catalog.episodes()]


@pytest.mark.slow
def test_emulated_rig_session_replays_to_the_same_episodes_and_decisions(tmp_path):
    """Live from `egoguide emulate rig` (headset + encoder + edge processes), then the session log
    replayed into an empty store: the same episodes, frames and filter decisions."""
    port = free_udp_port()
    # The emulated headset's 36 Hz head camera leaves ~20 % of wrist frames without a head image
    # within the edge's pairing window: tolerate that, keep every other default.
    filters = {"missing_fraction": {"head_image": 0.35}}
    cfg = ws_config(tmp_path, port, session="emu", filters=filters)
    with daemon_thread(cfg) as d:
        rig = subprocess.run(
            [sys.executable, "-m", "egoguide.cli.main", "emulate", "rig", "--workstation", f"127.0.0.1:{port}",
             "--ports", "auto", "--duration", "6", "--recording", "cycle:1.6:0.8", "--task", "pick cube",
             "--dir", str(tmp_path / "rig")], capture_output=True, text=True, timeout=60)
        assert rig.returncode == 0, rig.stderr[-2000:]
        # after the rig stops, an episode still open ends by silence (as it would live)
        assert wait_until(lambda: d.recorder.recording == 0 and d.recorder.wait_idle(0.1), timeout=10)
        time.sleep(0.3)
    live = Store(tmp_path / "state" / "store", readonly=True)
    rows = live.catalog.episodes()
    assert len(rows) >= 2, [r.id for r in rows]
    assert all(r.task == "pick cube" and r.rig == "edge-emu" for r in rows)
    assert any(r.status == "accepted" and r.frames >= 20 for r in rows), [(r.id, r.status, r.reasons) for r in rows]
    cfg2 = from_dict(ws_config(tmp_path / "again", port, session="emu", filters=filters))
    res = replay(tmp_path / "state" / "sessions" / "emu.000.lcmlog", cfg2, fast=True)
    assert res.bad == 0 and res.by_type["EdgeFrame"] > 40
    again = Store(cfg2.store_path, readonly=True)
    assert [episode_digest(live, r) for r in rows] == [episode_digest(again, r) for r in again.catalog.episodes()]


def test_replay_at_speed_keeps_the_pace(tmp_path):
    port = free_udp_port()
    with daemon_thread(ws_config(tmp_path, port, session="pace")):
        edge = EdgeSender(port)
        edge.send(Scene().frames(30), on=lambda k: 2 <= k < 28, period_s=0.02)  # ~0.6 s of log
        assert edge.events(timeout=10, until="accepted")
        edge.close()
    log = tmp_path / "state" / "sessions" / "pace.000.lcmlog"
    cfg2 = from_dict(ws_config(tmp_path / "r", port, session="pace"))
    res = replay(log, cfg2, speed=2.0)
    assert res.log_span_s > 0.5 and res.wall_s >= res.log_span_s / 2 * 0.9
    assert len(res.episodes) == 1


def test_daemon_subprocess_notifies_systemd_and_stops_cleanly(tmp_path):
    port = free_udp_port()
    cfg = write_toml(tmp_path / "ws.toml", ws_config(tmp_path, port, session="svc"))
    with daemon_process(cfg, tmp_path, watchdog_usec=300_000) as p:
        p.wait_ready()
        assert "listening on" in p.wait_for("STATUS=")
        p.wait_for("WATCHDOG=1", timeout=5)
        edge = EdgeSender(port)
        edge.send(Scene().frames(40), on=lambda k: k < 30)
        assert edge.events(timeout=10, until="accepted")
        edge.send(Scene().frames(40, start_index=100, t0_ns=2 * 10**12), on=lambda k: True)  # left open
        time.sleep(0.3)
        edge.close()
        assert p.stop() == 0, p.tail()
        p.wait_for("STOPPING=1")
    rows = Store(tmp_path / "state" / "store", readonly=True).catalog.episodes()
    assert [(r.frames, r.end_reason) for r in rows] == [(30, "stopped"), (40, "shutdown")]
    assert rows[1].interrupted and rows[1].status == "accepted"


def test_bad_config_is_a_clear_error(tmp_path):
    p = tmp_path / "ws.toml"
    p.write_text("[filters]\nblur_threshold = 3\n")
    r = subprocess.run([sys.executable, "-m", "egoguide.cli.main", "workstation", "run", "--config", str(p)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and f"{p}: [filters] unknown key 'blur_threshold'" in r.stderr


def test_faults_over_udp_reordered_duplicated_missing_and_undecodable(tmp_path):
    """What a flaky Wi-Fi link and a failing camera do to the frames, through the real socket path."""
    import random

    from egoguide.hw.testing import SceneConfig
    from egoguide.protocol import Missing

    port = free_udp_port()
    with daemon_thread(ws_config(tmp_path, port, session="faults")):
        edge = EdgeSender(port)
        good = [f for f in Scene().frames(40)]
        order = list(range(1, 39))
        rnd = random.Random(3)
        for i in range(0, 36, 3):  # local reordering, as a Wi-Fi retry does
            j = i + rnd.randrange(1, 3)
            order[i], order[j] = order[j], order[i]
        arrival = [good[0]] + [good[k] for k in order] + [good[7], good[20]]  # + duplicates
        edge.send(arrival, on=lambda k: True)
        edge.send([good[39]], on=lambda k: False)
        bad = Scene(SceneConfig(seed=5, corrupt_jpeg_frames=set(range(5, 25)),
                                drop={k: Missing.GRIPPER for k in range(30, 32)}))  # 5 %: tolerated
        edge.send(bad.frames(41, start_index=100, t0_ns=2 * 10**12), on=lambda k: k < 40)
        evs = edge.events(timeout=10, until="rejected")
        edge.close()
    assert [e.event for e in evs if e.event in ("accepted", "rejected")] == ["accepted", "rejected"]
    store = Store(tmp_path / "state" / "store", readonly=True)
    first, second = store.catalog.episodes()
    with store.load_episode(first.id) as ep:
        assert list(ep.index) == list(range(39)) and first.status == "accepted"
        assert [ep.wrist_jpeg(i) for i in range(39)] == [f.wrist_image.data for f in good[:39]]
    assert second.status == "rejected" and second.reason_codes == ["missing_wrist_image"]
    assert "20 undecodable" in second.reasons[0]["detail"] and second.reasons[0]["frames"][:3] == [5, 6, 7]
    with store.load_episode(second.id) as ep:  # kept as they arrived, for audit
        assert ep.wrist_jpeg(5) is not None and ep.wrist_image(5) is None and ep.missing[31] & Missing.GRIPPER
