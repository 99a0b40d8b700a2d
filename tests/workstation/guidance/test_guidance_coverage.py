"""Coverage analysis: covariance traces, pose spread, projections, and ``egoguide dataset coverage`` on two
real stores (a narrow, habitual dataset and a wide one), plus ``egoguide guidance rebuild/info``."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from guidance_scenes import Layout, episode_frames, habitual_layout

from egoguide.workstation.guidance.coverage import (
    covariance_trace,
    coverage_rows,
    pose_spread,
    projection,
    tsne_2d,
)


def test_covariance_trace_and_rows(rng):
    x = rng.standard_normal((200, 5)) * np.array([1, 2, 3, 0.5, 0.1])
    assert covariance_trace(x) == pytest.approx(np.trace(np.cov(x.T)))
    assert np.isnan(covariance_trace(x[:1]))
    rows = coverage_rows({"a": {"wrist.x": x}, "b": {"wrist.x": 1.1 * x}})
    assert rows[0]["dataset"] == "a" and "change_pct" not in rows[0]
    assert rows[1]["change_pct"] == pytest.approx(21.0)
    p = np.tile([0.0, 0, 0, 0, 0, 0, 1], (50, 1))
    p[:, 0] = rng.normal(0, 0.1, 50)
    sp = pose_spread(p)
    assert sp["translation_trace_m2"] == pytest.approx(np.var(p[:, 0], ddof=1)) and sp["rotation_rms_deg"] < 1e-3


def test_projections_keep_clusters_apart(rng):
    a = rng.standard_normal((60, 10))
    b = rng.standard_normal((60, 10)) + 6.0
    for method in ("pca", "tsne"):
        y = projection({"a": a, "b": b}, method)
        gap = np.linalg.norm(y["a"].mean(0) - y["b"].mean(0))
        spread = max(y["a"].std(0).max(), y["b"].std(0).max())
        assert gap > 2 * spread, method
    assert tsne_2d(a[:3]).shape == (3, 2)


def _record(store_dir, episodes):
    from egoguide.workstation.recorder import Recorder, RecorderConfig
    from egoguide.workstation.store import Store

    store = Store(store_dir)
    rec = Recorder(store, RecorderConfig(session="s1"), background=False)
    t, idx = 10**12, 0
    for frames in episodes:
        frames = [replace(f, index=idx + i, t_ns=t + i * 50_000_000) for i, f in enumerate(frames)]
        stop = replace(frames[-1], recording=False, index=frames[-1].index + 1, t_ns=frames[-1].t_ns + 50_000_000)
        for f in [*frames, stop]:
            rec.feed("edge-1", f, recv_t_ns=f.t_ns)
        rec.process_pending()
        t += 10**10
        idx += len(frames) + 1
    rec.close()
    n = len(store.catalog.episodes(accepted=True))
    store.close()
    return n


def wide_layout(rng) -> Layout:
    col = lambda: tuple(int(c) for c in rng.integers(30, 230, 3))  # noqa: E731
    return Layout(wall=col(), table=col(), objects=((rng.uniform(0.15, 0.85), rng.uniform(0.2, 0.8), 0.08, col()),
                                                    (rng.uniform(0.15, 0.85), rng.uniform(0.2, 0.8), 0.07, col())))


@pytest.fixture(scope="module")
def two_stores(tmp_path_factory):
    rng = np.random.default_rng(7)
    root = tmp_path_factory.mktemp("cov")
    narrow = [episode_frames(habitual_layout(rng), (0.3, 0.2), seed=e) for e in range(5)]
    wide = [episode_frames(wide_layout(rng), (rng.uniform(0.1, 0.9), rng.uniform(0.1, 0.9)), seed=e,
                           yaw=rng.uniform(-1, 1)) for e in range(5)]
    assert _record(root / "unguided", narrow) == 5
    assert _record(root / "guided", wide) == 5
    return root


def test_dataset_coverage_command(two_stores, tmp_path, capsys):
    from egoguide.cli.main import main

    png = tmp_path / "cov.png"
    rc = main(["dataset", "coverage", "--store", str(two_stores / "unguided"), "--compare", str(two_stores / "guided"),
               "--plot", str(png), "--json", "--rate", "10"])
    assert rc == 0
    rows = json.loads(capsys.readouterr().out)
    by = {(r["dataset"], r["features"]): r for r in rows}
    for feat in ("wrist.builtin", "head.builtin", "pose.translation"):
        u, g = by[("unguided", feat)], by[("guided", feat)]
        assert u["items"] == g["items"] == 5 * 15
        assert g["trace"] > u["trace"] and g["change_pct"] > 10
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rc = main(["dataset", "coverage", "--store", str(two_stores / "guided")])
    out = capsys.readouterr().out
    assert rc == 0 and "cov. trace" in out and "encoders: builtin" in out and "wrist.builtin" in out


def test_guidance_rebuild_and_info_commands(two_stores, tmp_path, capsys):
    from egoguide.cli.main import main

    mem = tmp_path / "mem"
    assert main(["guidance", "rebuild", "--store", str(two_stores / "guided"), "--out", str(mem)]) == 0
    assert "rebuilt from 5 episodes" in capsys.readouterr().out
    assert main(["guidance", "info", str(mem)]) == 0
    out = capsys.readouterr().out
    assert "'pick': 5 episodes" in out and "wrist.builtin" in out and "pose" in out
    assert main(["guidance", "encoders", "--encoder", "builtin"]) == 0
    assert "images/s" in capsys.readouterr().out
    rc = main(["guidance", "encoders", "--encoder", "dinov2=facebook/dinov2-not-here"])
    assert rc == 2 and "downloads are off" in capsys.readouterr().err


def test_service_syncs_stored_episodes_at_start(two_stores, tmp_path):
    import shutil

    from egoguide.workstation.consumers import ConsumerContext
    from egoguide.workstation.guidance import EncoderSpec, GuidanceConfig
    from egoguide.workstation.guidance.service import GuidanceService
    from egoguide.workstation.store import Store

    shutil.copytree(two_stores / "unguided", tmp_path / "state" / "store")
    store = Store(tmp_path / "state" / "store")
    svc = GuidanceService(GuidanceConfig(encoders=[EncoderSpec("builtin")], min_items=10))
    svc.start(ConsumerContext(publish=lambda r, g: None, store=store, recorder_state=lambda r: ("idle", "")))
    try:
        assert svc.wait_idle(30)
        assert svc.stats.episodes_synced == 5
        assert svc.engine.memory_dir == tmp_path / "state" / "guidance"  # next to the store by default
        assert svc.engine.memories("pick").sizes()["pose"] == 5 * 3
    finally:
        svc.stop()
        store.close()
    assert (tmp_path / "state" / "guidance").is_dir()
