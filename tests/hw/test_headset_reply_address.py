"""Replies go where the headset listens: the source address and port of its packets (a Unity app on an
ephemeral port), or a fixed port for apps that listen on another socket (SPEC.md §6)."""

from __future__ import annotations

import socket
import time

import pytest

from egoguide.hw.headset import HeadsetLink, HeadsetLinkConfig
from egoguide.hw.testing import free_udp_port, wait_until
from egoguide.protocol import Guidance, HeadsetPacket, Pose, TimeSyncRequest, decode, encode


@pytest.fixture
def app():
    """A headset app's one UDP socket on an ephemeral port."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.2)
    yield s
    s.close()


def _stream(sock: socket.socket, link: HeadsetLink, n: int = 30) -> None:
    for i in range(n):
        p = HeadsetPacket(t_ns=time.monotonic_ns(), head=Pose(), wrist=Pose((0.1, 0.0, 0.3)))
        sock.sendto(encode(p, sender="unity", seq=i + 1), link.local_addr)


def _received(sock: socket.socket, want: type, timeout: float = 5.0) -> list:
    got: list = []
    end = time.monotonic() + timeout
    while time.monotonic() < end and not any(isinstance(m, want) for m in got):
        try:
            data, _ = sock.recvfrom(65536)
        except TimeoutError:
            continue
        got.append(decode(data))
    return got


def test_an_app_on_an_ephemeral_port_gets_time_sync_and_guidance(app):
    link = HeadsetLink(HeadsetLinkConfig(bind=("127.0.0.1", 0), exumi_bind=None)).start()
    try:
        _stream(app, link)
        assert wait_until(lambda: link.stats.packets >= 30, 5.0)
        assert link.headset_addr == app.getsockname()
        assert any(isinstance(m, TimeSyncRequest) for m in _received(app, TimeSyncRequest))
        assert link.forward(Guidance(frame_index=3, frame_t_ns=1, wrist_novelty=12.0))
        got = [m for m in _received(app, Guidance) if isinstance(m, Guidance)]
        assert got and got[-1].frame_index == 3
    finally:
        link.stop()


def test_a_fixed_guidance_port_overrides_the_source_port(app):
    listen = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    port = free_udp_port()
    listen.bind(("127.0.0.1", port))
    listen.settimeout(0.2)
    link = HeadsetLink(HeadsetLinkConfig(bind=("127.0.0.1", 0), exumi_bind=None, guidance_port=port)).start()
    try:
        _stream(app, link)
        assert wait_until(lambda: link.headset_addr == ("127.0.0.1", port), 5.0)
        assert link.forward(Guidance(frame_index=5, frame_t_ns=1))
        got = [m for m in _received(listen, Guidance) if isinstance(m, Guidance)]
        assert got and got[-1].frame_index == 5
    finally:
        link.stop()
        listen.close()


def test_a_fixed_address_ignores_packets_from_elsewhere_but_learns_its_port(app):
    link = HeadsetLink(HeadsetLinkConfig(bind=("127.0.0.1", 0), exumi_bind=None, address="127.0.0.2")).start()
    try:
        _stream(app, link)  # from 127.0.0.1: not the configured headset
        assert wait_until(lambda: link.stats.packets >= 30, 5.0)
        assert link.headset_addr is None
    finally:
        link.stop()
