"""NTP-style clock synchronisation over any transport (TRANSPORTS.md §5).

The client stamps t1 (its clock) into a ``TimeSyncRequest``; the server stamps t2 when the request
arrived and t3 when it sends the ``TimeSyncReply`` (its clock); the client stamps t4 on arrival::

    offset = ((t2 - t1) + (t3 - t4)) / 2          # remote clock - local clock
    rtt    = (t4 - t1) - (t3 - t2)                # time on the wire, both ways

Whatever the path delays, the true offset at the exchange lies within ``offset ± rtt/2``; the error
of one sample is half the *difference* of the two one-way delays. Samples whose round trip is close
to the minimum had little queueing on either leg, so the estimator keeps the lowest-RTT fraction of a
sliding window and fits ``offset(t) = a + skew·(t − t_ref)`` through them by least squares (a
constant until the window spans long enough to see drift). A constant asymmetry of the two legs' base
delays cannot be observed by any such exchange; it is inside the reported uncertainty
(half the minimum RTT) but not removed.

A sample that the model cannot explain even allowing its own ±rtt/2 is evidence of a clock step;
``step_confirm`` such samples in a row make the estimator drop its window and start again from
them, and the client goes back to its fast rate.

Either side can serve: the edge is the client of the headset (which only stamps t2/t3), the
workstation the client of the edge. Clocks are injectable, so tests drive a simulated peer.
"""

from __future__ import annotations

import logging
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from .messages import TimeSyncReply, TimeSyncRequest

log = logging.getLogger(__name__)

ClockFn = Callable[[], int]


