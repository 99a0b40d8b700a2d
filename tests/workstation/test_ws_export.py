"""LeRobotDataset v3.0 export, read back with pyarrow and PyAV and checked frame by frame."""

from __future__ import annotations

import json
from dataclasses import replace

import av
import numpy as np
import pyarrow.parquet as pq
import pytest

from egoguide.hw.testing import FRAME_NS, Scene, SceneConfig
from egoguide.protocol import Missing
from egoguide.workstation.dataset.lerobot import ExportConfig, export_lerobot
from egoguide.workstation.filters import FilterConfig
from egoguide.workstation.recorder import Recorder, RecorderConfig
from egoguide.workstation.store import Store, StoreConfig, decode_jpeg

EPISODES = [  # (task, frames, scene options)
    ("pick cube", 30, {}),
    ("sort peppers", 24, {"drop": {0: Missing.HEAD_IMAGE, 7: Missing.HEAD_IMAGE, 8: Missing.WRIST_POSE}}),
    ("pick cube", 12, {}),  # too short: rejected, not exported by default
    ("pick cube", 22, {"partial": True}),
]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    s = Store(root / "store", StoreConfig(reserve_mb=0, min_free_mb=1))
    rec = Recorder(s, RecorderConfig(session="exp", scene="lab"), FilterConfig(max_missing_fraction=0.1),
                   background=False)
    for j, (task, n, opts) in enumerate(EPISODES):
        sc = Scene(SceneConfig(task=task, seed=j, **opts))
        t0 = 10**12 + j * 10**10
        for k, f in enumerate(sc.frames(n + 1, start_index=j * 1000, t0_ns=t0)):
            rec.feed("edge-01", replace(f, recording=k < n), recv_t_ns=t0 + k * FRAME_NS)
    rec.close()
    assert [r.status for r in s.catalog.episodes()] == ["accepted", "accepted", "rejected", "accepted"]
    return s


def _decode_all(path):
    with av.open(str(path)) as c:
        st = c.streams.video[0]
        return [(float(fr.time), fr.to_ndarray(format="rgb24")) for fr in c.decode(st)]


def _psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * np.log10(255**2 / max(mse, 1e-9))


