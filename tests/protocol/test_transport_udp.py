"""UDP specifics: fragmentation and bounded reassembly (pure, then over real sockets), reply-to-sender,
URLs, and failures a real rig meets (port in use, unreachable peer, oversized datagrams)."""

from __future__ import annotations

import os
import random
import socket
import struct
import time

import pytest

from egoguide.hw.testing import free_udp_port
from egoguide.protocol import FragmentError, Heartbeat, Limits, OversizeError, ProtocolError, encode
from egoguide.protocol.transport import TransportError, open_transport
from egoguide.protocol.transport.fragment import HEADER, HEADER_LEN, MAGIC, Fragmenter, Reassembler
from egoguide.protocol.transport.udp import UdpTransport

SMALL = Limits(max_datagram=1000, max_fragments=64, max_partial_messages=4, max_reassembly_bytes=20_000,
               reassembly_timeout_s=0.5, max_message_bytes=60_000)


def frag(msg_id: int, total: int, index: int, count: int, offset: int, payload: bytes) -> bytes:
    return HEADER.pack(MAGIC, msg_id, total, index, count, offset) + payload


def feed_all(r: Reassembler, datagrams, src="a", now=0.0) -> list[bytes]:
    out = []
    for d in datagrams:
        m = r.feed(d, src, now)
        if m is not None:
            out.append(m)
    return out


# -- Fragmenter ----------------------------------------------------------------------------------------
def test_small_messages_go_as_one_datagram_without_header():
    f = Fragmenter(SMALL)
    m = encode(Heartbeat(role="edge"))
    assert f.split(m) == [m]
    assert m[0] & 0xF0 == 0x80  # a msgpack map: the headset can parse it as is


