"""The v1 envelope: a msgpack map with a fixed key order and an optional trailing HMAC-SHA256 tag.

    {"v": [1, 0], "type": "EdgeFrame", "src": "edge-01", "epoch": 1718000000000000, "seq": 42,
     "t": 1700000000000000000, "clk": "edge", "body": {...}, "tag": <32 bytes>}

The tag, when present, is the last entry and covers every byte of the encoding before the 32 tag
bytes (SPEC.md §3). A sender computes it in one pass; a receiver with a key checks it *before* it
parses anything, so unauthenticated bytes never reach msgpack.

``decode``/``decode_envelope`` raise ``ProtocolError`` (a subclass per cause, see errors.py) for every
bad input and nothing else: msgpack's own exceptions, Unicode errors, stack-depth errors and anything
else it may raise are wrapped.
"""

from __future__ import annotations

import hashlib
import hmac
import operator
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any

import msgpack

from egoguide.protocol.errors import (
    AuthError,
    FieldError,
    OversizeError,
    ProtocolError,
    TruncatedError,
    UnknownTypeError,
    VersionError,
)
from egoguide.protocol.limits import DEFAULT_LIMITS, Limits
from egoguide.protocol.messages import MESSAGE_TYPES
from egoguide.protocol.schema import BLOB_PLACEHOLDER
from egoguide.protocol.structure import first_error

PROTOCOL_MAJOR = 1
PROTOCOL_MINOR = 0
SPEC_VERSION = f"{PROTOCOL_MAJOR}.{PROTOCOL_MINOR}"
TAG_LEN = 32
TAG_PREFIX = b"\xa3tag\xc4\x20"  # fixstr "tag", then the bin8 header of a 32-byte value
ENVELOPE_KEYS = ("v", "type", "src", "epoch", "seq", "t", "clk", "body")
_ENVELOPE_GET = operator.itemgetter(*ENVELOPE_KEYS)
_V_CURRENT = (PROTOCOL_MAJOR, PROTOCOL_MINOR)  # msgpack packs a tuple as an array; a constant allocates nothing
_VERSIONS = {m: (PROTOCOL_MAJOR, m) for m in range(16)}
# Any: the codec functions messages.message attaches to each class are not in its type.
_TYPES: dict[str, Any] = MESSAGE_TYPES  # (msgpack yields ints >= -2^63, so t needs only its upper bound checked)
_MAX_ID = 9223372036854775807  # seq and epoch: 0 .. 2^63-1 (C#: long, never negative)
_INT64_MIN = -9223372036854775808
_new = object.__new__
_setattr = object.__setattr__
_sha256 = hashlib.sha256
_hmac_digest = hmac.digest
_compare = hmac.compare_digest
_unpackb = msgpack.unpackb


@dataclass(frozen=True, slots=True)
class Envelope:
    """One decoded message with its envelope fields."""

    msg: Any
    sender: str
    seq: int
    t_ns: int
    clock: str
    epoch: int = 0
    version: tuple[int, int] = (PROTOCOL_MAJOR, PROTOCOL_MINOR)
    authenticated: bool = False
    size: int = 0

    @property
    def type(self) -> str:
        t: str = self.msg.TYPE
        return t


def _key_bytes(key: bytes | bytearray | str | None) -> bytes | None:
    """The key as bytes: ``bytes``/``bytearray`` are the raw key; a ``str`` is the key in hex (what a key
    file holds, SPEC.md §3.2), never its characters' bytes. None or empty: no key."""
    if key is None or len(key) == 0:
        return None
    if isinstance(key, str):
        try:
            return bytes.fromhex(key.strip())
        except ValueError:
            raise ValueError("a key given as str must be hex digits (pass bytes for a raw key)") from None
    return bytes(key)


# One Packer per thread: reusing it saves about half a microsecond per message over msgpack.packb.
_local = threading.local()


def _packer() -> msgpack.Packer:
    try:
        return _local.packer
    except AttributeError:
        _local.packer = msgpack.Packer(use_bin_type=True)
        return _local.packer


