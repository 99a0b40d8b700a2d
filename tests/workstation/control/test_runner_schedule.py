"""UMI's latency compensation as the runner applies it: chunk steps anchored to the observation time,
targets already due (before now + margin) dropped, the actuation latency subtracted; stale checks;
the lockstep and real clocks."""

from __future__ import annotations

import time

import numpy as np
import pytest

from egoguide.workstation.control.clock import LockstepClock, RealClock
from egoguide.workstation.control.runner import alpha_at
from egoguide.workstation.control.schedule import schedule_chunk, too_old

MS = 1_000_000
DT = (1 + np.arange(16)) / 20.0  # the policy's chunk: 16 steps at 20 Hz, first one 50 ms after the observation


def test_targets_are_anchored_to_the_observation_time_not_to_now():
    obs = 1_000 * MS
    s = schedule_chunk(obs, DT, now_ns=obs + 30 * MS, exec_margin_s=0.01)
    assert s.dropped == 0 and list(s.indices) == list(range(16))
    assert s.t_ns[0] == obs + 50 * MS and s.t_ns[-1] == obs + 800 * MS


def test_targets_due_before_now_plus_margin_are_dropped():
    obs = 1_000 * MS
    # 120 ms of observation + inference latency: steps due at +50 and +100 ms are past; +150 is kept
    # only if it is later than now + margin (130 ms): yes.
    s = schedule_chunk(obs, DT, now_ns=obs + 120 * MS, exec_margin_s=0.01)
    assert s.dropped == 2 and s.indices[0] == 2 and s.t_ns[0] == obs + 150 * MS
    # with a 40 ms margin the +150 ms step would arrive too late as well
    s = schedule_chunk(obs, DT, now_ns=obs + 120 * MS, exec_margin_s=0.04)
    assert s.dropped == 3 and s.indices[0] == 3
    # a step due exactly at now + margin is dropped too (it cannot be reached in time)
    s = schedule_chunk(obs, DT, now_ns=obs + 140 * MS, exec_margin_s=0.01)
    assert s.indices[0] == 3


def test_action_latency_sends_targets_earlier_and_drops_what_it_makes_due():
    obs = 1_000 * MS
    s = schedule_chunk(obs, DT, now_ns=obs + 20 * MS, exec_margin_s=0.01, action_latency_s=0.1)
    # step i is asked for 100 ms before it is wanted: steps 0 (+50 ms) and 1 (+100 ms) become due at
    # -50 and 0 ms, before now + margin (+30 ms), and are dropped; step 2 is sent for +50 ms
    assert s.dropped == 2 and s.indices[0] == 2 and s.t_ns[0] == obs + 50 * MS
    assert np.all(s.t_ns == obs + np.round(DT[s.indices] * 1e9).astype(np.int64) - 100 * MS)


def test_when_every_target_is_due_only_the_last_is_sent_one_period_ahead():
    obs = 1_000 * MS
    now = obs + 2_000 * MS  # the chunk is entirely in the past (a long stall)
    s = schedule_chunk(obs, DT, now, exec_margin_s=0.01, period_ns=100 * MS)
    assert s.fallback and list(s.indices) == [15] and s.t_ns[0] == now + 100 * MS and s.dropped == 15


def test_steps_already_executed_are_not_considered():
    obs = 1_000 * MS
    s = schedule_chunk(obs, DT, now_ns=obs, start=4)
    assert s.indices[0] == 4 and s.dropped == 0


@pytest.mark.parametrize("bad", [np.array([]), np.array([0.1, 0.1]), np.array([0.2, 0.1]), np.array([np.nan])])
def test_malformed_step_times_raise(bad):
    with pytest.raises(ValueError):
        schedule_chunk(0, bad, 0)


def test_too_old_refuses_missing_old_and_future_samples():
    now = 10_000 * MS
    assert too_old(None, now, 0.1)
    assert not too_old(now - 100 * MS, now, 0.1)
    assert too_old(now - 101 * MS, now, 0.1)
    assert too_old(now + 500 * MS, now, 0.1)  # a clock that jumped


def test_alpha_of_the_executed_step():
    assert alpha_at(None, 3) is None
    assert alpha_at(0.25, 3) == 0.25
    assert alpha_at(np.array([0.1, 0.2, 0.3]), 1) == pytest.approx(0.2)
    assert alpha_at(np.array([0.1, 0.2, 0.3]), 9) == pytest.approx(0.3)


def test_lockstep_clock_runs_tickers_at_their_period_in_time_order():
    c = LockstepClock(start_ns=0)
    seen: list[tuple[str, int]] = []
    c.add_ticker(20 * MS, lambda t: seen.append(("a", t)))
    c.add_ticker(50 * MS, lambda t: seen.append(("b", t)), start_ns=10 * MS)
    assert c.wait_until(100 * MS) == 100 * MS
    times = [t for _, t in seen]
    assert times == sorted(times)
    assert [t for n, t in seen if n == "a"] == [0, 20 * MS, 40 * MS, 60 * MS, 80 * MS, 100 * MS]
    assert [t for n, t in seen if n == "b"] == [10 * MS, 60 * MS]
    assert c.advance(5 * MS) == 105 * MS and c.now_ns() == 105 * MS


def test_real_clock_waits_to_an_absolute_deadline_and_uses_the_wait():
    c = RealClock()
    polls: list[float] = []
    t = time.monotonic_ns() + 30 * MS
    woke = c.wait_until(t, idle=lambda s: (polls.append(s), time.sleep(min(s, 0.005))))
    assert woke >= t and polls  # the runner's bus was polled while waiting
    assert c.wait_until(t - 10 * MS) >= t  # a deadline in the past returns at once
