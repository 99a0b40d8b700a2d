"""Issue 17: a clock step on the workstation side (the headset side is test_rig_devices.py).

Neither the edge nor the daemon has an option to offset its clocks, and the workstation's monotonic
clock cannot step; what steps is its wall clock (an NTP step, a wrong RTC corrected after boot). The
daemon takes the wall clock only for the catalog's times (``started_at``, ``ended_at``, the session
name); frame times are the edge's clock and the silence timer runs on the monotonic clock. So the
case is an in-process Recorder (the daemon's) over a real Store, with an injected wall-clock function
that steps while the person records (and between two episodes).

What a user relies on:

- the recording is not split: one episode, ``started``/``stopped``/decided, every frame kept;
- frame times stay monotonic (the edge's capture clock), the duration is that of the frames;
- ``started_at`` is the wall clock when the episode started;
- the catalog's times are plausible: an episode does not end before it started, and its wall-clock
  span is its duration (within a few seconds): ``ended_at`` is the start plus the duration on the
  edge's clock (it was the stepped wall clock at the stop: a step back of an hour gave an episode that
  ended an hour before it started).
- the next episode records normally after the step."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from egoguide.hw.testing import FRAME_NS, Scene, SceneConfig
from egoguide.workstation.filters import FilterConfig
from egoguide.workstation.recorder import Recorder, RecorderConfig
from egoguide.workstation.store import Store

pytestmark = pytest.mark.faults

WALL0 = 1_780_000_000.0  # some day in 2026
EDGE_T0 = 7_000 * 10**9  # the edge's monotonic clock (up 2 hours)
WS_T0 = 90_000 * 10**9  # the workstation's monotonic clock (up a day)
LATENCY_NS = 4_000_000


class Rig:
    """The daemon's recorder with a wall clock that the test steps; frames fed as they arrive."""

    def __init__(self, root) -> None:
        self.store = Store(root)
        self.events: list = []
        self.k = 0
        self.step_s = 0.0
        self.rec = Recorder(self.store, RecorderConfig(session="s"), FilterConfig(min_frames=3, min_duration_s=0.1),
                            on_event=lambda rig, ev: self.events.append(ev), background=False,
                            clock_ns=self.mono, wall=self.wall)
        self.frames = list(Scene(SceneConfig(width=64, height=48)).frames(40))

    def mono(self) -> int:
        return WS_T0 + self.k * FRAME_NS + LATENCY_NS

    def wall(self) -> float:
        return WALL0 + self.k * FRAME_NS / 1e9 + self.step_s

    def feed(self, n: int, on: bool, step_at: int | None = None, step_s: float = 0.0) -> None:
        for i in range(n):
            if i == step_at:
                self.step_s += step_s
            f = self.frames[self.k % len(self.frames)]
            f = replace(f, recording=on, index=self.k, t_ns=EDGE_T0 + self.k * FRAME_NS)
            self.rec.feed("edge-01", f, recv_t_ns=self.mono())
            self.rec.tick()  # the daemon's once-a-second check for silent rigs
            self.k += 1

    def kinds(self, since: int = 0) -> list[str]:
        return [e.event for e in self.events[since:]]

    def episode(self, n: int = 40, step_at: int | None = None, step_s: float = 0.0):
        m = len(self.events)
        wall_start = self.wall() + (step_s if step_at == 0 else 0.0)
        self.feed(n, True, step_at, step_s)
        self.feed(2, False)
        kinds = self.kinds(m)
        assert kinds[:2] == ["started", "stopped"] and kinds[2] in ("accepted", "rejected"), kinds
        eid = self.events[m].episode_id
        assert all(e.episode_id == eid for e in self.events[m:]), self.events[m:]  # not split
        return self.store.catalog.get(eid), wall_start

    def close(self) -> None:
        self.rec.close()
        self.store.close()


def check_kept(rig: Rig, row, n: int) -> None:
    assert row.frames == n and row.end_reason == "stopped" and not row.interrupted, row
    with rig.store.load_episode(row.id) as ep:
        t = np.asarray(ep.t_ns, dtype=np.int64)
        assert len(t) == n and np.all(np.diff(t) > 0), "frame times not monotonic"
        assert np.all(np.diff(t) == FRAME_NS)  # the edge's clock, untouched by the workstation's
    assert abs(row.duration_s - n * FRAME_NS / 1e9) < 1e-6, row.duration_s
    ok, why = rig.store.verify(row.id)
    assert ok, why


