"""Full-disk scenarios of issue 17, run by test_disk_space.py inside a private mount namespace where
argv[2] is a small tmpfs (the same way as tests/ws_diskfull.py). argv[1] names the scenario. Each
asserts as it goes and prints a JSON summary as its last line."""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

from egoguide.hw.testing import FRAME_NS, Scene, SceneConfig
from egoguide.workstation.filters import FilterConfig
from egoguide.workstation.recorder import Recorder, RecorderConfig
from egoguide.workstation.sessionlog import SessionLog, floors_for_store
from egoguide.workstation.store import Store, StoreConfig

MB = 1024 * 1024


def free(p: Path) -> int:
    st = os.statvfs(p)
    return st.f_bavail * st.f_frsize


def ballast(path: Path, nbytes: int) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        os.posix_fallocate(fd, 0, max(nbytes, 4096))
    finally:
        os.close(fd)


class Rig:
    """A recorder fed frames by hand, with the events the person would see."""

    def __init__(self, store: Store, log: SessionLog | None = None) -> None:
        self.events: list = []
        self.rec = Recorder(store, RecorderConfig(session="s"), FilterConfig(min_frames=3, min_duration_s=0.1),
                            on_event=lambda rig, ev: self.events.append(ev), background=False)
        self.frames = list(Scene(SceneConfig(width=320, height=240)).frames(400))  # ~30 kB a frame
        self.k = 0
        self.log = log
        self.logged: list[bool] = []

    def feed(self, n: int, on: bool) -> None:
        for _ in range(n):
            f = self.frames[self.k % len(self.frames)]
            f = replace(f, recording=on, index=self.k, t_ns=self.k * FRAME_NS)
            self.rec.feed("e", f, recv_t_ns=self.k * FRAME_NS)
            if self.log is not None:  # the daemon logs every frame it ingests
                self.logged.append(self.log.write("EGOGUIDE_EDGE_FRAME", f.wrist_image.data))
            self.k += 1

    def kinds(self, since: int = 0) -> list[str]:
        return [e.event for e in self.events[since:]]


def store_refusal_clears(mnt: Path) -> dict:
    """Defect 2: the free-space check refuses a new episode (the reserve stays in place); once space
    is freed, the next press of the button records again, without a restart."""
    cfg = StoreConfig(reserve_mb=0.25, min_free_mb=1.0)
    store = Store(mnt / "store", cfg)
    assert store.status.reserve_present
    rig = Rig(store)
    rig.feed(10, True)
    rig.feed(2, False)
    assert rig.kinds()[:2] == ["started", "stopped"], rig.kinds()
    ballast(mnt / "ballast", free(mnt) - int(0.5 * MB))  # leaves less than min_free_mb
    n = len(rig.events)
    rig.feed(3, True)
    refused = rig.kinds(n)
    assert refused == ["interrupted"] and "disk full" in rig.events[n].detail, refused
    assert store.status.disk_full and store.status.reserve_present  # refused at start: reserve kept
    rig.feed(2, False)
    store.housekeeping()  # the daemon's once-a-second check: still no room
    assert store.status.disk_full
    os.unlink(mnt / "ballast")  # the person frees space
    back = store.housekeeping()
    assert back and not store.status.disk_full, store.status
    n = len(rig.events)
    rig.feed(10, True)
    rig.feed(2, False)
    again = rig.kinds(n)
    assert again[:2] == ["started", "stopped"], again
    # without the daemon's housekeeping in between, open_episode re-checks by itself
    ballast(mnt / "ballast", free(mnt) - int(0.5 * MB))
    rig.feed(3, True)
    rig.feed(2, False)
    assert store.status.disk_full
    os.unlink(mnt / "ballast")
    n = len(rig.events)
    rig.feed(10, True)
    rig.feed(2, False)
    assert rig.kinds(n)[:2] == ["started", "stopped"], rig.kinds(n)
    rig.rec.close()
    rows = store.catalog.episodes()
    store.close()
    return {"episodes": len(rows), "refused_then_started": True}


def sessionlog_floor(mnt: Path) -> dict:
    """Defect 3: the session log stops at the store's floor, leaves the store room to start (and
    the released reserve to finalise) an episode, says so in its status, resumes when space is back."""
    cfg = StoreConfig(reserve_mb=0.5, min_free_mb=1.5)
    store = Store(mnt / "store", cfg)
    floor, resume = floors_for_store(cfg.min_free_mb, cfg.reserve_mb)  # what the daemon sets
    log = SessionLog(mnt / "sessions", "s", min_free_mb=floor, resume_free_mb=resume)
    ballast(mnt / "ballast", int(3.5 * MB))
    chunk = os.urandom(8192)
    wrote = 0
    while log.write("EGOGUIDE_EDGE_FRAME", chunk):
        wrote += 1
        assert wrote < 10_000, "the session log never stopped"
    f_paused = free(mnt)
    assert log.error.startswith("session log paused"), log.error
    assert f_paused >= floor * MB, f"the log wrote the disk down to {f_paused / MB:.2f} MB"
    assert log.skipped == 1 and log.below_floor
    # the store can still start an episode; it records until the disk is really full, releases its
    # reserve to finalise, and the session log (fed every frame) takes none of that space
    rig = Rig(store, log)
    rig.feed(300, True)
    kinds = rig.kinds()
    assert kinds[0] == "started" and "interrupted" in kinds, kinds
    assert "disk full" in [e for e in rig.events if e.event == "interrupted"][0].detail
    rig.feed(2, False)
    rows = store.catalog.episodes()
    assert rows and rows[0].end_reason == "disk_full" and rows[0].status in ("accepted", "rejected"), rows
    assert not any(rig.logged), "the session log wrote while below its floor"
    assert log.skipped == 1 + len(rig.logged)
    assert "events not logged" in log.error
    # space comes back: the store re-creates its reserve and records; the log writes again
    os.unlink(mnt / "ballast")
    assert store.housekeeping() and not store.status.disk_full
    end = time.monotonic() + 30
    while not log.write("EGOGUIDE_EDGE_FRAME", chunk):  # space is re-checked at most every 0.5 s
        assert time.monotonic() < end, f"the session log did not resume: {log.error}, {free(mnt) / MB:.2f} MB"
        time.sleep(0.05)
    assert log.error == "" and not log.below_floor
    n = len(rig.events)
    rig.feed(5, True)
    rig.feed(2, False)
    assert rig.kinds(n)[:2] == ["started", "stopped"], rig.kinds(n)
    rig.rec.close()
    log.close()
    store.close()
    return {"paused_at_mb": round(f_paused / MB, 2), "skipped": log.skipped, "resumed": True}


SCENARIOS = {"store_refusal_clears": store_refusal_clears, "sessionlog_floor": sessionlog_floor}

if __name__ == "__main__":
    print(json.dumps(SCENARIOS[sys.argv[1]](Path(sys.argv[2]))))
