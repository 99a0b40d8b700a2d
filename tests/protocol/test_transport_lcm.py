"""LCM specifics: channels per type, the bounded queue, own messages, threads, the session log, and the
errors a user sees when lcm is missing or multicast routing is broken. memq:// runs anywhere; udpm://
only inside the private namespace (``lcm`` marker)."""

from __future__ import annotations

import itertools
import shutil
import subprocess
import sys
import threading

import lcm
import pytest

from egoguide.protocol import Guidance, Heartbeat, TaskList, decode_envelope
from egoguide.protocol.channels import GUIDANCE, HEARTBEAT
from egoguide.protocol.transport import TransportError, open_transport
from egoguide.protocol.transport.lcm import LcmTransport

_n = itertools.count()


def memq_pair(**rx_opts):
    prefix = f"L{next(_n)}_"
    tx = open_transport("memq://", sender="tx", channel_prefix=prefix)
    rx = LcmTransport("memq://", sender="rx", channel_prefix=prefix, lc=tx.lcm, **rx_opts)
    return tx, rx, prefix


def test_each_message_type_has_its_channel_and_subscriptions_filter():
    tx, rx, prefix = memq_pair(subscribe=None)
    only_guidance = LcmTransport("memq://", lc=tx.lcm, subscribe=f"{prefix}{GUIDANCE}")
    tx.send(Heartbeat(role="x"))
    tx.send(Guidance(frame_index=1, frame_t_ns=2))
    tx.send(TaskList(tasks=["a"]), channel=f"{prefix}{GUIDANCE}")  # explicit channel wins
    got = only_guidance.drain(timeout=0.05)
    assert [type(r.msg).__name__ for r in got] == ["Guidance", "TaskList"]
    assert {r.channel for r in got} == {prefix + GUIDANCE}
    with pytest.raises(TransportError, match="publish-only"):
        rx.recv(timeout=0)


def test_channel_overrides_per_type():
    tx = open_transport("memq://", channels={"Heartbeat": "RIG2_HB"})
    rx = LcmTransport("memq://", lc=tx.lcm, subscribe="RIG2_.*")
    tx.send(Heartbeat(role="x"))
    r = rx.recv(timeout=0.1)
    assert r.channel == "RIG2_HB" and r.msg.role == "x"


def test_full_queue_drops_the_oldest_and_counts():
    tx, rx, _ = memq_pair(queue_size=4)
    for i in range(8):  # the receiver fell behind by twice its queue
        tx.send(Heartbeat(role="r", status=str(i)))
    got = rx.drain(timeout=0.05)
    assert [r.msg.status for r in got] == ["4", "5", "6", "7"]  # the newest survive
    assert rx.stats.dropped == 4 and rx.stats.received == 4


def test_own_messages_are_skipped_unless_asked_for():
    t = open_transport("memq://", sender="ws")
    t.send(Heartbeat(role="ws"))
    assert t.recv(timeout=0.02) is None and t.own_skipped == 1 and t.stats.received == 0
    echo = LcmTransport("memq://", sender="ws", receive_own=True)
    echo.send(Heartbeat(role="ws"))
    assert echo.recv(timeout=0.1).msg.role == "ws"


