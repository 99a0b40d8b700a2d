"""NTP-style clock synchronisation over any transport (TRANSPORTS.md §5).

The client stamps t1 (its clock) into a ``TimeSyncRequest``; the server stamps t2 when the request
arrived and t3 when it sends the ``TimeSyncReply`` (its clock); the client stamps t4 on arrival::

    offset = ((t2 - t1) + (t3 - t4)) / 2          # remote clock - local clock
    rtt    = (t4 - t1) - (t3 - t2)                # time on the wire, both ways

Whatever the path delays, the true offset at the exchange lies between ``t3 − t4`` (as if the reply
took no time) and ``t2 − t1`` (as if the request took none), i.e. within ``offset ± rtt/2``; one
sample's error is half the *difference* of its two one-way delays.

Minimum-delay filtering, per leg: over a sliding window, the fit uses the *upper envelope* (the
least-delayed requests) and the *lower envelope* (the least-delayed replies). This refines NTP's
minimum-RTT filter (RFC 5905 §10): the two legs need not reach their minimum in the same exchange,
so asymmetric queueing (Wi-Fi uplink vs downlink) averages out. The model is a line,
``offset(t) = a + skew·(t − t_ref)``: for each skew the envelopes give a band, and the skew that makes
the band widest is the one the data support (convex-hull clock fitting, as in Zhang, Liu & Xia 2002);
of the skews within ``skew_tolerance_ns`` of that best band, the one closest to zero is taken, so a
short or sparse window does not invent drift. The estimate is the middle of the band, and its half-width
(plus that tolerance and the extrapolation since the last sample) is the reported uncertainty. Until
the window spans ``min_skew_span_s`` the skew is held at 0. A constant asymmetry of the two legs'
*base* delays cannot be observed by any such exchange; it lies inside the uncertainty but is not removed.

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

import numpy as np

from egoguide.protocol.messages import TimeSyncReply, TimeSyncRequest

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
    min_samples: int = 5  # samples before ``synced``
    min_skew_span_s: float = 3.0  # fit a slope only once the window spans this long
    max_skew_ppm: float = 200.0  # search range; crystals drift tens of ppm
    skew_tolerance_ns: int = 100_000  # prefer the least skew whose band is within this of the best
    unmodelled_skew_ppm: float = 100.0  # drift allowed for in the uncertainty while skew is held at 0
    residual_skew_ppm: float = 10.0  # ... and once it is fitted, per second since the last sample
    max_rtt_ns: int = 1_000_000_000  # an exchange slower than this is discarded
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
        self._a = 0.0  # offset at t_ref, ns
        self._b = 0.0  # skew, ns per second
        self._half_width = 0.0
        self._min_rtt = 0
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
        cfg = self.cfg
        t_ref = q[-1].t_ns
        x = np.fromiter((s.t_ns - t_ref for s in q), dtype=np.float64, count=len(q))  # ns, <= 0
        o = np.fromiter((s.offset_ns for s in q), dtype=np.float64, count=len(q))
        r = np.fromiter((s.rtt_ns for s in q), dtype=np.float64, count=len(q))
        hi_pts, lo_pts = o + r / 2, o - r / 2  # per sample: t2 - t1 and t3 - t4

        def band(b: float) -> tuple[float, float]:
            return float(np.min(hi_pts - b * x)), float(np.max(lo_pts - b * x))

        def width(b: float) -> float:
            up, lo = band(b)
            return up - lo

        b = 0.0
        if len(q) >= 3 and -float(x[0]) >= cfg.min_skew_span_s * 1e9:
            # width(b) is concave (a min of lines minus a max of lines): ternary search for the top.
            lo_b, hi_b = -cfg.max_skew_ppm * 1e-6, cfg.max_skew_ppm * 1e-6
            for _ in range(30):  # 400 ppm * (2/3)^30: far below a ppm
                m1, m2 = lo_b + (hi_b - lo_b) / 3, hi_b - (hi_b - lo_b) / 3
                if width(m1) < width(m2):
                    lo_b = m1
                else:
                    hi_b = m2
            best_b = (lo_b + hi_b) / 2
            floor = width(best_b) - cfg.skew_tolerance_ns
            if width(0.0) < floor:
                # Walk from the best skew towards zero while the band stays within tolerance.
                inner, outer = best_b, 0.0
                for _ in range(30):
                    mid = (inner + outer) / 2
                    if width(mid) >= floor:
                        inner = mid
                    else:
                        outer = mid
                b = inner
        up, lo = band(b)
        self._t_ref, self._a, self._b = t_ref, (up + lo) / 2, b * 1e9  # b kept in ns per second
        self._half_width = (up - lo) / 2
        self._min_rtt = int(r.min())
        self._fitted = True

    # -- output -------------------------------------------------------------------------------------
    def _predict(self, t_ns: int) -> float:
        return self._a + self._b * ((t_ns - self._t_ref) / 1e9)

    def _uncertainty_at(self, t_ns: int) -> float:
        cfg = self.cfg
        dt = abs(t_ns - self._t_ref) / 1e9  # s since (or before) the newest sample
        rate = (cfg.residual_skew_ppm if self._b else cfg.unmodelled_skew_ppm) * 1e3  # ns/s
        # A negative half-width means samples disagree (jitter below the model); count it as spread.
        return abs(self._half_width) + (cfg.skew_tolerance_ns if self._b else 0) + dt * rate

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
        """A bound on |estimate − truth| at ``local_t_ns``: the half-width of the band between the
        envelopes (at most half the minimum RTT), the skew tolerance, and drift since the newest sample."""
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
                "half_width_ns": int(self._half_width),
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
        slow_hz: float = 2.0,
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
