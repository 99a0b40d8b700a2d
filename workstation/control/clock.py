"""Clocks for the policy runner: the real monotonic clock, and a lockstep clock for evaluation.

The runner schedules its ticks at absolute deadlines (``start + k·period``), never ``sleep(period)``,
so the time it spends observing and inferring does not accumulate as drift, and a late tick does not
delay the ones after it.

- ``RealClock``: ``time.monotonic_ns`` (the bridge's clock when both run on one host). While it waits
  for the next deadline it lets the runner poll the bus (``idle``), so robot states are taken in as
  they arrive rather than in a burst at the tick.
- ``LockstepClock``: simulated time for evaluation in one process. ``wait_until`` does not sleep: it
  advances the time to the deadline, running every registered ticker (the robot bridge's control
  cycle) at its own period on the way. Bridge, simulated arm and runner then see exactly the timing
  they would see in real time, deterministically and as fast as the CPU allows.
"""

from __future__ import annotations

import heapq
import time
from collections.abc import Callable
from typing import Protocol


class Clock(Protocol):
    realtime: bool

    def now_ns(self) -> int: ...

    def wait_until(self, t_ns: int, idle: Callable[[float], None] | None = None) -> int:
        """Return at ``t_ns`` or later (the time returned). ``idle(timeout_s)`` may be called to do
        useful waiting (it must return within about ``timeout_s``)."""
        ...

    def advance(self, dt_ns: int) -> int:
        """Let ``dt_ns`` pass (time spent computing, in simulation; a no-op in real time)."""
        ...


class RealClock:
    realtime = True
    #: below this much remaining time the clock sleeps instead of polling (a poll may overshoot by ~1 ms)
    spin_ns = 2_000_000

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def wait_until(self, t_ns: int, idle: Callable[[float], None] | None = None) -> int:
        while True:
            now = time.monotonic_ns()
            rem = t_ns - now
            if rem <= 0:
                return now
            if idle is not None and rem > self.spin_ns:
                idle((rem - self.spin_ns // 2) / 1e9)
            else:
                time.sleep(rem / 1e9)

    def advance(self, dt_ns: int) -> int:
        return time.monotonic_ns()  # real time passes by itself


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

    def wait_until(self, t_ns: int, idle: Callable[[float], None] | None = None) -> int:
        while self._heap and self._heap[0][0] <= t_ns:
            due, order, period, fn = heapq.heappop(self._heap)
            self._t = max(self._t, due)
            fn(self._t)
            heapq.heappush(self._heap, (due + period, order, period, fn))
        self._t = max(self._t, int(t_ns))
        return self._t

    def advance(self, dt_ns: int) -> int:
        return self.wait_until(self._t + max(0, int(dt_ns)))


__all__ = ["Clock", "RealClock", "LockstepClock"]
