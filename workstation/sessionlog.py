"""The session log: every message the daemon ingests (and every one it sends), in LCM's log format.

Written with ``lcm.EventLog`` — one event per message, the channel from ``protocol/channels.py``, the
payload the protocol-v1 envelope, the timestamp the wall-clock arrival in microseconds, as
``lcm-logger`` would write it — so ``lcm-logplayer`` republishes a session onto a bus and
``egoguide replay`` feeds it through the recorder again. Files rotate by size:
``<dir>/<session>.000.lcmlog``, ``.001``, ...

What the session was travels in the log too, so a replay reproduces it: on the channel
``EGOGUIDE_SESSION`` (``SESSION_CHANNEL``; JSON, not a protocol envelope: ``lcm-logplayer`` republishes
it like any event, our decoders count it as not theirs) the first event of every part is the session's
description (``{"kind": "session", ...}``: its name, host, the recorder's settings — scene, operator,
per-rig overrides, guided —, the filters, the consumers, the tool-point calibrations in force), and
each episode the recorder starts adds ``{"kind": "episode", "rig", "id", "first_index", "guided",
"scene", "operator", "task", "partial", "tool_calibration"}``. ``egoguide replay`` reads them
(``read_session_notes``) and runs with the same settings and the same guided flag per episode.

A write error (disk full) turns the log off with a clear status instead of stopping ingest; it is
retried when space is back.

Free-space floor: below ``min_free_mb`` the log stops writing, counts what it leaves out
(``skipped``) and says so in ``error`` (the daemon's status line); it resumes above
``resume_free_mb``. The daemon sets both from the store's settings (``floors_for_store``): the log
stops a reserve's worth above the store's own floor, so it never takes the room the store needs to
start an episode, and resumes a second reserve's worth higher, so the space the store frees by
releasing its reserve to finalise an episode is never eaten by the log.
"""

from __future__ import annotations

import json
import logging
import os
import re
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lcm

log = logging.getLogger(__name__)

SUFFIX = ".lcmlog"
SESSION_CHANNEL = "EGOGUIDE_SESSION"  # JSON notes: what the session was (not a protocol envelope)
NOTES_FORMAT = "egoguide-session-notes/1"
_PART = re.compile(r"^(?P<session>.+)\.(?P<n>\d{3,})\.lcmlog$")
EVENT_OVERHEAD = 28  # sync word, event number, timestamp, channel and data lengths
SPACE_CHECK_S = 0.5  # statvfs at most this often ...
SPACE_CHECK_BYTES = 256 * 1024  # ... or after this much written, whichever comes first
MB = 1024 * 1024


def floors_for_store(store_min_free_mb: float, store_reserve_mb: float) -> tuple[float, float]:
    """(min_free_mb, resume_free_mb) for a session log that shares a disk with the store."""
    return store_min_free_mb + store_reserve_mb, store_min_free_mb + 2 * store_reserve_mb