def test_export_matches_the_source_frame_by_frame(store, tmp_path):
    out = tmp_path / "ds"
    res = export_lerobot(store, out)
    rows = store.catalog.episodes(accepted=True)
    assert res.episodes == 3 and res.frames == 30 + 24 + 22 and res.tasks == ["pick cube", "sort peppers"]

    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 76, 2)
    assert info["splits"] == {"train": "0:3"} and info["chunks_size"] == 1000
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    f = info["features"]
    assert f["observation.state"] == {"dtype": "float32", "shape": [8], "names": [
        "wrist.x", "wrist.y", "wrist.z", "wrist.qx", "wrist.qy", "wrist.qz", "wrist.qw", "gripper.width_m"]}
    assert f["action"]["names"][0] == "target.wrist.x" and f["observation.head_pose"]["shape"] == [7]
    for key in ("observation.images.wrist", "observation.images.head"):
        assert f[key]["dtype"] == "video" and f[key]["shape"] == [120, 160, 3]
        assert f[key]["names"] == ["height", "width", "channels"]
        vi = f[key]["info"]
        assert vi["video.codec"] in ("av1", "h264") and vi["video.pix_fmt"] == "yuv420p" and vi["video.fps"] == 20
        assert vi["has_audio"] is False and vi["is_depth_map"] is False
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert f[k]["shape"] == [1] and f[k]["names"] is None

    tasks = pq.read_table(out / "meta" / "tasks.parquet")
    assert tasks.schema.pandas_metadata["index_columns"] == ["task"]
    task_index = dict(zip(tasks.column("task").to_pylist(), tasks.column("task_index").to_pylist(), strict=True))

    data = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet")
    assert json.loads(data.schema.metadata[b"huggingface"])["info"]["features"]["observation.state"] == \
        {"feature": {"dtype": "float32", "_type": "Value"}, "length": 8, "_type": "List"}
    eps = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [e["length"] for e in eps] == [30, 24, 22] and [e["egoguide/episode_id"] for e in eps] == [r.id for r in rows]
    assert eps[2]["egoguide/partial"] is True
    assert all(e["egoguide/tool_calibration_sha256"] == "" for e in eps)  # recorded without handeye.json
    # Every observation.* / action* key is what LeRobot's dataset_to_policy_features feeds a policy:
    # the bookkeeping columns stay out of that namespace.
    info = json.loads((out / "meta" / "info.json").read_text())
    inputs = {k for k in info["features"] if k.startswith(("observation", "action"))}
    assert inputs == {"observation.state", "observation.head_pose", "action", "observation.images.wrist",
                      "observation.images.head"}
    assert {"egoguide.missing", "egoguide.capture_t_ns"} <= set(info["features"])

    videos = {k: _decode_all(out / f"videos/{k}/chunk-000/file-000.mp4")
              for k in ("observation.images.wrist", "observation.images.head")}
    assert all(len(v) == 76 for v in videos.values())
    d = data.to_pydict()
    for e, row in zip(eps, rows, strict=True):
        assert e["dataset_to_index"] - e["dataset_from_index"] == e["length"]
        assert e["tasks"] == [row.task]
        with store.load_episode(row.id) as ep:
            for i in range(len(ep)):
                g = e["dataset_from_index"] + i
                assert d["index"][g] == g and d["episode_index"][g] == e["episode_index"]
                assert d["frame_index"][g] == i and d["timestamp"][g] == pytest.approx(i / 20)
                assert d["task_index"][g] == task_index[row.task]
                assert d["egoguide.capture_t_ns"][g] == ep.t_ns[i] and d["egoguide.missing"][g] == ep.missing[i]
                if np.isfinite(ep.wrist_pose[i]).all():
                    np.testing.assert_allclose(d["observation.state"][g][:7], ep.wrist_pose[i], rtol=1e-6, atol=1e-7)
                else:  # held from the previous frame, and flagged
                    assert d["observation.state"][g][:7] == d["observation.state"][g - 1][:7]
                    assert d["egoguide.missing"][g] & Missing.WRIST_POSE
                assert d["observation.state"][g][7] == pytest.approx(ep.gripper_width[i], abs=1e-7)
                nxt = min(i + 1, len(ep) - 1)
                assert d["action"][g] == d["observation.state"][e["dataset_from_index"] + nxt]
                for key, view in (("observation.images.wrist", "wrist"), ("observation.images.head", "head")):
                    t_video, img = videos[key][g]
                    assert t_video == pytest.approx(e[f"videos/{key}/from_timestamp"] + i / 20, abs=1e-6)
                    src_i = i
                    while ep.jpeg(view, src_i) is None:  # a missing image shows the nearest earlier one
                        src_i = src_i - 1 if src_i > 0 else next(j for j in range(len(ep)) if ep.jpeg(view, j))
                    src = decode_jpeg(ep.jpeg(view, src_i))
                    assert _psnr(img, src) > 24, (row.id, key, i)  # lossy (AV1 crf 30, 4:2:0), but close
                    j = next(j for j in range(src_i + 1, src_i + len(ep)) if ep.jpeg(view, j % len(ep)))
                    other = decode_jpeg(ep.jpeg(view, j % len(ep)))
                    assert _psnr(img, src) > _psnr(img, other) + 3, "each video frame is its own source frame"
            assert e["videos/observation.images.wrist/to_timestamp"] == pytest.approx(
                e["videos/observation.images.wrist/from_timestamp"] + len(ep) / 20)

    stats = json.loads((out / "meta" / "stats.json").read_text())
    st = np.array(d["observation.state"])
    np.testing.assert_allclose(stats["observation.state"]["mean"], st.mean(0), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(stats["observation.state"]["min"], st.min(0))
    assert stats["observation.state"]["count"] == [76]
    assert set(stats["observation.state"]) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    assert np.array(stats["observation.images.wrist"]["mean"]).shape == (3, 1, 1)
    assert 0.2 < np.array(stats["observation.images.wrist"]["mean"]).mean() < 0.8
    assert "stats/observation.state/mean" in eps[0] and len(eps[0]["stats/observation.state/mean"]) == 8
    prov = json.loads((out / "meta" / "egoguide.json").read_text())
    assert [p["id"] for p in prov["episodes"]] == [r.id for r in rows]


def test_export_refuses_to_overwrite_and_can_include_rejected(store, tmp_path):
    out = tmp_path / "ds"
    export_lerobot(store, out, cfg=ExportConfig(vcodec="libx264"))
    with pytest.raises(FileExistsError):
        export_lerobot(store, out)
    res = export_lerobot(store, out, store.catalog.episodes(), overwrite=True)
    assert res.episodes == 4 and res.frames == 88
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 4
    assert not list(tmp_path.glob(".ds.partial-*")), "the export is assembled aside and renamed"


def test_export_rolls_over_to_new_files(store, tmp_path):
    out = tmp_path / "ds"
    tiny = 0.001  # MB: every episode starts a new data file and new video files; 2 files per chunk folder
    export_lerobot(store, out, cfg=ExportConfig(data_files_size_in_mb=tiny, video_files_size_in_mb=tiny, chunks_size=2))
    eps = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [(e["data/chunk_index"], e["data/file_index"]) for e in eps] == [(0, 0), (0, 1), (1, 0)]
    total = 0
    for e in eps:
        data = pq.read_table(out / f"data/chunk-{e['data/chunk_index']:03d}/file-{e['data/file_index']:03d}.parquet")
        assert data.column("episode_index").to_pylist() == [e["episode_index"]] * e["length"]
        total += data.num_rows
        for key in ("observation.images.wrist", "observation.images.head"):
            ci, fi = e[f"videos/{key}/chunk_index"], e[f"videos/{key}/file_index"]
            assert (ci, fi) == (e["data/chunk_index"], e["data/file_index"])
            frames = _decode_all(out / f"videos/{key}/chunk-{ci:03d}/file-{fi:03d}.mp4")
            assert len(frames) == e["length"] and e[f"videos/{key}/from_timestamp"] == 0.0
    assert total == 76
