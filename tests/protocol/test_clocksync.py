"""Clock sync: a simulated peer (250 ms offset, 50 ppm skew, asymmetric jitter) and a real UDP exchange."""

from __future__ import annotations

import time

import numpy as np
import pytest

from egoguide.protocol import Heartbeat, TimeSyncReply, TimeSyncRequest
from egoguide.protocol.clocksync import (
    ClockSyncConfig,
    ClockSyncEstimator,
    SyncSample,
    TimeSyncClient,
    TimeSyncServer,
)
from egoguide.protocol.transport.udp import UdpTransport


class SimPeer:
    """A remote clock ``remote = local·(1 + skew) + offset`` behind a link with asymmetric jitter:
    the forward leg is 2 ms + U(0, 8) ms, the return leg 2 ms + Exp(2 ms) capped at 8 ms."""

    def __init__(self, seed: int, offset_ns: float = 250e6, skew_ppm: float = 50.0) -> None:
        self.g = np.random.default_rng(seed)
        self.offset = offset_ns
        self.skew = skew_ppm * 1e-6

    def remote(self, local: float) -> float:
        return local * (1 + self.skew) + self.offset

    def true_offset(self, local: float) -> float:
        return self.remote(local) - local

    def exchange(self, t1: float) -> tuple[int, int, int, int]:
        fwd = 2e6 + self.g.uniform(0, 8e6)
        back = 2e6 + min(self.g.exponential(2e6), 8e6)
        t2 = self.remote(t1 + fwd)
        t3 = t2 + self.g.uniform(50e3, 300e3)  # server turnaround
        t4 = t1 + fwd + (t3 - t2) / (1 + self.skew) + back
        return int(t1), int(t2), int(t3), int(t4)


def drive(est: ClockSyncEstimator, peer: SimPeer, t0: float, seconds: float, rate_hz: float,
          step_at_s: float | None = None, step_ns: float = 0.0):
    """Run exchanges at ``rate_hz``; yield (elapsed_s, estimate error, uncertainty) before each."""
    t = t0
    stepped = False
    while t - t0 < seconds * 1e9:
        if step_at_s is not None and not stepped and t - t0 >= step_at_s * 1e9:
            peer.offset += step_ns
            stepped = True
        if est.synced:
            yield (t - t0) / 1e9, est.offset_at(int(t)) - peer.true_offset(t), est.uncertainty_at(int(t))
        est.add(*peer.exchange(t))
        t += 1e9 / rate_hz


def test_sample_math_matches_ntp():
    s = SyncSample.from_stamps(t1=1000, t2=5000, t3=5100, t4=1300)
    assert s.offset_ns == ((5000 - 1000) + (5100 - 1300)) / 2
    assert s.rtt_ns == 300 - 100
    assert s.t_ns == 1150


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_converges_to_offset_and_skew(seed):
    peer = SimPeer(seed)
    est = ClockSyncEstimator()
    errs = []
    for elapsed, err, _ in drive(est, peer, 1e12, 40, 10):
        if elapsed >= 5:
            errs.append(abs(err))
    assert est.synced
    assert np.percentile(errs, 99) < 1.5e6  # within 1.5 ms although each sample's error is up to 4 ms
    assert abs(est.skew_ppm - 50) < 15  # the drift is seen once the window spans it
    # A constant-offset guess would be 1.5 ms wrong after 30 s at 50 ppm; the fit tracks it.
    assert abs(est.offset_at(int(1e12 + 40e9)) - peer.true_offset(1e12 + 40e9)) < 1e6


def test_uncertainty_bounds_the_error():
    peer = SimPeer(3)
    est = ClockSyncEstimator()
    inside = [abs(e) <= u for _, e, u in drive(est, peer, 5e11, 30, 10)]
    assert len(inside) > 250
    assert np.mean(inside) > 0.98
    assert 1e6 < est.uncertainty_at(int(5e11 + 30e9)) < 10e6  # ~ half the minimum RTT (4 ms) plus the fit residual


def test_mapping_both_ways_is_consistent():
    peer = SimPeer(4)
    est = ClockSyncEstimator()
    for _ in drive(est, peer, 1e12, 20, 10):
        pass
    local = int(1e12 + 20e9)
    remote = est.to_remote(local)
    assert abs(remote - peer.remote(local)) < 2e6
    assert abs(est.to_local(remote) - local) <= 1  # exact inverse, skew included


def test_recovers_after_a_one_second_clock_step():
    peer = SimPeer(5)
    est = ClockSyncEstimator()
    after = []
    for elapsed, err, _ in drive(est, peer, 1e12, 30, 10, step_at_s=15, step_ns=1e9):
        if elapsed > 15:
            after.append((elapsed, abs(err)))
    assert est.steps == 1
    # Within a second of the step the estimate follows the new offset again, and stays with it.
    settled = [e for t, e in after if t > 16]
    assert max(settled) < 5e6
    assert np.percentile(settled, 90) < 1.5e6
    # The three samples that revealed the step are not averaged with the old offset.
    assert abs(est.offset_at(int(1e12 + 30e9)) - peer.true_offset(1e12 + 30e9)) < 2e6


