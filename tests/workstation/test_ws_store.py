"""The episode store: round trip, atomic finalise, crash recovery, corrupted records, the catalog."""

from __future__ import annotations

import os
import sqlite3
import time
from dataclasses import replace

import numpy as np
import pytest

from egoguide.hw.testing import Scene, SceneConfig
from egoguide.protocol import Missing
from egoguide.workstation.store import (
    SCHEMA_VERSION,
    Catalog,
    CatalogError,
    Episode,
    Store,
    StoreConfig,
    downsample_indices,
)
from egoguide.workstation.store import records as R

CFG = StoreConfig(reserve_mb=0.25, min_free_mb=1)


def _meta(store: Store, rig: str = "edge-01", **kw) -> dict:
    return {"id": store.new_episode_id("s1", rig), "rig": rig, "task": "pick cube", "session": "s1",
            "started_at": time.time(), **kw}


def _record(store: Store, frames, rig="edge-01", finalize=True, **kw):
    w = store.open_episode(_meta(store, rig, **kw))
    for i, f in enumerate(frames):
        w.append(f, 10_000 + i)
    if not finalize:
        return w
    return store.finalize(w, {"reason": "stopped", "wall_time": time.time()})


def test_round_trip_keeps_jpegs_and_lowdim_exactly(tmp_path):
    store = Store(tmp_path, CFG)
    scene = Scene(SceneConfig(drop={3: Missing.HEAD_IMAGE | Missing.GRIPPER, 5: Missing.WRIST_POSE}))
    frames = list(scene.frames(30))
    row = _record(store, frames, scene="bench-2", operator="ana", partial=True)
    assert row.status == "pending" and row.frames == 30 and row.partial and row.scene == "bench-2"
    assert row.duration_s == pytest.approx(30 * 0.05)
    assert not list(store.recording_dir.iterdir()), "the log is renamed, not copied"
    with store.load_episode(row.id) as ep:
        assert len(ep) == 30 and ep.task == "pick cube" and ep.operator == "ana"
        for i, f in enumerate(frames):
            assert ep.t_ns[i] == f.t_ns and ep.index[i] == f.index
            assert ep.wrist_jpeg(i) == (f.wrist_image.data if f.wrist_image else None)
            assert ep.head_jpeg(i) == (f.head_image.data if f.head_image else None)
            if f.wrist_pose is not None:
                np.testing.assert_array_equal(ep.wrist_pose[i], f.wrist_pose.to_list())
            else:
                assert np.isnan(ep.wrist_pose[i]).all() and ep.missing[i] & Missing.WRIST_POSE
            if f.gripper_width_m is None:
                assert np.isnan(ep.gripper_width[i]) and ep.missing[i] & Missing.GRIPPER
            else:
                assert ep.gripper_width[i] == f.gripper_width_m
        assert ep.missing[3] & Missing.HEAD_IMAGE and ep.head_jpeg(3) is None
        assert ep.pairing_error_ns[0] == 2_000_000
        img = ep.wrist_image(0)
        assert img.shape == (120, 160, 3) and img.dtype == np.uint8
        assert ep.wrist_image(0, "gray", 2).shape == (60, 80)
    ok, why = store.verify(row.id)
    assert ok, why
    store.close()


def test_out_of_order_and_duplicate_frames_are_indexed_in_capture_order(tmp_path):
    store = Store(tmp_path, CFG)
    frames = list(Scene().frames(12))
    arrival = frames[:4] + [frames[6], frames[4], frames[5]] + frames[7:] + [frames[8]]  # late + duplicate
    row = _record(store, arrival)
    with store.load_episode(row.id) as ep:
        assert list(ep.index) == list(range(12))
        assert [ep.wrist_jpeg(i) for i in range(12)] == [f.wrist_image.data for f in frames]
        assert ep.meta["counts"] == {"frames_in_log": 13, "duplicates": 1, "reordered": 2}


