"""What a session was travels in its log: ``egoguide replay`` with no config gives back the scene, the
operator, each episode's guided flag (as the live recorder decided it from its consumers) and the
tool-point calibration in force."""

from __future__ import annotations

import json

import numpy as np
from ws_support import EdgeSender, daemon_thread, episode_digest, ws_config

from egoguide.common.transform_file import TransformFile, save_transform
from egoguide.hw.testing import Scene, free_udp_port
from egoguide.workstation.config import from_dict
from egoguide.workstation.consumers import FrameConsumer
from egoguide.workstation.replay import replay
from egoguide.workstation.sessionlog import SESSION_CHANNEL, read_events, read_session_notes, session_files
from egoguide.workstation.store import Store


class _GuidesFirstEpisode(FrameConsumer):
    """Says it is guiding the rig for the first episode only (as a guidance service whose
    published novelty stopped would)."""

    name = "guides-first"

    def __init__(self) -> None:
        self.started = 0

    def offer_frame(self, rig, frame) -> None:
        pass

    def guided(self, rig: str) -> bool:
        self.started += 1
        return self.started == 1


def test_replay_reproduces_the_session_scene_guided_and_tool_calibration(tmp_path):
    port = free_udp_port()
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.03, 0.15]
    cal = save_transform(tmp_path / "handeye.json", TransformFile("controller", "tool", T))
    cfg = ws_config(tmp_path, port, session="lab7", recorder={"scene": "bench-3", "operator": "ana"},
                    ingest={"tool_calibration": str(cal)})
    with daemon_thread(cfg, consumers=[_GuidesFirstEpisode()]):
        edge = EdgeSender(port)
        edge.send(Scene().frames(95), on=lambda k: 5 <= k < 45 or 52 <= k < 92, period_s=0.001)
        evs = edge.events(timeout=15, until="accepted", n=2)
        assert sum(e.event == "accepted" for e in evs) == 2
        edge.close()
    log0 = tmp_path / "state" / "sessions" / "lab7.000.lcmlog"
    first = next(iter(read_events(session_files(log0))))
    assert first[1] == SESSION_CHANNEL and json.loads(first[2])["recorder"]["scene"] == "bench-3"
    notes = read_session_notes(session_files(log0))
    assert notes.session["recorder"]["guided"] == "auto" and len(notes.episodes) == 2
    live = Store(tmp_path / "state" / "store", readonly=True)
    lrows = live.catalog.episodes()
    assert [r.guided for r in lrows] == [True, False] and {r.scene for r in lrows} == {"bench-3"}
    # A replay with a bare config: the session as the log says it was.
    cal.unlink()  # the calibration travels in the log: the file is not needed
    again_cfg = from_dict(ws_config(tmp_path / "r", port))
    res = replay(log0, again_cfg, fast=True)
    assert res.settings == "log" and res.session == "lab7"
    again = Store(again_cfg.store_path, readonly=True)
    rows = again.catalog.episodes()
    assert [(r.id, r.guided, r.scene, r.operator, r.status) for r in rows] == \
        [(r.id, r.guided, r.scene, r.operator, r.status) for r in lrows]
    assert [r.tool_calibration["sha256"] for r in rows] == [r.tool_calibration["sha256"] for r in lrows]
    assert [episode_digest(live, r) for r in lrows] == [episode_digest(again, r) for r in rows]
    # Asked to ignore the log's settings, it is the config's session: no scene, unguided, raw pose.
    plain_cfg = from_dict(ws_config(tmp_path / "p", port))
    res = replay(log0, plain_cfg, fast=True, session="plain", use_log_settings=False)
    plain = Store(plain_cfg.store_path, readonly=True).catalog.episodes()
    assert [(r.guided, r.scene, r.tool_calibration) for r in plain] == [(False, "", {})] * 2
