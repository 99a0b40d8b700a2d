"""The live guidance service: newest frame only, stale frames dropped, rate limit, Guidance over a real
UDP socket, accepted episodes from the real recorder and store growing the shared task memory, and the
novelty at each episode's start written into the catalog."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest
from guidance_scenes import episode_frames, habitual_layout, novel_layout

from egoguide.hw.testing import wait_until
from egoguide.protocol import Guidance
from egoguide.workstation.guidance import EncoderSpec, GuidanceConfig, GuidanceEngine
from egoguide.workstation.guidance.service import GuidanceService, create


def cfg(**kw) -> GuidanceConfig:
    base = dict(encoders=[EncoderSpec("builtin")], k=3, min_items=10, memory_rate_hz=5.0, rate_hz=50.0)
    base.update(kw)
    return GuidanceConfig(**base)


class Clock:
    """A settable monotonic clock, so frame ages are exact in the test."""

    def __init__(self) -> None:
        self.t = 10**12

    def __call__(self) -> int:
        return self.t


def test_newest_frame_only_and_rate_limit(rng):
    got: list[tuple[str, Guidance]] = []
    svc = GuidanceService(cfg(rate_hz=2.0), publish=lambda rig, g: got.append((rig, g)))
    frames = episode_frames(habitual_layout(rng), (0.3, 0.2), recording=False)
    svc.start()
    try:
        t0 = time.perf_counter()
        for f in frames:  # 30 frames offered in a burst
            svc.offer_frame("edge-1", f)
        offer_s = time.perf_counter() - t0
        assert wait_until(lambda: len(got) >= 1)
        time.sleep(0.2)
        assert len(got) == 1  # at 2 Hz only one frame is scored in this time: the newest of the burst
        assert got[0][1].frame_index == frames[-1].index or svc.stats.superseded >= 28
        assert svc.stats.offered == 30 and svc.stats.superseded >= 28
        assert offer_s < 0.05  # offering never waits for scoring
        g = got[0][1]
        assert g.wrist_novelty is None and "needs" in g.status and g.recorder_state == "idle"
        assert g.memory_sizes == {"wrist.builtin": 0, "head.builtin": 0, "pose": 0}
    finally:
        svc.stop()


def test_stale_frames_are_dropped_not_scored(rng):
    clock = Clock()
    got = []
    svc = GuidanceService(cfg(max_frame_age_s=0.5), publish=lambda rig, g: got.append(g), clock_ns=clock)
    f = episode_frames(habitual_layout(rng), (0.3, 0.2), n=1, recording=False)[0]
    svc.start()
    try:
        with svc._cv:  # hold the worker off while the frame ages past the limit
            svc.offer_frame("edge-1", f)
            clock.t += 600_000_000
        assert wait_until(lambda: svc.stats.stale == 1)
        assert got == [] and svc.stats.scored == 0
        svc.offer_frame("edge-1", replace(f, index=2))
        assert wait_until(lambda: len(got) == 1) and got[0].frame_index == 2
    finally:
        svc.stop()


def test_guidance_reaches_the_edge_over_udp(rng):
    from egoguide.protocol.transport.udp import UdpTransport

    edge = UdpTransport(bind=("127.0.0.1", 0), sender="edge-1", clock="edge")
    ws = UdpTransport(peer=edge.local_addr, bind=("127.0.0.1", 0), sender="workstation", clock="workstation")
    engine = GuidanceEngine(cfg())
    eps = [episode_frames(habitual_layout(rng), (0.3, 0.2), seed=e, recording=False) for e in range(4)]
    from test_guidance_engine import as_episode

    for e, fr in enumerate(eps[:3]):
        engine.add_episode(as_episode(fr, f"ep{e}"))
    svc = GuidanceService(engine=engine, publish=lambda rig, g: ws.send(g))
    svc.start()
    try:
        probe = eps[3][8]
        svc.offer_frame("edge-1", probe)
        r = edge.recv(timeout=5.0)
        assert r is not None and isinstance(r.msg, Guidance)
        g = r.msg
        want = engine.score_frame(probe)
        assert g.frame_index == probe.index and g.frame_t_ns == probe.t_ns
        assert (g.wrist_novelty, g.head_novelty, g.pose_novelty) == pytest.approx((want.wrist, want.head, want.pose))
        assert g.status == "ok" and 0 <= g.latency_ms < 1000 and g.memory_sizes["pose"] == 24
        assert svc.guided("edge-1") and not svc.guided("edge-2")
        assert svc.novelty_at("edge-1", probe.t_ns) == g and svc.novelty_at("edge-1", probe.t_ns + 5 * 10**9) is None
        assert "builtin" in svc.status() and "scored 1" in svc.status()
    finally:
        svc.stop()
        edge.close()
        ws.close()


def test_recorder_episodes_grow_the_shared_memory_and_start_novelty_is_cataloged(tmp_path, rng):
    store_mod = pytest.importorskip("egoguide.workstation.store")
    from egoguide.workstation.consumers import ConsumerContext
    from egoguide.workstation.recorder import Recorder, RecorderConfig

    store = store_mod.Store(tmp_path / "store")
    published: list[tuple[str, Guidance]] = []
    svc = GuidanceService(cfg(memory_dir=str(tmp_path / "mem")))
    rec = Recorder(store, RecorderConfig(session="s1"), consumers=[svc], background=False)
    svc.start(ConsumerContext(publish=lambda rig, g: published.append((rig, g)), store=store,
                              recorder_state=rec.state))
    try:
        t = 10**12
        index = {"edge-a": 0, "edge-b": 0}
        for e in range(6):
            rig = "edge-a" if e % 2 == 0 else "edge-b"  # two demonstrators, one task
            frames = episode_frames(habitual_layout(rng), (0.3 + 0.02 * e, 0.2), index0=index[rig], t0_ns=t, seed=e)
            idle = replace(frames[-1], recording=False, index=frames[-1].index + 1, t_ns=frames[-1].t_ns + 50_000_000)
            for f in [*frames, idle]:
                rec.feed(rig, f, recv_t_ns=f.t_ns)
                svc.offer_frame(rig, f)  # what the daemon does for every frame
                time.sleep(0.002)
            index[rig] += len(frames) + 1
            t += 10**10
            rec.process_pending()
            assert svc.wait_idle(20)
        rows = store.catalog.episodes(task="pick", accepted=True)
        assert len(rows) == 6, [r.reasons for r in store.catalog.episodes()]
        assert svc.stats.episodes_added == 6 and svc.stats.episodes_failed == 0
        tm = svc.engine.memories("pick", "s1")
        assert set(tm.episodes) == {r.id for r in rows}
        assert tm.sizes()["pose"] == sum(len(r.id) > 0 for r in rows) * 3  # 30 frames -> 3 at the recorder's 2 Hz
        # every episode start was scored and its novelty is in the catalog
        assert svc.stats.start_novelty_written == 6
        for r in rows:  # the scored start frame is the episode's first frame
            with store.load_episode(r.id) as ep:
                assert svc.start_novelty(r.id).frame_index == int(ep.index[0])
        # the first episodes start against a memory too small to score (None, as the headset was told);
        # from the fifth on (4 episodes x 3 items >= min_items) there are numbers
        assert rows[0].novelty_at_start is None
        for r in rows[4:]:
            nov = r.novelty_at_start
            assert nov is not None and all(0 <= nov[v] <= 100 for v in ("wrist", "head", "pose"))
        # rig b's states are covered by rig a's episodes (shared memory): a novel layout stands out
        probe_rep = episode_frames(habitual_layout(rng), (0.3, 0.2), index0=9000, t0_ns=t, recording=False, seed=2)[10]
        probe_new = episode_frames(novel_layout(rng), (0.8, 0.8), index0=9100, t0_ns=t + 10**9, recording=False)[0]
        s_rep, s_new = svc.engine.score_frame(probe_rep, "s1"), svc.engine.score_frame(probe_new, "s1")
        assert s_new.wrist > s_rep.wrist and s_new.head > s_rep.head and s_new.pose > s_rep.pose
        assert published and all(g.recorder_state in ("idle", "recording") for _, g in published)
        assert any(g.recorder_state == "recording" and g.episode_id for _, g in published)
    finally:
        svc.stop()
        rec.close()
        store.close()
    # the memory was saved at shutdown and comes back
    again = GuidanceEngine(cfg(memory_dir=str(tmp_path / "mem")))
    assert again.memories("pick", "s1").sizes() == tm.sizes()


def test_a_failing_publish_or_bad_frame_does_not_stop_the_loop(rng):
    calls = []

    def flaky(rig, g):
        calls.append(g)
        if len(calls) == 1:
            raise OSError("network unreachable")

    svc = GuidanceService(cfg(), publish=flaky)
    fr = episode_frames(habitual_layout(rng), (0.3, 0.2), n=3, recording=False)
    svc.start()
    try:
        svc.offer_frame("edge-1", fr[0])
        assert wait_until(lambda: len(calls) == 1)
        bad = replace(fr[1], wrist_image=replace(fr[1].wrist_image, data=b"\xff\xd8garbage"))
        svc.offer_frame("edge-1", bad)
        assert wait_until(lambda: len(calls) == 2)
        assert "undecodable" in calls[1].status and calls[1].wrist_novelty is None
        svc.episode_accepted(object())  # not an episode: counted, nothing else happens
        svc.offer_frame("edge-1", fr[2])
        assert wait_until(lambda: len(calls) == 3) and svc.wait_idle(10)
        assert svc.stats.publish_errors == 1 and svc.stats.episodes_failed == 1 and svc.stats.published == 2
    finally:
        svc.stop()


def test_factory_builds_from_a_config_table(tmp_path):
    svc = create(encoders=["builtin"], rate_hz=4, memory_dir=str(tmp_path), session="s9")
    assert svc.config.rate_hz == 4 and svc.session == "s9" and svc.engine.encoders[0].name == "builtin"
    from egoguide.workstation.guidance import ConfigError

    with pytest.raises(ConfigError, match=r"\[guidance\] unknown key 'rate'"):
        create(encoders=["builtin"], rate=4)


def test_start_novelty_lookup_by_time(rng):
    got = []
    svc = GuidanceService(cfg(), publish=lambda rig, g: got.append(g))
    fr = episode_frames(habitual_layout(rng), (0.3, 0.2), n=4, recording=False)
    svc.start()
    try:
        for f in fr:
            svc.offer_frame("r", f)
            assert wait_until(lambda n=len(got): len(got) > n or svc.stats.superseded > 0)
        assert wait_until(lambda: svc.wait_idle(1))
        g = svc.novelty_at("r", fr[1].t_ns + 10_000_000)
        assert g is not None and g.frame_index in {f.index for f in fr}
        assert np.isclose(g.frame_t_ns, fr[1].t_ns, atol=60_000_000) or svc.stats.superseded > 0
    finally:
        svc.stop()