def test_single_outlier_is_not_a_step():
    peer = SimPeer(6)
    est = ClockSyncEstimator()
    for _ in drive(est, peer, 1e12, 10, 10):
        pass
    t = 1e12 + 10.05e9
    t1, t2, t3, t4 = peer.exchange(t)
    est.add(t1, t2 + 500_000_000, t3 + 500_000_000, t4)  # one corrupted reply
    for _ in drive(est, peer, 1e12 + 10.1e9, 2, 10):
        pass
    assert est.steps == 0
    assert abs(est.offset_at(int(1e12 + 12e9)) - peer.true_offset(1e12 + 12e9)) < 2e6


def test_impossible_exchanges_are_refused():
    est = ClockSyncEstimator(ClockSyncConfig(max_rtt_ns=100_000_000))
    assert est.add(1000, 10, 20, 900) is None  # t4 before t1
    assert est.add(1000, 20, 10, 2000) is None  # t3 before t2
    assert est.add(0, 10, 20, 500_000_000) is None  # half a second on the wire
    assert est.rejected == 3 and not est.synced


def test_client_and_server_over_udp_loopback():
    """The edge (client) syncs to a headset-like server whose clock runs 250 ms ahead and 50 ppm fast."""
    base = time.monotonic_ns()

    def headset_clock() -> int:
        now = time.monotonic_ns()
        return int(now + 250_000_000 + (now - base) * 50e-6)

    headset = UdpTransport(bind=("127.0.0.1", 0), sender="quest", clock="headset", reply_to_sender=True)
    edge = UdpTransport(peer=headset.local_addr, bind=("127.0.0.1", 0), sender="edge", clock="edge")
    try:
        server = TimeSyncServer(headset, clock_ns=headset_clock)
        client = TimeSyncClient(edge, fast_hz=200, slow_hz=50, fast_count=20)
        other = []
        sent_hb = False
        end = time.monotonic() + 3.0
        while time.monotonic() < end and client.replies < 40:
            client.poll()
            r = headset.recv(timeout=0.002)
            if r is not None and not server.on_message(r):
                other.append(r.msg)
            r = edge.recv(timeout=0.002)
            if r is not None:
                client.on_message(r)
            if client.replies >= 10 and not sent_hb:
                edge.send(Heartbeat(role="edge"))  # ordinary traffic shares the link
                sent_hb = True
        est = client.est
        assert est.synced and client.replies >= 10
        truth = headset_clock() - time.monotonic_ns()
        err = abs(est.offset_ns - truth)
        assert err < 5_000_000  # loopback: a few hundred µs of RTT at most
        assert err <= est.uncertainty_ns + 200_000
        assert server.answered >= client.replies
        assert other == [Heartbeat(role="edge")]
    finally:
        headset.close()
        edge.close()


def test_client_ignores_replies_it_did_not_ask_for():
    headset = UdpTransport(bind=("127.0.0.1", 0), sender="quest", clock="headset", reply_to_sender=True)
    edge = UdpTransport(peer=headset.local_addr, bind=("127.0.0.1", 0), sender="edge", clock="edge")
    try:
        client = TimeSyncClient(edge, fast_hz=10)
        assert client.poll()
        assert not client.poll()  # the next one is not due for 100 ms
        req = headset.recv(timeout=1.0).msg
        assert isinstance(req, TimeSyncRequest)
        # Someone else's t1 under our id, an id we never sent, then the genuine reply.
        headset.send(TimeSyncReply(id=req.id, t1_ns=req.t1_ns + 1, t2_ns=5, t3_ns=6))
        headset.send(TimeSyncReply(id=req.id + 7, t1_ns=req.t1_ns, t2_ns=5, t3_ns=6))
        t = time.monotonic_ns()
        headset.send(TimeSyncReply(id=req.id, t1_ns=req.t1_ns, t2_ns=t, t3_ns=t))
        headset.send(Heartbeat(role="headset"))
        got = [edge.recv(timeout=1.0) for _ in range(4)]
        assert [client.on_message(r) for r in got] == [True, True, True, False]
        assert client.unmatched == 2 and client.replies == 1 and client.est.accepted == 1
        # A second copy of the genuine reply (e.g. a duplicate datagram) is not counted twice.
        headset.send(TimeSyncReply(id=req.id, t1_ns=req.t1_ns, t2_ns=t, t3_ns=t))
        assert client.on_message(edge.recv(timeout=1.0)) and client.replies == 1
    finally:
        headset.close()
        edge.close()
