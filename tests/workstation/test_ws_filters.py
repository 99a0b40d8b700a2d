"""Static filters (paper §3.2): each rejection names its reason and the frames involved."""

from __future__ import annotations

import time
from dataclasses import replace

import pytest

from egoguide.hw.testing import Scene, SceneConfig, wait_until
from egoguide.protocol import Missing
from egoguide.workstation.filters import FilterConfig, evaluate
from egoguide.workstation.store import Store, StoreConfig


def _episode(tmp_path, n=60, **scene):
    store = Store(tmp_path, StoreConfig(reserve_mb=0, min_free_mb=1))
    w = store.open_episode({"id": store.new_episode_id("s", "r"), "rig": "r", "task": "t", "session": "s"})
    for f in Scene(SceneConfig(**scene)).frames(n):
        w.append(f, 0)
    row = store.finalize(w, {"reason": "stopped", "wall_time": time.time()})
    return store, store.load_episode(row.id)


def test_clean_episode_is_accepted(tmp_path):
    _, ep = _episode(tmp_path)
    d = evaluate(ep)
    assert d.accepted and d.reasons == []
    assert d.summary["wrist_blur_median"] > 100 and 50 < d.summary["wrist_brightness_median"] < 200


def test_too_short(tmp_path):
    _, ep = _episode(tmp_path, n=12)
    d = evaluate(ep)
    assert d.codes == ["too_short"] and "12 frames" in d.reasons[0].detail


def test_missing_modality_beyond_tolerance_names_the_frames(tmp_path):
    _, ep = _episode(tmp_path, drop={i: Missing.HEAD_IMAGE for i in range(30, 36)})
    d = evaluate(ep)
    [r] = d.reasons
    assert r.code == "missing_head_image" and r.frames == list(range(30, 36)) and r.count == 6
    assert "longest gap 0.30 s" in r.detail
    # within tolerance with a looser limit: 6/60 = 10 %
    assert evaluate(ep, FilterConfig(max_missing_fraction=0.15)).accepted
    assert evaluate(ep, FilterConfig(missing_fraction={"head_image": 0.15})).accepted
    assert not evaluate(ep, FilterConfig(missing_fraction={"wrist_image": 0.15})).accepted
    # a short gap on a modality not required is fine
    assert evaluate(ep, FilterConfig(required=["wrist_image", "wrist_pose"])).accepted


def test_a_single_long_gap_rejects_even_below_the_fraction(tmp_path):
    _, ep = _episode(tmp_path, n=200, drop={i: Missing.WRIST_POSE for i in range(50, 62)})
    d = evaluate(ep)  # 6 % of frames but 0.6 s in one piece
    assert d.codes == ["missing_wrist_pose"] and "from frame 50" in d.reasons[0].detail


def test_undecodable_jpegs_count_as_missing_images(tmp_path):
    _, ep = _episode(tmp_path, corrupt_jpeg_frames=set(range(10, 20)))
    d = evaluate(ep)
    [r] = d.reasons
    assert r.code == "missing_wrist_image" and "10 undecodable" in r.detail and r.frames == list(range(10, 20))


def test_wrist_jump(tmp_path):
    _, ep = _episode(tmp_path, jump_frames={25})
    d = evaluate(ep)
    [r] = d.reasons
    assert r.code == "wrist_jump" and r.frames == [25, 26] and "16." in r.detail
    assert evaluate(ep, FilterConfig(max_jumps=2)).accepted
    assert evaluate(ep, FilterConfig(wrist_max_speed_mps=20.0)).accepted


def test_blur_and_brightness(tmp_path):
    _, ep = _episode(tmp_path, blur_frames=set(range(0, 20)), dark_frames=set(range(40, 55)))
    d = evaluate(ep)
    assert d.codes == ["blurred_wrist", "brightness_wrist"]
    blur, dark = d.reasons
    assert blur.frames == list(range(20)) and dark.frames == list(range(40, 55)) and "15 dark" in dark.detail


def test_reevaluation_uses_cached_metrics(tmp_path):
    store, ep = _episode(tmp_path, blur_frames=set(range(0, 20)))
    assert not evaluate(ep, cache_dir=store.metrics_dir).accepted
    cache = store.metrics_dir / f"{ep.id}.npz"
    assert cache.exists()
    stamp = cache.stat().st_mtime_ns
    looser = FilterConfig(max_blurred_fraction=0.5)
    assert evaluate(ep, looser, cache_dir=store.metrics_dir).accepted
    assert cache.stat().st_mtime_ns == stamp, "new thresholds reuse the cached metrics"
    # a different decode scale is a different metric: recomputed, not misread
    assert evaluate(ep, FilterConfig(image_reduce=4, max_blurred_fraction=0.5), cache_dir=store.metrics_dir).accepted


def test_frames_lost_in_transit(tmp_path):
    store = Store(tmp_path, StoreConfig(reserve_mb=0, min_free_mb=1))
    w = store.open_episode({"id": "x", "rig": "r", "task": "t", "session": "s"})
    for k, f in enumerate(Scene().frames(60)):
        if k % 5 != 0:  # every fifth frame never arrived
            w.append(f, 0)
    row = store.finalize(w, {"reason": "stopped"})
    d = evaluate(store.load_episode(row.id))
    assert "frames_lost" in d.codes


def test_frames_out_of_counter_order_are_not_lost(tmp_path):
    """Stored in capture order, a frame the edge sent before an earlier-captured one is reordered,
    not lost."""
    store = Store(tmp_path, StoreConfig(reserve_mb=0, min_free_mb=1))
    w = store.open_episode({"id": "x", "rig": "r", "task": "t", "session": "s"})
    frames = list(Scene().frames(60))
    for k in range(0, 60, 10):  # counter values k+1 and k+2 swap their capture times
        a, b = frames[k + 1], frames[k + 2]
        frames[k + 1], frames[k + 2] = replace(a, index=b.index), replace(b, index=a.index)
    for f in frames:
        w.append(f, 0)
    d = evaluate(store.load_episode(store.finalize(w, {"reason": "stopped"}).id))
    assert "frames_lost" not in d.codes and d.summary["frames_lost"] == 0


def test_unknown_settings_are_refused():
    with pytest.raises(ValueError, match="unknown filter settings: blur"):
        FilterConfig.from_dict({"blur": 3})
    with pytest.raises(ValueError, match="modalities"):
        FilterConfig.from_dict({"required": ["wrist_imag"]})


def test_metrics_computed_while_recording_give_the_same_decision(tmp_path):

    from egoguide.workstation.filters import LiveMetrics, MetricsWorker

    store, ep = _episode(tmp_path, blur_frames=set(range(0, 20)), dark_frames={30, 31})
    live, worker = LiveMetrics(2), MetricsWorker()
    for i in range(len(ep)):
        for view in ("wrist", "head"):
            worker.submit(live, int(ep.index[i]), int(ep.t_ns[i]), view, ep.jpeg(view, i))
    wait_until(lambda: len(live.values) >= 2 * len(ep), 10)
    worker.stop()
    assert len(live.values) == 2 * len(ep)
    with_live = evaluate(ep, live=live)
    cold = evaluate(ep)
    assert with_live.reason_dicts == cold.reason_dicts and not cold.accepted
    half = LiveMetrics(2)  # only some frames done in time: the rest is computed at the decision
    half.values = dict(list(live.values.items())[::2])
    assert evaluate(ep, live=half).reason_dicts == cold.reason_dicts
