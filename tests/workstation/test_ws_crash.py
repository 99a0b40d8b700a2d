"""kill -9 of the daemon (a real subprocess) in the middle of an episode, then a restart."""

from __future__ import annotations

import os
import random
import signal
import threading
import time

from ws_support import EdgeSender, daemon_process, ws_config

from egoguide.hw.testing import Scene, free_udp_port, write_toml
from egoguide.workstation.sessionlog import read_events, session_files
from egoguide.workstation.store import Store

FPS = 20


def test_kill_9_mid_episode_loses_at_most_half_a_second(tmp_path):
    port = free_udp_port()
    cfg = write_toml(tmp_path / "ws.toml", ws_config(tmp_path, port, session="crash"))
    p = daemon_process(cfg, tmp_path)
    edge = EdgeSender(port)
    stop = threading.Event()
    sent_at: list[float] = []
    frames = list(Scene().frames(200))

    def stream():  # a live edge at 20 Hz, recording throughout
        for f in frames:
            if stop.is_set():
                return
            edge.send([f])
            sent_at.append(time.monotonic())
            time.sleep(1 / FPS)

    try:
        p.wait_ready()
        th = threading.Thread(target=stream)
        th.start()
        time.sleep(1.0 + random.Random(4).random())  # somewhere in the middle of the episode
        os.kill(p.pid, signal.SIGKILL)
        killed_at = time.monotonic()
        p.proc.wait(timeout=10)
        stop.set()
        th.join()
        sent_before = sum(1 for t in sent_at if t < killed_at)
        assert sent_before >= 20
        assert list((tmp_path / "state" / "store" / "recording").glob("*.eglog")), "the open log survives"

        with daemon_process(cfg, tmp_path, "daemon2") as p2:
            p2.wait_ready()
            assert p2.stop() == 0, p2.tail()
    finally:
        stop.set()
        p.close()
        edge.close()

    store = Store(tmp_path / "state" / "store", readonly=True)
    [row] = store.catalog.episodes()
    assert row.recovered and row.interrupted and row.end_reason == "recovered"
    lost = sent_before - row.frames
    assert 0 <= lost <= FPS // 2, f"{lost} frames lost ({sent_before} sent before the kill, {row.frames} kept)"
    assert row.status == "accepted", row.reasons  # recovered episodes are filtered at the restart
    ok, why = store.verify(row.id)
    assert ok, why
    with store.load_episode(row.id) as ep:
        assert list(ep.index) == list(range(row.frames))
        assert [ep.wrist_jpeg(i) for i in range(len(ep))] == [f.wrist_image.data for f in frames[:row.frames]]
    # the killed run's session log is still readable (a cut-off last event is dropped), and the
    # restart continued the session in a new part
    parts = session_files(tmp_path / "state" / "sessions" / "crash.000.lcmlog")
    assert [q.name for q in parts] == ["crash.000.lcmlog", "crash.001.lcmlog"]
    n = sum(1 for _ in read_events(parts[:1]))
    assert n >= row.frames
