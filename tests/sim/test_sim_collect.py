"""``egoguide sim collect``: simulated demonstrations through the real recorder, filters and store, and the
paper's coverage claim measured with the guidance package's coverage analysis."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from egoguide.protocol import Missing
from egoguide.sim.collect import CollectConfig, collect, dataset_coverage
from egoguide.workstation.store import Store

EGOGUIDE = [sys.executable, "-m", "egoguide.cli.main"]


def test_unguided_store_catalog_and_episodes(tmp_path):
    res = collect(CollectConfig(task="sort", mode="unguided", episodes=5, out=str(tmp_path), seed=3, partial=0.5,
                                camera_dropouts=0.4, image_size=(64, 48), session="s1"))
    truth = res.episodes
    assert len(truth) == 5
    # this seed gives a mix: some partial starts, some camera dropouts (checked, so the test keeps its teeth)
    assert 0 < sum(t.partial for t in truth) < 5
    assert 0 < sum(t.dropout is not None for t in truth) < 5
    store = Store(tmp_path, readonly=True)
    rows = {r.id: r for r in store.catalog.episodes()}
    assert set(rows) == {t.episode_id for t in truth}
    for t in truth:
        r = rows[t.episode_id]
        assert r.task == "sort" and r.session == "s1" and r.guided is False
        assert r.partial == t.partial == (t.start_stage > 0)
        assert r.end_reason == "stopped" and not r.interrupted
        if t.dropout is None:
            assert r.status == "accepted", r.reasons
        else:
            assert r.status == "rejected" and "missing_wrist_image" in r.reason_codes
        assert r.frames == t.recorded_steps  # every recorded step is a stored frame
        with store.load_episode(r.id) as ep:
            assert len(ep) == r.frames
            dt = np.diff(ep.t_ns)
            assert np.all(dt == 50_000_000)  # 20 Hz on one edge clock
            assert np.all(np.isfinite(ep.wrist_pose)) and np.all(np.isfinite(ep.head_pose))
            assert np.allclose(np.linalg.norm(ep.wrist_pose[:, 3:], axis=1), 1.0)
            assert np.all((ep.gripper_width >= 0) & (ep.gripper_width <= 0.09))
            for i in (0, len(ep) // 2, len(ep) - 1):
                head = ep.head_image(i)
                assert head is not None and head.shape == (48, 64, 3) and head.std() > 3
                wrist = ep.wrist_image(i)
                lost = t.dropout is not None and t.dropout[0] <= i <= t.dropout[1]
                assert (wrist is None) == lost and bool(ep.missing[i] & Missing.WRIST_IMAGE) == lost
                if not lost:
                    assert wrist.shape == (48, 64, 3) and wrist.std() > 3
    # the simulator's ground truth sits next to the store, one line per episode
    lines = [json.loads(x) for x in (tmp_path / "sim" / "episodes.jsonl").read_text().splitlines()]
    assert [x["episode_id"] for x in lines] == [t.episode_id for t in truth]
    assert all(x["success"] for x in lines if x["dropout"] is None)
    store.close()


def test_guided_scores_starts_with_the_engine_whose_memory_grows(tmp_path):
    from egoguide.workstation.guidance.config import GuidanceConfig
    from egoguide.workstation.guidance.engine import GuidanceEngine

    res = collect(CollectConfig(task="pick_cube", mode="guided", episodes=4, out=str(tmp_path), seed=2,
                                image_size=(48, 48), session="g"))
    t = res.episodes
    assert res.accepted == 4
    # no memory yet: every candidate of the first two episodes is unscored and the habit is kept
    for e in t[:2]:
        assert len(e.scores) == 4 and all(v is None for s in e.scores for v in s) and e.choice == 0
    # after two accepted episodes the memory answers, and the most novel candidate is chosen
    for e in t[2:]:
        assert all(v is not None for s in e.scores for v in s)
        means = [np.mean(s) for s in e.scores]
        assert e.choice == int(np.argmax(means))
    store = Store(tmp_path, readonly=True)
    rows = store.catalog.episodes()
    assert all(r.guided for r in rows)
    assert rows[0].novelty_at_start is None and rows[3].novelty_at_start is not None
    # the memories were saved next to the store and hold every accepted episode
    eng = GuidanceEngine(GuidanceConfig(memory_dir=str(tmp_path / "guidance")))
    assert all(eng.has_episode("pick_cube", r.id) for r in rows)
    assert eng.memories("pick_cube").sizes()["wrist.builtin"] > 20
    store.close()
    # a second run into the same folder continues the numbering (new demonstrations, same memories)
    res2 = collect(CollectConfig(task="pick_cube", mode="guided", episodes=1, out=str(tmp_path), seed=2,
                                 image_size=(48, 48), session="g2"))
    assert res2.episodes[0].index == 4 and all(v is not None for v in res2.episodes[0].scores[0])


@pytest.mark.slow
def test_guided_collection_covers_more_than_unguided(tmp_path):
    """The paper's figures on the simulated rig: same demonstrator, same number of episodes; guided
    starts chosen by the live novelty spread wider in feature space and in start pose."""
    stores = {}
    for mode in ("unguided", "guided"):
        out = tmp_path / mode
        collect(CollectConfig(task="pick_cube", mode=mode, episodes=14, out=str(out), seed=1, image_size=(64, 64),
                              session=mode))
        stores[mode] = out
    cov = dataset_coverage(stores)
    trace = {(r["dataset"], r["features"]): r["trace"] for r in cov["rows"]}
    for view in ("wrist.builtin", "head.builtin", "pose.translation"):
        assert trace[("guided", view)] > 1.05 * trace[("unguided", view)], cov["table"]
    sp = cov["start_pose"]
    assert sp["guided"]["translation_trace_m2"] > 10 * sp["unguided"]["translation_trace_m2"], cov["table"]
    assert sp["guided"]["rotation_rms_deg"] > sp["unguided"]["rotation_rms_deg"], cov["table"]


def test_cli(tmp_path):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    r = subprocess.run([*EGOGUIDE, "sim", "--help"], capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 0 and "collect" in r.stdout
    r = subprocess.run([*EGOGUIDE, "sim", "collect", "--mode", "unguided", "--episodes", "2", "--out",
                        str(tmp_path / "d"), "--size", "48", "--partial", "--json"],
                       capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["episodes"] == 2 and summary["accepted"] == 2 and summary["frames"] > 100
    # The summary says what was stored: the catalog's frames; what was made but not stored is apart.
    from egoguide.workstation.store import Store

    with Store(tmp_path / "d", readonly=True) as st:
        assert summary["frames"] == sum(row.frames for row in st.catalog.episodes())
    assert summary["frames_streamed"] == summary["frames"] + summary["frames_not_recording"] + summary["frames_dropped"]
    r = subprocess.run([*EGOGUIDE, "dataset", "stats", "--store", str(tmp_path / "d")], capture_output=True,
                       text=True, timeout=60, env=env)
    assert r.returncode == 0 and "pick_cube" in r.stdout
    r = subprocess.run([*EGOGUIDE, "sim", "collect", "--mode", "guided", "--task", "juggle", "--episodes", "1",
                        "--out", str(tmp_path / "e")], capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 2 and "unknown task" in r.stderr
