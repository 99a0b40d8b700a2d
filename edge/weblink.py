"""The WebSocket side of the headset link, as a ``Transport``, and the mux that puts it next to UDP.

A browser cannot send UDP, so the headset page sends the same envelopes over a WebSocket (binary
frames). ``WebSocketTransport`` turns those frames into ``Received`` exactly as ``UdpTransport`` turns
datagrams into them: the same ``decode_envelope`` with the same ``Limits``, an HMAC key (the paired
session's), a ``ReplayWindow`` when keyed, the same ``record_error`` counters. ``HeadsetMux`` then
shows the headset link (hw/headset/link.py) one transport that is both, so a WebSocket sample takes
the very path a UDP HeadsetPacket takes: the same receive thread, ring buffers, clock-sync client,
jump detection and statistics. Replies find their way back by address: a page's address is
``("ws:<session id>", port)``, which the mux routes to its WebSocket and anything else to UDP.

Threads: the asyncio server thread (webserver.py) calls ``feed``/``feed_error`` and runs the writers;
the link's receive thread calls ``recv`` (which decodes and counts, so every counter has one writer);
any thread may ``send`` (it only encodes and hands the bytes to the event loop).
"""

from __future__ import annotations

import asyncio
import logging
import os
import select
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from egoguide.edge.pairing import Session
from egoguide.protocol import (
    DEFAULT_LIMITS,
    AuthError,
    Encoder,
    Limits,
    ProtocolError,
    TaskList,
    decode_envelope,
)
from egoguide.protocol.auth import ReplayWindow
from egoguide.protocol.transport import Received, Transport, TransportStats
from egoguide.protocol.transport.common import RateLimitedLog, TransportError, record_error

log = logging.getLogger(__name__)

Addr = tuple[str, int]
WS_HOST_PREFIX = "ws:"
POLICY_VIOLATION = 1008


def is_ws_addr(addr: Any) -> bool:
    return isinstance(addr, tuple) and len(addr) == 2 and isinstance(addr[0], str) \
        and addr[0].startswith(WS_HOST_PREFIX)


@dataclass
class WsPeer:
    """A paired page: its session, the encoder for what we send it, and its live connection."""

    session: Session
    encoder: Encoder
    conn: Any = None  # websockets ServerConnection while connected
    out: asyncio.Queue[bytes] | None = None  # frames waiting for the writer task (event loop side)
    remote: str = ""  # ip:port of the connection
    connected_at: float = 0.0
    frames: int = 0
    bad_streak: int = 0  # bad frames since the last good one
    dropped_out: int = 0  # outgoing frames dropped (writer backed up)
    generation: int = 0  # bumps per connection, so a stale close cannot detach a newer connection

    @property
    def sid(self) -> str:
        return self.session.sid

    @property
    def addr(self) -> Addr:
        return (WS_HOST_PREFIX + self.session.sid, 0)


@dataclass
class _Item:
    peer: WsPeer
    data: bytes | None
    recv_t: int
    error: ProtocolError | None = None


@dataclass
class WsStats:
    connections: int = 0
    replaced: int = 0
    closed_bad: int = 0  # connections closed for a run of bad frames
    backpressure_waits: int = 0
    extra: dict[str, int] = field(default_factory=dict)