def test_killed_writer_is_recovered_at_start_up(tmp_path):
    store = Store(tmp_path, CFG)
    w = _record(store, Scene().frames(25), finalize=False)
    eid = w.meta["id"]
    os.close(w.fd)  # the process dies: no END, no index, no rename
    store2 = Store(tmp_path, CFG)
    [rep] = store2.status.recovered
    assert rep.episode_id == eid and rep.frames == 25 and rep.clean and rep.kept
    row = store2.catalog.get(eid)
    assert row.recovered and row.status == "pending" and row.frames == 25 and row.end_reason == "recovered"
    assert "ended on a whole record" in row.note
    assert store2.verify(eid)[0]
    with store2.load_episode(eid) as ep:
        assert ep.recovered and len(ep) == 25


def test_truncated_last_record_is_dropped_and_reported(tmp_path):
    store = Store(tmp_path, CFG)
    w = _record(store, Scene().frames(10), finalize=False)
    path = w.path
    os.close(w.fd)
    with open(path, "r+b") as fh:  # the kernel had only half of the 10th frame
        fh.truncate(os.path.getsize(path) - 500)
    store2 = Store(tmp_path, CFG)
    [rep] = store2.status.recovered
    assert rep.frames == 9 and not rep.clean
    assert "truncated record" in rep.note and "recovery stops at the last good record" in rep.note


def test_corrupted_record_ends_recovery_at_the_last_good_record(tmp_path):
    store = Store(tmp_path, CFG)
    frames = list(Scene().frames(20))
    w = _record(store, frames, finalize=False)
    path, eid = w.path, w.meta["id"]
    os.close(w.fd)
    buf = memoryview(path.read_bytes())
    recs = R.scan(buf).records
    frame_recs = [r for r in recs if r.type == R.FRAME]
    target = frame_recs[12]
    with open(path, "r+b") as fh:  # one bit flips inside the 13th frame's wrist JPEG
        fh.seek(target.payload_off + R.FRAME_STRUCT.size + 100)
        b = fh.read(1)
        fh.seek(-1, 1)
        fh.write(bytes([b[0] ^ 0x10]))
    store2 = Store(tmp_path, CFG)
    [rep] = store2.status.recovered
    assert rep.frames == 12 and not rep.clean
    assert "checksum mismatch" in rep.note and f"byte {target.offset}" in rep.note
    with store2.load_episode(eid) as ep:
        assert [ep.wrist_jpeg(i) for i in range(12)] == [f.wrist_image.data for f in frames[:12]]
    assert store2.verify(eid)[0]


def test_crash_between_rename_and_catalog_is_reindexed(tmp_path):
    store = Store(tmp_path, CFG)
    row = _record(store, Scene().frames(8))
    store.catalog.delete(row.id)  # as if the process died right after the rename
    store.close()
    store2 = Store(tmp_path, CFG)
    again = store2.catalog.get(row.id)
    assert again is not None and again.frames == 8 and again.sha256 == row.sha256


def test_crash_after_index_before_rename_completes_the_rename(tmp_path):
    store = Store(tmp_path, CFG)
    w = _record(store, Scene().frames(8), finalize=False)
    from egoguide.workstation.store.writer import close_log

    close_log(w, w._frames, {"reason": "stopped"}, {})
    os.close(w.fd)  # died before os.replace
    store2 = Store(tmp_path, CFG)
    [rep] = store2.status.recovered
    assert rep.frames == 8 and "finalised" in rep.note
    assert store2.catalog.get(w.meta["id"]).end_reason == "stopped"


def test_log_without_frames_is_removed(tmp_path):
    store = Store(tmp_path, CFG)
    w = store.open_episode(_meta(store))
    os.close(w.fd)
    store2 = Store(tmp_path, CFG)
    [rep] = store2.status.recovered
    assert not rep.kept and store2.catalog.count() == 0 and not list(store2.recording_dir.iterdir())


