"""The guidance engine with the builtin encoder on rendered tabletop states: three novelty values that
behave as a demonstrator needs (repeated low, new high, accepted episodes lower their own states),
honest statuses, persistence, scopes, and rebuilding from the workstation's store."""

from __future__ import annotations

import numpy as np
import pytest
from guidance_scenes import episode_frames, habitual_layout, novel_layout, views, wrist_pose

from egoguide.workstation.guidance import EncoderSpec, EpisodeData, GuidanceConfig, GuidanceEngine


def cfg(**kw) -> GuidanceConfig:
    base = dict(encoders=[EncoderSpec("builtin")], k=3, min_items=20, memory_rate_hz=5.0)
    base.update(kw)
    return GuidanceConfig(**base)


def as_episode(frames, eid: str, session: str = "s1") -> EpisodeData:
    return EpisodeData(
        id=eid, task=frames[0].task, session=session, t_ns=np.array([f.t_ns for f in frames]),
        wrist_pose=np.array([f.wrist_pose.to_list() for f in frames]),
        images={"wrist": [f.wrist_image.data for f in frames], "head": [f.head_image.data for f in frames]})


def habitual_episode(rng, e: int, **kw):
    lay = habitual_layout(rng)
    start = (0.3 + rng.uniform(-0.05, 0.05), 0.2 + rng.uniform(-0.05, 0.05))
    return episode_frames(lay, start, seed=e, yaw=rng.uniform(-0.1, 0.1), **kw)


@pytest.fixture(params=[1, 3], ids=["k1", "k3"])
def filled(rng, request):
    eng = GuidanceEngine(cfg(k=request.param))
    eps = [habitual_episode(rng, e) for e in range(8)]
    for e, fr in enumerate(eps[:6]):
        rep = eng.add_episode(as_episode(fr, f"ep{e}"))
        assert rep.added == {"wrist.builtin": 8, "head.builtin": 8, "pose": 8}  # 30 frames at 20 Hz -> 5 Hz
    return eng, eps


def test_repeated_state_scores_low_new_state_high(filled, rng):
    eng, eps = filled
    rep = eng.score_frame(eps[2][12])  # a state already in the memory (every 4th frame entered it)
    assert rep.status == "ok"
    # with k = 1 an exact repeat has nothing to add; with larger k a state counts as covered once about
    # k similar ones are stored, so one repeat lowers it less
    limit = 5 if eng.config.k == 1 else 35
    assert rep.wrist < limit and rep.head < limit and rep.pose < 5, rep
    lay = novel_layout(rng)
    w, h = views(lay, (0.9, 0.9))
    new = eng.score("pick", images={"wrist": w, "head": h},
                    wrist_pose=np.array(wrist_pose((0.9, 0.9), 0.0, 1.2).to_list()))
    assert new.wrist > 90 and new.head > 90 and new.pose > 90, new
    for s in (rep, new):
        assert all(0.0 <= v <= 100.0 for v in (s.wrist, s.head, s.pose))
    assert new.sizes == {"wrist.builtin": 48, "head.builtin": 48, "pose": 48}


def test_accepted_episodes_lower_the_novelty_of_their_own_states(filled):
    eng, eps = filled
    states = eps[6][::4]  # the frames that enter the memory at 5 Hz
    before = [eng.score_frame(f) for f in states]
    eng.add_episode(as_episode(eps[6], "ep6"))
    after = [eng.score_frame(f) for f in states]
    for v in ("wrist", "head", "pose"):
        b = np.array([getattr(x, v) for x in before])
        a = np.array([getattr(x, v) for x in after])
        # (one state's value can move up a little: the new episode also enters the reference distribution)
        assert a.max() <= (1 if eng.config.k == 1 else 35) and a.mean() < b.mean() - 10, (v, b, a)
    # states of an episode that was not added stay more novel
    other = [eng.score_frame(f).wrist for f in eps[7][::4]]
    assert np.mean(other) > np.mean([a.wrist for a in after]) + 10


def test_small_memory_and_missing_inputs_say_so(rng):
    eng = GuidanceEngine(cfg())
    fr = habitual_episode(rng, 0)
    s = eng.score_frame(fr[0])
    assert s.wrist is None and s.head is None and s.pose is None
    assert "needs at least k=3" in s.status and "estimating distance scales" in s.status
    eng.add_episode(as_episode(fr, "a"))
    s = eng.score_frame(fr[0])
    assert s.wrist is None and "1 episode(s)" in s.status
    from dataclasses import replace

    from egoguide.protocol import Missing

    eng.add_episode(as_episode(habitual_episode(rng, 1), "b"))
    eng.add_episode(as_episode(habitual_episode(rng, 2), "c"))
    s = eng.score_frame(replace(fr[3], head_image=None, missing=int(Missing.HEAD_IMAGE)))
    assert s.wrist is not None and s.head is None and s.pose is not None and s.status == "head image missing"
    bad = replace(fr[3], wrist_image=replace(fr[3].wrist_image, data=b"\xff\xd8 not a jpeg"))
    s = eng.score_frame(bad)
    assert s.wrist is None and "wrist image undecodable" in s.status and s.head is not None