def _pack(env: dict[str, Any]) -> bytes:
    """Pack with this thread's Packer; an integer msgpack cannot hold (beyond int64/uint64) is a FieldError."""
    try:
        packed: bytes = _packer().pack(env)  # (msgpack has no type hints: Any)
        return packed
    except OverflowError:
        raise FieldError("an integer field is outside the int64 range") from None


def _bad_envelope(sender: Any, seq: Any, t: Any, clock: Any, epoch: Any, minor: Any) -> FieldError:
    if type(sender) is not str:
        return FieldError("envelope: sender must be a string")
    if type(clock) is not str:
        return FieldError("envelope: clock must be a string")
    if type(seq) is not int or not (0 <= seq <= _MAX_ID):
        return FieldError(f"envelope: seq must be an integer in 0..2^63-1, got {seq!r}")
    if type(epoch) is not int or not (0 <= epoch <= _MAX_ID):
        return FieldError(f"envelope: epoch must be an integer in 0..2^63-1, got {epoch!r}")
    if type(minor) is not int or not (0 <= minor <= 255):
        return FieldError(f"envelope: minor version must be in 0..255, got {minor!r}")
    return FieldError(f"envelope: t must be int64 nanoseconds, got {t!r}")


def encode(
    msg: Any,
    key: bytes | str | None = None,
    *,
    sender: str = "",
    seq: int = 0,
    t_ns: int | None = None,
    clock: str = "",
    epoch: int = 0,
    minor: int = PROTOCOL_MINOR,
    validate: bool = False,
) -> bytes:
    """Encode ``msg`` in an envelope. With ``key``, append an HMAC-SHA256 tag.

    Raises ``TypeError`` for an object that is not a protocol message, and a ``ProtocolError`` subclass
    for what it checks: NaN/inf in floats and poses, non-unit quaternions, enumerations and ranges, and
    any value msgpack cannot represent (numpy scalars are converted). With ``validate=True`` it runs
    every check a receiver runs except the size limits: the type of every field and each image's size
    against its JPEG header too. Those are off by default because they cost as much as the rest of the
    encode, and the receiver makes them anyway (an invalid message is refused there, never misread).
    """
    try:
        to_wire = msg._to_wire_checked if validate else msg._to_wire
        tname = msg.TYPE
    except AttributeError:
        raise TypeError(f"{type(msg).__name__} is not a protocol message") from None
    if t_ns is None:
        t_ns = time.time_ns()
    if not (type(sender) is str and type(clock) is str and type(seq) is int and type(t_ns) is int
            and type(epoch) is int and type(minor) is int and 0 <= seq <= _MAX_ID and 0 <= epoch <= _MAX_ID
            and _INT64_MIN <= t_ns <= _MAX_ID and 0 <= minor <= 255):
        raise _bad_envelope(sender, seq, t_ns, clock, epoch, minor)
    blobs: list[bytes] = []
    packed: bytes
    env = {"v": _V_CURRENT if minor == PROTOCOL_MINOR else (PROTOCOL_MAJOR, minor), "type": tname,
           "src": sender, "epoch": epoch, "seq": seq, "t": t_ns, "clk": clock, "body": None}
    k = None if key is None or not key else _key_bytes(key)
    if k is not None:
        env["tag"] = _TAG_PLACEHOLDER
    try:
        env["body"] = to_wire(msg, blobs)
        packed = _local.packer.pack(env)
    except (TypeError, ValueError, OverflowError, AttributeError):
        # No Packer in this thread yet, or a value the lean encoder passed through that msgpack cannot
        # represent (a numpy scalar, a wrong type): the checking encoder converts it or says what is wrong.
        blobs = []
        env["body"] = msg._to_wire_checked(msg, blobs)
        packed = _pack(env)
    if not blobs:
        if k is None:
            return packed
        chunks = [packed]
    else:
        spliced = _splice(packed, blobs)
        if spliced is None:  # the placeholder turned up elsewhere too: pack the plain body instead
            env["body"] = msg._to_body(msg)
            spliced = [_pack(env)]
        if k is None:
            return b"".join(spliced)
        chunks = spliced
    # The tag covers every byte before its own 32; feed the chunks to the HMAC without joining them.
    chunks[-1] = chunks[-1][:-TAG_LEN]
    h = hmac.new(k, None, _sha256)
    for c in chunks:
        h.update(c)
    chunks.append(h.digest())
    return b"".join(chunks)


