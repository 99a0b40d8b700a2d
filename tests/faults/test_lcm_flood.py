"""Issue 17: the LCM bus flooded. The daemon ingests a wired edge on the bus (udpm inside the private
namespace: run through scripts/netns); meanwhile another process on the bus floods the same channel
with garbage, truncated envelopes, and valid EdgeFrames of another sender, as fast as it can.

What a user relies on: every frame of the wired edge's episode is kept (counted), the episode is
decided as usual and the person's RecorderEvents are published; the refused messages are counted in
the STATUS= line ("bad packets"); the flooding sender is a rig that never records (no episode)."""

from __future__ import annotations

import os
import re
import threading
import time
from dataclasses import replace

import lcm
import pytest
from ws_support import daemon_thread, ws_config

from egoguide.hw.testing import Scene, free_udp_port, wait_until
from egoguide.protocol import encode
from egoguide.protocol.channels import EDGE_FRAME
from egoguide.protocol.transport import open_transport
from egoguide.workstation.store import Store

pytestmark = [pytest.mark.faults, pytest.mark.lcm]


def bad_count(line: str) -> int:
    m = re.search(r"(\d+) bad packets", line)
    return int(m.group(1)) if m else 0


def test_a_flooded_bus_does_not_starve_the_valid_edge_stream(tmp_path):
    bus = f"udpm://239.255.76.69:{20000 + os.getpid() % 20000}?ttl=0"
    cfg = ws_config(tmp_path, free_udp_port(), session="flood")
    cfg["ingest"]["urls"] = [bus]
    stop = threading.Event()
    flooded = {"garbage": 0, "valid": 0}
    scene = Scene()
    foreign = [encode(replace(f, recording=False), None, sender="flooder", clock="edge", t_ns=f.t_ns)
               for f in scene.frames(20)]

    def flood() -> None:
        lc = lcm.LCM(bus)
        k = 0
        while not stop.is_set():
            for _ in range(10):  # 30 messages a burst, ~100 bursts a second: ~150x the edge's rate
                lc.publish(EDGE_FRAME, os.urandom(200))  # garbage
                lc.publish(EDGE_FRAME, foreign[k % 20][: len(foreign[k % 20]) // 2])  # cut short
                lc.publish(EDGE_FRAME, foreign[k % 20])  # valid, another sender, not recording
                flooded["garbage"] += 2
                flooded["valid"] += 1
                k += 1
            time.sleep(0.01)

    with daemon_thread(cfg) as d:
        edge = open_transport(bus, sender="edge-wired", clock="edge", subscribe=None)
        th = threading.Thread(target=flood, daemon=True)
        th.start()
        try:
            assert wait_until(lambda: flooded["valid"] > 200, 30)
            frames = list(scene.frames(80))
            for k, f in enumerate(frames):  # 2 idle, 70 recording, 8 idle: one whole episode
                edge.send(replace(f, recording=2 <= k < 72))
                time.sleep(0.02)
            assert wait_until(lambda: d.recorder.stats.accepted + d.recorder.stats.rejected >= 1, 60), \
                d.status_line()
        finally:
            stop.set()
            th.join(10)
            edge.close()
        assert wait_until(lambda: bad_count(d.status_line()) > 0, 30), d.status_line()
        line = d.status_line()
        assert "flooder" in d.ingest.links and d.recorder.states().get("flooder") in ("idle", None)
    rows = Store(tmp_path / "state" / "store", readonly=True).catalog.episodes()
    assert [(r.rig, r.frames) for r in rows] == [("edge-wired", 70)], (rows, flooded, line)
    assert rows[0].status == "accepted", rows[0].reasons
