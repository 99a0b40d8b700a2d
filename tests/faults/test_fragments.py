"""Issue 17, defect 5: an episode whose start the recorder did not see is a fragment, not a
demonstration. Before the fix a daemon restarted mid-recording (or an edge back after the silence
timeout) started an ordinary episode on the first ``recording=True`` frame, and 45-74-frame
fragments were accepted and trained on as whole demonstrations.

What a user relies on: the episode is kept and marked (catalog ``start = "joined"``, its note, the
``started`` event's detail, the ``accepted`` event's reasons, the daemon's status line), shown by
``dataset list`` (flag F) and ``dataset stats`` (its own column, not counted as an episode), left out
of the LeRobot export and of both policy sources unless asked for (then flagged partial)."""

from __future__ import annotations

import contextlib
import io
import json
import sqlite3
import threading
from dataclasses import replace

import pytest

from egoguide.cli.main import main
from egoguide.hw.testing import FRAME_NS, Scene
from egoguide.workstation.dataset.lerobot import ExportConfig, export_lerobot
from egoguide.workstation.filters import FilterConfig
from egoguide.workstation.policy.sources import open_source
from egoguide.workstation.recorder import Recorder, RecorderConfig
from egoguide.workstation.store import Store, StoreConfig
from egoguide.workstation.store.catalog import Catalog

pytestmark = pytest.mark.faults
CFG = StoreConfig(reserve_mb=0, min_free_mb=0, fsync_interval_s=0.05)
FILTERS = FilterConfig(min_frames=5, min_duration_s=0.2)


class Edge:
    """One edge's frame stream (a running frame counter and clock), fed to whichever recorder."""

    def __init__(self) -> None:
        self.frames = list(Scene().frames(40))
        self.k = 0

    def feed(self, rec: Recorder, n: int, on: bool, rig: str = "edge-01") -> None:
        for _ in range(n):
            f = replace(self.frames[self.k % len(self.frames)], index=self.k, t_ns=self.k * FRAME_NS, recording=on)
            rec.feed(rig, f, recv_t_ns=self.k * FRAME_NS)
            self.k += 1


def recorder(store: Store, events: list) -> Recorder:
    return Recorder(store, RecorderConfig(session="s", silence_timeout_s=2.0), FILTERS,
                    on_event=lambda rig, ev: events.append(ev), background=False)


def cli(*args: str) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        rc = main(list(args))
    return rc, out.getvalue()


@pytest.fixture
def store_with_fragments(tmp_path):
    """Three episodes: a whole one, one after a daemon restart mid-recording, one after the edge was
    silent past the timeout and came back still recording."""
    store = Store(tmp_path / "store", CFG)
    edge, events = Edge(), []
    a = recorder(store, events)
    edge.feed(a, 3, False)
    edge.feed(a, 20, True)
    edge.feed(a, 2, False)
    edge.feed(a, 15, True)  # the person is recording when the daemon dies
    a.store.abandon_all()  # kill -9: nothing finalised (the log is recovered at the next start)
    store.close()
    store = Store(tmp_path / "store", CFG)  # the restarted daemon
    b = recorder(store, events)
    b.process_pending()
    n_restart = len(events)
    edge.feed(b, 20, True)  # still recording: the restarted daemon comes in mid-demonstration
    edge.feed(b, 2, False)
    restart_events = events[n_restart:]
    edge.feed(b, 12, True)  # a whole one again ...
    t_silent = edge.k * FRAME_NS
    b.tick(now_ns=t_silent + 3 * 10**9)  # ... until the edge goes silent past the timeout
    edge.k += 60  # 3 s of frames never arrived
    n_back = len(events)
    edge.feed(b, 15, True)  # it comes back, the person still recording
    edge.feed(b, 2, False)
    back_events = events[n_back:]
    b.close()
    yield store, restart_events, back_events, b
    store.close()