class WebSocketTransport(Transport):
    """Paired pages' WebSocket frames as a Transport (see the module docstring)."""

    def __init__(self, *, sender: str = "edge", clock: str = "edge", limits: Limits = DEFAULT_LIMITS,
                 max_queue: int = 512, max_queue_bytes: int = 32 * 1024 * 1024, max_bad_streak: int = 64,
                 out_queue: int = 256, log_interval_s: float = 5.0) -> None:
        self.sender = sender
        self.clock = clock
        self.limits = limits
        self.stats = TransportStats()
        self.ws_stats = WsStats()
        self.replay = ReplayWindow()
        self.max_queue = max_queue
        self.max_queue_bytes = max_queue_bytes
        self.max_bad_streak = max_bad_streak
        self.out_queue = out_queue
        self.peers: dict[str, WsPeer] = {}
        self.loop: asyncio.AbstractEventLoop | None = None
        self.last_task_list: TaskList | None = None  # handed to a page as soon as it connects
        # (arrival, edge clock; sample / capture time, headset clock): for latency figures
        self.pose_times: deque[tuple[int, int]] = deque(maxlen=4096)
        self.image_times: deque[tuple[int, int]] = deque(maxlen=1024)
        self._in: deque[_Item] = deque()
        self._in_bytes = 0
        self._lock = threading.Lock()
        self._stats_lock = threading.Lock()
        self._badlog = RateLimitedLog(log, log_interval_s)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._closed = False

    # -- the event-loop side (webserver.py) ------------------------------------------------------
    def attach(self, session: Session, conn: Any, out: asyncio.Queue[bytes], remote: str) -> tuple[WsPeer, Any]:
        """Make ``conn`` the live connection of ``session``; returns (peer, the connection it replaced)."""
        with self._lock:
            peer = self.peers.get(session.sid)
            if peer is None or peer.session is not session:
                peer = WsPeer(session, Encoder(self.sender, self.clock, session.key))
                self.peers[session.sid] = peer
            old = peer.conn
            peer.conn, peer.out, peer.remote = conn, out, remote
            peer.connected_at = time.monotonic()
            peer.generation += 1
            peer.bad_streak = 0
        with self._stats_lock:
            self.ws_stats.connections += 1
            if old is not None:
                self.ws_stats.replaced += 1
        return peer, old

    def detach(self, peer: WsPeer, conn: Any) -> None:
        with self._lock:
            if peer.conn is conn:
                peer.conn, peer.out = None, None

    def forget(self, sid: str) -> None:
        with self._lock:
            self.peers.pop(sid, None)

    def room(self) -> bool:
        """False while the link thread is behind: the server stops reading (TCP pushes back)."""
        return len(self._in) < self.max_queue and self._in_bytes < self.max_queue_bytes

    def feed(self, peer: WsPeer, data: bytes, recv_t: int) -> None:
        self._push(_Item(peer, data, recv_t))

    def feed_error(self, peer: WsPeer, err: ProtocolError, recv_t: int | None = None) -> None:
        """Something bad arrived that never became a frame (a text frame, an oversized one)."""
        self._push(_Item(peer, None, recv_t or time.monotonic_ns(), err))

    def _push(self, item: _Item) -> None:
        with self._lock:
            self._in.append(item)
            self._in_bytes += len(item.data) if item.data is not None else 0
        try:
            os.write(self._wake_w, b"x")
        except (BlockingIOError, OSError):
            pass  # the pipe is full of wake-ups already, or closed

    # -- the receiving side (the headset link's thread) --------------------------------------------
    def fileno(self) -> int:
        return self._wake_r

    def _pop(self) -> _Item | None:
        # Drain the wake pipe first, then look: an item pushed after this read re-arms the pipe.
        try:
            while os.read(self._wake_r, 4096):
                pass
        except (BlockingIOError, OSError):
            pass
        with self._lock:
            if not self._in:
                return None
            item = self._in.popleft()
            self._in_bytes -= len(item.data) if item.data is not None else 0
            return item

    def _refuse(self, item: _Item, e: ProtocolError) -> None:
        with self._stats_lock:
            record_error(self.stats, e)
        peer = item.peer
        peer.bad_streak += 1
        self._badlog.warning("refused WebSocket message from %s (%s): %s", peer.sid, peer.remote, e)
        if peer.bad_streak == self.max_bad_streak:
            with self._stats_lock:
                self.ws_stats.closed_bad += 1
            self.close_peer(peer, POLICY_VIOLATION,
                            f"{peer.bad_streak} invalid messages in a row; last: {e.code}: {e}"[:120])

    def _accept(self, item: _Item) -> Received | None:
        peer = item.peer
        if item.error is not None:
            self._refuse(item, item.error)
            return None
        assert item.data is not None
        try:
            env = decode_envelope(item.data, peer.session.key, self.limits)
            if env.sender != peer.session.sender:
                raise AuthError(f"sender id {env.sender[:64]!r} is not this paired page's ({peer.session.sender!r})")
            if peer.session.key is not None:
                self.replay.check(env.sender, env.epoch, env.seq)
        except ProtocolError as e:
            self._refuse(item, e)
            return None
        peer.bad_streak = 0
        peer.frames += 1
        with self._stats_lock:
            self.stats.received += 1
            self.stats.received_bytes += len(item.data)
        if env.type == "HeadsetPacket":
            m = env.msg
            self.pose_times.append((item.recv_t, m.t_ns))
            if m.head_image_t_ns is not None:
                self.image_times.append((item.recv_t, m.head_image_t_ns))
        return Received(env, item.recv_t, "", peer.addr, None)

    def recv(self, timeout: float | None = None) -> Received | None:
        if self._closed:
            raise TransportError("transport is closed")
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        while True:
            item = self._pop()
            if item is not None:
                r = self._accept(item)
                if r is not None:
                    return r
                continue
            wait = None if deadline is None else deadline - time.monotonic()
            if wait is not None and wait <= 0:
                return None
            try:
                select.select([self._wake_r], [], [], wait)
            except (OSError, ValueError):
                if self._closed:
                    return None
                raise

    # -- sending (any thread) ----------------------------------------------------------------------
    def send(self, msg: Any, *, channel: str | None = None, addr: Addr | None = None) -> int:
        """Encode ``msg`` for the page at ``addr`` (or every connected page when None) and queue it."""
        if self._closed:
            raise TransportError("transport is closed")
        if isinstance(msg, TaskList):
            self.last_task_list = msg
        if addr is None:
            with self._lock:
                peers = [p for p in self.peers.values() if p.conn is not None]
        else:
            if not is_ws_addr(addr):
                raise TransportError(f"not a WebSocket peer address: {addr!r}")
            with self._lock:
                p = self.peers.get(addr[0][len(WS_HOST_PREFIX):])
            peers = [p] if p is not None else []
        sent = 0
        for p in peers:
            sent += self.send_to(p, msg)
        if not peers:
            with self._stats_lock:
                self.stats.dropped += 1
                self.stats.errors_by_code["no_peer"] = self.stats.errors_by_code.get("no_peer", 0) + 1
        return sent

    def send_to(self, peer: WsPeer, msg: Any) -> int:
        data = peer.encoder.encode(msg)
        loop, out = self.loop, peer.out
        if loop is None or out is None or peer.conn is None:
            with self._stats_lock:
                self.stats.dropped += 1
                self.stats.errors_by_code["no_peer"] = self.stats.errors_by_code.get("no_peer", 0) + 1
            return 0
        try:
            loop.call_soon_threadsafe(self._enqueue_out, peer, out, data)
        except RuntimeError:  # the loop has stopped
            return 0
        with self._stats_lock:
            self.stats.sent += 1
            self.stats.sent_bytes += len(data)
        return len(data)

    def _enqueue_out(self, peer: WsPeer, out: asyncio.Queue[bytes], data: bytes) -> None:
        if out.qsize() >= self.out_queue:  # a page that stopped reading: drop, never grow
            peer.dropped_out += 1
            with self._stats_lock:
                self.stats.dropped += 1
            return
        out.put_nowait(data)

    def close_peer(self, peer: WsPeer, code: int, reason: str) -> None:
        loop, conn = self.loop, peer.conn
        if loop is None or conn is None:
            return
        try:
            asyncio.run_coroutine_threadsafe(conn.close(code, reason), loop)
        except RuntimeError:
            pass

    def connected(self) -> list[WsPeer]:
        with self._lock:
            return [p for p in self.peers.values() if p.conn is not None]

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass


