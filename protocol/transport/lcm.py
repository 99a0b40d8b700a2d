"""LCM transport: ``udpm://`` multicast for the workstation-side bus, ``memq://`` in-process (TRANSPORTS.md §3).

Every message keeps the v1 envelope as its LCM payload (LCM's own type fingerprints are not used), on
the channel its type maps to (``protocol/channels.py``), so ``lcm-logger``, ``lcm-spy`` and
``lcm-logplayer`` see one channel per message type.

Threading: LCM dispatches callbacks from inside ``handle``. Here ``handle_timeout`` runs only from
the thread that calls ``recv`` (one at a time, under a lock shared by every transport on the same
``lcm.LCM``), and the callback only appends to a bounded queue (drop-oldest, counted), so decoding and
validation happen in the caller's thread and nothing can raise out of LCM's dispatcher.

udpm is multicast with no authentication of its own and LCM's C reassembly has had memory-safety
bugs: keep it on a trusted wired segment (TTL 0 stays on the host), and set a key.
"""

from __future__ import annotations

import logging
import re
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable
from typing import Any
from urllib.parse import parse_qsl, urlsplit

import lcm as _lcm

from egoguide.protocol.auth import ReplayWindow
from egoguide.protocol.channels import DEFAULT_LCM_URL, channel_for
from egoguide.protocol.codec import Encoder, decode_envelope
from egoguide.protocol.errors import OversizeError, ProtocolError
from egoguide.protocol.limits import DEFAULT_LIMITS, Limits
from egoguide.protocol.transport.base import Received, Transport, TransportStats
from egoguide.protocol.transport.common import RateLimitedLog, TransportError, record_error

log = logging.getLogger(__name__)

LCM_MAX_CHANNEL = 63
DEFAULT_RECV_BUF = 4 * 1024 * 1024
# One handle lock per lcm.LCM object (keyed by id; the transports holding a lock keep the LCM alive).
_HANDLE_LOCKS: weakref.WeakValueDictionary[int, Any] = weakref.WeakValueDictionary()
_LOCKS_GUARD = threading.Lock()