class SessionLog:
    def __init__(self, directory: str | Path, session: str, max_file_mb: float = 1024.0,
                 min_free_mb: float = 0.0, resume_free_mb: float | None = None) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.session = session
        self.max_bytes = int(max_file_mb * 1024 * 1024)
        self.min_free = int(min_free_mb * MB)
        self.resume_free = max(self.min_free, int((min_free_mb if resume_free_mb is None else resume_free_mb) * MB))
        self.below_floor = False  # paused for lack of space (not a write error)
        self.skipped = 0  # events not written (paused or off)
        self.free_bytes = -1
        self._space_t = -1e9
        self._since_check = 0
        self._lock = threading.Lock()
        self._log: lcm.EventLog | None = None
        self._bytes = 0
        self._part = self._next_part()
        self.path: Path | None = None
        self.events = 0
        self.files: list[Path] = []
        self.error = ""
        self._retry_at = 0.0
        self._info: bytes | None = None  # the session's description, first in every part (describe)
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
        info = self._info
        if info is not None:  # every part says what the session was, so any part replays alone
            self._log.write_event(time.time_ns() // 1000, SESSION_CHANNEL, info)
            self._bytes += EVENT_OVERHEAD + len(SESSION_CHANNEL) + len(info)
            self.events += 1

    def describe(self, info: dict[str, Any]) -> bool:
        """Record what the session is (see the module doc); repeated at the start of every part."""
        data = json.dumps({"kind": "session", "format": NOTES_FORMAT, **info}, sort_keys=True,
                          default=str).encode()
        with self._lock:
            self._info = data
            return self._write(SESSION_CHANNEL, data, None)

    def note(self, kind: str, **fields: Any) -> bool:
        """One more fact about the session (``kind = "episode"``: an episode the recorder started)."""
        return self.write(SESSION_CHANNEL, json.dumps({"kind": kind, **fields}, sort_keys=True,
                                                      default=str).encode())

    def _check_space(self, n: int) -> bool:
        """True when there is room to write ``n`` more bytes above the floor (statvfs, rate-limited)."""
        if self.min_free <= 0:
            return True
        now = time.monotonic()
        self._since_check += n
        # Far above the floor a check every SPACE_CHECK_S / SPACE_CHECK_BYTES is enough; near it,
        # every event is checked so the floor holds to the event.
        near = self.free_bytes < self.min_free + 2 * SPACE_CHECK_BYTES + n
        if not self.below_floor and not near and now - self._space_t < SPACE_CHECK_S \
                and self._since_check < SPACE_CHECK_BYTES:
            return True
        if self.below_floor and now - self._space_t < SPACE_CHECK_S:
            return False
        self._space_t, self._since_check = now, 0
        try:
            st = os.statvfs(self.dir)
            self.free_bytes = st.f_bavail * st.f_frsize
        except OSError:
            return not self.below_floor
        if self.below_floor:
            if self.free_bytes < self.resume_free:
                return False
            self.below_floor = False
            log.warning("session log: %.1f MB free again: writing (%d events were not logged)",
                        self.free_bytes / MB, self.skipped)
            if self.error.startswith("session log paused"):
                self.error = ""
            return True
        if self.free_bytes - n < self.min_free:
            self.below_floor = True
            log.error("session log: only %.1f MB free (floor %.1f MB): not logging until %.1f MB are free",
                      self.free_bytes / MB, self.min_free / MB, self.resume_free / MB)
            return False
        return True

    def write(self, channel: str, data: bytes, utime_us: int | None = None) -> bool:
        """Append one event; False when the log is off (after a write error) or paused below its
        free-space floor (then ``skipped`` counts it)."""
        with self._lock:
            ok = self._write(channel, data, utime_us)
            if not ok:
                self.skipped += 1
                if self.below_floor:
                    self.error = (f"session log paused: {self.free_bytes / MB:.0f} MB free "
                                  f"(floor {self.min_free / MB:.0f} MB), {self.skipped} events not logged")
            return ok

    def _write(self, channel: str, data: bytes, utime_us: int | None) -> bool:
        """``write`` without the lock (the caller holds it)."""
        if not self._check_space(EVENT_OVERHEAD + len(channel) + len(data)):
            return False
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
        assert self._log is not None  # open, or just reopened (_open sets it or raises)
        n = EVENT_OVERHEAD + len(channel) + len(data)
        if self._bytes and self._bytes + n > self.max_bytes:
            self._log.close()
            self._part += 1
            self._open()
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


@dataclass
class SessionNotes:
    """What a session log says about its session: the description and the episodes started."""

    session: dict[str, Any] = field(default_factory=dict)  # the first description found ({} = none)
    episodes: dict[tuple[str, int], dict[str, Any]] = field(default_factory=dict)  # (rig, first_index)

    def episode(self, rig: str, first_index: int) -> dict[str, Any] | None:
        return self.episodes.get((rig, int(first_index)))


def read_session_notes(paths: Iterable[str | Path]) -> SessionNotes:
    """The ``EGOGUIDE_SESSION`` events of a session log (a log written before they existed has none)."""
    out = SessionNotes()
    for _ts, channel, data in read_events(paths):
        if channel != SESSION_CHANNEL:
            continue
        try:
            d = json.loads(bytes(data).decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            continue
        if not isinstance(d, dict):
            continue
        if d.get("kind") == "session" and not out.session:
            out.session = d
        elif d.get("kind") == "episode" and isinstance(d.get("rig"), str) and isinstance(d.get("first_index"), int):
            out.episodes[(d["rig"], d["first_index"])] = d
    return out
