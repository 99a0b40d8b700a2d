"""Pieces shared by the transports: the error type, bad-input accounting, rate-limited logging."""

from __future__ import annotations

import logging
import time

from egoguide.protocol.errors import ProtocolError
from egoguide.protocol.transport.base import TransportStats


class TransportError(RuntimeError):
    """A transport could not be opened or used (bad URL, port in use, broken multicast routing...).

    Distinct from ``ProtocolError``: that is bad *input* and is counted, never raised out of ``recv``;
    this is a configuration or system problem the caller has to see.
    """


def record_error(stats: TransportStats, exc: ProtocolError) -> None:
    """Count one refused message by cause: auth -> unauthenticated, replay -> replayed, else malformed."""
    code = getattr(exc, "code", "invalid")
    if code == "auth":
        stats.unauthenticated += 1
    elif code == "replay":
        stats.replayed += 1
    else:
        stats.malformed += 1
    stats.errors_by_code[code] = stats.errors_by_code.get(code, 0) + 1
    stats.last_error = f"{code}: {exc}"[:200]


class RateLimitedLog:
    """Log bad input at most once per ``interval_s``, saying how many were suppressed in between.

    A flood of garbage datagrams must not turn into a flood of journal lines.
    """

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0) -> None:
        self.log = logger
        self.interval_s = interval_s
        self._last = -1e18
        self._suppressed = 0

    def warning(self, text: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last < self.interval_s:
            self._suppressed += 1
            return
        if self._suppressed:
            text += f" ({self._suppressed} more suppressed in the last {self.interval_s:g} s)"
        self._suppressed = 0
        self._last = now
        self.log.warning(text, *args)