class _HandleLock:
    """A weak-referenceable lock (``threading.Lock`` objects are not)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()


def _lock_for(lc: Any) -> _HandleLock:
    with _LOCKS_GUARD:
        lk = _HANDLE_LOCKS.get(id(lc))
        if lk is None:
            lk = _HandleLock()
            _HANDLE_LOCKS[id(lc)] = lk
        return lk


def _with_recv_buf(url: str) -> str:
    """Ask for a 4 MiB kernel receive buffer on udpm unless the URL says otherwise.

    With the usual 208 KiB default, a burst of a few large (fragmented) messages overflows it and LCM
    loses them; LCM's docs recommend raising net.core.rmem_max to match.
    """
    u = urlsplit(url)
    if u.scheme != "udpm" or any(k == "recv_buf_size" for k, _ in parse_qsl(u.query)):
        return url
    sep = "&" if u.query else "?"
    return url.split("#")[0] + f"{sep}recv_buf_size={DEFAULT_RECV_BUF}"


class LcmTransport(Transport):
    def __init__(
        self,
        url: str = DEFAULT_LCM_URL,
        *,
        key: bytes | str | None = None,
        sender: str = "",
        clock: str = "",
        limits: Limits = DEFAULT_LIMITS,
        subscribe: str | None = "",
        channel_prefix: str = "",
        channels: dict[str, str] | None = None,
        queue_size: int = 256,
        receive_own: bool = False,
        lc: Any = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        encoder: Encoder | None = None,
        replay_window: ReplayWindow | None = None,
        log_interval_s: float = 5.0,
    ) -> None:
        """``subscribe``: channel regex to receive; "" = every EgoGuide channel (with the prefix);
        None = publish only. ``channels`` overrides the channel per message type name.
        ``lc``: share an existing ``lcm.LCM`` (needed for two ends of one ``memq://``)."""
        self.limits = limits
        self.key = key or None
        self.encoder = encoder or Encoder(sender, clock, key, clock_ns=clock_ns)
        self.replay = replay_window if replay_window is not None else (ReplayWindow() if self.key else None)
        self.stats = TransportStats()
        self.prefix = channel_prefix
        self.channels = dict(channels or {})
        for name, ch in self.channels.items():
            self._check_channel(ch, f"channel for {name}")
        self.queue_size = max(1, queue_size)
        self.receive_own = receive_own
        self.own_skipped = 0
        self._now = clock_ns
        self._badlog = RateLimitedLog(log, log_interval_s)
        self._queue: deque[tuple[str, bytes, int]] = deque()
        self._handle_failures = 0  # consecutive failed handle calls (see _pump)
        self._closed = False
        self._send_lock = threading.Lock()  # unique sequence numbers when several threads publish
        self.url = url
        if lc is None:
            full = _with_recv_buf(url)
            try:
                lc = _lcm.LCM(full)
            except (RuntimeError, OSError) as e:
                raise TransportError(self._explain(url, e)) from None
        self._lc = lc
        self._hl = _lock_for(lc)
        self._sub = None
        if subscribe is not None:
            regex = subscribe or re.escape(channel_prefix) + "EGOGUIDE_.*"
            try:
                re.compile(regex)
            except re.error as e:
                raise TransportError(f"bad channel regex {regex!r}: {e}") from None
            self.subscription_regex = regex
            try:
                # For udpm the first subscribe starts LCM's receive thread and its multicast
                # self-test, which can block for up to 10 s when routing is broken.
                self._sub = lc.subscribe(regex, self._on_message)
                self._sub.set_queue_capacity(self.queue_size)
            except (RuntimeError, OSError) as e:
                raise TransportError(self._explain(url, e)) from None

    @staticmethod
    def _explain(url: str, e: BaseException) -> str:
        text = f"cannot open LCM {url!r}: {e}."
        if url.startswith("udpm"):
            text += (" udpm needs a multicast route: on an isolated machine "
                     "`ip route add 239.0.0.0/8 dev lo` (tests use scripts/netns); LCM's self-test fails "
                     "(after up to 10 s) when multicast routing or a firewall blocks it. "
                     "See https://lcm-proj.github.io/lcm/content/multicast-setup.html")
        return text

    @staticmethod
    def _check_channel(ch: str, what: str) -> None:
        if not ch or len(ch) > LCM_MAX_CHANNEL:
            raise TransportError(f"{what}: LCM channel names are 1..{LCM_MAX_CHANNEL} chars, got {ch!r}")

    @property
    def lcm(self) -> Any:
        """The underlying ``lcm.LCM`` (for the session-log writer or an extra subscription)."""
        return self._lc

    def fileno(self) -> int:
        return int(self._lc.fileno())

    def channel_of(self, msg: Any) -> str:
        name = msg.TYPE
        return self.channels.get(name) or channel_for(name, self.prefix)

    # -- send ---------------------------------------------------------------------------------------
    def send(self, msg: Any, *, channel: str | None = None, addr: tuple[str, int] | None = None) -> int:
        """Publish ``msg`` on its type's channel (or ``channel``). ``addr`` is meaningless here."""
        ch = self.channel_of(msg) if channel is None else channel
        with self._send_lock:
            data = self.encoder.encode(msg)
        return self.send_encoded(data, ch)

    def send_encoded(self, data: bytes, channel: str) -> int:
        if self._closed:
            raise TransportError("transport is closed")
        self._check_channel(channel, "channel")
        if len(data) > self.limits.max_message_bytes:
            raise OversizeError(f"message of {len(data)} B > limit {self.limits.max_message_bytes}")
        try:
            self._lc.publish(channel, data)
        except (RuntimeError, OSError) as e:
            # A network error must not kill the publisher's loop; count it, say so, go on.
            self.stats.errors_by_code["send"] = self.stats.errors_by_code.get("send", 0) + 1
            self.stats.last_error = f"publish {channel}: {e}"
            self._badlog.warning("LCM publish on %s failed: %s", channel, e)
            return 0
        self.stats.sent += 1
        self.stats.sent_bytes += len(data)
        return len(data)

    # -- receive ------------------------------------------------------------------------------------
    def _on_message(self, channel: str, data: bytes) -> None:
        # Runs inside lcm.handle: never raise, never block, never decode here.
        q = self._queue
        if len(q) >= self.queue_size:
            q.popleft()
            self.stats.dropped += 1
        q.append((channel, data, self._now()))

    def _pump(self, timeout_s: float) -> None:
        """Move what LCM has into our queue: wait up to ``timeout_s`` for the first, then drain."""
        hl = self._hl.lock
        if not hl.acquire(timeout=max(timeout_s, 0.0)):
            return  # another thread is handling; it will fill the queues of every transport
        try:
            ms = int(timeout_s * 1000)
            n = self._lc.handle_timeout(ms) if ms > 0 else self._lc.handle_timeout(0)
            # Drain everything LCM already holds (its queue is as deep as ours), so that a consumer
            # that fell behind loses the oldest messages here, where it is counted, and then
            # continues with the newest. Bounded, so a flood cannot pin this thread.
            budget = 2 * self.queue_size
            while n > 0 and budget > 0:
                n = self._lc.handle_timeout(0)
                budget -= 1
            self._handle_failures = 0
        except (RuntimeError, OSError) as e:
            # pylcm reports a signal interrupting its select (SIGTERM on shutdown) as a bare
            # "returned -1" OSError, indistinguishable from a real failure. Treat a few in a row as
            # "nothing received" (after a short pause, so a persistent fault cannot spin), and
            # only a persistent run of them as the transport having failed.
            self._handle_failures += 1
            if self._handle_failures > 50:
                raise TransportError(f"LCM handle failed repeatedly: {e}") from None
            time.sleep(min(max(timeout_s, 0.0), 0.01))
        finally:
            hl.release()

    def _accept(self, channel: str, data: bytes, recv_t: int) -> Received | None:
        st = self.stats
        try:
            env = decode_envelope(data, self.key, self.limits)
            if not self.receive_own and env.sender == self.encoder.sender and env.epoch == self.encoder.epoch:
                self.own_skipped += 1
                return None
            if self.replay is not None:
                self.replay.check(env.sender, env.epoch, env.seq)
        except ProtocolError as e:
            record_error(st, e)
            self._badlog.warning("refused LCM message on %s: %s", channel, e)
            return None
        st.received += 1
        st.received_bytes += len(data)
        return Received(env, recv_t, channel, None)

    def recv(self, timeout: float | None = None) -> Received | None:
        if self._closed:
            raise TransportError("transport is closed")
        if self._sub is None:
            raise TransportError("this LcmTransport is publish-only (subscribe=None)")
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        while True:
            while self._queue:
                r = self._accept(*self._queue.popleft())
                if r is not None:
                    return r
            if deadline is None:
                wait = 1.0
            else:
                wait = deadline - time.monotonic()
                if wait <= 0:
                    self._pump(0.0)
                    if not self._queue:
                        return None
                    continue
            self._pump(min(wait, 1.0))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._sub is not None:
            try:
                self._lc.unsubscribe(self._sub)
            except (RuntimeError, ValueError, OSError):
                pass
            self._sub = None

    def __repr__(self) -> str:
        return f"LcmTransport({self.url!r}, prefix={self.prefix!r})"


def from_url(url: str, **kw: Any) -> LcmTransport:
    """``udpm://GROUP:PORT?ttl=0`` or ``memq://``; the query goes to LCM unchanged."""
    u = urlsplit(url)
    if u.scheme not in ("udpm", "memq"):
        raise TransportError(f"not an LCM URL: {url!r}")
    return LcmTransport(url, **kw)
