"""Issue 17: kill -9 of the workstation daemon at seeded random points of an episode, in a whole rig
(daemon and edge as processes, the headset emulator as the person), then a restart.

tests/workstation/test_ws_crash.py covers the frames kept after a kill while recording from a
stand-in edge; here the point of the kill varies and what the person and the user see is asserted:

- while recording: the killed episode is recovered (kept, ``end_reason = recovered``, filtered at the
  restart); the recording still under way when the daemon comes back is a fragment: the person's
  ``started`` says so, the STATUS= line counts it, and the daemon records the next whole episode.
- during finalise (between the ``stopped`` the person saw and the decision): the episode is in the
  catalog exactly once, with every frame of the ``stopped`` event, verified and decided.
- during the guidance memory update (just after ``accepted``): the restarted daemon's memory holds
  the episode exactly once (the Guidance the person gets shows the same memory sizes as before the
  kill, not zero, not twice), and the novelty keeps coming."""

from __future__ import annotations

import random

import pytest
from rig_support import Rig, settle

from egoguide.hw.testing import wait_until

pytestmark = pytest.mark.faults


def sizes(g) -> dict[str, int]:
    return {k: int(v) for k, v in (g.memory_sizes or {}).items()}


def whole_episode(rig: Rig, seconds: float = 1.5) -> list:
    """The person presses record, demonstrates, releases; the events up to the decision."""
    m = rig.mark()
    rig.record(True)
    rig.wait_event("started", m)
    settle(seconds)
    rig.record(False)
    rig.wait_event(("accepted", "rejected"), m, timeout=90)
    return rig.events(m)


@pytest.mark.parametrize("point,seed", [("recording", 1), ("finalise", 2), ("guidance", 3)])
def test_kill_9_of_the_daemon_at_a_random_point(tmp_path, point, seed):
    rnd = random.Random(seed)
    with Rig(tmp_path, guidance=(point == "guidance")) as rig:
        if point == "recording":
            m = rig.mark()
            rig.record(True)
            rig.wait_event("started", m)
            settle(0.5 + rnd.random())  # somewhere in the demonstration
            rig.kill_ws()
            rig.start_ws()  # systemd's Restart=: the person is still recording
            m2 = rig.mark()
            started = rig.wait_event("started", m2)
            assert started.detail.startswith("fragment: start not seen"), started
            settle(1.0)
            rig.record(False)
            rig.wait_event(("accepted", "rejected"), m2, timeout=90)
            assert wait_until(lambda: "1 fragments" in rig.ws_status(), 30), rig.ws_status()
            rows = rig.rows()
            assert [(r.start, r.end_reason) for r in rows] == [("pressed", "recovered"), ("joined", "stopped")], rows
            assert rows[0].recovered and rows[0].status in ("accepted", "rejected") and rows[0].frames >= 10
            assert rows[1].fragment and rows[1].status in ("accepted", "rejected")
            ep = rig.load(rows[0].id)
            assert ep["verified"], ep["why"]
            assert ep["index"] == list(range(ep["index"][0], ep["index"][0] + len(ep["index"])))  # no hole
        elif point == "finalise":
            m = rig.mark()
            rig.record(True)
            rig.wait_event("started", m)
            settle(1.5)
            rig.record(False)
            stopped = rig.wait_event("stopped", m)
            settle(rnd.random() * 0.3)  # finalising and filtering run now, on the recorder's thread
            rig.kill_ws()
            rig.start_ws()
            rows = rig.rows()
            assert wait_until(lambda: all(r.status in ("accepted", "rejected") for r in rig.rows()), 60), rig.rows()
            rows = rig.rows()
            assert len(rows) == 1 and rows[0].id == stopped.episode_id, rows
            assert rows[0].frames == stopped.frames, (rows[0], stopped)
            assert rig.load(rows[0].id)["verified"]
        else:
            first = whole_episode(rig)
            assert first[-1].event == "accepted", first
            settle(rnd.random() * 0.5)  # the memory thread encodes and adds the episode now
            rig.kill_ws()
            # what the memory held before the kill is not known here; the restart must end up with it once
            rig.start_ws()
            m = rig.mark()
            assert wait_until(lambda: any(sizes(g) for g in rig.guidance(m)), 60), rig.ws_status()
            after_restart = sizes([g for g in rig.guidance(m) if sizes(g)][-1])
            # a second episode is added on top of it; the sizes grow by that episode only
            second = whole_episode(rig)
            assert second[-1].event == "accepted", second
            m2 = rig.mark()
            assert wait_until(lambda: any(sizes(g) != after_restart and sizes(g) for g in rig.guidance(m2)), 60), \
                rig.ws_status()
            grown = sizes([g for g in rig.guidance(m2) if sizes(g)][-1])
            rows = rig.rows()
            assert [r.status for r in rows] == ["accepted", "accepted"], rows
            n1, n2 = rows[0].memory_frames, rows[1].memory_frames
            assert n1 > 0 and n2 > 0, rows
            # the first episode is in the restarted memory exactly once, the second is added on top
            assert after_restart["wrist.builtin"] == after_restart["pose"] == n1, (after_restart, n1)
            assert grown["wrist.builtin"] == grown["pose"] == n1 + n2, (grown, n1, n2)
        # and the daemon keeps serving: the next whole episode is recorded and decided
        last = whole_episode(rig)
        assert [e.event for e in last][:2] == ["started", "stopped"], last
        assert not last[0].detail, last[0]  # a seen start: not a fragment