_TAG_PLACEHOLDER = bytes(TAG_LEN)
_BLOB_MARK = b"\xc4\x10" + BLOB_PLACEHOLDER  # how msgpack packs the placeholder (bin8, 16 bytes)


_BIN16 = struct.Struct(">BH").pack
_BIN32 = struct.Struct(">BI").pack


def _splice(packed: bytes, blobs: list[bytes]) -> list[bytes] | None:
    """Replace each packed placeholder by the bin header and bytes of its blob, in order.

    The pieces are joined once by the caller, so each large byte string is copied once instead of
    twice (into msgpack's buffer, then out of it). None if the placeholder count does not match (it
    also occurs in some other value), in which case the caller packs the plain body instead.
    """
    parts = packed.split(_BLOB_MARK)
    if len(parts) != len(blobs) + 1:
        return None
    i = 1
    for blob in blobs:  # blobs are >= BLOB_MIN (2 KiB) long: bin16 or bin32. In place, no new lists.
        n = len(blob)
        parts.insert(i, _BIN16(0xC5, n) if n < 0x10000 else _BIN32(0xC6, n))
        parts.insert(i + 1, blob)
        i += 3
    return parts


def _no_ext(code: int, data: bytes) -> Any:
    raise FieldError(f"msgpack extension type {code} is not used by this protocol")


def _unpack_error(e: Exception, data: bytes, limits: Limits) -> ProtocolError:
    """Map whatever msgpack raised to the ProtocolError subclass for its cause."""
    n = len(data)
    # The order of the checks is SPEC.md §10.1's (the first problem in byte order), not msgpack's.
    found = first_error(data, limits)
    if found is not None:
        return found
    if isinstance(e, ProtocolError):
        return e
    if isinstance(e, msgpack.ExtraData):
        return ProtocolError("trailing bytes after the message")
    text = str(e)
    if isinstance(e, ValueError):
        if "incomplete" in text or "insufficient" in text:
            return TruncatedError(f"truncated message ({n} bytes)")
        if "exceeds max_" in text:
            # "<declared> exceeds max_<kind>_len(<cap>)". Bins, extensions and (within the configured
            # caps) arrays and maps are capped at the message length: declaring more than the message
            # holds means it was cut short. Beyond the configured caps it is an oversize value.
            declared, _, rest = text.partition(" exceeds max_")
            kind = rest.split("_", 1)[0]
            cap = {"array": limits.max_list, "map": limits.max_map, "str": 0}.get(kind)
            try:
                big = int(declared)
            except ValueError:
                big = 0
            if cap is None or (kind != "str" and big <= cap):
                return TruncatedError(f"truncated message: a {kind} declares {big} but the message has {n} bytes")
            return OversizeError(f"a value exceeds its limit: {text[:200]}")
    # msgpack documents that unpack may raise other types too (FormatError, StackError, TypeError,
    # UnicodeDecodeError, ...): all of them mean bad input.
    return ProtocolError(f"malformed msgpack: {type(e).__name__}: {text[:200]}")


def _map_count(data: bytes) -> int:
    """The entry count the first byte(s) declare, or -1 if ``data`` does not start with a map."""
    b0 = data[0]
    if 0x80 <= b0 <= 0x8F:
        return b0 & 0x0F
    if b0 == 0xDE and len(data) >= 3:
        return (data[1] << 8) | data[2]
    if b0 == 0xDF and len(data) >= 5:
        return int.from_bytes(data[1:5], "big")
    return -1


