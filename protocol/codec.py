"""The v1 envelope: msgpack map, fixed key order, optional trailing HMAC-SHA256 tag (SPEC.md §2).

    {"v": [1, 0], "type": "EdgeFrame", "src": "edge-01", "epoch": 1234, "seq": 42,
     "t": 1700000000000000000, "clk": "edge", "body": {...}, "tag": <32 bytes>}

The tag, when present, is the last entry, and covers every byte of the encoding before the 32 tag
bytes. That lets a sender compute it in one pass and a receiver verify it without re-serialising.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import time
from dataclasses import dataclass
from typing import Any

import msgpack

from .errors import (
    AuthError,
    FieldError,
    OversizeError,
    ProtocolError,
    TruncatedError,
    UnknownTypeError,
    VersionError,
)
from .limits import DEFAULT_LIMITS, Limits
from .messages import MESSAGE_TYPES

PROTOCOL_MAJOR = 1
PROTOCOL_MINOR = 0
SPEC_VERSION = f"{PROTOCOL_MAJOR}.{PROTOCOL_MINOR}"
TAG_LEN = 32
_TAG_PREFIX = b"\xa3tag\xc4\x20"  # fixstr "tag" then bin8 of length 32
_PLACEHOLDER = b"\x00" * TAG_LEN


@dataclass(frozen=True)
class Envelope:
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
        return self.msg.TYPE


def _key_bytes(key: bytes | str | None) -> bytes | None:
    if key is None or key == b"" or key == "":
        return None
    return key.encode() if isinstance(key, str) else bytes(key)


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
) -> bytes:
    """Encode ``msg`` in an envelope. With ``key``, append an HMAC-SHA256 tag."""
    try:
        body = msg._to_body(msg)
    except AttributeError:
        raise TypeError(f"{type(msg).__name__} is not a protocol message") from None
    env = {
        "v": [PROTOCOL_MAJOR, minor],
        "type": msg.TYPE,
        "src": sender,
        "epoch": epoch,
        "seq": seq,
        "t": time.time_ns() if t_ns is None else t_ns,
        "clk": clock,
        "body": body,
    }
    k = _key_bytes(key)
    if k is None:
        return msgpack.packb(env, use_bin_type=True)
    env["tag"] = _PLACEHOLDER
    data = msgpack.packb(env, use_bin_type=True)
    head = memoryview(data)[:-TAG_LEN]
    return bytes(head) + hmac.new(k, head, hashlib.sha256).digest()


def _unpack(data: bytes, limits: Limits) -> Any:
    n = len(data)
    lim = min(n, limits.max_message_bytes)
    try:
        return msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_str_len=min(lim, max(limits.max_string * 4, 1024)),
            max_bin_len=lim,
            max_array_len=min(lim, limits.max_list),
            max_map_len=min(lim, limits.max_map),
            max_ext_len=0,
        )
    except msgpack.ExtraData:
        raise ProtocolError("trailing bytes after the message") from None
    except ValueError as e:
        text = str(e)
        if "incomplete" in text or "insufficient" in text:
            raise TruncatedError(f"truncated message ({n} bytes)") from None
        if "exceeds max" in text or "exceeds" in text:
            raise OversizeError(f"a field exceeds its limit: {text}") from None
        raise ProtocolError(f"malformed msgpack: {text}") from None
    except Exception as e:  # FormatError, StackError, TypeError (unhashable key) ... all bad input
        raise ProtocolError(f"malformed msgpack: {type(e).__name__}: {e}") from None


def decode_envelope(
    data: bytes | bytearray | memoryview, key: bytes | str | None = None, limits: Limits = DEFAULT_LIMITS
) -> Envelope:
    """Decode and validate one message. Raises ``ProtocolError`` (a subclass per cause) on bad input."""
    if not isinstance(data, bytes):
        data = bytes(data)
    n = len(data)
    if n == 0:
        raise TruncatedError("empty message")
    if n > limits.max_message_bytes:
        raise OversizeError(f"message of {n} bytes > limit {limits.max_message_bytes}")
    env = _unpack(data, limits)
    if type(env) is not dict:
        raise ProtocolError("envelope is not a map")
    v = env.get("v")
    if type(v) is not list or len(v) < 2 or type(v[0]) is not int or type(v[1]) is not int:
        raise VersionError("envelope: missing or malformed version 'v'")
    if v[0] != PROTOCOL_MAJOR:
        raise VersionError(f"protocol major version {v[0]} is not supported (this side speaks {SPEC_VERSION})")
    tname = env.get("type")
    cls = MESSAGE_TYPES.get(tname) if type(tname) is str else None
    if cls is None:
        raise UnknownTypeError(f"unknown message type {tname!r}")
    src, seq, t, clk = env.get("src", ""), env.get("seq"), env.get("t"), env.get("clk", "")
    epoch = env.get("epoch", 0)
    if type(src) is not str or len(src) > limits.max_sender_id:
        raise FieldError(f"envelope: sender id must be a string of at most {limits.max_sender_id} chars")
    if type(clk) is not str or len(clk) > limits.max_sender_id:
        raise FieldError("envelope: clock id must be a short string")
    if type(seq) is not int or seq < 0 or seq >= 2**64:
        raise FieldError("envelope: seq must be an unsigned integer")
    if type(t) is not int or not (-(2**63) <= t < 2**64):
        raise FieldError("envelope: timestamp 't' must be integer nanoseconds")
    if type(epoch) is not int or not (0 <= epoch < 2**32):
        raise FieldError("envelope: epoch must be a uint32")
    tag = env.get("tag")
    authenticated = False
    k = _key_bytes(key)
    if tag is not None:
        if type(tag) is not bytes or len(tag) != TAG_LEN or data[-TAG_LEN:] != tag \
                or data[-TAG_LEN - len(_TAG_PREFIX):-TAG_LEN] != _TAG_PREFIX:
            raise AuthError("envelope: tag malformed or not the last entry")
        if k is not None:
            want = hmac.new(k, memoryview(data)[:-TAG_LEN], hashlib.sha256).digest()
            if not hmac.compare_digest(want, tag):
                raise AuthError("envelope: bad HMAC tag (wrong key or altered message)")
            authenticated = True
    elif k is not None:
        raise AuthError("envelope: missing HMAC tag but a key is configured")
    body = env.get("body")
    msg = cls._from_body(body, limits, tname)
    return Envelope(msg, src, seq, t, clk, epoch, (v[0], v[1]), authenticated, n)


def decode(
    data: bytes | bytearray | memoryview, key: bytes | str | None = None, limits: Limits = DEFAULT_LIMITS
) -> Any:
    """Decode one message (the body only). See ``decode_envelope`` for sender, sequence and time."""
    return decode_envelope(data, key, limits).msg


def new_epoch() -> int:
    """A random per-process epoch, so a restarted sender's sequence numbers start a new window."""
    return int.from_bytes(os.urandom(4), "little")


class Encoder:
    """Stamps outgoing messages for one sender: sequence numbers, clock id, epoch and key."""

    def __init__(self, sender: str, clock: str, key: bytes | str | None = None, epoch: int | None = None,
                 clock_ns=time.monotonic_ns) -> None:
        self.sender = sender
        self.clock = clock
        self.key = _key_bytes(key)
        self.epoch = new_epoch() if epoch is None else epoch
        self.seq = 0
        self._now = clock_ns

    def encode(self, msg: Any, t_ns: int | None = None) -> bytes:
        self.seq += 1
        return encode(msg, self.key, sender=self.sender, seq=self.seq,
                      t_ns=self._now() if t_ns is None else t_ns, clock=self.clock, epoch=self.epoch)
