"""The daemon on the LCM bus (udpm inside the private namespace: run with scripts/netns): republishing
what it ingests, ingesting from an edge that publishes on the bus, and lcm-logplayer playing a
session log back onto the bus."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from ws_support import EdgeSender, daemon_thread, ws_config

from egoguide.hw.testing import Scene, free_udp_port
from egoguide.protocol.channels import EDGE_FRAME, RECORDER_EVENT
from egoguide.protocol.transport import open_transport
from egoguide.workstation.store import Store

pytestmark = pytest.mark.lcm
BUS = "udpm://239.255.76.67:7667?ttl=0"
_NEXT_TO_PYTHON = Path(sys.executable).with_name("lcm-logplayer")  # pip install lcm puts it in the venv
PLAYER = shutil.which("lcm-logplayer") or (str(_NEXT_TO_PYTHON) if _NEXT_TO_PYTHON.exists() else None)


def _collect(bus, seconds, want=None):
    got = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        r = bus.recv(timeout=0.05)
        if r is not None:
            got.append(r)
            if want and want(got):
                break
    return got


def test_daemon_republishes_on_the_bus(tmp_path):
    port = free_udp_port()
    listener = open_transport(BUS, sender="dashboard")
    with daemon_thread(ws_config(tmp_path, port, session="bus", ingest={"lcm_url": BUS})):
        edge = EdgeSender(port)
        edge.send(Scene().frames(30), on=lambda k: 2 <= k < 27, period_s=0.01)
        got = _collect(listener, 8, lambda g: any(getattr(r.msg, "event", "") == "accepted" for r in g)
                       and sum(1 for r in g if r.channel == EDGE_FRAME) >= 30)
        edge.close()
    listener.close()
    frames = [r for r in got if r.channel == EDGE_FRAME]
    events = [r.msg.event for r in got if r.channel == RECORDER_EVENT]
    assert len(frames) == 30 and frames[0].env.sender == "edge-01", "frames keep their edge as sender"
    assert events == ["started", "stopped", "accepted"]


def test_daemon_ingests_from_an_edge_on_the_bus(tmp_path):
    cfg = ws_config(tmp_path, free_udp_port(), session="wired")
    cfg["ingest"]["urls"] = [BUS]
    with daemon_thread(cfg):
        edge = open_transport(BUS, sender="edge-wired", clock="edge", subscribe=None)
        for k, f in enumerate(Scene().frames(40)):
            edge.send(f.__class__(**{**f.__dict__, "recording": k < 35}))
            time.sleep(0.005)
        time.sleep(1.0)
        edge.close()
    [row] = Store(tmp_path / "state" / "store", readonly=True).catalog.episodes()
    assert row.rig == "edge-wired" and row.frames == 35 and row.status == "accepted"


@pytest.mark.skipif(PLAYER is None, reason="lcm-logplayer is not installed")
def test_lcm_logplayer_plays_a_session_log(tmp_path):
    port = free_udp_port()
    with daemon_thread(ws_config(tmp_path, port, session="play")):
        edge = EdgeSender(port)
        edge.send(Scene().frames(25), on=lambda k: k < 22)
        assert edge.events(timeout=10, until="accepted")
        edge.close()
    log = tmp_path / "state" / "sessions" / "play.000.lcmlog"
    listener = open_transport(BUS, sender="spy")
    p = subprocess.Popen([PLAYER, "-s", "4", "-l", BUS, str(log)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    got = _collect(listener, 10, lambda g: sum(1 for r in g if r.channel == EDGE_FRAME) >= 25)
    p.wait(timeout=10)
    listener.close()
    idx = [r.msg.index for r in got if r.channel == EDGE_FRAME]
    assert idx == list(range(25))