@dataclass(frozen=True)
class SyncSample:
    t_ns: int  # local time of the exchange, (t1 + t4) / 2
    offset_ns: float  # remote - local
    rtt_ns: int

    @classmethod
    def from_stamps(cls, t1: int, t2: int, t3: int, t4: int) -> SyncSample:
        return cls((t1 + t4) // 2, ((t2 - t1) + (t3 - t4)) / 2.0, (t4 - t1) - (t3 - t2))


@dataclass(frozen=True)
class ClockSyncConfig:
    window_s: float = 30.0  # samples older than this (local time) leave the fit
    max_samples: int = 512
    best_fraction: float = 0.1  # the lowest-RTT share of the window that the fit uses
    min_best: int = 5  # ... but at least this many samples
    min_samples: int = 5  # samples before ``synced``
    min_skew_span_s: float = 10.0  # fit a slope only once the chosen samples span this long
    max_skew_ppm: float = 500.0  # clamp: crystals drift tens of ppm; more is noise in a short window
    max_rtt_ns: int = 1_000_000_000  # an exchange slower than this is discarded
    unmodelled_skew_ppm: float = 100.0  # drift allowed for in the uncertainty before a slope is fitted
    step_margin_ns: int = 2_000_000  # slack beyond rtt/2 + uncertainty before a sample looks stepped
    step_confirm: int = 3  # consecutive inconsistent samples that mean "the clock stepped"


class ClockSyncEstimator:
    """Offset and skew of a remote clock relative to the local one, from four-timestamp samples."""

    def __init__(self, config: ClockSyncConfig | None = None, clock_ns: ClockFn = time.monotonic_ns) -> None:
        self.cfg = config or ClockSyncConfig()
        self._now = clock_ns
        self._samples: deque[SyncSample] = deque()
        self._suspect: list[SyncSample] = []
        self.steps = 0  # clock steps detected
        self.rejected = 0  # samples refused (negative or excessive RTT)
        self.accepted = 0
        # fit: offset(t) = a + b * (t - t_ref) ; ns and ns/ns
        self._t_ref = 0
        self._a = 0.0
        self._b = 0.0
        self._rms = 0.0
        self._b_se = 0.0
        self._min_rtt = 0
        self._t_mean = 0
        self._fitted = False

    # -- input --------------------------------------------------------------------------------------
    def add(self, t1: int, t2: int, t3: int, t4: int) -> SyncSample | None:
        """One exchange (t1, t4 local; t2, t3 remote). Returns the sample, or None if refused."""
        s = SyncSample.from_stamps(t1, t2, t3, t4)
        if t4 < t1 or t3 < t2 or s.rtt_ns < 0 or s.rtt_ns > self.cfg.max_rtt_ns:
            self.rejected += 1
            return None
        self.add_sample(s)
        return s

    def add_sample(self, s: SyncSample) -> None:
        self.accepted += 1
        if self._fitted and len(self._samples) >= self.cfg.min_samples:
            err = abs(s.offset_ns - self._predict(s.t_ns))
            allowed = s.rtt_ns / 2 + self._uncertainty_at(s.t_ns) + self.cfg.step_margin_ns
            if err > allowed:
                self._suspect.append(s)
                if len(self._suspect) >= self.cfg.step_confirm and self._suspects_agree():
                    self._restart_from(self._suspect)
                return
            self._suspect.clear()
        self._samples.append(s)
        self._trim(s.t_ns)
        self._fit()

    def _suspects_agree(self) -> bool:
        """Steps are consistent: the suspect samples must agree with each other within their RTTs."""
        ss = self._suspect[-self.cfg.step_confirm:]
        lo = max(x.offset_ns - x.rtt_ns / 2 for x in ss) - self.cfg.step_margin_ns
        hi = min(x.offset_ns + x.rtt_ns / 2 for x in ss) + self.cfg.step_margin_ns
        if lo <= hi:
            return True
        self._suspect = self._suspect[-(self.cfg.step_confirm - 1):]
        return False

    def _restart_from(self, samples: list[SyncSample]) -> None:
        self.steps += 1
        log.warning("clock step detected (offset moved by %.1f ms); restarting the estimate",
                    (samples[-1].offset_ns - self._predict(samples[-1].t_ns)) / 1e6)
        self._samples = deque(samples[-self.cfg.step_confirm:])
        self._suspect = []
        self._fitted = False
        self._fit()

    def reset(self) -> None:
        self._samples.clear()
        self._suspect.clear()
        self._fitted = False

    def _trim(self, now: int) -> None:
        horizon = now - int(self.cfg.window_s * 1e9)
        q = self._samples
        while q and (q[0].t_ns < horizon or len(q) > self.cfg.max_samples):
            q.popleft()

    def _fit(self) -> None:
        q = self._samples
        if not q:
            self._fitted = False
            return
        n = len(q)
        k = min(n, max(self.cfg.min_best, int(round(n * self.cfg.best_fraction))))
        best = sorted(q, key=lambda s: s.rtt_ns)[:k]
        t_ref = q[-1].t_ns
        xs = [(s.t_ns - t_ref) / 1e9 for s in best]  # seconds, <= 0
        ys = [s.offset_ns for s in best]
        mx = sum(xs) / k
        my = sum(ys) / k
        sxx = sum((x - mx) ** 2 for x in xs)
        span = max(xs) - min(xs)
        b = 0.0  # ns per second
        if k >= 3 and span >= self.cfg.min_skew_span_s and sxx > 0:
            b = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sxx
            lim = self.cfg.max_skew_ppm * 1e3  # ppm -> ns/s
            b = max(-lim, min(lim, b))
        a = my - b * mx
        res = [y - (a + b * x) for x, y in zip(xs, ys, strict=True)]
        rms = (sum(r * r for r in res) / k) ** 0.5
        self._b_se = (rms / sxx**0.5) if (b and sxx > 0) else 0.0
        self._t_ref, self._a, self._b, self._rms = t_ref, a, b, rms
        self._t_mean = t_ref + int(mx * 1e9)
        self._min_rtt = best[0].rtt_ns
        self._fitted = True

    # -- output -------------------------------------------------------------------------------------
    def _predict(self, t_ns: int) -> float:
        return self._a + self._b * ((t_ns - self._t_ref) / 1e9)

    def _uncertainty_at(self, t_ns: int) -> float:
        dt = abs(t_ns - self._t_mean) / 1e9  # s
        # With a slope: its standard error. With only a constant: the drift it cannot see yet.
        rate = self._b_se if self._b else self.cfg.unmodelled_skew_ppm * 1e3  # ns/s
        drift = dt * rate
        return self._min_rtt / 2 + 2 * self._rms + drift

    @property
    def synced(self) -> bool:
        return self._fitted and len(self._samples) >= self.cfg.min_samples

    @property
    def sample_count(self) -> int:
        return len(self._samples)

    @property
    def skew_ppm(self) -> float:
        """Remote clock rate minus local, in parts per million (0 until the window spans enough)."""
        return self._b / 1e3

    @property
    def min_rtt_ns(self) -> int:
        return self._min_rtt

    def offset_at(self, local_t_ns: int) -> int:
        """remote − local at local time ``local_t_ns``, in ns (0 before the first sample)."""
        return int(round(self._predict(local_t_ns))) if self._fitted else 0

    @property
    def offset_ns(self) -> int:
        return self.offset_at(self._now())

    def uncertainty_at(self, local_t_ns: int) -> int:
        """A bound on |estimate − truth| at ``local_t_ns``: half the best RTT, twice the fit residual,
        and the slope's standard error carried from the fitted samples' centre."""
        if not self._fitted:
            return 2**62
        return int(self._uncertainty_at(local_t_ns))

    @property
    def uncertainty_ns(self) -> int:
        return self.uncertainty_at(self._now())

    def to_remote(self, local_t_ns: int) -> int:
        return local_t_ns + self.offset_at(local_t_ns)

    def to_local(self, remote_t_ns: int) -> int:
        """Inverse of ``to_remote``: remote = l + a + b·(l − t_ref)  =>  l = (remote − a + b·t_ref) / (1 + b)."""
        if not self._fitted:
            return remote_t_ns
        b = self._b / 1e9  # ns per ns
        # Solve relative to t_ref to keep the numbers small.
        rel = (remote_t_ns - self._t_ref - self._a) / (1.0 + b)
        return self._t_ref + int(round(rel))

    def summary(self) -> dict[str, Any]:
        return {"synced": self.synced, "offset_ns": self.offset_ns, "uncertainty_ns": self.uncertainty_ns
                if self._fitted else None, "skew_ppm": round(self.skew_ppm, 3), "min_rtt_ns": self._min_rtt,
                "samples": len(self._samples), "steps": self.steps, "rejected": self.rejected}


def make_reply(req: TimeSyncRequest, t2_ns: int, t3_ns: int) -> TimeSyncReply:
    return TimeSyncReply(id=req.id, t1_ns=req.t1_ns, t2_ns=t2_ns, t3_ns=t3_ns)


class TimeSyncServer:
    """Answers TimeSyncRequests with t2 (arrival) and t3 (departure) on ``clock_ns``.

    ``use_recv_stamp``: take t2 from ``Received.recv_t_ns`` (the transport's monotonic stamp at
    arrival, better than reading the clock later in the loop). Only valid when ``clock_ns`` is the
    transport's clock (``time.monotonic_ns``); it is switched off automatically otherwise.
    """

    def __init__(self, transport: Any, clock_ns: ClockFn = time.monotonic_ns,
                 use_recv_stamp: bool | None = None) -> None:
        self.transport = transport
        self.clock_ns = clock_ns
        self.use_recv_stamp = (clock_ns is time.monotonic_ns) if use_recv_stamp is None else use_recv_stamp
        self.answered = 0

    def on_message(self, r: Any) -> bool:
        """Handle one Received; True if it was a TimeSyncRequest (answered)."""
        msg = r.msg
        if not isinstance(msg, TimeSyncRequest):
            return False
        t2 = r.recv_t_ns if self.use_recv_stamp else self.clock_ns()
        reply = make_reply(msg, t2, self.clock_ns())
        self.transport.send(reply, addr=r.addr)
        self.answered += 1
        return True


class TimeSyncClient:
    """Sends TimeSyncRequests over a transport and feeds matching replies to an estimator.

    Fast (``fast_hz``) for the first ``fast_count`` samples and after a clock step, then ``slow_hz``.
    The caller's loop calls ``poll()`` often and hands every Received to ``on_message``; or, on a
    transport of its own, ``run_once(timeout)`` does both.
    """

    def __init__(
        self,
        transport: Any,
        estimator: ClockSyncEstimator | None = None,
        *,
        clock_ns: ClockFn = time.monotonic_ns,
        fast_hz: float = 10.0,
        slow_hz: float = 1.0,
        fast_count: int = 30,
        addr: tuple[str, int] | None = None,
        use_recv_stamp: bool | None = None,
        max_outstanding: int = 16,
    ) -> None:
        self.transport = transport
        self.clock_ns = clock_ns
        self.est = estimator or ClockSyncEstimator(clock_ns=clock_ns)
        self.fast_hz, self.slow_hz, self.fast_count = fast_hz, slow_hz, fast_count
        self.addr = addr
        self.use_recv_stamp = (clock_ns is time.monotonic_ns) if use_recv_stamp is None else use_recv_stamp
        self.max_outstanding = max_outstanding
        # Random start: several clients on one LCM channel must not answer each other's replies.
        self._next_id = int.from_bytes(os.urandom(4), "little")
        self._outstanding: dict[int, int] = {}  # id -> t1
        self._next_send = 0
        self._fast_left = fast_count
        self._steps_seen = 0
        self.sent = 0
        self.replies = 0
        self.unmatched = 0

    @property
    def interval_s(self) -> float:
        return 1.0 / (self.fast_hz if self._fast_left > 0 else self.slow_hz)

    def poll(self, now: int | None = None) -> bool:
        """Send a request if one is due; True if sent."""
        now = self.clock_ns() if now is None else now
        if now < self._next_send:
            return False
        self._next_send = now + int(self.interval_s * 1e9)
        rid = self._next_id
        self._next_id = (self._next_id + 1) & 0xFFFFFFFF
        if len(self._outstanding) >= self.max_outstanding:
            self._outstanding.pop(next(iter(self._outstanding)))  # lost reply: forget the oldest
        t1 = self.clock_ns()
        self._outstanding[rid] = t1
        self.transport.send(TimeSyncRequest(id=rid, t1_ns=t1), addr=self.addr)
        self.sent += 1
        return True

    def on_message(self, r: Any) -> bool:
        """Handle one Received; True if it was a TimeSyncReply to one of our requests."""
        msg = r.msg
        if not isinstance(msg, TimeSyncReply):
            return False
        t4 = r.recv_t_ns if self.use_recv_stamp else self.clock_ns()
        t1 = self._outstanding.get(msg.id)
        if t1 is None or t1 != msg.t1_ns:
            self.unmatched += 1  # another client's, a duplicate, or a forgery: t1 must be ours
            return True
        del self._outstanding[msg.id]
        self.replies += 1
        if self.est.add(t1, msg.t2_ns, msg.t3_ns, t4) is not None and self._fast_left > 0:
            self._fast_left -= 1
        if self.est.steps != self._steps_seen:
            self._steps_seen = self.est.steps
            self._fast_left = self.fast_count
            self._next_send = 0
        return True

    def run_once(self, timeout: float = 0.05) -> Any:
        """poll(), then receive one message; returns it if it was not a time-sync message."""
        self.poll()
        r = self.transport.recv(timeout=timeout)
        if r is None or self.on_message(r):
            return None
        return r
