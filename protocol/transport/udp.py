"""Unicast UDP transport with fragmentation and bounded reassembly (TRANSPORTS.md §1-2).

Used on every Wi-Fi hop (headset <-> edge, edge -> workstation). One socket both sends and receives:

    t = UdpTransport(peer=("192.168.1.20", 7720), bind=("0.0.0.0", 7721), sender="edge-01", clock="edge")
    t.send(frame)                       # to the default peer
    r = t.recv(timeout=0.05)            # Received(env, recv_t_ns, addr=...) or None

With ``reply_to_sender=True`` the default destination is whoever last sent us an *accepted* message
(the edge answers whichever headset spoke last). Only accepted messages move it, so with a key set a
forged datagram cannot redirect our traffic.

``recv`` never raises for bad input: oversized datagrams, inconsistent fragments, undecodable,
unauthenticated or replayed messages are counted in ``stats`` and logged at a bounded rate.
"""

from __future__ import annotations

import logging
import select
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from egoguide.protocol.auth import ReplayWindow
from egoguide.protocol.codec import Encoder, decode_envelope
from egoguide.protocol.errors import ProtocolError
from egoguide.protocol.limits import DEFAULT_LIMITS, Limits
from egoguide.protocol.transport.base import Received, Transport, TransportStats
from egoguide.protocol.transport.common import RateLimitedLog, TransportError, record_error
from egoguide.protocol.transport.fragment import Fragmenter, Reassembler

log = logging.getLogger(__name__)

Addr = tuple[str, int]
# SO_TIMESTAMPNS is 35 on Linux; Python's socket module does not export it.
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35) if sys.platform.startswith("linux") else None
_TIMESPEC = struct.Struct("@qq")
DEFAULT_RCVBUF = 4 * 1024 * 1024