def _envelope_error(env: dict[str, Any], data: bytes, limits: Limits) -> ProtocolError | None:
    """Why the fast-path test refused ``env``, or None if it is acceptable after all (slow path)."""
    v = env.get("v")
    if type(v) is not list or len(v) != 2 or type(v[0]) is not int or type(v[1]) is not int \
            or v[0] < 0 or v[1] < 0:
        return VersionError("envelope: missing or malformed version 'v' (expected [major, minor])")
    if v[0] != PROTOCOL_MAJOR:
        return VersionError(
            f"protocol major version {v[0]} is not supported (this side speaks {SPEC_VERSION})")
    for k in ENVELOPE_KEYS:
        if k not in env:
            return FieldError(f"envelope: missing required key {k!r}")
    tname = env["type"]
    if type(tname) is not str:
        return FieldError("envelope: type must be a string")
    if tname not in MESSAGE_TYPES:
        return UnknownTypeError(f"unknown message type {tname[:64]!r}")
    src, clk, seq, epoch, t = env["src"], env["clk"], env["seq"], env["epoch"], env["t"]
    if type(src) is not str:
        return FieldError("envelope: src (sender id) must be a string")
    if len(src.encode()) > limits.max_sender_id:
        return OversizeError(f"envelope: sender id of {len(src.encode())} bytes > limit {limits.max_sender_id}")
    if type(clk) is not str:
        return FieldError("envelope: clk (clock id) must be a string")
    if len(clk.encode()) > limits.max_sender_id:
        return OversizeError(f"envelope: clock id of {len(clk.encode())} bytes > limit {limits.max_sender_id}")
    if type(seq) is not int or not (0 <= seq <= _MAX_ID):
        return FieldError("envelope: seq must be an integer in 0..2^63-1")
    if type(epoch) is not int or not (0 <= epoch <= _MAX_ID):
        return FieldError("envelope: epoch must be an integer in 0..2^63-1")
    if type(t) is not int or not (_INT64_MIN <= t <= _MAX_ID):
        return FieldError("envelope: t must be int64 nanoseconds")
    if _map_count(data) != len(env):
        return FieldError("envelope: duplicate keys")
    return None  # e.g. a map16 envelope (more than 15 entries: a newer minor version's extra keys)


class _EnvelopeBuilder:
    """Same slots as Envelope without the frozen __setattr__ (see types._ImageBuilder)."""

    __slots__ = ("msg", "sender", "seq", "t_ns", "clock", "epoch", "version", "authenticated", "size")


