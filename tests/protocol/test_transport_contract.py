"""One contract, every transport backend (python-can back2back style): UDP on 127.0.0.1, LCM memq://,
and LCM udpm:// inside the private network namespace (marked ``lcm``)."""

from __future__ import annotations

import itertools
import socket
import time

import cv2
import numpy as np
import pytest

from egoguide.protocol import (
    MESSAGE_TYPES,
    DeviceInfo,
    DeviceStatus,
    EdgeFrame,
    Guidance,
    HeadsetPacket,
    Heartbeat,
    Image,
    Pose,
    RecorderEvent,
    RobotCommand,
    RobotState,
    RobotTarget,
    TaskList,
    TimeSyncReply,
    TimeSyncRequest,
    encode,
)
from egoguide.protocol.transport import TransportError, open_transport
from egoguide.protocol.transport.lcm import LcmTransport

KEY = bytes(range(32))
UDPM_URL = "udpm://239.255.76.67:7667?ttl=0"
_unique = itertools.count()


def noise_jpeg(w: int, h: int, seed: int) -> bytes:
    """Incompressible JPEG: random pixels at high quality, so a 1024x768 one is ~700 KB."""
    img = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


def sample_messages(jpeg) -> list:
    """One realistic instance of every message type."""
    head = Pose((0.1, 1.6, -0.2), (0.0, 0.7071067811865476, 0.0, 0.7071067811865476))
    wrist = Pose((0.3, 1.1, 0.25), (0.0, 0.0, 0.0, 1.0))
    wimg = Image(jpeg(320, 240, seed=1), 320, 240)
    himg = Image(jpeg(160, 120, seed=2), 160, 120)
    msgs = [
        HeadsetPacket(t_ns=123_456_789, head=head, wrist=wrist, buttons=5, trigger=0.5, recording=True,
                      task="pour", head_image=himg, head_image_t_ns=123_000_000),
        EdgeFrame(index=7, t_ns=10**18, wrist_image=wimg, head_image=himg, head_image_t_ns=10**18 - 5,
                  wrist_pose=wrist, head_pose=head, pose_t_ns=10**18 + 3, pairing_error_ns=3,
                  gripper_width_m=0.042, encoder_raw=2048, clock_offset_ns=-250_000_000,
                  clock_uncertainty_ns=400_000, recording=True, task="pour", missing=0),
        Guidance(frame_index=7, frame_t_ns=10**18, wrist_novelty=12.5, head_novelty=80.0, pose_novelty=None,
                 memory_sizes={"wrist": 100, "head": 90}, latency_ms=31.5, status="ok"),
        DeviceStatus(devices=[DeviceInfo("camera", rate_hz=20.0), DeviceInfo("encoder", state="degraded",
                                                                              drops=3, last_error="crc")],
                     uptime_s=12.5, frames_sent=250),
        RecorderEvent(event="rejected", episode_id="ep-0001", reasons=["too short", "tracking lost"]),
        TimeSyncRequest(id=1, t1_ns=1000),
        TimeSyncReply(id=1, t1_ns=1000, t2_ns=2000, t3_ns=2100),
        RobotState(t_ns=5, tcp_pose=wrist, gripper_width_m=0.05, joints=[0.0, -1.2, 1.5, 0.1, 0.2, 0.3]),
        RobotCommand(seq=3, targets=[RobotTarget(t_ns=10, pose=wrist, gripper_width_m=0.02)], deadline_ns=99),
        Heartbeat(role="edge", uptime_s=1.5, status="ok"),
        TaskList(tasks=["pour", "wipe"], current="pour"),
    ]
    assert {type(m).TYPE for m in msgs} == set(MESSAGE_TYPES), "a message type has no sample here"
    return msgs


class Pair:
    """A sender and a receiver on one backend, plus a way to inject raw bytes at the receiver."""

    def __init__(self, kind: str, key: bytes | None = None) -> None:
        self.kind = kind
        if kind == "udp":
            self.rx = open_transport("udp://?bind=127.0.0.1:0", key=key, sender="rx", clock="rx")
            port = self.rx.local_addr[1]
            self.tx = open_transport(f"udp://127.0.0.1:{port}?bind=127.0.0.1:0", key=key, sender="tx",
                                     clock="tx")
            self._raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        else:
            # A fresh channel prefix per pair keeps stray traffic of another test off this one.
            prefix = f"T{next(_unique)}_"
            url = "memq://" if kind == "lcm-memq" else UDPM_URL
            self.tx = open_transport(url, key=key, sender="tx", clock="tx", channel_prefix=prefix)
            # memq:// is one queue per lcm.LCM, so both ends must share it.
            lc = self.tx.lcm if kind == "lcm-memq" else None
            self.rx = LcmTransport(url, key=key, sender="rx", clock="rx", channel_prefix=prefix, lc=lc)
            self._chan = prefix + "EGOGUIDE_HEARTBEAT"

    def inject(self, data: bytes) -> None:
        if self.kind == "udp":
            self._raw.sendto(data, self.rx.local_addr)
        else:
            self.tx.lcm.publish(self._chan, data)

    def close(self) -> None:
        self.tx.close()
        self.rx.close()
        if self.kind == "udp":
            self._raw.close()


BACKENDS = ["udp", "lcm-memq", pytest.param("lcm-udpm", marks=pytest.mark.lcm)]


@pytest.fixture(params=BACKENDS)
def kind(request) -> str:
    return request.param


