"""Clocks for the policy runner: the real monotonic clock, and a lockstep clock for evaluation.

The runner schedules its ticks at absolute deadlines (``start + k·period``), never ``sleep(period)``,
so the time it spends observing and inferring does not accumulate as drift, and a late tick does not
delay the ones after it.

- ``RealClock``: ``time.monotonic_ns`` (the bridge's clock when both run on one host). While it waits
  for the next deadline it lets the runner poll the bus (``idle``), so robot states are taken in as
  they arrive rather than in a burst at the tick.
- ``BridgeClock``: the robot bridge's monotonic clock on a runner that may run on another host. Robot
  states and command target times are stamped in the bridge host's clock; this clock is a time-sync
  client of the bridge (``protocol/clocksync.py``; the bridge answers ``TimeSyncRequest`` on its bus
  with its own clock) and reads ``now`` and waits on the bridge's clock, converting this host's
  monotonic stamps (camera frames) with ``from_local``. Replies are taken only from the bridge's sender
  id (the workstation daemon may answer time sync on the same bus). Until ``synced`` the runner sends
  nothing. On one host the offset converges to ~0, so this is the default (``[runner] bridge_clock``).
- ``clock_offset_ms`` (tests): both real clocks can pretend that this host's monotonic clock reads that
  much ahead, i.e. a runner on another host whose clock differs by a known offset.
- ``LockstepClock``: simulated time for evaluation in one process. ``wait_until`` does not sleep: it
  advances the time to the deadline, running every registered ticker (the robot bridge's control
  cycle) at its own period on the way. Bridge, simulated arm and runner then see exactly the timing
  they would see in real time, deterministically and as fast as the CPU allows.
"""

from __future__ import annotations

import dataclasses
import heapq
import logging
import time
from collections.abc import Callable
from typing import Any, Protocol

from egoguide.protocol.clocksync import ClockSyncEstimator, TimeSyncClient
from egoguide.protocol.messages import TimeSyncReply, TimeSyncRequest

log = logging.getLogger(__name__)


class Clock(Protocol):
    realtime: bool

    def now_ns(self) -> int: ...

    def wait_until(self, t_ns: int, idle: Callable[[float], object] | None = None) -> int:
        """Return at ``t_ns`` or later (the time returned). ``idle(timeout_s)`` may be called to do
        useful waiting (it must return within about ``timeout_s``)."""
        ...

    def advance(self, dt_ns: int) -> int:
        """Let ``dt_ns`` pass (time spent computing, in simulation; a no-op in real time)."""
        ...