def decode_envelope(
    data: bytes | bytearray | memoryview, key: bytes | str | None = None, limits: Limits = DEFAULT_LIMITS,
    *, _msg_only: bool = False,
) -> Envelope:
    """Decode and validate one message. Raises ``ProtocolError`` (a subclass per cause) on bad input.

    With ``key``, the message must carry a valid tag (checked before parsing). Without one, a tag that
    is present is checked for form only and ``authenticated`` is False. (``_msg_only`` is how ``decode``
    skips building the Envelope.)
    """
    if type(data) is not bytes:
        if not isinstance(data, bytearray | memoryview):
            raise TypeError(f"decode needs bytes, got {type(data).__name__}")
        data = bytes(data)
    n = len(data)
    if n == 0:
        raise TruncatedError("empty message")
    if n > limits.max_message_bytes:
        raise OversizeError(f"message of {n} bytes > limit {limits.max_message_bytes}")
    authenticated = False
    if key is not None:
        k = _key_bytes(key)
        if k is not None:
            if n < TAG_LEN + 7 or data[-TAG_LEN - 6:-TAG_LEN] != TAG_PREFIX:
                raise AuthError("envelope: missing HMAC tag but a key is configured")
            if not _compare(_hmac_digest(k, memoryview(data)[:-TAG_LEN], "sha256"), data[-TAG_LEN:]):
                raise AuthError("envelope: bad HMAC tag (wrong key or altered message)")
            authenticated = True
    # A declared array/map length makes msgpack pre-allocate, so it is capped by the bytes present too.
    al, ml = limits.max_list, limits.max_map
    try:
        env = _unpackb(data, raw=False, strict_map_key=True, max_str_len=limits.max_string,
                       max_bin_len=n, max_array_len=al if al < n else n, max_map_len=ml if ml < n else n,
                       max_ext_len=n, ext_hook=_no_ext)
    except Exception as e:  # every failure of msgpack is bad input
        raise _unpack_error(e, data, limits) from None
    if type(env) is not dict:
        raise ProtocolError(f"envelope is not a map (got {type(env).__name__})")
    # Fast path: one combined test of a well-formed envelope; _envelope_error explains a refusal.
    try:
        v = env["v"]
        tname = env["type"]
        src = env["src"]
        epoch = env["epoch"]
        seq = env["seq"]
        t = env["t"]
        clk = env["clk"]
        body = env["body"]
        cls = _TYPES.get(tname) if type(tname) is str else None
    except KeyError:
        cls = None
    ms = limits.max_sender_id
    if not (cls is not None and type(v) is list and len(v) == 2 and v[0] == 1 and type(v[0]) is int
            and type(v[1]) is int and v[1] >= 0
            and type(src) is str and len(src) <= ms and src.isascii() and type(clk) is str and len(clk) <= ms
            and clk.isascii()
            and type(seq) is int and 0 <= seq <= _MAX_ID and type(epoch) is int and 0 <= epoch <= _MAX_ID
            and type(t) is int and t <= _MAX_ID and data[0] == 0x80 + len(env)):
        err = _envelope_error(env, data, limits)
        if err is not None:
            raise err
        v, tname, src, epoch, seq, t, clk, body = _ENVELOPE_GET(env)
        cls = _TYPES[tname]
    if "tag" in env:
        # The tag must be the last entry: its key and bin8 header sit right before the final 32 bytes.
        tag = env["tag"]
        if type(tag) is not bytes or len(tag) != TAG_LEN or data[-TAG_LEN - 6:-TAG_LEN] != TAG_PREFIX \
                or data[-TAG_LEN:] != tag:
            raise AuthError("envelope: tag malformed or not the last entry")
    elif authenticated:  # the trailing bytes looked like a tag but the envelope has none
        raise AuthError("envelope: missing HMAC tag but a key is configured")
    msg = cls._from_body(body, limits, tname)
    if _msg_only:
        return msg  # type: ignore[no-any-return]  # decode()'s path: the bare message, not an Envelope
    out: Any = _new(_EnvelopeBuilder)
    out.msg = msg
    out.sender = src
    out.seq = seq
    out.t_ns = t
    out.clock = clk
    out.epoch = epoch
    out.version = _VERSIONS.get(v[1]) or (PROTOCOL_MAJOR, v[1])  # a shared tuple for the usual minors
    out.authenticated = authenticated
    out.size = n
    out.__class__ = Envelope
    env_out: Envelope = out  # an _EnvelopeBuilder that has become an Envelope
    return env_out


def decode(
    data: bytes | bytearray | memoryview, key: bytes | str | None = None, limits: Limits = DEFAULT_LIMITS
) -> Any:
    """Decode one message (the body only). See ``decode_envelope`` for sender, sequence and time."""
    return decode_envelope(data, key, limits, _msg_only=True)


_last_epoch = 0
_epoch_lock = threading.Lock()


def new_epoch() -> int:
    """A fresh epoch for this process: wall-clock microseconds, strictly increasing within the process.

    Receivers treat a higher epoch from a sender id as that sender having restarted (SPEC.md §3.3), so
    epochs must grow across restarts; wall-clock time does that without any state on disk.
    """
    global _last_epoch
    with _epoch_lock:
        e = max(time.time_ns() // 1000, _last_epoch + 1)
        _last_epoch = e
        return e


class Encoder:
    """Stamps outgoing messages for one sender: sequence numbers, clock id, epoch and key."""

    def __init__(self, sender: str, clock: str, key: bytes | str | None = None, epoch: int | None = None,
                 clock_ns: Any = time.monotonic_ns, validate: bool = False) -> None:
        self.validate = validate  # run every receiver check on each message sent (see encode)
        self.sender = sender
        self.clock = clock
        self.key = _key_bytes(key)
        self.epoch = new_epoch() if epoch is None else epoch
        self.seq = 0
        self._now = clock_ns
        self._lock = threading.Lock()  # one sender may be used from several threads

    def encode(self, msg: Any, t_ns: int | None = None) -> bytes:
        with self._lock:
            self.seq += 1
            seq = self.seq
        return encode(msg, self.key, sender=self.sender, seq=seq, t_ns=self._now() if t_ns is None else t_ns,
                      clock=self.clock, epoch=self.epoch, validate=self.validate)