@pytest.fixture
def pair(kind):
    p = Pair(kind)
    yield p
    p.close()


@pytest.fixture
def keyed(kind):
    p = Pair(kind, key=KEY)
    yield p
    p.close()


def recv_n(t, n: int, timeout: float = 2.0) -> list:
    out = []
    end = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        r = t.recv(timeout=max(0.0, end - time.monotonic()))
        if r is not None:
            out.append(r)
    return out


class TestTransportContract:
    def test_every_message_type_round_trips(self, pair, jpeg):
        msgs = sample_messages(jpeg)
        t0 = time.monotonic_ns()
        for m in msgs:
            assert pair.tx.send(m) > 0
        got = recv_n(pair.rx, len(msgs))
        t1 = time.monotonic_ns()
        assert [r.msg for r in got] == msgs
        assert [r.env.sender for r in got] == ["tx"] * len(msgs)
        assert [r.env.clock for r in got] == ["tx"] * len(msgs)
        seqs = [r.env.seq for r in got]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        assert all(t0 <= r.recv_t_ns <= t1 for r in got), "receive stamps must be the receiver's monotonic clock"
        if pair.kind != "udp":
            assert got[0].channel.endswith("EGOGUIDE_HEADSET") and got[1].channel.endswith("EGOGUIDE_EDGE_FRAME")

    def test_megabyte_message_arrives_whole(self, pair):
        wrist = Image(noise_jpeg(1024, 768, 1), 1024, 768)
        head = Image(noise_jpeg(800, 600, 2), 800, 600)
        frame = EdgeFrame(index=1, t_ns=1, wrist_image=wrist, head_image=head)
        n = pair.tx.send(frame)
        assert n > 1_000_000
        if pair.kind == "udp":
            assert len(pair.tx.fragmenter.split(b"\x80" * n)) >= 16  # really went as fragments
        (r,) = recv_n(pair.rx, 1)
        assert r.msg == frame
        assert pair.rx.stats.received_bytes == n

    def test_bad_input_is_counted_and_the_stream_goes_on(self, pair):
        good = encode(Heartbeat(role="x"), sender="other", seq=1, t_ns=0)
        wrong_major = good.replace(b"\xa1v\x92\x01", b"\xa1v\x92\x07")
        assert wrong_major != good
        bad = [b"", b"\x00garbage", good[:-3], good + b"x", wrong_major, b"\xc1" * 50, b"\x81\xa1v\x92\x01\x00"]
        pair.tx.send(Heartbeat(role="first"))
        for b in bad:
            pair.inject(b)
        pair.tx.send(Heartbeat(role="last"))
        got = recv_n(pair.rx, 2)
        assert [r.msg.role for r in got] == ["first", "last"]
        assert pair.rx.recv(timeout=0.05) is None
        st = pair.rx.stats
        # UDP delivers an empty datagram, LCM does too; every bad one is counted as malformed.
        assert st.malformed == len(bad)
        assert st.received == 2 and st.unauthenticated == 0 and st.replayed == 0
        assert sum(st.errors_by_code.values()) == len(bad)
        assert st.errors_by_code.get("version") == 1
        assert st.last_error

    def test_with_a_key_unauthenticated_and_replayed_are_dropped(self, keyed):
        hb = Heartbeat(role="real")
        real = keyed.tx.encoder.encode(hb)
        no_tag = encode(Heartbeat(role="forged"), sender="tx", seq=99, t_ns=0)
        wrong_key = encode(Heartbeat(role="forged"), b"\x01" * 32, sender="tx", seq=100, t_ns=0)
        tampered = bytearray(real)
        i = bytes(tampered).index(b"real")
        tampered[i] = ord("R")
        keyed.inject(real)
        for b in (no_tag, wrong_key, bytes(tampered), real, real):
            keyed.inject(b)
        keyed.tx.send(Heartbeat(role="after"))
        got = recv_n(keyed.rx, 2)
        assert [r.msg.role for r in got] == ["real", "after"]
        assert all(r.env.authenticated for r in got)
        assert keyed.rx.recv(timeout=0.05) is None
        st = keyed.rx.stats
        assert st.unauthenticated == 3
        assert st.replayed == 2
        assert st.malformed == 0 and st.received == 2

    def test_stats_and_timeouts(self, pair):
        assert pair.rx.recv(timeout=0.02) is None
        sizes = [pair.tx.send(Heartbeat(role="r", status="s" * i)) for i in range(5)]
        got = pair.rx.drain(timeout=0.3)
        assert len(got) == 5
        assert pair.tx.stats.sent == 5 and pair.tx.stats.sent_bytes == sum(sizes)
        assert pair.rx.stats.received == 5 and pair.rx.stats.received_bytes == sum(sizes)
        assert [r.env.size for r in got] == sizes
        d = pair.rx.stats.as_dict()
        assert d["received"] == 5 and d["dropped"] == 0 and isinstance(d["errors_by_code"], dict)

    def test_iteration_yields_messages(self, pair):
        pair.tx.send(Heartbeat(role="a"))
        pair.tx.send(Heartbeat(role="b"))
        it = iter(pair.rx)
        assert [next(it).msg.role, next(it).msg.role] == ["a", "b"]

    def test_closed_transport_says_so(self, kind):
        p = Pair(kind)
        p.close()
        with pytest.raises(TransportError, match="closed"):
            p.tx.send(Heartbeat(role="x"))
        with pytest.raises(TransportError, match="closed"):
            p.rx.recv(timeout=0)
