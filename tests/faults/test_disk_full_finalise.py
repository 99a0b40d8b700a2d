"""Issue 17: the disk fills between a normal stop and the finalise of the episode (the person released
the button; the recorder has not yet closed the log), on a real small filesystem: a tmpfs in a private
mount namespace, as test_disk_space.py. This file is also the script run inside it (``__main__``).

What a user relies on:

- with the reserve in place (the store's normal setup), the reserve is released and the episode is
  finalised anyway: kept once, every frame, verified, decided, ``end_reason = stopped`` (it did end
  normally); the store is marked ``disk_full`` (DISK FULL) and refuses the next press while the disk
  stays full; once space is freed the flag clears and the next press records, without a restart;
- with no room even for the finalise (no reserve), the person sees ``stopped`` then ``interrupted``
  "finalise failed: …"; the episode's log is kept in ``recording/`` (nothing lost), the store is
  marked ``disk_full``; once space is back the daemon records again, and the episode is recovered at
  the next start (``end_reason = recovered``, every frame, verified, filtered, the person sees
  ``recovered``).
- A running daemon does not wait for a restart: once space is back its recorder finalises the kept
  log on the next tick (the person sees ``recovered``, then the decision)."""

from __future__ import annotations

import errno
import json
import os
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.faults

SCRIPT = Path(__file__).resolve()
MB = 1024 * 1024


def run_in_tmpfs(tmp_path: Path, scenario: str, size: str = "4m") -> dict:
    import shutil
    import subprocess

    if shutil.which("unshare") is None:
        pytest.skip("needs unshare(1) to mount a size-limited tmpfs in a private mount namespace")
    mnt = tmp_path / "small"
    mnt.mkdir()
    inner = f"mount -t tmpfs -o size={size} tmpfs '{mnt}' && exec '{sys.executable}' '{SCRIPT}' {scenario} '{mnt}'"
    r = subprocess.run(["unshare", "-rm", "sh", "-c", inner], capture_output=True, text=True, timeout=120)
    if r.returncode != 0 and "mount" in r.stderr and SCRIPT.name not in r.stderr:
        pytest.skip(f"cannot mount a tmpfs in a private namespace here: {r.stderr.strip()[:200]}")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-4000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_disk_full_at_finalise_the_reserve_finalises_the_episode(tmp_path):
    res = run_in_tmpfs(tmp_path, "reserve_finalises")
    assert res["kept"] and res["refused_while_full"] and res["served_after"]


def test_disk_full_at_finalise_without_room_keeps_the_log_for_recovery(tmp_path):
    res = run_in_tmpfs(tmp_path, "no_room_recovered")
    assert res["kept_log"] and res["served_after"] and res["recovered_frames"] == res["frames"]


def test_disk_full_at_finalise_the_kept_log_is_finalised_once_space_is_back(tmp_path):
    res = run_in_tmpfs(tmp_path, "no_room_finalised_without_restart")
    assert res["finalised_without_restart"]


# --- the scenarios, run inside the tmpfs (python this_file SCENARIO MOUNTPOINT) ---------------------
def fill(mnt: Path) -> None:
    """Take every free byte of the filesystem."""
    from fs_scenarios import ballast, free

    ballast(mnt / "ballast", free(mnt))
    k = 0
    while True:  # what fallocate's rounding left
        try:
            with open(mnt / f"crumb{k}", "wb") as fh:
                fh.write(b"\0" * 4096)
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as e:
            assert e.errno in (errno.ENOSPC, errno.EDQUOT), e
            return
        k += 1
        assert k < 10_000


def unfill(mnt: Path) -> None:
    for p in mnt.glob("crumb*"):
        p.unlink()
    (mnt / "ballast").unlink()


def fill_before_finalise(store, mnt: Path) -> list:
    """The disk fills between the stop and the finalise: the next finalise first fills it."""
    original = store.finalize
    calls: list = []

    def finalize(w, end, extra_meta=None):
        if not calls:
            fill(mnt)
        calls.append(end.get("reason"))
        return original(w, end, extra_meta)

    store.finalize = finalize
    return calls


def record_once(rig, n: int = 10) -> list[str]:
    k = len(rig.events)
    rig.feed(n, True)
    rig.feed(2, False)
    return rig.kinds(k)


