"""The edge's link to the headset: the UDP endpoint for HeadsetPackets and the exUMI text datagrams,
ring buffers of recent samples and head images, clock sync (the edge asks, the headset answers),
and the path that sends Guidance / RecorderEvent / TaskList back.

Samples are kept on the headset's own clock, keyed by their sample time; a reader converts a frame
time with ``to_remote`` and a sample time back with ``to_local``, so a new clock estimate applies to
every stored sample at once. exUMI datagrams carry no time; their receive time (edge clock) stands in,
and they live in their own ring on the edge clock.

Faults the link sees and counts (``stats``): duplicated and reordered packets (a ring refuses a
sample time it already has; a late one is put in its place), malformed / unauthenticated / replayed
datagrams (the transport's counters), and a headset clock that jumps: packets whose time disagrees
with the clock estimate by more than ``clock_jump_ms`` several times in a row make the link drop its
samples and its estimate and synchronise again, instead of pairing frames with the wrong instants.
Until the first sync, a one-way estimate (the largest ``sample time - receive time`` of the last two
seconds, i.e. the least delayed packet) keeps pairing possible, and frames say CLOCK_UNSYNCED.
"""

from __future__ import annotations

import dataclasses
import logging
import select
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, cast

from egoguide.common.ringbuffer import TimeRing, rate_from_times
from egoguide.common.service import ErrorCounter
from egoguide.protocol import (
    DEFAULT_LIMITS,
    DeviceInfo,
    Guidance,
    HeadsetPacket,
    Image,
    Limits,
    ProtocolError,
    RecorderEvent,
    TaskList,
    TimeSyncReply,
    TimeSyncRequest,
    is_exumi,
    parse_exumi,
)
from egoguide.protocol.channels import EXUMI_PORT, HEADSET_PORT
from egoguide.protocol.clocksync import ClockSyncConfig, ClockSyncEstimator, TimeSyncClient
from egoguide.protocol.transport import open_transport
from egoguide.protocol.transport.udp import UdpTransport

log = logging.getLogger(__name__)

Addr = tuple[str, int]
FORWARDED = (Guidance, RecorderEvent, TaskList)


@dataclass
class HeadsetLinkConfig:
    bind: Addr = ("0.0.0.0", HEADSET_PORT)
    exumi_bind: Addr | None = ("0.0.0.0", EXUMI_PORT)  # None: no exUMI socket
    address: str = ""  # the headset's IP; "" = learn it from its packets
    # Where replies (Guidance, RecorderEvent, TaskList, TimeSyncRequest) go: 0 = the source port of the
    # headset's packets (a Unity app on an ephemeral port gets them); a port = always that one, for apps
    # that send from one socket and listen on another. The exUMI text path has its own socket and is unchanged.
    guidance_port: int = 0
    sync_fast_hz: float = 10.0
    sync_slow_hz: float = 5.0  # two tiny datagrams per exchange; more exchanges, better min-RTT picks
    clock_jump_ms: float = 250.0
    jump_confirm: int = 5  # consecutive packets that disagree with the clock before it counts as a jump
    capacity: int = 512  # samples kept (about 7 s at 72 Hz)
    stale_s: float = 1.0  # no packet for this long: the headset counts as down
    sender: str = "edge"
    limits: Limits = field(default_factory=lambda: DEFAULT_LIMITS)


@dataclass
class HeadsetStats:
    packets: int = 0
    exumi: int = 0
    exumi_bad: int = 0
    exumi_other: int = 0  # other text lines of the exUMI app, ignored
    duplicates: int = 0
    reordered: int = 0
    clock_jumps: int = 0
    forwarded: int = 0
    forward_dropped: int = 0  # nothing to send to yet (no headset heard)
    sync_replies: int = 0
    other: int = 0  # valid messages the headset has no business sending us


def kernel_arrival(r: Any) -> Any:
    """``r`` with its receive time taken from the kernel's stamp (SO_TIMESTAMPNS, CLOCK_REALTIME) moved
    onto the monotonic clock, when there is one: the moment the datagram reached the socket, not when
    this thread got round to reading it, which on a busy Pi can be milliseconds later. Sample arrival
    times and the t4 of clock sync both come from it."""
    kt = getattr(r, "kernel_t_ns", None)
    if not kt:
        return r
    mono = kt + (time.monotonic_ns() - time.time_ns())
    if 0 <= r.recv_t_ns - mono < 1_000_000_000:
        return dataclasses.replace(r, recv_t_ns=mono)
    return r


