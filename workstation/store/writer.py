"""Writing one episode: append frames to its log, finalise it atomically, or recover it after a crash.

Every frame goes to the kernel as soon as it is appended (one ``writev`` per frame, no user-space
buffer), so a killed process loses nothing that ``append`` returned from; ``fsync`` runs at least
every ``fsync_interval_s`` (from the store's syncer thread) so a power cut loses at most that much.

A write that fails half-way (disk full, quota, file-size limit) is cut back to the last whole record
with ``ftruncate`` before ``StoreFullError`` is raised, so the log stays a clean prefix and can still be
finalised.
"""

from __future__ import annotations

import errno
import hashlib
import logging
import math
import mmap
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.protocol import EdgeFrame, Missing
from egoguide.workstation.store import records as R

log = logging.getLogger(__name__)

FULL_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}
_NAN7 = (math.nan,) * 7


class StoreFullError(OSError):
    """The disk (or quota, or file-size limit) is full: recording must stop."""


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def derived_missing(f: EdgeFrame) -> int:
    """The frame's own ``missing`` bits plus a bit for every field that is simply absent."""
    m = int(f.missing)
    if f.wrist_image is None:
        m |= Missing.WRIST_IMAGE
    if f.head_image is None:
        m |= Missing.HEAD_IMAGE
    if f.wrist_pose is None:
        m |= Missing.WRIST_POSE
    if f.head_pose is None:
        m |= Missing.HEAD_POSE
    if f.gripper_width_m is None:
        m |= Missing.GRIPPER
    return m


def _opt(v: int | None) -> int:
    return R.NONE_I64 if v is None else int(v)


def _pose(p: Any) -> tuple[float, ...]:
    return _NAN7 if p is None else (*p.position, *p.orientation)


@dataclass
class Finalized:
    path: Path
    frames: int
    bytes: int
    sha256: str
    meta: dict[str, Any]
    counts: dict[str, int] = field(default_factory=dict)