def test_large_messages_are_cut_to_the_datagram_limit():
    f = Fragmenter(SMALL)
    m = os.urandom(5000)
    ds = f.split(m)
    assert len(ds) == -(-5000 // (1000 - HEADER_LEN))
    assert all(len(d) <= 1000 for d in ds)
    ids = {struct.unpack_from(">I", d, 4)[0] for d in ds}
    assert len(ids) == 1
    assert f.split(m)[0][4:8] != ds[0][4:8]  # the next message gets a new id
    assert feed_all(Reassembler(SMALL), ds) == [m]


def test_a_small_message_that_starts_like_a_header_is_still_unambiguous():
    f = Fragmenter(SMALL)
    m = MAGIC + b"not a fragment"
    ds = f.split(m)
    assert len(ds) == 2
    assert feed_all(Reassembler(SMALL), ds) == [m]


def test_unsendable_size_is_refused_at_the_sender():
    f = Fragmenter(SMALL)
    with pytest.raises(OversizeError):
        f.split(b"\x80" * 60_001)


# -- Reassembler -----------------------------------------------------------------------------------------
def test_reordered_and_interleaved_fragments_from_two_senders():
    f1, f2 = Fragmenter(SMALL, first_id=5), Fragmenter(SMALL, first_id=5)  # same ids, different sources
    rng = random.Random(7)
    msgs = [os.urandom(rng.randrange(1500, 4000)) for _ in range(3)]
    stream = [(d, "A") for m in msgs for d in f1.split(m)] + [(d, "B") for m in msgs for d in f2.split(m)]
    rng.shuffle(stream)
    r = Reassembler(Limits(max_datagram=1000, max_partial_messages=8))  # all six are in flight at once
    out = [(src, m) for d, src in stream if (m := r.feed(d, src, 0.0)) is not None]
    assert sorted(m for s, m in out if s == "A") == sorted(msgs)
    assert sorted(m for s, m in out if s == "B") == sorted(msgs)
    assert r.partial_count == 0 and r.held_bytes == 0 and r.stats.completed == 6


def test_a_lost_fragment_loses_only_its_message():
    f = Fragmenter(SMALL)
    msgs = [os.urandom(3000) for _ in range(3)]
    parts = [f.split(m) for m in msgs]
    del parts[1][2]  # drop one fragment of the middle message
    r = Reassembler(SMALL)
    got = feed_all(r, [d for p in parts for d in p], now=1.0)
    assert got == [msgs[0], msgs[2]]
    assert r.partial_count == 1
    r.expire(1.0 + SMALL.reassembly_timeout_s + 0.01)
    assert r.partial_count == 0 and r.held_bytes == 0
    assert r.stats.expired == 1 and r.stats.dropped == 1


def test_stale_partials_expire_while_fresh_ones_stay():
    f = Fragmenter(SMALL)
    r = Reassembler(SMALL)
    old, new = f.split(os.urandom(3000)), f.split(os.urandom(3000))
    r.feed(old[0], "a", 10.0)
    r.feed(new[0], "a", 10.4)
    assert r.feed(new[1], "a", 10.6) is None  # feeding expires the 0.6 s old partial
    assert r.partial_count == 1 and r.stats.expired == 1
    assert feed_all(r, new[2:], now=10.7)  # the fresh one still completes
    # The rest of the expired message can no longer complete it (it starts a new, partial one).
    assert feed_all(r, old[1:], now=10.8) == []


def test_memory_is_capped_and_the_oldest_partials_go_first():
    f = Fragmenter(SMALL)
    r = Reassembler(SMALL)
    messages = [f.split(os.urandom(9000)) for _ in range(5)]  # 10 fragments of ~980 B each
    for p in messages:
        for d in p[:-1]:  # never complete
            r.feed(d, "a", 0.0)
            assert r.held_bytes <= SMALL.max_reassembly_bytes
            assert r.partial_count <= SMALL.max_partial_messages
    assert r.stats.evicted >= 2
    # The newest message is still there and completes with its last fragment.
    assert r.feed(messages[-1][-1], "a", 0.0) is not None
    # The oldest was evicted: its last fragment alone starts a new partial instead of completing it.
    assert r.feed(messages[0][-1], "a", 0.0) is None


def test_partial_message_count_is_capped():
    r = Reassembler(SMALL)
    for i in range(10):
        r.feed(frag(i, 2000, 0, 2, 0, b"x" * 900), "a", 0.0)
    assert r.partial_count == SMALL.max_partial_messages
    assert r.stats.evicted == 10 - SMALL.max_partial_messages


def test_a_forged_total_length_does_not_reserve_memory():
    r = Reassembler(SMALL)
    r.feed(frag(1, 20_000, 0, 64, 0, b"x" * 10), "a", 0.0)
    assert r.held_bytes == 10


@pytest.mark.parametrize("bad, reason", [
    (frag(1, 2000, 2, 2, 0, b"x" * 10), "index"),  # index >= count
    (frag(1, 2000, 0, 1, 0, b"x" * 10), "count"),  # a fragmented message of one fragment
    (frag(1, 2000, 0, 65, 0, b"x" * 10), "count"),  # more than max_fragments
    (frag(1, 60_001, 0, 2, 0, b"x" * 10), "total"),  # bigger than max_message_bytes
    (frag(1, 2000, 1, 2, 1995, b"x" * 10), "range"),  # runs past the end
    (frag(1, 2000, 1, 2, 10, b""), "range"),  # empty payload
    (MAGIC + b"\x00\x00", "short"),  # header cut off
    (frag(1, 3000, 1, 2, 1000, b"x" * 10), "mismatch"),  # count/total disagree with fragment 0
    (frag(1, 2000, 0, 2, 0, b"x" * 11), "duplicate"),  # index 0 again with another size
])
def test_inconsistent_fragments_raise_are_counted_and_spare_the_others(bad, reason):
    r = Reassembler(SMALL)
    other = Fragmenter(SMALL).split(os.urandom(2500))
    r.feed(other[0], "b", 0.0)  # another message under reassembly
    r.feed(frag(1, 2000, 0, 2, 0, b"x" * 10), "a", 0.0)
    with pytest.raises(FragmentError) as ei:
        r.feed(bad, "a", 0.0)
    assert isinstance(ei.value, ProtocolError) and ei.value.code == "fragment"
    assert r.stats.errors == 1 and r.stats.errors_by_reason == {reason: 1}
    assert feed_all(r, other[1:], src="b") != []  # the other sender's message is untouched


def test_fragments_that_leave_a_gap_are_refused_on_completion():
    r = Reassembler(SMALL)
    r.feed(frag(9, 30, 0, 2, 0, b"a" * 10), "a", 0.0)
    with pytest.raises(FragmentError):
        r.feed(frag(9, 30, 1, 2, 20, b"b" * 10), "a", 0.0)  # bytes 10..20 never sent
    assert r.partial_count == 0 and r.held_bytes == 0 and r.stats.spoiled == 1


def test_oversized_datagram_is_refused():
    r = Reassembler(SMALL)
    with pytest.raises(OversizeError):
        r.feed(b"\x80" * 1001, "a", 0.0)


def test_random_garbage_never_escapes_as_anything_but_protocol_error():
    rng = random.Random(3)
    r = Reassembler(SMALL)
    for _ in range(3000):
        if rng.random() < 0.5:
            d = frag(rng.randrange(4), rng.randrange(0, 70_000), rng.randrange(70), rng.randrange(70),
                     rng.randrange(0, 70_000), os.urandom(rng.randrange(0, 1000)))
        else:
            d = os.urandom(rng.randrange(0, 1100))
        try:
            r.feed(d, rng.randrange(3), rng.random() * 10)
        except ProtocolError:
            pass
        assert r.held_bytes <= SMALL.max_reassembly_bytes
        assert r.partial_count <= SMALL.max_partial_messages


# -- over real sockets ------------------------------------------------------------------------------------
@pytest.fixture
def link():
    lim = Limits(reassembly_timeout_s=0.1)
    rx = UdpTransport(bind=("127.0.0.1", 0), sender="rx", clock="rx", limits=lim)
    tx = UdpTransport(peer=rx.local_addr, bind=("127.0.0.1", 0), sender="tx", clock="tx", limits=lim)
    yield tx, rx
    tx.close()
    rx.close()


def test_lost_fragment_on_the_wire_loses_one_message(link):
    tx, rx = link
    big = [Heartbeat(role="r", status="x" * 200) for _ in range(3)]
    # Send each message's datagrams by hand, dropping one fragment of the second.
    from egoguide.protocol.transport.fragment import Fragmenter as F

    f = F(Limits(max_datagram=120))
    for i, m in enumerate(big):
        ds = f.split(tx.encoder.encode(m))
        assert len(ds) >= 3
        for j, d in enumerate(ds):
            if i == 1 and j == 1:
                continue
            tx.sock.sendto(d, rx.local_addr)
    got = [rx.recv(timeout=1.0) for _ in range(2)]
    assert [r.env.seq for r in got] == [1, 3]
    assert rx.recv(timeout=0.3) is None  # an idle receive lets the stale partial expire
    assert rx.stats.dropped == 1 and rx.stats.malformed == 0
    assert rx.reassembler.partial_count == 0


def test_receive_stamps(link):
    tx, rx = link
    before_rt, before = time.time_ns(), time.monotonic_ns()
    tx.send(Heartbeat(role="x"))
    r = rx.recv(timeout=1.0)
    assert before <= r.recv_t_ns <= time.monotonic_ns()
    assert r.addr == tx.local_addr
    if rx.timestamps:  # kernel stamp, CLOCK_REALTIME
        assert before_rt - 1_000_000 <= r.kernel_t_ns <= time.time_ns()


def test_oversized_datagram_on_the_wire_is_counted():
    lim = Limits(max_datagram=500)
    rx = UdpTransport(bind=("127.0.0.1", 0), limits=lim)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.sendto(b"\x80" * 2000, rx.local_addr)
        s.sendto(encode(Heartbeat(role="ok")), rx.local_addr)
        assert rx.recv(timeout=1.0).msg.role == "ok"
        assert rx.stats.malformed == 1 and rx.stats.errors_by_code == {"oversize": 1}
    finally:
        s.close()
        rx.close()


def test_edge_replies_to_whichever_headset_spoke_last():
    key = b"k" * 32
    edge = UdpTransport(bind=("127.0.0.1", 0), sender="edge", key=key, reply_to_sender=True)
    q1 = UdpTransport(peer=edge.local_addr, bind=("127.0.0.1", 0), sender="q1", key=key)
    q2 = UdpTransport(peer=edge.local_addr, bind=("127.0.0.1", 0), sender="q2", key=key)
    spoof = UdpTransport(peer=edge.local_addr, bind=("127.0.0.1", 0), sender="q1")  # no key
    try:
        assert edge.send(Heartbeat(role="edge")) == 0  # nobody has spoken yet: dropped, counted
        assert edge.stats.dropped == 1 and edge.stats.errors_by_code["no_peer"] == 1
        q1.send(Heartbeat(role="headset"))
        edge.recv(timeout=1.0)
        edge.send(Heartbeat(role="edge", status="to q1"))
        assert q1.recv(timeout=1.0).msg.status == "to q1"
        q2.send(Heartbeat(role="headset"))
        edge.recv(timeout=1.0)
        spoof.send(Heartbeat(role="headset"))  # unauthenticated: must not redirect replies
        assert edge.recv(timeout=0.2) is None and edge.stats.unauthenticated == 1
        edge.send(Heartbeat(role="edge", status="to q2"))
        assert q2.recv(timeout=1.0).msg.status == "to q2"
        assert q1.recv(timeout=0.05) is None and spoof.recv(timeout=0.05) is None
    finally:
        for t in (edge, q1, q2, spoof):
            t.close()


def test_send_without_any_peer_is_a_clear_error():
    t = UdpTransport(bind=("127.0.0.1", 0))
    try:
        with pytest.raises(TransportError, match="no peer"):
            t.send(Heartbeat(role="x"))
    finally:
        t.close()


def test_unreachable_peer_does_not_break_the_loop():
    dead = ("127.0.0.1", free_udp_port())  # nothing listens there: the kernel answers with ICMP port unreachable
    t = UdpTransport(peer=dead, bind=("127.0.0.1", 0))
    try:
        for _ in range(3):
            t.send(Heartbeat(role="x"))
            assert t.recv(timeout=0.02) is None
        assert t.stats.sent >= 1
    finally:
        t.close()


def test_port_in_use_is_a_clear_error():
    a = UdpTransport(bind=("127.0.0.1", 0))
    try:
        with pytest.raises(TransportError, match="cannot bind"):
            UdpTransport(bind=a.local_addr)
    finally:
        a.close()


# -- URLs -------------------------------------------------------------------------------------------------
def test_open_transport_urls():
    rx = open_transport("udp://?bind=127.0.0.1:0&reply=1&rcvbuf=1048576&timestamps=0")
    try:
        assert isinstance(rx, UdpTransport) and rx.reply_to_sender and rx.peer is None
        assert not rx.timestamps
        port = rx.local_addr[1]
        tx = open_transport(f"udp://localhost:{port}", sender="s", clock="c")
        try:
            assert tx.peer == ("127.0.0.1", port)
            tx.send(Heartbeat(role="x"))
            r = rx.recv(timeout=1.0)
            assert (r.env.sender, r.env.clock) == ("s", "c")
        finally:
            tx.close()
    finally:
        rx.close()


@pytest.mark.parametrize("url, match", [
    ("tcp://127.0.0.1:1", "unknown transport scheme 'tcp'"),
    ("127.0.0.1:7720", "needs a scheme"),
    ("udp://127.0.0.1", "HOST:PORT"),
    ("udp://127.0.0.1:99999", "HOST:PORT"),
    ("udp://?bind=nowhere", "bind must be HOST:PORT"),
    ("udp://?bind=127.0.0.1:0&colour=red", "unknown udp:// option 'colour'"),
    ("udp://?bind=127.0.0.1:0&reply=maybe", "reply must be"),
    ("udp://no-such-host.invalid:7720", "cannot resolve"),
])
def test_bad_urls_are_clear_errors(url, match):
    with pytest.raises(TransportError, match=match):
        open_transport(url)


def test_threads_sending_at_once_never_reuse_a_sequence_number():
    import threading

    key = b"k" * 32
    rx = UdpTransport(bind=("127.0.0.1", 0), key=key)
    tx = UdpTransport(peer=rx.local_addr, bind=("127.0.0.1", 0), sender="edge", key=key)
    try:
        def burst(k):
            for i in range(50):
                tx.send(Heartbeat(role="edge", status=f"{k}-{i}"))

        threads = [threading.Thread(target=burst, args=(k,)) for k in range(4)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(10)
        got = rx.drain(timeout=0.3)
        assert len(got) == 200 and len({r.env.seq for r in got}) == 200
        assert rx.stats.replayed == 0
    finally:
        tx.close()
        rx.close()