def resolve(host: str, port: int) -> Addr:
    """Resolve an IPv4 host name once, at open time, with a clear error."""
    try:
        infos = socket.getaddrinfo(host or "0.0.0.0", port, socket.AF_INET, socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as e:
        raise TransportError(f"cannot resolve UDP address {host!r}:{port}: {e}") from None
    a = infos[0][4]
    return (str(a[0]), int(a[1]))


class UdpTransport(Transport):
    def __init__(
        self,
        peer: Addr | None = None,
        bind: Addr = ("0.0.0.0", 0),
        *,
        key: bytes | str | None = None,
        sender: str = "",
        clock: str = "",
        limits: Limits = DEFAULT_LIMITS,
        reply_to_sender: bool = False,
        rcvbuf: int = DEFAULT_RCVBUF,
        timestamps: bool = True,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        encoder: Encoder | None = None,
        replay_window: ReplayWindow | None = None,
        log_interval_s: float = 5.0,
    ) -> None:
        self.limits = limits
        self.key = key or None
        self.encoder = encoder or Encoder(sender, clock, key, clock_ns=clock_ns)
        # A replay window needs authenticated sequence numbers to mean anything.
        self.replay = replay_window if replay_window is not None else (ReplayWindow() if self.key else None)
        self.reply_to_sender = reply_to_sender
        self.stats = TransportStats()
        self.fragmenter = Fragmenter(limits)
        self.reassembler = Reassembler(limits)
        self._reasm_dropped = 0
        self._now = clock_ns
        self._badlog = RateLimitedLog(log, log_interval_s)
        self.peer: Addr | None = resolve(*peer) if peer is not None else None
        self.last_sender: Addr | None = None
        self._closed = False
        # Several threads may send (frames, relayed guidance): sequence numbers and fragment ids must
        # stay unique, or the receiver's replay window would drop the duplicates.
        self._send_lock = threading.RLock()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._setup_socket(resolve(*bind), rcvbuf, timestamps)
        except BaseException:
            self.sock.close()
            raise

    def _setup_socket(self, bind: Addr, rcvbuf: int, timestamps: bool) -> None:
        s = self.sock
        if rcvbuf:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            got = s.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
            # Linux reports twice what it grants; less than asked means net.core.rmem_max clamped it.
            if got < rcvbuf:
                log.warning("UDP receive buffer is %d B, asked for %d B: large messages may be lost in "
                            "bursts. Raise it with: sysctl -w net.core.rmem_max=%d", got, rcvbuf, rcvbuf)
            self.rcvbuf = got
        self.timestamps = False
        if timestamps and _SO_TIMESTAMPNS is not None:
            try:
                s.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self.timestamps = True
            except OSError:
                pass
        try:
            s.bind(bind)
        except OSError as e:
            raise TransportError(f"cannot bind UDP {bind[0]}:{bind[1]}: {e.strerror or e}") from None
        self._ancbuf = socket.CMSG_SPACE(_TIMESPEC.size) if self.timestamps else 0

    # -- info ---------------------------------------------------------------------------------------
    @property
    def local_addr(self) -> Addr:
        a = self.sock.getsockname()
        return (str(a[0]), int(a[1]))

    def fileno(self) -> int:
        return self.sock.fileno()

    def destination(self, addr: Addr | None = None) -> Addr | None:
        if addr is not None:
            return addr
        if self.reply_to_sender and self.last_sender is not None:
            return self.last_sender
        return self.peer

    # -- send ---------------------------------------------------------------------------------------
    def send(self, msg: Any, *, channel: str | None = None, addr: Addr | None = None) -> int:
        """Encode and send ``msg`` (fragmented if needed). Returns bytes sent; 0 if it could not go.

        A network error (cable pulled, no route) is counted and logged, not raised: the caller's loop
        keeps running and the next message tries again. Sending with no destination at all is a
        configuration error and raises ``TransportError``, except in reply-to-sender mode before any
        peer has spoken, where the message is dropped and counted.
        """
        dest = self.destination(addr)
        if dest is None:
            if self.reply_to_sender:
                self.stats.dropped += 1
                self.stats.errors_by_code["no_peer"] = self.stats.errors_by_code.get("no_peer", 0) + 1
                return 0
            raise TransportError("UdpTransport has no peer: give one at open time or pass addr=")
        with self._send_lock:
            return self.send_encoded(self.encoder.encode(msg), dest)

    def send_encoded(self, data: bytes, addr: Addr | None = None) -> int:
        """Send an already encoded message (e.g. one being forwarded unchanged)."""
        if self._closed:
            raise TransportError("transport is closed")
        dest = self.destination(addr)
        if dest is None:
            raise TransportError("UdpTransport has no peer: give one at open time or pass addr=")
        with self._send_lock:
            datagrams = self.fragmenter.split(data)
        try:
            for d in datagrams:
                self.sock.sendto(d, dest)
        except OSError as e:
            self.stats.errors_by_code["send"] = self.stats.errors_by_code.get("send", 0) + 1
            self.stats.last_error = f"send to {dest[0]}:{dest[1]}: {e.strerror or e}"
            self._badlog.warning("UDP send to %s:%d failed: %s", dest[0], dest[1], e.strerror or e)
            return 0
        self.stats.sent += 1
        self.stats.sent_bytes += len(data)
        return len(data)

    # -- receive ------------------------------------------------------------------------------------
    def _read_datagram(self) -> tuple[bytes, Addr, int | None] | None:
        """One datagram without blocking, or None when none is queued."""
        try:
            data, anc, flags, addr = self.sock.recvmsg(self.limits.max_datagram + 1, self._ancbuf,
                                                       socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as e:  # e.g. ECONNREFUSED reported by ICMP: not fatal for a datagram socket
            self.stats.errors_by_code["socket"] = self.stats.errors_by_code.get("socket", 0) + 1
            self.stats.last_error = f"socket: {e.strerror or e}"
            return None
        kt = None
        for level, typ, cdata in anc:
            if level == socket.SOL_SOCKET and typ == _SO_TIMESTAMPNS and len(cdata) >= _TIMESPEC.size:
                sec, nsec = _TIMESPEC.unpack_from(cdata)
                kt = sec * 1_000_000_000 + nsec
        if flags & socket.MSG_TRUNC:
            data = data + b"\0"  # make the oversize visible to the reassembler's size check
        return data, (str(addr[0]), int(addr[1])), kt

    def _accept(self, data: bytes, addr: Addr, recv_t: int, kt: int | None) -> Received | None:
        st = self.stats
        try:
            whole = self.reassembler.feed(data, addr, recv_t / 1e9)
        except ProtocolError as e:
            record_error(st, e)
            self._badlog.warning("bad UDP datagram from %s:%d: %s", addr[0], addr[1], e)
            return None
        finally:
            d = self.reassembler.stats.dropped
            if d != self._reasm_dropped:
                st.dropped += d - self._reasm_dropped
                self._reasm_dropped = d
        if whole is None:
            return None
        try:
            env = decode_envelope(whole, self.key, self.limits)
            if self.replay is not None:
                self.replay.check(env.sender, env.epoch, env.seq)
        except ProtocolError as e:
            record_error(st, e)
            self._badlog.warning("refused UDP message from %s:%d: %s", addr[0], addr[1], e)
            return None
        st.received += 1
        st.received_bytes += len(whole)
        self.last_sender = addr
        return Received(env, recv_t, "", addr, kt)

    def recv(self, timeout: float | None = None) -> Received | None:
        if self._closed:
            raise TransportError("transport is closed")
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        while True:
            got = self._read_datagram()
            if got is not None:
                r = self._accept(got[0], got[1], self._now(), got[2])
                if r is not None:
                    return r
                continue
            if deadline is None:
                wait: float | None = None
            else:
                wait = deadline - time.monotonic()
                if wait <= 0:
                    # Nothing queued: a good moment to let stale partial messages go.
                    self._expire()
                    return None
            try:
                ready, _, _ = select.select([self.sock], [], [], wait)
            except InterruptedError:
                continue
            except (OSError, ValueError):  # closed under us from another thread
                if self._closed:
                    return None
                raise
            if not ready and deadline is None:
                continue

    def _expire(self) -> None:
        self.reassembler.expire(self._now() / 1e9)
        d = self.reassembler.stats.dropped
        if d != self._reasm_dropped:
            self.stats.dropped += d - self._reasm_dropped
            self._reasm_dropped = d

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.sock.close()

    def __repr__(self) -> str:
        try:
            local = "{}:{}".format(*self.local_addr)
        except OSError:
            local = "closed"
        peer = "{}:{}".format(*self.peer) if self.peer else "-"
        return f"UdpTransport(bind={local}, peer={peer}, reply_to_sender={self.reply_to_sender})"


def _parse_hostport(text: str, what: str) -> Addr:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise TransportError(f"{what} must be HOST:PORT, got {text!r}")
    return (host or "0.0.0.0", int(port))


def _flag(text: str, what: str) -> bool:
    t = text.strip().lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off", ""):
        return False
    raise TransportError(f"{what} must be 0/1/true/false, got {text!r}")


def from_url(url: str, **kw: Any) -> UdpTransport:
    """``udp://PEER_HOST:PEER_PORT?bind=HOST:PORT&reply=1&rcvbuf=N&timestamps=0`` (peer optional)."""
    from urllib.parse import parse_qsl, urlsplit

    u = urlsplit(url)
    if u.scheme != "udp":
        raise TransportError(f"not a udp:// URL: {url!r}")
    peer = _parse_hostport(u.netloc, "udp:// peer") if u.netloc else None
    opts: dict[str, Any] = {}
    for name, value in parse_qsl(u.query, keep_blank_values=True):
        if name == "bind":
            opts["bind"] = _parse_hostport(value, "bind")
        elif name == "reply":
            opts["reply_to_sender"] = _flag(value, "reply")
        elif name == "rcvbuf":
            if not value.isdigit():
                raise TransportError(f"rcvbuf must be a byte count, got {value!r}")
            opts["rcvbuf"] = int(value)
        elif name == "timestamps":
            opts["timestamps"] = _flag(value, "timestamps")
        else:
            raise TransportError(f"unknown udp:// option {name!r} (known: bind, reply, rcvbuf, timestamps)")
    opts.update(kw)
    return UdpTransport(peer, **opts)

