"""A bounded, time-ordered ring of timestamped samples, shared by a producer thread and readers.

Samples are kept sorted by time, so a slightly late one (a reordered headset packet) lands in its
place; a duplicate time is refused. Queries answer "what bracket this instant" and "what is nearest",
which is all that interpolation and pairing need. Times are integer nanoseconds on one clock.
"""

from __future__ import annotations

import bisect
import threading
from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class TimeRing(Generic[T]):
    def __init__(self, capacity: int = 512) -> None:
        if capacity < 2:
            raise ValueError("a TimeRing needs room for at least two samples")
        self.capacity = capacity
        self._t: list[int] = []
        self._v: list[T] = []
        self._lock = threading.Lock()
        self.pushed = 0
        self.refused = 0  # duplicate times, or older than everything in a full ring
        self.version = 0  # bumps on every accepted push; a waiter can tell something arrived
        self._cond = threading.Condition(self._lock)

    def push(self, t_ns: int, item: T) -> bool:
        with self._cond:
            t = self._t
            if not t or t_ns > t[-1]:  # the common case: in order
                t.append(t_ns)
                self._v.append(item)
            else:
                i = bisect.bisect_left(t, t_ns)
                if i < len(t) and t[i] == t_ns:
                    self.refused += 1
                    return False
                if i == 0 and len(t) >= self.capacity:
                    self.refused += 1
                    return False
                t.insert(i, t_ns)
                self._v.insert(i, item)
            if len(t) > self.capacity:
                del t[0]
                del self._v[0]
            self.pushed += 1
            self.version += 1
            self._cond.notify_all()
            return True

    def wait_for(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Block until ``predicate()`` (called with the ring locked) holds or ``timeout`` passes."""
        with self._cond:
            return self._cond.wait_for(predicate, timeout)

    def clear(self) -> None:
        with self._lock:
            self._t.clear()
            self._v.clear()
            self.version += 1

    def __len__(self) -> int:
        return len(self._t)

    def latest(self) -> tuple[int, T] | None:
        with self._lock:
            return (self._t[-1], self._v[-1]) if self._t else None

    def oldest(self) -> tuple[int, T] | None:
        with self._lock:
            return (self._t[0], self._v[0]) if self._t else None


    def bracket(self, t_ns: int) -> tuple[tuple[int, T] | None, tuple[int, T] | None]:
        """The last sample at or before ``t_ns`` and the first one after it (either may be None)."""
        with self._lock:
            i = bisect.bisect_right(self._t, t_ns)
            before = (self._t[i - 1], self._v[i - 1]) if i > 0 else None
            after = (self._t[i], self._v[i]) if i < len(self._t) else None
            return before, after

    def nearest(self, t_ns: int) -> tuple[int, T] | None:
        before, after = self.bracket(t_ns)
        if before is None:
            return after
        if after is None:
            return before
        return before if t_ns - before[0] <= after[0] - t_ns else after

    def last_two(self) -> list[tuple[int, T]]:
        with self._lock:
            return list(zip(self._t[-2:], self._v[-2:], strict=True))

    def between(self, t0_ns: int, t1_ns: int) -> list[tuple[int, T]]:
        """Samples with t0 <= t <= t1, oldest first."""
        with self._lock:
            i = bisect.bisect_left(self._t, t0_ns)
            j = bisect.bisect_right(self._t, t1_ns)
            return list(zip(self._t[i:j], self._v[i:j], strict=True))

    def snapshot(self) -> list[tuple[int, T]]:
        with self._lock:
            return list(zip(self._t, self._v, strict=True))


def interpolate_scalar(ring: TimeRing[float], t_ns: int, max_gap_ns: int, max_hold_ns: int
                       ) -> tuple[float, int] | None:
    """Linear interpolation of a scalar series at ``t_ns``; returns (value, distance to the nearest
    sample in ns) or None. Between two samples further apart than ``max_gap_ns`` (a dropout) there is
    no answer; beyond either end the nearest value is held for at most ``max_hold_ns``."""
    before, after = ring.bracket(t_ns)
    if before is not None and after is not None:
        gap = after[0] - before[0]
        if gap <= max_gap_ns:
            u = (t_ns - before[0]) / gap
            return before[1] + u * (after[1] - before[1]), min(t_ns - before[0], after[0] - t_ns)
    best = None
    for s in (before, after):
        if s is not None and abs(t_ns - s[0]) <= max_hold_ns and (best is None or abs(t_ns - s[0]) < best[1]):
            best = (s[1], abs(t_ns - s[0]))
    return best


def rate_from_times(times: list[int], now_ns: int) -> float:
    """Events per second from the event times within a window: (n-1) intervals over first-to-now, so
    a fresh stream reads right at once and a stalled one decays toward 0."""
    if len(times) < 2:
        return 0.0
    span = now_ns - times[0]
    return (len(times) - 1) * 1e9 / span if span > 0 else 0.0


__all__ = ["TimeRing", "interpolate_scalar", "rate_from_times"]