class _LockedSender:
    """One lock around ``send`` so the receive thread (time sync) and the main loop can both send."""

    def __init__(self, transport: Any, lock: threading.Lock) -> None:
        self._t = transport
        self._lock = lock

    def send(self, msg: Any, **kw: Any) -> int:
        with self._lock:
            return int(self._t.send(msg, **kw))


class HeadsetLink:
    def __init__(self, config: HeadsetLinkConfig | None = None, key: bytes | None = None,
                 transport: Any = None) -> None:
        self.cfg = cfg = config or HeadsetLinkConfig()
        self.key = key
        self.transport: UdpTransport = transport or cast(UdpTransport, open_transport(  # udp:// opens one
            f"udp://?bind={cfg.bind[0]}:{cfg.bind[1]}", key=key, sender=cfg.sender, clock="edge", limits=cfg.limits))
        self._send_lock = threading.Lock()
        self._sender = _LockedSender(self.transport, self._send_lock)
        self.exumi_sock: socket.socket | None = None
        if cfg.exumi_bind is not None:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                s.bind(cfg.exumi_bind)
            except OSError as e:
                s.close()
                self.transport.close()
                raise OSError(f"cannot bind the exUMI port {cfg.exumi_bind[0]}:{cfg.exumi_bind[1]}: "
                              f"{e.strerror or e}") from None
            s.setblocking(False)
            self.exumi_sock = s
        self.samples: TimeRing[HeadsetPacket] = TimeRing(cfg.capacity)  # headset clock
        self.images: TimeRing[Image] = TimeRing(64)  # headset clock
        self.exumi_samples: TimeRing[HeadsetPacket] = TimeRing(cfg.capacity)  # edge clock
        self.stats = HeadsetStats()
        self.errors = ErrorCounter("headset", logger=log)
        self.headset_addr: Addr | None = (
            (cfg.address, cfg.guidance_port) if cfg.address and cfg.guidance_port else None)
        self.last_packet_t = 0  # edge clock, any packet
        self.last_native_t = 0  # edge clock, the last HeadsetPacket
        self.last_packet: HeadsetPacket | None = None
        self._clock_lock = threading.Lock()
        self._new_sync()
        self._oneway: deque[tuple[int, int]] = deque(maxlen=256)  # (recv_t, t_h - recv_t)
        self._jump_votes = 0
        self._recv_times: deque[int] = deque(maxlen=200)
        # The receive thread appends to these deques while status and merge threads read them, and
        # iterating a deque that changes raises: _times_lock guards _recv_times, _clock_lock _oneway.
        self._times_lock = threading.Lock()
        self._latency: deque[int] = deque(maxlen=256)  # recv_t - to_local(t_h), for wait deadlines
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _new_sync(self) -> None:
        with self._clock_lock:
            self.estimator = ClockSyncEstimator(ClockSyncConfig())
            self.sync = TimeSyncClient(self._sender, self.estimator, fast_hz=self.cfg.sync_fast_hz,
                                       slow_hz=self.cfg.sync_slow_hz, addr=self.headset_addr)

    # -- lifecycle ---------------------------------------------------------------------------------
    @property
    def local_addr(self) -> Addr:
        return self.transport.local_addr

    @property
    def exumi_addr(self) -> Addr | None:
        if self.exumi_sock is None:
            return None
        a = self.exumi_sock.getsockname()
        return (str(a[0]), int(a[1]))

    def start(self) -> HeadsetLink:
        self._thread = threading.Thread(target=self._run, name="headset-link", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.transport.close()
        if self.exumi_sock is not None:
            self.exumi_sock.close()

    def _run(self) -> None:
        fds: list[Any] = [self.transport.fileno()]
        if self.exumi_sock is not None:
            fds.append(self.exumi_sock)
        while not self._stop.is_set():
            try:
                if self.headset_addr is not None:
                    self.sync.poll()
                ready, _, _ = select.select(fds, [], [], 0.02)
                for fd in ready:
                    if fd is self.exumi_sock:
                        self._drain_exumi()
                    else:
                        while (r := self.transport.recv(timeout=0)) is not None:
                            self.handle(r)
            except (OSError, ValueError) as e:
                if self._stop.is_set():
                    return
                self.errors.add("socket", str(e))
                self._stop.wait(0.1)
            except Exception as e:  # noqa: BLE001 - the link must outlive a bug in one message's handling
                self.errors.add("internal", f"{type(e).__name__}: {e}")
                log.exception("headset link: unexpected error")
                self._stop.wait(0.05)

    # -- receive -----------------------------------------------------------------------------------
    def handle(self, r: Any) -> None:
        r = kernel_arrival(r)
        msg = r.msg
        if isinstance(msg, HeadsetPacket):
            self._learn_addr(r.addr)
            self._on_packet(msg, r.recv_t_ns)
        elif isinstance(msg, TimeSyncReply):
            with self._clock_lock:
                self.sync.on_message(r)
            self.stats.sync_replies += 1
        elif isinstance(msg, TimeSyncRequest):
            self.stats.other += 1  # the headset does not run a clock server for us to answer
        else:
            self.stats.other += 1

    def _learn_addr(self, addr: Addr | None) -> None:
        """Replies go to the address the headset's packets come from (its IP unless ``address`` fixes
        it; its source port unless ``guidance_port`` fixes it)."""
        if addr is None or (self.cfg.address and self.cfg.guidance_port):
            return
        if self.cfg.address and addr[0] != self.cfg.address:
            return  # a fixed headset: packets from elsewhere do not redirect its replies
        want = (addr[0], self.cfg.guidance_port or int(addr[1]))
        if self.headset_addr != want:
            if self.headset_addr is not None:
                log.info("headset moved from %s:%d to %s:%d", *self.headset_addr, *want)
            self.headset_addr = want
            with self._clock_lock:
                self.sync.addr = want

    def _on_packet(self, p: HeadsetPacket, recv_t: int) -> None:
        self.stats.packets += 1
        self.last_packet_t = recv_t
        self.last_native_t = recv_t
        with self._times_lock:
            self._recv_times.append(recv_t)
        self._check_clock(p.t_ns, recv_t)
        latest = self.samples.latest()
        if latest is not None and p.t_ns < latest[0]:
            self.stats.reordered += 1
        if not self.samples.push(p.t_ns, p):
            self.stats.duplicates += 1
            return
        if latest is None or p.t_ns > latest[0]:
            self.last_packet = p
        if p.head_image is not None:
            self.images.push(p.head_image_t_ns if p.head_image_t_ns is not None else p.t_ns, p.head_image)
        self._latency.append(recv_t - self.to_local(p.t_ns))

    def _check_clock(self, t_h: int, recv_t: int) -> None:
        """Track the one-way offset and detect a jump of the headset clock (then start afresh: the
        stored samples are on the old time base, the estimate is wrong)."""
        d = t_h - recv_t  # = offset - network delay
        with self._clock_lock:
            synced = self.estimator.synced
            ref = self.estimator.offset_at(recv_t) if synced else self._oneway_offset()
        limit = self.cfg.clock_jump_ms * 1e6
        if ref is not None and (d - ref > limit or ref - d > limit):
            self._jump_votes += 1
            if self._jump_votes < self.cfg.jump_confirm:
                return
            self.stats.clock_jumps += 1
            self.errors.add("clock_jump", f"headset clock moved by {(d - ref) / 1e6:+.1f} ms; re-synchronising")
            self.samples.clear()
            self.images.clear()
            with self._clock_lock:
                self._oneway.clear()
            self._latency.clear()
            self._jump_votes = 0
            self._new_sync()
            with self._clock_lock:
                self._oneway.append((recv_t, d))
            return
        self._jump_votes = 0
        with self._clock_lock:
            self._oneway.append((recv_t, d))

    def _oneway_offset(self) -> int | None:
        if not self._oneway:
            return None
        horizon = self._oneway[-1][0] - 2_000_000_000
        return max(d for t, d in self._oneway if t >= horizon)

    def _drain_exumi(self) -> None:
        assert self.exumi_sock is not None
        while True:
            try:
                data, addr = self.exumi_sock.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                return
            now = time.monotonic_ns()
            if not is_exumi(data):
                if len(data) <= 256 and data.isascii() and data.decode("ascii").strip().isprintable():
                    self.stats.exumi_other += 1  # exUMI's session messages (Start, Stop, WorldFrame...)
                    continue
                self.stats.exumi_bad += 1
                self.errors.add("exumi", f"not an exUMI datagram from {addr[0]}")
                continue
            try:
                # exUMI's Y/N flag is its recording toggle (read from the app's source), so the
                # recording state comes from the datagram itself.
                p = parse_exumi(data, now, self.cfg.limits)
            except ProtocolError as e:
                self.stats.exumi_bad += 1
                self.errors.add("exumi", str(e))
                continue
            self.stats.exumi += 1
            self.last_packet_t = now
            with self._times_lock:
                self._recv_times.append(now)
            if not self.exumi_samples.push(now, p):
                self.stats.duplicates += 1

    # -- clock -------------------------------------------------------------------------------------
    @property
    def clock_synced(self) -> bool:
        return self.estimator.synced

    def offset_ns(self, local_t: int) -> int | None:
        """headset - edge at ``local_t``: the sync estimate, else the one-way estimate, else None."""
        with self._clock_lock:
            if self.estimator.synced:
                return self.estimator.offset_at(local_t)
            return self._oneway_offset()

    def uncertainty_ns(self, local_t: int) -> int:
        with self._clock_lock:
            if self.estimator.synced:
                return self.estimator.uncertainty_at(local_t)
        return 0

    def to_remote(self, local_t: int) -> int | None:
        with self._clock_lock:
            if self.estimator.synced:
                return self.estimator.to_remote(local_t)
            off = self._oneway_offset()
        return None if off is None else local_t + off

    def to_local(self, remote_t: int) -> int:
        with self._clock_lock:
            if self.estimator.synced:
                return self.estimator.to_local(remote_t)
            off = self._oneway_offset()
        return remote_t - (off or 0)


    # -- send --------------------------------------------------------------------------------------
    def forward(self, msg: Any) -> bool:
        """Send Guidance / RecorderEvent / TaskList to the headset. False if there is no headset yet."""
        if self.headset_addr is None:
            self.stats.forward_dropped += 1
            return False
        n = self._sender.send(msg, addr=self.headset_addr)
        if n:
            self.stats.forwarded += 1
        return bool(n)

    # -- health ------------------------------------------------------------------------------------
    def receiving(self, now: int | None = None) -> bool:
        now = time.monotonic_ns() if now is None else now
        return bool(self.last_packet_t) and now - self.last_packet_t < self.cfg.stale_s * 1e9

    def info(self) -> DeviceInfo:
        now = time.monotonic_ns()
        ts = self.transport.stats
        if not self.last_packet_t:
            state = "starting"
        elif not self.receiving(now):
            state = "down"
        elif not self.clock_synced and not self.stats.exumi:
            state = "degraded"
        else:
            state = "ok"
        with self._times_lock:
            times = list(self._recv_times)
        rate = rate_from_times([t for t in times if now - t < 2e9], now)
        bad = ts.malformed + ts.unauthenticated + ts.replayed + self.stats.exumi_bad
        last = self.errors.last_error or ts.last_error
        if state == "down":
            last = f"no headset packet for {(now - self.last_packet_t) / 1e9:.1f} s" + (f"; {last}" if last else "")
        elif state == "degraded":
            last = "clock not synchronised yet" + (f"; {last}" if last else "")
        return DeviceInfo(name="headset", state=state, rate_hz=round(rate, 1),
                          drops=self.stats.duplicates + ts.dropped, errors=bad + self.errors.total,
                          last_error=last[:200], backend="udp {}:{}".format(*self.local_addr))

    def summary(self) -> dict[str, Any]:
        ts = self.transport.stats
        return {**self.stats.__dict__, "malformed": ts.malformed, "unauthenticated": ts.unauthenticated,
                "replayed": ts.replayed, "clock": self.estimator.summary(),
                "headset": "{}:{}".format(*self.headset_addr) if self.headset_addr else ""}
