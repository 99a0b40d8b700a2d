"""The transport interface: send a message, receive with a timeout or iterate, statistics.

Every transport carries the same v1 envelope. A receive never raises for bad input: malformed,
unauthenticated or replayed datagrams are counted in ``stats`` (and logged at a bounded rate) and
the loop goes on to the next one.
"""

from __future__ import annotations

import abc
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from egoguide.protocol.codec import Envelope

log = logging.getLogger(__name__)


@dataclass
class TransportStats:
    sent: int = 0
    sent_bytes: int = 0
    received: int = 0
    received_bytes: int = 0
    dropped: int = 0  # lost to a full queue, a missing fragment, or expiry
    malformed: int = 0  # not decodable (ProtocolError other than auth/replay)
    unauthenticated: int = 0  # missing or bad tag with a key configured
    replayed: int = 0  # duplicate or stale sequence number
    errors_by_code: dict[str, int] = field(default_factory=dict)
    last_error: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class Received:
    """One accepted message with where it came from and when it arrived (receiver's monotonic clock)."""

    env: Envelope
    recv_t_ns: int
    channel: str = ""  # LCM channel, or "" for UDP
    addr: tuple[str, int] | None = None  # UDP peer
    kernel_t_ns: int | None = None  # kernel receive stamp (SO_TIMESTAMPNS, CLOCK_REALTIME), UDP only

    @property
    def msg(self) -> Any:
        return self.env.msg


class Transport(abc.ABC):
    """Abstract transport. Subclasses implement ``_send_bytes`` and ``_recv_internal``."""

    stats: TransportStats

    @abc.abstractmethod
    def send(self, msg: Any, *, channel: str | None = None, addr: tuple[str, int] | None = None) -> int:
        """Encode and send ``msg``; returns the bytes sent. ``channel``/``addr`` override the defaults."""

    @abc.abstractmethod
    def recv(self, timeout: float | None = None) -> Received | None:
        """Next accepted message, or None after ``timeout`` seconds (None = block)."""

    def __iter__(self) -> Iterator[Received]:
        while True:
            r = self.recv(timeout=None)
            if r is not None:
                yield r

    def drain(self, timeout: float = 0.0) -> list[Received]:
        """Everything that arrives within ``timeout`` (at least what is already queued)."""
        out: list[Received] = []
        end = time.monotonic() + timeout
        while True:
            r = self.recv(timeout=max(0.0, end - time.monotonic()))
            if r is None:
                return out
            out.append(r)

    @abc.abstractmethod
    def close(self) -> None: ...

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