def reserve_finalises(mnt: Path) -> dict:
    from fs_scenarios import Rig

    from egoguide.workstation.store import Store, StoreConfig

    store = Store(mnt / "store", StoreConfig(reserve_mb=0.25, min_free_mb=1.0))
    assert store.status.reserve_present
    rig = Rig(store)
    calls = fill_before_finalise(store, mnt)
    kinds = record_once(rig)
    assert calls == ["stopped"], calls
    assert kinds[:2] == ["started", "stopped"] and kinds[2] in ("accepted", "rejected"), kinds
    stopped = rig.events[1]
    rows = store.catalog.episodes(finalized=False)
    assert len(rows) == 1 and rows[0].id == stopped.episode_id, rows
    row = rows[0]
    assert row.status in ("accepted", "rejected") and row.end_reason == "stopped" and not row.interrupted, row
    assert row.frames == stopped.frames == 10, (row, stopped)
    ok, why = store.verify(row.id)
    assert ok, why
    assert not list((mnt / "store" / "recording").iterdir())  # nothing left behind
    # marked: disk full, the reserve spent; the next press is refused while the disk stays full
    assert store.status.disk_full and not store.status.reserve_present, store.status
    store.housekeeping()
    assert store.status.disk_full
    k = len(rig.events)
    rig.feed(3, True)
    rig.feed(2, False)
    refused = rig.kinds(k)
    assert refused == ["interrupted"] and "disk full" in rig.events[k].detail, refused
    # space comes back: the flag clears, the reserve is re-created, the next press records
    unfill(mnt)
    assert store.housekeeping() and not store.status.disk_full and store.status.reserve_present
    again = record_once(rig)
    assert again[:2] == ["started", "stopped"], again
    rig.rec.close()
    store.close()
    # a restart finds nothing to recover: the episode is in the catalog once
    store = Store(mnt / "store")
    assert store.status.recovered == []
    ids = [r.id for r in store.catalog.episodes(finalized=False)]
    assert ids.count(row.id) == 1 and len(ids) == 2, ids
    store.close()
    return {"kept": True, "refused_while_full": True, "served_after": True}


def _no_room(mnt: Path):
    from fs_scenarios import Rig

    from egoguide.workstation.store import Store, StoreConfig

    store = Store(mnt / "store", StoreConfig(reserve_mb=0.0, min_free_mb=1.0))
    rig = Rig(store)
    calls = fill_before_finalise(store, mnt)
    kinds = record_once(rig)
    assert calls == ["stopped"], calls
    assert kinds == ["started", "stopped", "interrupted"], kinds
    eid = rig.events[1].episode_id
    frames = rig.events[1].frames
    assert rig.events[2].episode_id == eid and rig.events[2].detail.startswith("finalise failed"), rig.events[2]
    # kept: the log is still in recording/, the catalog knows the episode; marked: disk full
    log_path = mnt / "store" / "recording" / f"{eid}.eglog"
    assert log_path.exists(), list((mnt / "store" / "recording").iterdir())
    assert store.catalog.get(eid) is not None
    assert store.status.disk_full
    # space comes back: the daemon records again, without a restart
    unfill(mnt)
    assert store.housekeeping() and not store.status.disk_full
    again = record_once(rig)
    assert again[:2] == ["started", "stopped"] and again[2] in ("accepted", "rejected"), again
    return store, rig, eid, frames, log_path


def no_room_recovered(mnt: Path) -> dict:
    from fs_scenarios import Rig

    from egoguide.workstation.store import Store

    store, rig, eid, frames, log_path = _no_room(mnt)
    rig.rec.close()
    store.close()
    # the next start recovers the kept log: every frame, verified, filtered; the person is told
    store = Store(mnt / "store")
    assert [r.episode_id for r in store.status.recovered] == [eid], store.status.recovered
    row = store.catalog.get(eid)
    assert row.recovered and row.end_reason == "recovered" and row.frames == frames, row
    ok, why = store.verify(eid)
    assert ok, why
    assert not log_path.exists()
    rig = Rig(store)
    assert rig.rec.process_pending() == 1
    assert rig.kinds()[:2] == ["recovered", store.catalog.get(eid).status], rig.kinds()
    assert store.catalog.get(eid).status in ("accepted", "rejected")
    rig.rec.close()
    store.close()
    return {"kept_log": True, "served_after": True, "frames": frames, "recovered_frames": row.frames}


def no_room_finalised_without_restart(mnt: Path) -> dict:
    store, rig, eid, frames, log_path = _no_room(mnt)
    for _ in range(3):  # the daemon's once-a-second housekeeping and recorder tick, with space back
        store.housekeeping()
        rig.rec.tick()
    row = store.catalog.get(eid)
    done = row is not None and row.status != "recording" and row.frames == frames and not log_path.exists()
    # what the person sees: the episode comes back as recovered, and is decided
    done = done and "recovered" in rig.kinds() and row.status in ("accepted", "rejected") and row.recovered
    rig.rec.close()
    store.close()
    return {"finalised_without_restart": done, "status": row.status if row else None}


SCENARIOS = {"reserve_finalises": reserve_finalises, "no_room_recovered": no_room_recovered,
             "no_room_finalised_without_restart": no_room_finalised_without_restart}

if __name__ == "__main__":
    print(json.dumps(SCENARIOS[sys.argv[1]](Path(sys.argv[2]))))
