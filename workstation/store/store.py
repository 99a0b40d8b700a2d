"""The store: a folder of episode files plus the SQLite catalog that indexes them.

    <root>/catalog.sqlite         the catalog (schema migrations in catalog.py)
    <root>/recording/<id>.eglog   episodes being recorded (append-only logs)
    <root>/episodes/<id>.egep     finalised episodes (never modified again)
    <root>/metrics/<id>.npz       cached per-frame image metrics of the filters (safe to delete)
    <root>/.reserve               a few MB of ballast, released when the disk fills so that open
                                  episodes can still be finalised and the catalog still written
"""

from __future__ import annotations

import errno
import hashlib
import logging
import os
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from egoguide.workstation.store import records as R
from egoguide.workstation.store.catalog import Catalog, EpisodeRow
from egoguide.workstation.store.episode import Episode
from egoguide.workstation.store.writer import (
    FULL_ERRNOS,
    EpisodeWriter,
    Finalized,
    StoreFullError,
    fsync_dir,
    recover_log,
)

log = logging.getLogger(__name__)

LOG_SUFFIX = ".eglog"
EPISODE_SUFFIX = ".egep"
_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def safe_name(text: str, limit: int = 48) -> str:
    s = _SAFE.sub("_", text).strip("._") or "x"
    return s[:limit]


@dataclass
class StoreConfig:
    fsync_interval_s: float = 0.5  # a power cut loses at most this much of an open episode
    reserve_mb: float = 16.0  # ballast released on a full disk so open episodes can be finalised
    min_free_mb: float = 64.0  # do not start an episode with less free space than this


@dataclass
class RecoveryReport:
    episode_id: str
    frames: int
    note: str
    clean: bool
    kept: bool  # False when the log held no frame and was removed


@dataclass
class StoreStatus:
    disk_full: bool = False
    free_bytes: int = 0
    last_error: str = ""
    open_episodes: int = 0
    reserve_present: bool = False
    recovered: list[RecoveryReport] = field(default_factory=list)


