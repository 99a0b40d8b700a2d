"""The episode file: an append-only log of checksummed records, closed by an index.

One format serves both stages of an episode's life, so finalising never copies the JPEG bytes:

    recording/<id>.eglog   while recording: MAGIC + META + FRAME records, appended as frames arrive
    episodes/<id>.egep     after finalising: the same bytes + END + INDEX record + trailer, renamed

Layout (all integers little-endian)::

    file    = MAGIC(8) record* [trailer]
    record  = length:u32  crc32:u32  type:u8  payload[length]       crc32 covers type + payload
    trailer = index_offset:u64  TRAILER_MAGIC(8)                    only in a finalised file

Record types: META (JSON, the episode's metadata at start), FRAME (a fixed struct of the low-dim
streams followed by the wrist and head JPEG bytes exactly as they arrived), END (JSON: why and when
the episode ended), INDEX (JSON meta + an uncompressed .npz of every low-dim array and the file
offsets of every JPEG, so a reader seeks straight to frame ``i``).

A reader of an unfinished log (crash recovery) walks the records from the start and stops at the
first one that is truncated or fails its checksum; everything before it is intact by construction.
"""

from __future__ import annotations

import io
import json
import struct
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

MAGIC = b"EGOGEP1\n"
TRAILER_MAGIC = b"EGOGIDX1"
HEAD = struct.Struct("<IIB")  # payload length, crc32(type + payload), type
TRAILER = struct.Struct("<Q8s")
MAX_RECORD = 64 * 1024 * 1024  # a larger length field can only be corruption

META, FRAME, END, INDEX = 1, 2, 3, 4
TYPE_NAMES = {META: "meta", FRAME: "frame", END: "end", INDEX: "index"}

NONE_I64 = -(2**63)  # "absent" for optional integer fields

# One frame's low-dim streams. JPEG bytes follow the struct: wrist first, then head.
FRAME_STRUCT = struct.Struct(
    "<qqq"  # 0-2   index, t_ns (edge clock), recv_t_ns (workstation clock)
    "7d7d"  # 3-16  wrist pose, head pose: x y z qx qy qz qw (NaN when absent)
    "d"  # 17    gripper width, metres (NaN when absent)
    "qqq"  # 18-20 pairing_error_ns, pose_t_ns, head_image_t_ns (NONE_I64 when absent)
    "qqq"  # 21-23 clock_offset_ns, clock_uncertainty_ns, encoder_raw (NONE_I64 when absent)
    "IIB"  # 24-26 missing bit mask, buttons, flags (bit0 recording, bit1 partial)
    "IIHHHH"  # 27-32 wrist_len, head_len, wrist w, wrist h, head w, head h
)
FLAG_RECORDING, FLAG_PARTIAL = 1, 2


class RecordError(ValueError):
    """A record could not be read: truncated, bad checksum or bad framing."""


@dataclass(frozen=True)
class FrameRecord:
    """The decoded struct of one FRAME record plus where its JPEGs lie in the file."""

    index: int
    t_ns: int
    recv_t_ns: int
    wrist_pose: tuple[float, ...]
    head_pose: tuple[float, ...]
    gripper_width: float
    pairing_error_ns: int
    pose_t_ns: int
    head_image_t_ns: int
    clock_offset_ns: int
    clock_uncertainty_ns: int
    encoder_raw: int
    missing: int
    buttons: int
    flags: int
    wrist_off: int  # absolute file offset of the wrist JPEG (0 when absent)
    wrist_len: int
    head_off: int
    head_len: int
    wrist_wh: tuple[int, int]
    head_wh: tuple[int, int]


def frame_from_fields(v: tuple[Any, ...], payload_off: int) -> FrameRecord:
    """A FrameRecord from the FRAME_STRUCT values of a record whose payload starts at ``payload_off``."""
    wl, hl = v[27], v[28]
    base = payload_off + FRAME_STRUCT.size
    return FrameRecord(
        index=v[0], t_ns=v[1], recv_t_ns=v[2], wrist_pose=tuple(v[3:10]), head_pose=tuple(v[10:17]),
        gripper_width=v[17], pairing_error_ns=v[18], pose_t_ns=v[19], head_image_t_ns=v[20],
        clock_offset_ns=v[21], clock_uncertainty_ns=v[22], encoder_raw=v[23], missing=v[24], buttons=v[25],
        flags=v[26], wrist_off=base if wl else 0, wrist_len=wl, head_off=base + wl if hl else 0, head_len=hl,
        wrist_wh=(v[29], v[30]), head_wh=(v[31], v[32]),
    )