class RealClock:
    realtime = True
    synced = True  # the local clock needs no synchronisation
    #: below this much remaining time the clock sleeps instead of polling (a poll may overshoot by ~1 ms)
    spin_ns = 2_000_000

    def __init__(self, clock_offset_ms: float = 0.0) -> None:
        # Tests: this host's monotonic clock reads ``clock_offset_ms`` ahead (a runner on another host).
        self.inject_ns = int(round(float(clock_offset_ms) * 1e6))

    def local_ns(self) -> int:
        """This host's monotonic clock (with the injected offset)."""
        return time.monotonic_ns() + self.inject_ns

    def from_local(self, t_ns: int) -> int:
        """A ``time.monotonic_ns()`` stamp taken in this process (a camera frame), on this clock."""
        return int(t_ns) + self.inject_ns

    def now_ns(self) -> int:
        return self.local_ns()

    def wait_until(self, t_ns: int, idle: Callable[[float], object] | None = None) -> int:
        while True:
            now = self.now_ns()
            rem = t_ns - now
            if rem <= 0:
                return now
            if idle is not None and rem > self.spin_ns:
                idle((rem - self.spin_ns // 2) / 1e9)
            else:
                time.sleep(rem / 1e9)

    def advance(self, dt_ns: int) -> int:
        return self.now_ns()  # real time passes by itself

    def summary(self) -> dict[str, Any]:
        return {"mode": "local", "synced": True, "offset_ns": 0, "injected_offset_ns": self.inject_ns}


class BridgeClock(RealClock):
    """The robot bridge's monotonic clock, through clock sync with the bridge over the runner's bus.

    ``transport`` must receive the time-sync channel; the runner hands every message it receives to
    ``on_message`` (True: consumed) and calls ``poll`` often (sends a request when one is due). Only
    replies from ``bridge_sender`` count. ``now_ns``/``wait_until``/``from_local`` follow the current
    estimate; before ``synced`` they read the local clock (offset 0), so a runner must not command yet."""

    def __init__(self, transport: Any, bridge_sender: str = "robot-bridge", *, clock_offset_ms: float = 0.0,
                 fast_hz: float = 20.0, slow_hz: float = 2.0, fast_count: int = 30,
                 estimator: ClockSyncEstimator | None = None) -> None:
        super().__init__(clock_offset_ms)
        self.bridge_sender = bridge_sender
        # t4 from the transport's receive stamp (time.monotonic_ns), shifted like every local stamp
        self.client = TimeSyncClient(transport, estimator or ClockSyncEstimator(clock_ns=self.local_ns),
                                     clock_ns=self.local_ns, fast_hz=fast_hz, slow_hz=slow_hz,
                                     fast_count=fast_count, use_recv_stamp=True)
        self.est = self.client.est
        self.foreign_replies = 0  # TimeSyncReplies from other senders (not the bridge), ignored
        self.send_errors = 0

    @property
    def synced(self) -> bool:  # type: ignore[override]  # read-only, from the estimator; RealClock's is a constant attribute
        return self.est.synced

    def now_ns(self) -> int:
        return self.est.to_remote(self.local_ns())

    def from_local(self, t_ns: int) -> int:
        return self.est.to_remote(int(t_ns) + self.inject_ns)

    @property
    def offset_ns(self) -> int:
        """The estimate of bridge − local (local: this host's monotonic clock, as shifted)."""
        return self.est.offset_at(self.local_ns())

    @property
    def uncertainty_ns(self) -> int | None:
        return self.est.uncertainty_at(self.local_ns()) if self.est.synced else None

    def poll(self) -> None:
        try:
            self.client.poll()
        except Exception as e:  # a full socket buffer: the next request goes out on schedule
            self.send_errors += 1
            log.debug("bridge clock: time-sync request failed: %s", e)

    def on_message(self, r: Any) -> bool:
        """Take a received message if it is time sync (True), else leave it to the caller (False)."""
        msg = r.msg
        if isinstance(msg, TimeSyncRequest):
            return True  # another client's request: the bridge answers it, not us
        if not isinstance(msg, TimeSyncReply):
            return False
        if r.env.sender != self.bridge_sender:
            self.foreign_replies += 1  # e.g. the workstation daemon answering on the same bus
            return True
        if self.inject_ns:
            r = dataclasses.replace(r, recv_t_ns=r.recv_t_ns + self.inject_ns)
        self.client.on_message(r)
        return True

    def summary(self) -> dict[str, Any]:
        e = self.est
        return {"mode": "sync", "synced": e.synced, "offset_ns": self.offset_ns,
                "uncertainty_ns": self.uncertainty_ns, "min_rtt_ns": e.min_rtt_ns, "samples": e.sample_count,
                "steps": e.steps, "skew_ppm": round(e.skew_ppm, 3), "requests": self.client.sent,
                "replies": self.client.replies, "foreign_replies": self.foreign_replies,
                "injected_offset_ns": self.inject_ns, "bridge_sender": self.bridge_sender}

    def status(self) -> str:
        """For the runner's status line."""
        e = self.est
        if not e.synced:
            return (f"waiting for the bridge's clock ({self.bridge_sender!r}: {e.sample_count}/{e.cfg.min_samples} "
                    f"samples, {self.client.sent} requests)")
        u = self.uncertainty_ns or 0
        return f"bridge clock offset {self.offset_ns / 1e6:+.3f} ms ± {u / 1e6:.3f} ms"


class LockstepClock:
    """Simulated monotonic time. ``add_ticker(period_ns, fn)`` registers ``fn(now_ns)`` to run every
    period (first at ``start`` or now); ``wait_until`` runs the due tickers in time order."""

    realtime = False

    def __init__(self, start_ns: int = 1_000_000_000) -> None:
        self._t = int(start_ns)
        self._heap: list[tuple[int, int, int, Callable[[int], None]]] = []  # (due, order, period, fn)
        self._order = 0

    def now_ns(self) -> int:
        return self._t

    def add_ticker(self, period_ns: int, fn: Callable[[int], None], start_ns: int | None = None) -> None:
        if period_ns <= 0:
            raise ValueError("ticker period must be positive")
        self._order += 1
        heapq.heappush(self._heap, (self._t if start_ns is None else int(start_ns), self._order, int(period_ns), fn))

    def clear_tickers(self) -> None:
        self._heap.clear()

    def wait_until(self, t_ns: int, idle: Callable[[float], object] | None = None) -> int:
        while self._heap and self._heap[0][0] <= t_ns:
            due, order, period, fn = heapq.heappop(self._heap)
            self._t = max(self._t, due)
            fn(self._t)
            heapq.heappush(self._heap, (due + period, order, period, fn))
        self._t = max(self._t, int(t_ns))
        return self._t

    def advance(self, dt_ns: int) -> int:
        return self.wait_until(self._t + max(0, int(dt_ns)))


__all__ = ["Clock", "RealClock", "BridgeClock", "LockstepClock"]
