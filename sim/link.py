"""The simulated world's state over UDP, so devices in other processes see the same world.

One process simulates (the sim headset emulator: the person, the objects, the gripper). The edge's sim
camera and sim rotary sensor are in another process; each subscribes to the simulating process and
renders or reads what the latest state shows. This is the sim's equivalent of light reaching a lens
and a magnet turning under an encoder: the only thing shared is the world.

Wire format (loopback only; msgpack maps, at most ``MAX_DATAGRAM`` bytes):
- subscriber -> publisher: ``{"v": 1, "sub": 1}``, sent on open and then every second; a publisher
  forgets a subscriber it has not heard from for ``SUBSCRIPTION_TTL_S``;
- publisher -> subscribers: ``{"v": 1, "seq": n, "mono_ns": t, "state": World.render_state()}`` at
  every world step. ``mono_ns`` is the simulating process's ``time.monotonic_ns()`` at that step
  (the same clock for every process on the machine), i.e. when the world looked like this.

Anything malformed is counted (``LinkStats``) and dropped; the link keeps going.
"""

from __future__ import annotations

import collections
import logging
import select
import socket
import threading
import time
from dataclasses import dataclass
from typing import Any

import msgpack

log = logging.getLogger(__name__)

VERSION = 1
MAX_DATAGRAM = 16384
SUBSCRIPTION_TTL_S = 3.0
RESUBSCRIBE_S = 1.0
MAX_SUBSCRIBERS = 32
DEFAULT_PORT = 7790

Addr = tuple[str, int]


def _loopback(host: str) -> str:
    ip = socket.gethostbyname(host)
    if not ip.startswith("127."):
        raise ValueError(f"the sim link runs on loopback only, not {host} ({ip})")
    return ip


@dataclass
class LinkStats:
    sent: int = 0
    received: int = 0
    bad: int = 0  # undecodable or malformed datagrams
    oversize: int = 0
    stale: int = 0  # out-of-order states (older seq than the newest)
    subscribers: int = 0
    last_error: str = ""


@dataclass(frozen=True)
class StateMsg:
    seq: int
    mono_ns: int
    state: dict[str, Any]


class SimStatePublisher:
    """Bound to ``bind``; ``publish(state, mono_ns)`` sends to every live subscriber."""

    def __init__(self, bind: Addr = ("127.0.0.1", DEFAULT_PORT)) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((_loopback(bind[0]), bind[1]))
        self.sock.setblocking(False)
        self.addr: Addr = self.sock.getsockname()
        self.subscribers: dict[Addr, float] = {}
        self.stats = LinkStats()
        self.seq = 0
        self._lock = threading.Lock()

    def _drain(self) -> None:
        now = time.monotonic()
        while True:
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM + 1)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:  # e.g. ICMP port unreachable from a subscriber that went away
                self.stats.last_error = str(e)
                continue
            try:
                m = msgpack.unpackb(data, raw=False, max_bin_len=0, max_str_len=64, max_array_len=16,
                                    max_map_len=8)
                ok = isinstance(m, dict) and m.get("v") == VERSION and m.get("sub") == 1
            except Exception:
                ok = False
            if not ok:
                self.stats.bad += 1
                continue
            if addr not in self.subscribers and len(self.subscribers) >= MAX_SUBSCRIBERS:
                self.stats.last_error = "too many subscribers"
                continue
            self.subscribers[addr] = now
        for a, seen in list(self.subscribers.items()):
            if now - seen > SUBSCRIPTION_TTL_S:
                del self.subscribers[a]
        self.stats.subscribers = len(self.subscribers)

    def publish(self, state: dict[str, Any], mono_ns: int | None = None) -> int:
        """Send one state to all subscribers; returns how many it went to."""
        with self._lock:
            self._drain()
            self.seq += 1
            data = msgpack.packb({"v": VERSION, "seq": self.seq,
                                  "mono_ns": int(time.monotonic_ns() if mono_ns is None else mono_ns),
                                  "state": state}, use_bin_type=True)
            if len(data) > MAX_DATAGRAM:
                self.stats.oversize += 1
                return 0
            n = 0
            for a in list(self.subscribers):
                try:
                    self.sock.sendto(data, a)
                    n += 1
                except OSError as e:
                    self.stats.last_error = str(e)
            self.stats.sent += n
            return n

    def close(self) -> None:
        self.sock.close()


def _check_state_msg(m: Any) -> StateMsg:
    if not isinstance(m, dict) or m.get("v") != VERSION:
        raise ValueError("not a sim state message of version 1")
    seq, mono, state = m.get("seq"), m.get("mono_ns"), m.get("state")
    if not isinstance(seq, int) or not isinstance(mono, int) or not isinstance(state, dict):
        raise ValueError("seq, mono_ns and state are required")
    return StateMsg(seq, mono, state)


class SimStateSubscriber:
    """Subscribes to a publisher at ``addr`` and keeps the newest states (``history`` of them)."""

    def __init__(self, addr: Addr = ("127.0.0.1", DEFAULT_PORT), history: int = 64) -> None:
        self.target: Addr = (_loopback(addr[0]), int(addr[1]))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.stats = LinkStats()
        self.states: collections.deque[StateMsg] = collections.deque(maxlen=history)
        self._last_sub = 0.0
        self._sub = msgpack.packb({"v": VERSION, "sub": 1})
        self.subscribe()

    def subscribe(self) -> None:
        self._last_sub = time.monotonic()
        try:
            self.sock.sendto(self._sub, self.target)
        except OSError as e:
            self.stats.last_error = str(e)

    def poll(self, timeout: float = 0.0) -> StateMsg | None:
        """Take in what has arrived, waiting up to ``timeout`` for a new state if none is waiting;
        return the newest state, or None if none has ever arrived."""
        if time.monotonic() - self._last_sub > RESUBSCRIBE_S:
            self.subscribe()
        deadline = time.monotonic() + timeout
        fresh = False
        while True:
            wait = 0.0 if fresh else max(0.0, deadline - time.monotonic())
            ready, _, _ = select.select([self.sock], [], [], wait)
            if not ready:
                break
            try:
                data, _ = self.sock.recvfrom(MAX_DATAGRAM + 1)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError as e:  # ICMP "port unreachable": no publisher there (yet)
                self.stats.last_error = str(e)
                if not fresh and time.monotonic() < deadline:
                    time.sleep(min(0.02, max(0.0, deadline - time.monotonic())))
                    continue
                break
            if len(data) > MAX_DATAGRAM:
                self.stats.oversize += 1
                continue
            try:
                msg = _check_state_msg(msgpack.unpackb(data, raw=False, max_bin_len=0, max_str_len=256,
                                                      max_array_len=64, max_map_len=64))
            except Exception as e:
                self.stats.bad += 1
                self.stats.last_error = f"bad state datagram: {e}"[:200]
                continue
            self.stats.received += 1
            # Order by the time the world looked like this (one clock for all processes on this
            # machine), not by seq: a restarted publisher starts counting again.
            if self.states and msg.mono_ns <= self.states[-1].mono_ns:
                self.stats.stale += 1
                continue
            self.states.append(msg)
            fresh = True
        return self.states[-1] if self.states else None

    def latest(self) -> StateMsg | None:
        return self.states[-1] if self.states else None

    def close(self) -> None:
        self.sock.close()