def unpack_frame(payload: bytes | memoryview, payload_off: int) -> FrameRecord:
    """Decode a FRAME payload that starts at absolute file offset ``payload_off``."""
    if len(payload) < FRAME_STRUCT.size:
        raise RecordError("frame record shorter than its fixed part")
    v = FRAME_STRUCT.unpack_from(payload, 0)
    if FRAME_STRUCT.size + v[27] + v[28] != len(payload):
        raise RecordError("frame record length does not match its JPEG lengths")
    return frame_from_fields(v, payload_off)


def record_head(rtype: int, payload_parts: list[bytes | memoryview]) -> bytes:
    """The 9-byte head of a record whose payload is the concatenation of ``payload_parts``."""
    crc = zlib.crc32(bytes((rtype,)))
    n = 0
    for p in payload_parts:
        crc = zlib.crc32(p, crc)
        n += len(p)
    if n > MAX_RECORD:
        raise ValueError(f"record of {n} bytes exceeds {MAX_RECORD}")
    return HEAD.pack(n, crc, rtype)


def json_payload(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


@dataclass(frozen=True)
class Record:
    type: int
    offset: int  # of the record head
    payload_off: int
    payload: memoryview

    @property
    def end(self) -> int:
        return self.payload_off + len(self.payload)

    def json(self) -> Any:
        return json.loads(bytes(self.payload))


def read_record(buf: memoryview, off: int) -> Record:
    """The record at ``off`` in ``buf``, checked. Raises RecordError when truncated or corrupt."""
    if off + HEAD.size > len(buf):
        raise RecordError(f"truncated record head at byte {off}")
    n, crc, rtype = HEAD.unpack_from(buf, off)
    if n > MAX_RECORD:
        raise RecordError(f"implausible record length {n} at byte {off}")
    start = off + HEAD.size
    if start + n > len(buf):
        raise RecordError(f"truncated record at byte {off}: needs {n} bytes, {len(buf) - start} left")
    payload = buf[start:start + n]
    if zlib.crc32(payload, zlib.crc32(bytes((rtype,)))) != crc:
        raise RecordError(f"checksum mismatch in the {TYPE_NAMES.get(rtype, rtype)} record at byte {off}")
    if rtype not in TYPE_NAMES:
        raise RecordError(f"unknown record type {rtype} at byte {off}")
    return Record(rtype, off, start, payload)


@dataclass
class ScanResult:
    records: list[Record]
    good_end: int  # byte offset just past the last good record
    error: str = ""  # why the scan stopped early ("" when it reached the end cleanly)


def scan(buf: memoryview, stop_at_index: bool = True) -> ScanResult:
    """Walk records from the start; stop at the first bad one (reported in ``error``)."""
    if len(buf) < len(MAGIC) or bytes(buf[: len(MAGIC)]) != MAGIC:
        return ScanResult([], 0, "not an episode log (bad magic)")
    off = len(MAGIC)
    out: list[Record] = []
    n = len(buf)
    while off < n:
        try:
            r = read_record(buf, off)
        except RecordError as e:
            return ScanResult(out, off, str(e))
        out.append(r)
        off = r.end
        if stop_at_index and r.type == INDEX:
            break
    return ScanResult(out, off, "")


# ---- the INDEX record -------------------------------------------------------------------------

def pack_index(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> bytes:
    bio = io.BytesIO()
    np.savez(bio, **arrays)  # type: ignore[arg-type]  # numpy's stub matches **arrays to allow_pickle too
    # (uncompressed: the arrays are small and loading must be quick)
    mj = json_payload(meta)
    return struct.pack("<I", len(mj)) + mj + bio.getvalue()


def unpack_index(payload: memoryview) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    if len(payload) < 4:
        raise RecordError("index record too short")
    (mlen,) = struct.unpack_from("<I", payload, 0)
    if 4 + mlen > len(payload):
        raise RecordError("index record meta overruns the record")
    meta = json.loads(bytes(payload[4:4 + mlen]))
    with np.load(io.BytesIO(bytes(payload[4 + mlen:])), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return meta, arrays


def read_trailer(buf: memoryview) -> int | None:
    """Offset of the INDEX record if ``buf`` ends with a valid trailer, else None."""
    if len(buf) < len(MAGIC) + TRAILER.size:
        return None
    off, magic = TRAILER.unpack_from(buf, len(buf) - TRAILER.size)
    if magic != TRAILER_MAGIC or off >= len(buf) - TRAILER.size:
        return None
    return int(off)


def read_index(mm: Any) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Meta and arrays of a finalised file from an mmap (or bytes), through its trailer. Copies only
    the index record, so no buffer export outlives the call."""
    size = len(mm)
    if size < len(MAGIC) + TRAILER.size or bytes(mm[: len(MAGIC)]) != MAGIC:
        raise RecordError("not an episode file (bad magic)")
    off, magic = TRAILER.unpack(bytes(mm[size - TRAILER.size:size]))
    if magic != TRAILER_MAGIC or off + HEAD.size > size - TRAILER.size:
        raise RecordError("not a finalised episode (no index trailer)")
    head = bytes(mm[off:off + HEAD.size])
    n = HEAD.unpack(head)[0]
    if off + HEAD.size + n > size - TRAILER.size:
        raise RecordError("index record overruns the file")
    rec = read_record(memoryview(head + bytes(mm[off + HEAD.size:off + HEAD.size + n])), 0)
    if rec.type != INDEX:
        raise RecordError("the trailer does not point at the index record")
    return unpack_index(rec.payload)


# ---- from frame records to the arrays of the INDEX record -------------------------------------

_I64_FIELDS = ("index", "t_ns", "recv_t_ns", "pairing_error_ns", "pose_t_ns", "head_image_t_ns",
               "clock_offset_ns", "clock_uncertainty_ns", "encoder_raw")


def build_arrays(frames: list[FrameRecord]) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """Arrays for the INDEX record: frames sorted by capture time, exact duplicates dropped.

    Frames are appended in arrival order, so a frame that arrived late sits later in the log; the
    index puts it in capture order without moving any bytes. Returns the arrays and counts of what
    was reordered and dropped.
    """
    n0 = len(frames)
    order = sorted(range(n0), key=lambda i: (frames[i].t_ns, frames[i].index, i))
    late, newest = 0, None  # frames that arrived after one captured later than them
    seen_arrival: set[tuple[int, int]] = set()
    for f in frames:
        k = (f.index, f.t_ns)
        if k in seen_arrival:
            continue
        seen_arrival.add(k)
        if newest is not None and f.t_ns < newest:
            late += 1
        newest = f.t_ns if newest is None else max(newest, f.t_ns)
    keep: list[FrameRecord] = []
    seen: set[tuple[int, int]] = set()
    for i in order:
        f = frames[i]
        k = (f.index, f.t_ns)
        if k in seen:
            continue
        seen.add(k)
        keep.append(f)
    n = len(keep)
    a: dict[str, np.ndarray] = {k: np.fromiter((getattr(f, k) for f in keep), np.int64, n) for k in _I64_FIELDS}
    a["wrist_pose"] = np.array([f.wrist_pose for f in keep], np.float64).reshape(n, 7)
    a["head_pose"] = np.array([f.head_pose for f in keep], np.float64).reshape(n, 7)
    a["gripper_width"] = np.fromiter((f.gripper_width for f in keep), np.float64, n)
    a["missing"] = np.fromiter((f.missing for f in keep), np.uint32, n)
    a["buttons"] = np.fromiter((f.buttons for f in keep), np.uint32, n)
    a["flags"] = np.fromiter((f.flags for f in keep), np.uint8, n)
    a["wrist_off"] = np.fromiter((f.wrist_off for f in keep), np.uint64, n)
    a["wrist_len"] = np.fromiter((f.wrist_len for f in keep), np.uint32, n)
    a["head_off"] = np.fromiter((f.head_off for f in keep), np.uint64, n)
    a["head_len"] = np.fromiter((f.head_len for f in keep), np.uint32, n)
    a["wrist_wh"] = np.array([f.wrist_wh for f in keep], np.uint16).reshape(n, 2)
    a["head_wh"] = np.array([f.head_wh for f in keep], np.uint16).reshape(n, 2)
    return a, {"frames_in_log": n0, "duplicates": n0 - n, "reordered": late}
