"""The session log: every message the daemon ingests (and every one it sends), in LCM's log format.

Written with ``lcm.EventLog`` — one event per message, the channel from ``protocol/channels.py``, the
payload the protocol-v1 envelope, the timestamp the wall-clock arrival in microseconds, as
``lcm-logger`` would write it — so ``lcm-logplayer`` republishes a session onto a bus and
``egoguide replay`` feeds it through the recorder again. Files rotate by size:
``<dir>/<session>.000.lcmlog``, ``.001``, ...

A write error (disk full) turns the log off with a clear status instead of stopping ingest; it is
retried when space is back.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

import lcm

log = logging.getLogger(__name__)

SUFFIX = ".lcmlog"
_PART = re.compile(r"^(?P<session>.+)\.(?P<n>\d{3,})\.lcmlog$")
EVENT_OVERHEAD = 28  # sync word, event number, timestamp, channel and data lengths


class SessionLog:
    def __init__(self, directory: str | Path, session: str, max_file_mb: float = 1024.0) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.session = session
        self.max_bytes = int(max_file_mb * 1024 * 1024)
        self._lock = threading.Lock()
        self._log: lcm.EventLog | None = None
        self._bytes = 0
        self._part = self._next_part()
        self.path: Path | None = None
        self.events = 0
        self.files: list[Path] = []
        self.error = ""
        self._retry_at = 0.0
        self._open()

    def _next_part(self) -> int:
        n = -1
        for p in self.dir.glob(f"{self.session}.*{SUFFIX}"):
            m = _PART.match(p.name)
            if m and m["session"] == self.session:
                n = max(n, int(m["n"]))
        return n + 1

    def _open(self) -> None:
        p = self.dir / f"{self.session}.{self._part:03d}{SUFFIX}"
        self._log = lcm.EventLog(str(p), "w", overwrite=False)
        self._bytes = 0
        self.path = p
        self.files.append(p)
        log.info("session log: writing %s", p)

    def write(self, channel: str, data: bytes, utime_us: int | None = None) -> bool:
        """Append one event; False when the log is off (after a write error)."""
        with self._lock:
            if self._log is None:
                if not self.error or time.monotonic() < self._retry_at:
                    return False
                try:  # space may be back: start a new part
                    self._part += 1
                    self._open()
                    log.warning("session log: writing again after: %s", self.error)
                    self.error = ""
                except (OSError, ValueError) as e:
                    self._log = None
                    self._retry_at = time.monotonic() + 10.0
                    self.error = f"session log off: {e}"
                    return False
            n = EVENT_OVERHEAD + len(channel) + len(data)
            if self._bytes and self._bytes + n > self.max_bytes:
                self._log.close()
                self._part += 1
                self._open()
            assert self._log is not None
            try:
                self._log.write_event(time.time_ns() // 1000 if utime_us is None else utime_us, channel, data)
            except (OSError, ValueError) as e:
                self.error = f"session log off: {e}"
                log.error("session log %s: write failed (%s); logging is off until space is back", self.path, e)
                try:
                    self._log.close()
                except Exception:
                    pass
                self._log = None
                self._retry_at = time.monotonic() + 10.0
                return False
            self._bytes += n
            self.events += 1
            return True

    def close(self) -> None:
        with self._lock:
            if self._log is not None:
                self._log.close()
                self._log = None


def session_files(path: str | Path) -> list[Path]:
    """All parts of the session ``path`` belongs to, in order (a single non-rotated file as is)."""
    p = Path(path)
    m = _PART.match(p.name)
    if not m:
        return [p]
    parts = []
    for q in p.parent.glob(f"{m['session']}.*{SUFFIX}"):
        mq = _PART.match(q.name)
        if mq and mq["session"] == m["session"]:
            parts.append((int(mq["n"]), q))
    return [q for _, q in sorted(parts)]


def session_name(path: str | Path) -> str:
    p = Path(path)
    m = _PART.match(p.name)
    return m["session"] if m else p.name.removesuffix(SUFFIX)


def read_events(paths: Iterable[str | Path]) -> Iterator[tuple[int, str, bytes]]:
    """(timestamp_us, channel, data) of every event, file after file. A truncated last event (the
    daemon was killed mid-write) ends that file quietly, as in lcm-logplayer."""
    for p in paths:
        ev = lcm.EventLog(str(p), "r")
        try:
            for e in ev:
                yield e.timestamp, e.channel, e.data
        finally:
            ev.close()