def test_fragments_are_marked_where_the_person_and_the_user_look(store_with_fragments, tmp_path):
    store, restart_events, back_events, rec = store_with_fragments
    rows = store.catalog.episodes()
    by_start = [(r.start, r.recovered, r.end_reason) for r in rows]
    assert by_start == [("pressed", False, "stopped"), ("pressed", True, "recovered"),
                        ("joined", False, "stopped"), ("pressed", False, "interrupted"),
                        ("joined", False, "stopped")], by_start
    frag = [r for r in rows if r.fragment]
    assert len(frag) == 2 and "start not seen" in frag[0].note and "silent" in frag[1].note
    assert rec.stats.fragments == 2
    # what the person sees at the headset
    started = [e for e in restart_events if e.event == "started"][0]
    assert started.detail.startswith("fragment: start not seen")
    done = [e for e in restart_events if e.event in ("accepted", "rejected")][0]
    assert done.reasons and done.reasons[0].startswith("fragment:")
    assert [e for e in back_events if e.event == "started"][0].detail.startswith("fragment:")
    # dataset list: flag F; --json: the start column
    root = str(store.root)
    rc, out = cli("dataset", "list", "--store", root)
    lines = {ln.split()[0]: ln for ln in out.splitlines() if ln.startswith("s-")}
    assert rc == 0 and all("F" in lines[r.id].split()[2] for r in frag)  # id, status, flags, ...
    assert not any("F" in lines[r.id].split()[2] for r in rows if not r.fragment)
    assert "F fragment" in out
    rc, out = cli("dataset", "list", "--store", root, "--json")
    assert sorted(e["start"] for e in json.loads(out)) == ["joined", "joined", "pressed", "pressed", "pressed"]
    # dataset stats: a Fragments column, not counted as episodes
    rc, out = cli("dataset", "stats", "--store", root, "--json")
    (g,) = json.loads(out)
    accepted_whole = [r for r in rows if r.status == "accepted" and not r.fragment]
    assert g["fragments"] == sum(1 for r in frag if r.status != "rejected") and g["episodes"] == len(accepted_whole)
    rc, out = cli("dataset", "stats", "--store", root)
    assert "Fragments" in out.splitlines()[0]


def test_training_and_export_leave_fragments_out_unless_asked(store_with_fragments, tmp_path):
    store, *_ = store_with_fragments
    rows = store.catalog.episodes()
    frag_ids = {r.id for r in rows if r.fragment}
    whole_ids = {r.id for r in rows if not r.fragment and r.status == "accepted"}
    assert frag_ids and whole_ids
    root = store.root
    src = open_source(f"{root}?status=all")
    assert {e.id for e in src.episodes()}.isdisjoint(frag_ids)
    src = open_source(f"{root}?status=all&fragments=1")
    infos = {e.id: e for e in src.episodes()}
    assert frag_ids <= set(infos) and all(infos[i].partial and infos[i].meta["fragment"] for i in frag_ids)
    # the LeRobot export leaves them out by default, says so, and marks them when taken in
    all_rows = store.catalog.episodes()
    res = export_lerobot(store, tmp_path / "lr", all_rows, ExportConfig(vcodec="libx264"))
    assert set(res.episode_ids).isdisjoint(frag_ids) and set(res.fragments_left_out) == frag_ids
    prov = json.loads((tmp_path / "lr" / "meta" / "egoguide.json").read_text())
    assert set(prov["fragments_left_out"]) == frag_ids
    res = export_lerobot(store, tmp_path / "lr2", all_rows, ExportConfig(vcodec="libx264", include_fragments=True))
    assert frag_ids <= set(res.episode_ids)
    lr = open_source(tmp_path / "lr2")
    assert {e.id for e in lr.episodes()}.isdisjoint(frag_ids)
    lr = open_source(f"{tmp_path / 'lr2'}?fragments=1")
    got = {e.id: e for e in lr.episodes()}
    assert frag_ids <= set(got) and all(got[i].partial for i in frag_ids)


def test_the_edges_first_frame_is_a_seen_start_and_old_catalogs_read(tmp_path):
    store = Store(tmp_path / "store", CFG)
    edge, events = Edge(), []
    rec = recorder(store, events)
    edge.feed(rec, 10, True)  # the edge's frame 0 already recording: nothing before it to miss
    edge.feed(rec, 2, False)
    rec.close()
    (row,) = store.catalog.episodes()
    assert row.start == "pressed" and not row.fragment
    store.close()
    # a schema-2 catalog (before the start column) upgrades, and reads read-only without upgrading
    p = tmp_path / "old.sqlite"
    c = Catalog.__new__(Catalog)
    c.path, c._lock = p, threading.RLock()
    c.db = sqlite3.connect(p, isolation_level=None)
    c.db.row_factory = sqlite3.Row
    assert c.migrate(target=2) == 2
    c.db.execute("INSERT INTO episodes (id, task, frames, status) VALUES ('old-1', 'pick cube', 42, 'accepted')")
    c.db.close()
    ro = Catalog(p, readonly=True)
    (old,) = ro.episodes()
    assert old.start == "" and not old.fragment and ro.version == 2
    ro.close()
    rw = Catalog(p)
    assert rw.get("old-1").start == "" and rw.version >= 3
    rw.close()