@pytest.mark.parametrize("step_s", [-3600.0, 3600.0], ids=["back_1h", "forward_1h"])
def test_wall_clock_step_while_recording_keeps_one_episode(tmp_path, step_s):
    rig = Rig(tmp_path / "store")
    try:
        row, wall_start = rig.episode(40, step_at=20, step_s=step_s)
        check_kept(rig, row, 40)
        assert row.started_at == pytest.approx(wall_start), (row.started_at, wall_start)
        assert rig.store.status.open_episodes == 0 and not rig.rec.stats.interrupted
        # and the next episode records normally, on the stepped clock
        nxt, wall_next = rig.episode(20)
        check_kept(rig, nxt, 20)
        assert nxt.started_at == pytest.approx(wall_next)
        assert len(rig.store.catalog.episodes(finalized=False)) == 2
    finally:
        rig.close()


@pytest.mark.parametrize("step_s", [-3600.0, 3600.0], ids=["back_1h", "forward_1h"])
def test_catalog_times_stay_plausible_across_a_wall_clock_step(tmp_path, step_s):
    rig = Rig(tmp_path / "store")
    try:
        row, _ = rig.episode(40, step_at=20, step_s=step_s)
        span = row.ended_at - row.started_at
        assert 0.0 <= span <= row.duration_s + 5.0, (row.started_at, row.ended_at, row.duration_s)
    finally:
        rig.close()


def test_wall_clock_step_back_between_episodes(tmp_path):
    """A step back between two episodes: both kept, each ``started_at`` what the clock said then; the
    ids (the recording order) do not collide or depend on the clock."""
    rig = Rig(tmp_path / "store")
    try:
        first, w1 = rig.episode(20)
        rig.step_s -= 3600.0
        second, w2 = rig.episode(20)
        for row in (first, second):
            check_kept(rig, row, 20)
            assert row.ended_at >= row.started_at  # no step inside either episode
        assert (first.started_at, second.started_at) == (pytest.approx(w1), pytest.approx(w2))
        assert first.id < second.id  # ids count episodes, whatever the clock
        rows = rig.store.catalog.episodes(finalized=False, order="id")
        assert [r.id for r in rows] == [first.id, second.id]
    finally:
        rig.close()


def test_the_daemons_view_of_the_edge_clock_after_the_edge_clock_steps():
    """The daemon's time sync toward an edge (``[ingest] clock_sync``: the estimate the dashboard shows
    as the edge's clock offset) when the edge's clock steps by 5 s: the step is detected after a few
    exchanges (counted in ``steps``), the estimate moves to the new offset, synced again, with no drift
    smeared into it; nothing before the step is kept in the fit."""
    from egoguide.protocol.clocksync import ClockSyncEstimator

    local = {"ns": WS_T0}
    est = ClockSyncEstimator(clock_ns=lambda: local["ns"])
    offset = EDGE_T0 - WS_T0  # edge - workstation
    rng = np.random.default_rng(7)

    def exchange(n: int) -> None:
        for _ in range(n):
            local["ns"] += 200_000_000  # the daemon asks a few times a second
            t1 = local["ns"]
            up, down = (int(x) for x in rng.integers(100_000, 600_000, 2))  # loopback-ish jitter
            t2 = t1 + up + offset
            t3 = t2 + 20_000
            t4 = t3 - offset + down
            est.add(t1, t2, t3, t4)

    exchange(30)
    assert est.synced and abs(est.offset_ns - offset) < 1_000_000 and est.steps == 0, est.summary()
    offset += 5_000_000_000  # the edge's clock steps
    exchange(10)
    assert est.steps == 1, est.summary()
    assert est.synced and abs(est.offset_ns - offset) < 1_000_000, est.summary()
    assert abs(est.skew_ppm) < 50, est.summary()  # the step is not taken for drift
    exchange(30)
    assert est.steps == 1 and abs(est.offset_ns - offset) < 1_000_000, est.summary()