class EpisodeWriter:
    """The open log of one episode. Thread-safe: the ingest thread appends, the syncer fsyncs."""

    def __init__(self, path: Path, meta: dict[str, Any], fsync_interval_s: float = 0.5) -> None:
        self.path = Path(path)
        self.meta = dict(meta)
        self.fsync_interval_s = fsync_interval_s
        self._lock = threading.Lock()
        self._frames: list[R.FrameRecord] = []
        self._hash = hashlib.sha256()
        self._dirty = False
        self._last_sync = time.monotonic()
        self.closed = False
        self.bytes_written = 0
        self.fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
        self.offset = 0
        try:
            self._write([R.MAGIC])
            self._record(R.META, [R.json_payload(self.meta)])
            os.fsync(self.fd)
            fsync_dir(self.path.parent)
        except BaseException:
            os.close(self.fd)
            self.path.unlink(missing_ok=True)
            raise

    @classmethod
    def reopen(cls, path: Path, meta: dict[str, Any], good_end: int, frames: list[R.FrameRecord],
               prefix_hash: Any) -> EpisodeWriter:
        """An existing log cut back to ``good_end`` (``prefix_hash``: sha256 of those bytes), open for
        appending."""
        w = cls.__new__(cls)
        w.path, w.meta, w.fsync_interval_s = Path(path), dict(meta), 0.5
        w._lock, w._frames, w._hash = threading.Lock(), list(frames), prefix_hash
        w._dirty, w._last_sync, w.closed, w.bytes_written = False, time.monotonic(), False, 0
        w.fd = os.open(path, os.O_WRONLY | os.O_CLOEXEC)
        os.ftruncate(w.fd, good_end)
        os.lseek(w.fd, good_end, os.SEEK_SET)
        w.offset = good_end
        return w

    # -- low level ----------------------------------------------------------------------------
    def _write(self, parts: list[bytes | memoryview]) -> None:
        """Write all of ``parts`` at the current offset or nothing (cut back on failure)."""
        start = self.offset
        total = sum(len(p) for p in parts)
        done = 0
        try:
            while done < total:
                if done == 0:
                    n = os.writev(self.fd, parts)
                else:  # a short write: send the rest
                    rest = b"".join(bytes(p) for p in parts)[done:]
                    n = os.write(self.fd, rest)
                if n == 0:
                    raise StoreFullError(errno.ENOSPC, "no progress writing the episode log")
                done += n
        except OSError as e:
            self._cut_back(start)
            if isinstance(e, StoreFullError) or e.errno in FULL_ERRNOS:
                raise StoreFullError(e.errno or errno.ENOSPC, f"disk full writing {self.path.name}: "
                                     f"{e.strerror or e}") from None
            raise
        self.offset = start + total
        for p in parts:
            self._hash.update(p)
        self.bytes_written += total
        self._dirty = True

    def _cut_back(self, start: int) -> None:
        try:
            os.ftruncate(self.fd, start)
            os.lseek(self.fd, start, os.SEEK_SET)
        except OSError as e:  # nothing more we can do; the reader stops at the bad record anyway
            log.error("could not cut %s back to %d bytes: %s", self.path, start, e)

    def _record(self, rtype: int, parts: list[bytes | memoryview]) -> int:
        off = self.offset
        self._write([R.record_head(rtype, parts), *parts])
        return off

    # -- frames ---------------------------------------------------------------------------------
    def append(self, f: EdgeFrame, recv_t_ns: int) -> R.FrameRecord:
        """Append one frame; returns its record. Raises StoreFullError when the disk is full."""
        w = f.wrist_image.data if f.wrist_image is not None else b""
        h = f.head_image.data if f.head_image is not None else b""
        wi, hi = f.wrist_image, f.head_image
        flags = (R.FLAG_RECORDING if f.recording else 0) | (R.FLAG_PARTIAL if f.partial else 0)
        fields = (
            int(f.index), int(f.t_ns), int(recv_t_ns), *_pose(f.wrist_pose), *_pose(f.head_pose),
            math.nan if f.gripper_width_m is None else float(f.gripper_width_m),
            _opt(f.pairing_error_ns), _opt(f.pose_t_ns), _opt(f.head_image_t_ns),
            int(f.clock_offset_ns), int(f.clock_uncertainty_ns), _opt(f.encoder_raw),
            derived_missing(f) & 0xFFFFFFFF, int(f.buttons) & 0xFFFFFFFF, flags, len(w), len(h),
            wi.width if wi is not None else 0, wi.height if wi is not None else 0,
            hi.width if hi is not None else 0, hi.height if hi is not None else 0,
        )
        parts: list[bytes | memoryview] = [R.FRAME_STRUCT.pack(*fields)]
        if w:
            parts.append(w)
        if h:
            parts.append(h)
        with self._lock:
            if self.closed:
                raise ValueError("episode log is closed")
            off = self._record(R.FRAME, parts)
            rec = R.frame_from_fields(fields, off + R.HEAD.size)
            self._frames.append(rec)
            return rec

    @property
    def frames(self) -> int:
        return len(self._frames)

    def sync(self) -> None:
        with self._lock:
            if self.closed or not self._dirty:
                return
            os.fsync(self.fd)
            self._dirty = False
            self._last_sync = time.monotonic()

    def sync_if_due(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if self._dirty and now - self._last_sync >= self.fsync_interval_s:
            self.sync()

    # -- finishing ------------------------------------------------------------------------------
    def finalize(self, end: dict[str, Any], dest: Path, extra_meta: dict[str, Any] | None = None) -> Finalized:
        """Close the log with END + INDEX + trailer, fsync, rename to ``dest``. Retryable: a failure
        leaves the log as it was before the call (StoreFullError when the disk is full)."""
        with self._lock:
            if self.closed:
                raise ValueError("episode log is already closed")
            start, hash_before, nbytes = self.offset, self._hash.copy(), self.bytes_written
            try:
                final = close_log(self, self._frames, end, extra_meta or {})
                os.fsync(self.fd)
            except BaseException:
                self._cut_back(start)
                self.offset, self._hash, self.bytes_written = start, hash_before, nbytes
                raise
            os.close(self.fd)
            self.closed = True
            os.replace(self.path, dest)
            fsync_dir(dest.parent)
            if dest.parent != self.path.parent:
                fsync_dir(self.path.parent)
            return Finalized(dest, final["frames"], self.offset, self._hash.hexdigest(), final, final["counts"])

    def abandon(self) -> None:
        """Close without finalising (the log stays for recovery at the next start)."""
        with self._lock:
            if not self.closed:
                self.closed = True
                os.close(self.fd)

    def discard(self) -> None:
        """Close and delete the log (an episode that ended with no frames)."""
        self.abandon()
        self.path.unlink(missing_ok=True)
        fsync_dir(self.path.parent)


def summary(arrays: dict[str, Any]) -> dict[str, Any]:
    t = arrays["t_ns"]
    n = len(t)
    if n == 0:
        return {"frames": 0, "first_t_ns": None, "last_t_ns": None, "duration_s": 0.0}
    span = int(t[-1] - t[0])
    step = float(np.median(np.diff(t))) if n > 1 else 0.0
    # Duration as the time the frames cover (N frames at 20 Hz = N/20 s), as in the paper's table.
    return {"frames": n, "first_t_ns": int(t[0]), "last_t_ns": int(t[-1]), "duration_s": (span + step) / 1e9}


def close_log(w: EpisodeWriter, frames: list[R.FrameRecord], end: dict[str, Any],
              extra_meta: dict[str, Any]) -> dict[str, Any]:
    """Append END, INDEX and the trailer to an open log. Returns the final metadata."""
    arrays, counts = R.build_arrays(frames)
    final = {**w.meta, **extra_meta, "end": end, "counts": counts, "format": 1, **summary(arrays)}
    w._record(R.END, [R.json_payload(end)])
    idx_off = w._record(R.INDEX, [R.pack_index(final, arrays)])
    w._write([R.TRAILER.pack(idx_off, R.TRAILER_MAGIC)])
    return final


@dataclass
class Recovered:
    path: Path | None  # the finalised episode, None when the log held no frame
    frames: int
    note: str  # what recovery found, for the catalog and the log
    clean: bool  # True when the log ended on a whole record
    meta: dict[str, Any]
    sha256: str = ""
    bytes: int = 0
    discarded_bytes: int = 0


def _read_log(path: Path) -> dict[str, Any]:
    """Scan a log through a read-only memory map (a long episode is gigabytes: never read it whole).
    Returns plain values only, so no view into the map outlives the call."""
    out: dict[str, Any] = {"size": 0, "final_meta": None, "meta": {}, "frames": [], "bad_frames": 0,
                           "good_end": 0, "error": "empty file", "hash": hashlib.sha256()}
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        out["size"] = size
        if size == 0:
            return out
        mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    try:
        buf = memoryview(mm)
        try:
            if R.read_trailer(buf) is not None:  # finalised but not yet renamed when we stopped
                res = R.scan(buf)
                if res.records and res.records[-1].type == R.INDEX:
                    out["final_meta"], _ = R.unpack_index(res.records[-1].payload)
                    _hash_range(out["hash"], buf, size)
                    out["good_end"], out["error"] = size, ""
                    del res
                    return out
                del res
            res = R.scan(buf, stop_at_index=False)
            r = None
            for r in res.records:
                if r.type == R.META and not out["meta"]:
                    out["meta"] = r.json()
                elif r.type == R.FRAME:
                    try:
                        out["frames"].append(R.unpack_frame(r.payload, r.payload_off))
                    except R.RecordError:
                        out["bad_frames"] += 1
            out["good_end"], out["error"] = res.good_end, res.error
            del res, r
            _hash_range(out["hash"], buf, out["good_end"])
        finally:
            buf.release()
    finally:
        try:
            mm.close()
        except BufferError:  # a view is still referenced somewhere; the GC closes the map later
            pass
    return out


def _hash_range(h: Any, buf: memoryview, end: int, step: int = 8 * 1024 * 1024) -> None:
    for a in range(0, end, step):
        with buf[a:min(a + step, end)] as part:
            h.update(part)


def recover_log(path: Path, dest: Path, now_wall: float | None = None) -> Recovered:
    """Turn an unfinished log into a finalised episode marked recovered.

    Records are taken up to the first one that is truncated or fails its checksum; the rest of the
    file is cut off (its size is reported) and the note says where and why recovery stopped.
    """
    path = Path(path)
    scan = _read_log(path)
    size = scan["size"]
    if scan["final_meta"] is not None:
        meta = scan["final_meta"]
        os.replace(path, dest)
        fsync_dir(dest.parent)
        return Recovered(dest, meta["frames"], "log was finalised; completed the rename", True, meta,
                         scan["hash"].hexdigest(), size)
    meta = scan["meta"] or {"id": path.stem}
    frames: list[R.FrameRecord] = scan["frames"]
    good_end, error = scan["good_end"], scan["error"]
    if error:
        note = (f"recovered {len(frames)} frames; {error}: recovery stops at the last good record "
                f"(byte {good_end} of {size}, {size - good_end} bytes dropped)")
    else:
        note = f"recovered {len(frames)} frames; the log ended on a whole record"
    if scan["bad_frames"]:
        note += f"; {scan['bad_frames']} malformed frame records skipped"
    if not frames:
        return Recovered(None, 0, note, not error, meta, discarded_bytes=size - good_end)
    w = EpisodeWriter.reopen(path, meta, good_end, frames, scan["hash"])
    try:
        end = {"reason": "recovered", "note": note, "wall_time": now_wall if now_wall is not None else time.time()}
        final = close_log(w, frames, end, {"recovered": True, "recovery_note": note})
        os.fsync(w.fd)
    finally:
        w.abandon()
    os.replace(path, dest)
    fsync_dir(dest.parent)
    fsync_dir(path.parent)
    return Recovered(dest, final["frames"], note, not error, final, w._hash.hexdigest(), w.offset,
                     size - good_end)