@pytest.mark.parametrize("content", [b"", R.MAGIC, R.MAGIC + b"\x05\x00"], ids=["empty", "magic", "torn-head"])
def test_logs_cut_before_their_first_record_are_removed(tmp_path, content):
    store = Store(tmp_path, CFG)
    (store.recording_dir / "s1-x-0001.eglog").write_bytes(content)
    store.close()
    store2 = Store(tmp_path, CFG)
    [rep] = store2.status.recovered
    assert not rep.kept and rep.frames == 0 and not list(store2.recording_dir.iterdir())


def test_finalised_file_is_not_an_unfinished_log():
    with pytest.raises(R.RecordError):
        Episode.open(__file__)


def test_episode_ids_are_readable_and_unique(tmp_path):
    store = Store(tmp_path, CFG)
    a = _record(store, Scene().frames(3), rig="edge/01 lab")
    b = _record(store, Scene().frames(3), rig="edge/01 lab")
    assert a.id == "s1-edge_01_lab-0001" and b.id == "s1-edge_01_lab-0002"


def test_catalog_queries(tmp_path):
    store = Store(tmp_path, CFG)
    _record(store, Scene().frames(3), rig="a")
    r2 = _record(store, Scene().frames(3), rig="b", task="sort peppers", partial=True)
    store.catalog.set_decision(r2.id, False, [{"code": "too_short", "detail": "", "frames": []}], {})
    store.catalog.set_novelty(r2.id, wrist=80.0, head=None, pose=12.5)
    assert [r.rig for r in store.catalog.episodes()] == ["a", "b"]
    assert [r.id for r in store.catalog.episodes(task="sort peppers", accepted=False)] == [r2.id]
    assert store.catalog.episodes(accepted=True) == []
    row = store.catalog.get(r2.id)
    assert row.accepted is False and row.reason_codes == ["too_short"]
    assert row.novelty_at_start == {"wrist": 80.0, "head": None, "pose": 12.5}
    ro = Store(tmp_path, readonly=True)  # another process reading while the daemon runs
    assert len(ro.catalog.episodes(partial=True)) == 1
    with ro.load_episode(r2.id) as ep:
        assert ep.accepted is False and ep.novelty_at_start["pose"] == 12.5


def test_catalog_migrations_upgrade_and_refuse_newer(tmp_path):
    p = tmp_path / "catalog.sqlite"
    c = Catalog.__new__(Catalog)  # build a version-1 catalog the way an older egoguide left it
    import threading

    c.path, c._lock = p, threading.RLock()
    c.db = sqlite3.connect(p, isolation_level=None)
    c.db.row_factory = sqlite3.Row
    assert c.migrate(target=1) == 1
    c.db.execute("INSERT INTO episodes (id, task, frames) VALUES ('old-1', 'pick cube', 42)")
    c.db.close()
    cat = Catalog(p)
    assert cat.version == SCHEMA_VERSION
    row = cat.get("old-1")
    assert row.frames == 42 and row.guided is False and row.novelty_at_start is None
    cat.db.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    cat.close()
    with pytest.raises(CatalogError, match="newer"):
        Catalog(p)


def test_downsample_indices_one_per_window():
    t = np.arange(0, 40) * 50_000_000  # 20 Hz for 2 s
    idx = downsample_indices(t, 2.0)
    assert list(idx) == [0, 10, 20, 30]
    jitter = t + np.r_[0, np.full(39, 3_000_000)]
    assert list(downsample_indices(jitter, 2.0)) == [0, 10, 20, 30]
    assert len(downsample_indices(t, 0)) == 40


def test_downsampled_view_reads_the_same_bytes(tmp_path):
    store = Store(tmp_path, CFG)
    frames = list(Scene().frames(40))
    row = _record(store, [replace(f) for f in frames])
    ep = store.load_episode(row.id)
    mem = ep.downsample(2.0)
    assert list(mem.frame_indices) == [0, 10, 20, 30]
    assert mem.wrist_jpeg(1) == frames[10].wrist_image.data
    np.testing.assert_array_equal(mem.wrist_pose, ep.wrist_pose[[0, 10, 20, 30]])
    ep.close()