class Store:
    """Episodes on disk and their catalog. Safe to use from several threads."""

    def __init__(self, root: str | os.PathLike[str], config: StoreConfig | None = None, *,
                 recover: bool = True, readonly: bool = False) -> None:
        self.root = Path(root)
        self.config = config or StoreConfig()
        self.readonly = readonly
        self.recording_dir = self.root / "recording"
        self.episodes_dir = self.root / "episodes"
        self.metrics_dir = self.root / "metrics"
        if readonly:
            if not (self.root / "catalog.sqlite").exists():
                raise FileNotFoundError(f"no store at {self.root} (no catalog.sqlite)")
        else:
            for d in (self.root, self.recording_dir, self.episodes_dir, self.metrics_dir):
                d.mkdir(parents=True, exist_ok=True)
        self.catalog = Catalog(self.root / "catalog.sqlite", readonly=readonly)
        self.status = StoreStatus()
        self._writers: set[EpisodeWriter] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._syncer: threading.Thread | None = None
        if not readonly:
            if recover:
                self.status.recovered = self.recover()
            self.ensure_reserve()
            self.refresh_free()

    # -- paths ----------------------------------------------------------------------------------
    def episode_path(self, episode_id: str) -> Path:
        return self.episodes_dir / f"{episode_id}{EPISODE_SUFFIX}"

    def log_path(self, episode_id: str) -> Path:
        return self.recording_dir / f"{episode_id}{LOG_SUFFIX}"

    def rel(self, p: Path) -> str:
        return str(Path(p).relative_to(self.root))

    def new_episode_id(self, session: str, rig: str) -> str:
        """``<session>-<rig>-<n>``: readable, and the same when a session log is replayed into an
        empty store."""
        base = f"{safe_name(session, 40)}-{safe_name(rig, 32)}"
        n = len([r for r in self.catalog.episodes(session=session, rig=rig, finalized=False)]) + 1
        while True:
            eid = f"{base}-{n:04d}"
            if self.catalog.get(eid) is None and not self.episode_path(eid).exists() \
                    and not self.log_path(eid).exists():
                return eid
            n += 1

    # -- space ----------------------------------------------------------------------------------
    def refresh_free(self) -> int:
        try:
            st = os.statvfs(self.root)
            self.status.free_bytes = st.f_bavail * st.f_frsize
        except OSError:
            pass
        self.status.reserve_present = (self.root / ".reserve").exists()
        return self.status.free_bytes

    def ensure_reserve(self) -> bool:
        """(Re)create the ballast file when there is room for it. Returns True when it is present."""
        p = self.root / ".reserve"
        want = int(self.config.reserve_mb * 1024 * 1024)
        if want <= 0:
            return False
        if p.exists() and p.stat().st_size >= want:
            return True
        free = self.refresh_free()
        if free < want + int(self.config.min_free_mb * 1024 * 1024):
            return False
        try:
            fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_CLOEXEC, 0o600)
            try:
                os.posix_fallocate(fd, 0, want)
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError as e:
            p.unlink(missing_ok=True)
            log.warning("could not create the %s MB disk reserve: %s", self.config.reserve_mb, e)
            return False
        self.status.reserve_present = True
        if self.status.disk_full:
            self.status.disk_full = False
            log.info("disk space is back (%.0f MB free): recording can start again", free / 1e6)
        return True

    def release_reserve(self) -> int:
        p = self.root / ".reserve"
        try:
            n = p.stat().st_size
            p.unlink()
        except FileNotFoundError:
            return 0
        self.status.reserve_present = False
        log.warning("disk full: released the %.1f MB reserve to finalise open episodes", n / 1e6)
        return n

    def has_room(self) -> bool:
        free = self.refresh_free()
        return free >= int(self.config.min_free_mb * 1024 * 1024)

    def housekeeping(self) -> bool:
        """Re-check the disk (the daemon calls this about once a second; ``open_episode`` before it
        refuses): re-create a released reserve when there is room for it, and clear ``disk_full``
        once there is room again. Returns True when episodes may start.

        ``disk_full`` is cleared only with the reserve in place (or none configured): the reserve is
        what lets the next episode be finalised if the disk fills again. A refusal at start does not
        release the reserve, so "the reserve exists" must not mean "nothing to do" (it did, and the
        flag never cleared once space was freed)."""
        have_reserve = self.ensure_reserve() or self.config.reserve_mb <= 0
        if self.status.disk_full and have_reserve and self.has_room():
            self.status.disk_full = False
            log.info("disk space is back (%.0f MB free): recording can start again", self.status.free_bytes / 1e6)
        self.refresh_free()
        return not self.status.disk_full

    def mark_full(self, why: str) -> None:
        self.status.disk_full = True
        self.status.last_error = why
        self.release_reserve()

    # -- writing --------------------------------------------------------------------------------
    def open_episode(self, meta: dict[str, Any]) -> EpisodeWriter:
        """Start the log of a new episode (``meta`` must hold ``id``). StoreFullError when there is
        not enough free space to start one."""
        if self.readonly:
            raise PermissionError("store opened read-only")
        eid = meta["id"]
        if self.status.disk_full:
            self.housekeeping()  # space may be back since the flag was set
        if self.status.disk_full or not self.has_room():
            self.status.disk_full = True
            raise StoreFullError(errno.ENOSPC, f"not starting episode {eid}: only "
                                 f"{self.status.free_bytes / 1e6:.0f} MB free "
                                 f"(need {self.config.min_free_mb:g} MB)")
        try:
            w = EpisodeWriter(self.log_path(eid), meta, self.config.fsync_interval_s)
            self.catalog.upsert(eid, status="recording", path=self.rel(w.path), **_row_fields(meta))
        except OSError as e:
            if e.errno in FULL_ERRNOS:
                self.mark_full(str(e))
                raise StoreFullError(e.errno, str(e)) from None
            raise
        with self._lock:
            self._writers.add(w)
            self.status.open_episodes = len(self._writers)
        self._start_syncer()
        return w

    def finalize(self, w: EpisodeWriter, end: dict[str, Any], extra_meta: dict[str, Any] | None = None
                 ) -> EpisodeRow | None:
        """Finalise an open episode and index it (status ``pending`` until the filters decide).
        Returns None for an episode with no frame (its log is deleted). On a full disk the reserve
        is released and the finalisation retried once."""
        eid = w.meta["id"]
        with self._lock:
            self._writers.discard(w)
            self.status.open_episodes = len(self._writers)
        if w.frames == 0:
            w.discard()
            self.catalog.delete(eid)
            return None
        dest = self.episode_path(eid)
        try:
            fin = w.finalize(end, dest, extra_meta)
        except StoreFullError as e:
            self.mark_full(str(e))
            fin = w.finalize(end, dest, extra_meta)
        return self._index(fin, extra_meta or {})

    def recover_kept(self, episode_id: str) -> RecoveryReport | None:
        """Finalise one log the recorder kept when its finalise failed (the disk was full), now, as a
        restart would: the running daemon need not restart once space is back. None while it cannot
        be done yet (the log is missing, or writing failed again)."""
        p = self.recording_dir / f"{episode_id}{LOG_SUFFIX}"
        return self._recover_log(p) if p.exists() else None

    def _recover_log(self, p: Path) -> RecoveryReport | None:
        eid = p.stem
        dest = self.episode_path(eid)
        try:
            rec = recover_log(p, dest)
        except OSError as e:
            log.error("cannot recover %s: %s", p, e)
            return None
        meta = rec.meta
        if rec.path is None:
            p.unlink(missing_ok=True)
            fsync_dir(self.recording_dir)
            self.catalog.delete(eid)
            log.warning("episode %s: log held no frame, removed (%s)", eid, rec.note)
            return RecoveryReport(eid, 0, rec.note, rec.clean, False)
        fin = Finalized(rec.path, rec.frames, rec.bytes, rec.sha256, meta, meta.get("counts", {}))
        self._index(fin, {})
        log.warning("episode %s recovered: %s", eid, rec.note)
        return RecoveryReport(eid, rec.frames, rec.note, rec.clean, True)

    def _index(self, fin: Finalized, extra: dict[str, Any]) -> EpisodeRow:
        m = fin.meta
        end = m.get("end", {})
        reason = end.get("reason", "")
        fields = dict(
            status="pending", path=self.rel(fin.path), frames=fin.frames, bytes=fin.bytes, sha256=fin.sha256,
            duration_s=m.get("duration_s", 0.0), first_t_ns=m.get("first_t_ns"), last_t_ns=m.get("last_t_ns"),
            # Only the demonstrator's stop is a clean ending; a crash (recovered), silence, a full disk
            # or a shutdown all cut the episode short.
            end_reason=reason, interrupted=reason != "stopped" or bool(m.get("interrupted")),
            recovered=bool(m.get("recovered")),
            note="; ".join(x for x in (str(m.get("start_detail", "")),
                                       str(end.get("note", m.get("recovery_note", "")))) if x),
            ended_at=_ended_at(m, end), **_row_fields(m),
        )
        try:
            self.catalog.upsert(m["id"], **fields)
        except Exception as e:  # sqlite3.OperationalError "database or disk is full"
            if "full" in str(e).lower():
                self.mark_full(str(e))
                self.catalog.upsert(m["id"], **fields)
            else:
                raise
        row = self.catalog.get(m["id"])
        assert row is not None
        return row

    def abandon_all(self) -> None:
        """Close open logs without finalising them (they are recovered at the next start)."""
        with self._lock:
            ws, self._writers = list(self._writers), set()
        for w in ws:
            w.abandon()

    # -- syncing --------------------------------------------------------------------------------
    def _start_syncer(self) -> None:
        if self._syncer is None or not self._syncer.is_alive():
            self._syncer = threading.Thread(target=self._sync_loop, name="store-fsync", daemon=True)
            self._syncer.start()

    def _sync_loop(self) -> None:
        period = max(0.02, self.config.fsync_interval_s / 2)
        while not self._stop.wait(period):
            with self._lock:
                ws = list(self._writers)
            for w in ws:
                try:
                    w.sync_if_due()
                except OSError as e:
                    self.status.last_error = f"fsync {w.path.name}: {e.strerror or e}"
                    log.error("fsync of %s failed: %s", w.path, e)

    def sync_all(self) -> None:
        with self._lock:
            ws = list(self._writers)
        for w in ws:
            w.sync()

    # -- reading --------------------------------------------------------------------------------
    def load_episode(self, episode_id: str) -> Episode:
        row = self.catalog.get(episode_id)
        if row is None:
            raise KeyError(f"no episode {episode_id!r} in {self.root}")
        if row.status == "recording":
            raise ValueError(f"episode {episode_id} is still recording")
        return Episode.open(self.root / row.path, row=row)

    def episodes(self, **filters: Any) -> list[EpisodeRow]:
        return self.catalog.episodes(**filters)

    def verify(self, episode_id: str) -> tuple[bool, str]:
        """Check an episode file against its catalog checksum and every record's CRC (streamed: an
        episode can be gigabytes)."""
        import mmap

        row = self.catalog.get(episode_id)
        if row is None:
            return False, "not in the catalog"
        p = self.root / row.path
        try:
            if row.sha256 and file_sha256(p) != row.sha256:
                return False, "sha256 does not match the catalog"
            with open(p, "rb") as fh:
                mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        except (OSError, ValueError) as e:
            return False, f"cannot read {p}: {e}"
        try:
            buf = memoryview(mm)
            try:
                res = R.scan(buf)
                ok_index = bool(res.records) and res.records[-1].type == R.INDEX and R.read_trailer(buf) is not None
                err = res.error
                del res
            finally:
                buf.release()
        finally:
            try:
                mm.close()
            except BufferError:
                pass
        if err:
            return False, err
        if not ok_index:
            return False, "no index"
        return True, f"{row.frames} frames ok"

    # -- recovery -------------------------------------------------------------------------------
    def recover(self) -> list[RecoveryReport]:
        """Finalise every log left in recording/ by a crash, and index episode files the catalog does
        not know (a crash between the rename and the catalog write)."""
        reports = []
        for p in sorted(self.recording_dir.glob(f"*{LOG_SUFFIX}")):
            rep = self._recover_log(p)
            if rep is not None:
                reports.append(rep)
        for p in sorted(self.episodes_dir.glob(f"*{EPISODE_SUFFIX}")):
            known = self.catalog.get(p.stem)
            if known is not None and known.status != "recording":
                continue
            try:
                with Episode.open(p) as ep:
                    meta = dict(ep.meta)
            except (OSError, R.RecordError) as e:
                log.error("episode file %s is unreadable: %s", p, e)
                continue
            self._index(Finalized(p, meta["frames"], p.stat().st_size, file_sha256(p), meta), {})
            log.warning("episode %s was finalised but not in the catalog: indexed it", p.stem)
        for row in self.catalog.episodes(status="recording", finalized=False):
            if not self.log_path(row.id).exists() and not self.episode_path(row.id).exists():
                log.warning("catalog row %s has no file left; removing it", row.id)
                self.catalog.delete(row.id)
        return reports

    def pending(self) -> list[EpisodeRow]:
        """Finalised episodes that still wait for the filters' decision."""
        return self.catalog.episodes(status="pending")

    def close(self) -> None:
        self._stop.set()
        if self._syncer is not None:
            self._syncer.join(timeout=2)
        self.sync_all()
        self.catalog.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def file_sha256(path: Path, chunk: int = 8 * 1024 * 1024) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while True:
            b = fh.read(chunk)
            if not b:
                return h.hexdigest()
            h.update(b)


def _ended_at(m: dict[str, Any], end: dict[str, Any]) -> float | None:
    """When the episode ended, as wall time: its start plus its duration on the edge's monotonic
    clock, so a wall-clock step during the episode (NTP, a manual set) cannot make it end before it
    starts or last an hour; the wall clock read at the stop stays in the episode's metadata."""
    started, dur = m.get("started_at"), m.get("duration_s")
    if isinstance(started, int | float) and isinstance(dur, int | float) and dur >= 0:
        return float(started) + float(dur)
    wall = end.get("wall_time")
    return float(wall) if isinstance(wall, int | float) else None


_META_COLUMNS = ("rig", "task", "session", "scene", "operator", "partial", "guided", "started_at", "start",
                 "tool_calibration")


def _row_fields(meta: dict[str, Any]) -> dict[str, Any]:
    return {k: meta[k] for k in _META_COLUMNS if k in meta}


__all__ = ["Store", "StoreConfig", "StoreStatus", "RecoveryReport", "StoreFullError", "safe_name"]