def test_two_threads_receiving_never_collide_in_lcm_handle():
    tx, rx, _ = memq_pair(queue_size=1000)
    n = 400
    got: list[int] = []
    errors: list[BaseException] = []
    lock = threading.Lock()

    def worker():
        try:
            while True:
                r = rx.recv(timeout=0.2)
                if r is None:
                    return
                with lock:
                    got.append(int(r.msg.status))
        except BaseException as e:  # a RuntimeError from lcm.handle would land here
            errors.append(e)

    for i in range(n):
        tx.send(Heartbeat(role="r", status=str(i)))
    threads = [threading.Thread(target=worker) for _ in range(2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(10)
    assert not errors
    assert sorted(got) == list(range(n))


def test_the_underlying_lcm_feeds_a_session_log(tmp_path):
    """The workstation records what it ingests with lcm.EventLog; lcm-logplayer/spy read the file."""
    tx, rx, prefix = memq_pair()
    path = tmp_path / "session.lcmlog"
    log = lcm.EventLog(str(path), "w", overwrite=True)
    rx.lcm.subscribe(prefix + ".*", lambda ch, data: log.write_event(0, ch, data))
    tx.send(Heartbeat(role="edge"))
    tx.send(Guidance(frame_index=3, frame_t_ns=4, wrist_novelty=50.0))
    assert len(rx.drain(timeout=0.05)) == 2
    log.close()
    events = list(lcm.EventLog(str(path), "r"))
    assert [e.channel for e in events] == [prefix + HEARTBEAT, prefix + GUIDANCE]
    assert decode_envelope(events[1].data).msg.wrist_novelty == 50.0


def test_bad_channel_names_and_regexes_are_clear_errors():
    with pytest.raises(TransportError, match="1..63"):
        open_transport("memq://", channels={"Heartbeat": "X" * 64})
    with pytest.raises(TransportError, match="bad channel regex"):
        open_transport("memq://", subscribe="(")
    t = open_transport("memq://")
    with pytest.raises(TransportError, match="1..63"):
        t.send(Heartbeat(role="x"), channel="")


def test_a_pi_without_lcm_still_opens_udp():
    code = (
        "import sys; sys.modules['lcm'] = None\n"  # as if the package were not installed
        "from egoguide.protocol.transport import open_transport, TransportError\n"
        "t = open_transport('udp://?bind=127.0.0.1:0'); t.close()\n"
        "try:\n"
        "    open_transport('memq://')\n"
        "except TransportError as e:\n"
        "    print('ERR', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "ERR memq:// needs the 'lcm' Python package" in out.stdout


def _can_unshare() -> bool:
    if not shutil.which("unshare") or not shutil.which("ip"):
        return False
    return subprocess.run(["unshare", "-rn", "true"], capture_output=True).returncode == 0


@pytest.mark.skipif(not _can_unshare(), reason="needs `unshare -rn` to make a namespace with no multicast route")
def test_broken_multicast_routing_is_a_clear_error():
    # A private namespace of its own with loopback up but no multicast route: what a user gets on
    # a machine whose routing table has no route for 239.0.0.0/8. No traffic leaves the namespace.
    code = (
        "from egoguide.protocol.transport import open_transport, TransportError\n"
        "try:\n"
        "    open_transport('udpm://239.255.76.67:7667?ttl=0')\n"
        "except TransportError as e:\n"
        "    print('ERR', e)\n"
    )
    out = subprocess.run(["unshare", "-rn", "sh", "-c", 'ip link set lo up && exec "$0" -c "$1"',
                          sys.executable, code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "ERR cannot open LCM" in out.stdout and "multicast route" in out.stdout


UDPM = "udpm://239.255.76.67:7667?ttl=0"


@pytest.mark.lcm
def test_udpm_reaches_every_subscriber_across_processes(jpeg):
    prefix = f"P{next(_n)}_"
    a = open_transport(UDPM, sender="a", channel_prefix=prefix)
    b = open_transport(UDPM, sender="b", channel_prefix=prefix)
    code = (
        "import sys, time\n"
        "from egoguide.protocol import Heartbeat\n"
        "from egoguide.protocol.transport import open_transport\n"
        f"t = open_transport({UDPM!r}, sender='child', channel_prefix={prefix!r})\n"
        "time.sleep(0.2)\n"
        "for i in range(5):\n"
        "    t.send(Heartbeat(role='child', status=str(i)))\n"
    )
    try:
        child = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
        assert child.returncode == 0, child.stderr
        for t in (a, b):
            got = t.drain(timeout=0.3)
            assert [(r.env.sender, r.msg.status) for r in got] == [("child", str(i)) for i in range(5)]
            assert all(r.channel == prefix + HEARTBEAT for r in got)
    finally:
        a.close()
        b.close()