def _merged(a: TransportStats, b: TransportStats) -> TransportStats:
    codes = dict(a.errors_by_code)
    for k, v in b.errors_by_code.items():
        codes[k] = codes.get(k, 0) + v
    return TransportStats(
        sent=a.sent + b.sent, sent_bytes=a.sent_bytes + b.sent_bytes, received=a.received + b.received,
        received_bytes=a.received_bytes + b.received_bytes, dropped=a.dropped + b.dropped,
        malformed=a.malformed + b.malformed, unauthenticated=a.unauthenticated + b.unauthenticated,
        replayed=a.replayed + b.replayed, errors_by_code=codes, last_error=b.last_error or a.last_error)


class HeadsetMux(Transport):
    """UDP and the WebSocket endpoint as the headset link's one transport.

    ``fileno()`` is an epoll descriptor watching both (readable when either has something), so the
    link's ``select`` wakes for a WebSocket frame as promptly as for a datagram. ``stats`` adds the two
    up: the link's counters and health report cover both paths.
    """

    def __init__(self, udp: Any, ws: WebSocketTransport) -> None:
        self.udp = udp
        self.ws = ws
        self._ep = select.epoll()
        self._ep.register(udp.fileno(), select.EPOLLIN)
        self._ep.register(ws.fileno(), select.EPOLLIN)
        self._turn = False

    @property
    def stats(self) -> TransportStats:  # type: ignore[override]  # read-only merge of the two; Transport's is a plain attribute
        return _merged(self.udp.stats, self.ws.stats)

    @property
    def local_addr(self) -> Addr:
        return self.udp.local_addr

    @property
    def key(self) -> Any:
        return self.udp.key

    def fileno(self) -> int:
        return self._ep.fileno()

    def send(self, msg: Any, *, channel: str | None = None, addr: Addr | None = None) -> int:
        if is_ws_addr(addr):
            return self.ws.send(msg, addr=addr)
        if isinstance(msg, TaskList):
            self.ws.last_task_list = msg
        return int(self.udp.send(msg, channel=channel, addr=addr))

    def recv(self, timeout: float | None = None) -> Received | None:
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        while True:
            # alternate which side goes first, so a flood on one cannot starve the other
            self._turn = not self._turn
            first, second = (self.ws, self.udp) if self._turn else (self.udp, self.ws)
            r = first.recv(timeout=0) or second.recv(timeout=0)
            if r is not None:
                return r
            wait = -1.0 if deadline is None else deadline - time.monotonic()
            if deadline is not None and wait <= 0:
                return None
            try:
                self._ep.poll(wait)
            except InterruptedError:
                continue

    def close(self) -> None:
        self.ws.close()
        self.udp.close()
        try:
            self._ep.close()
        except OSError:
            pass