def test_save_reload_and_no_double_adding(tmp_path, rng):
    c = cfg(memory_dir=str(tmp_path / "mem"))
    eng = GuidanceEngine(c)
    eps = [habitual_episode(rng, e) for e in range(5)]
    for e, fr in enumerate(eps[:4]):
        eng.add_episode(as_episode(fr, f"ep{e}"))
    want = [eng.score_frame(f) for f in eps[4][::5]]
    back = GuidanceEngine(c)
    got = [back.score_frame(f) for f in eps[4][::5]]
    for a, b in zip(want, got, strict=True):
        assert (a.wrist, a.head, a.pose, a.sizes) == (b.wrist, b.head, b.pose, b.sizes)
    assert back.add_episode(as_episode(eps[0], "ep0")).skipped == "already in memory"
    assert back.memories("pick").sizes()["pose"] == 32
    assert "4 episodes" in back.status_line() and "builtin" in back.status_line()


def test_memory_from_another_encoder_is_set_aside(tmp_path, rng):
    c = cfg(memory_dir=str(tmp_path / "mem"))
    eng = GuidanceEngine(c)
    for e in range(3):
        eng.add_episode(as_episode(habitual_episode(rng, e), f"ep{e}"))
    other = GuidanceEngine(c)
    other.encoders[0].fingerprint = "0123456789abcdef"  # as if the builtin encoder had changed
    tm = other.memories("pick")
    assert tm.features["wrist.builtin"].size == 0 and tm.pose.size == 24  # pose memory is unaffected
    assert any("different settings" in p and "stale" in p for p in tm.problems)
    assert list((tm.folder).glob("wrist.builtin.stale-*"))
    assert "different settings" in other.score_frame(habitual_episode(rng, 9)[0]).status


def test_scopes_task_and_session(rng):
    frs = [habitual_episode(rng, e) for e in range(4)]
    shared = GuidanceEngine(cfg(scope="task"))
    per_session = GuidanceEngine(cfg(scope="session"))
    for e, fr in enumerate(frs):
        for eng in (shared, per_session):
            eng.add_episode(as_episode(fr, f"ep{e}", session="monday"))
    assert shared.score_frame(frs[0][5], session="tuesday").wrist is not None  # kept across sessions
    s = per_session.score_frame(frs[0][5], session="tuesday")  # a new session starts empty
    assert s.wrist is None and s.sizes["wrist.builtin"] == 0
    assert per_session.score_frame(frs[0][5], session="monday").wrist is not None
    # tasks never mix
    other_task = shared.score_frame(episode_frames(habitual_layout(rng), (0.3, 0.2), task="pour")[0])
    assert other_task.sizes["wrist.builtin"] == 0
    assert shared.reset("pick") == 1 and shared.memories("pick").sizes()["pose"] == 0


def test_rebuild_from_the_store_equals_the_incremental_memory(tmp_path, rng):
    store_mod = pytest.importorskip("egoguide.workstation.store")
    store = store_mod.Store(tmp_path / "store")
    frames = [habitual_episode(rng, e, index0=1000 * e, t0_ns=10**12 + e * 10**10) for e in range(4)]
    ids = []
    for e, fr in enumerate(frames):
        w = store.open_episode({"id": f"ep{e}", "task": "pick", "session": "s1", "rig": "edge-1"})
        for f in fr:
            w.append(f, f.t_ns)
        row = store.finalize(w, {"reason": "stopped"})
        store.catalog.set_decision(row.id, True, [], {})
        ids.append(row.id)
    live = GuidanceEngine(cfg())
    for e, fr in enumerate(frames):
        live.add_episode(as_episode(fr, ids[e]))
    rebuilt = GuidanceEngine(cfg())
    eps = [store.load_episode(r.id) for r in store.catalog.episodes(task="pick", accepted=True)]
    assert rebuilt.rebuild(eps) == 4
    for name, mem in live.memories("pick").all_memories().items():
        other = rebuilt.memories("pick").all_memories()[name]
        assert other.groups() == mem.groups()
        np.testing.assert_allclose(other.loo_values(), mem.loo_values(), atol=1e-6)
    for ep in eps:
        ep.close()
    store.close()
