"""UDP fragmentation and bounded reassembly (TRANSPORTS.md §2), modelled on LCM's udpm scheme.

A message that fits in one datagram is sent as is, with no header: the datagram *is* the msgpack
envelope, whose first byte is a map marker (0x80-0x8f, 0xde or 0xdf). A larger message is cut into
fragments, each carrying a 20-byte big-endian header::

    offset size field
    0      4    magic        b"EGF1" (0x45 0x47 0x46 0x31); never a msgpack map marker
    4      4    msg_id       uint32, per sender, increments per fragmented message (wraps)
    8      4    total_len    uint32, length of the whole message in bytes
    12     2    frag_index   uint16, 0 .. frag_count-1
    14     2    frag_count   uint16, 2 .. Limits.max_fragments
    16     4    frag_offset  uint32, where this fragment's payload starts in the message
    20     ...  payload      frag_offset + len(payload) <= total_len

Reassembly is keyed by (source address, msg_id). Like LCM, a lost fragment loses only its own message;
unlike LCM's historical bugs, every field that arrives is checked before it is used, memory is counted
by the bytes actually received (a forged ``total_len`` cannot make us allocate), and the store is capped
by message count and bytes, oldest evicted first. The HMAC tag covers the reassembled message, so a
forged fragment can at worst spoil one message, never inject one.

Pure logic, no sockets: the transport and the fuzzer feed it datagrams directly.
"""

from __future__ import annotations

import os
import struct
from collections import OrderedDict
from collections.abc import Hashable
from dataclasses import dataclass, field

from egoguide.protocol.errors import FragmentError, OversizeError
from egoguide.protocol.limits import DEFAULT_LIMITS, Limits

MAGIC = b"EGF1"
HEADER = struct.Struct(">4sIIHHI")
HEADER_LEN = HEADER.size  # 20
assert HEADER_LEN == 20


def is_fragment(datagram: bytes | bytearray | memoryview) -> bool:
    return bytes(datagram[:4]) == MAGIC


class Fragmenter:
    """Cuts messages into datagrams of at most ``limits.max_datagram`` bytes."""

    def __init__(self, limits: Limits = DEFAULT_LIMITS, first_id: int | None = None) -> None:
        self.limits = limits
        if limits.max_datagram <= HEADER_LEN:
            raise ValueError(f"max_datagram must exceed the {HEADER_LEN}-byte fragment header")
        self.payload_size = limits.max_datagram - HEADER_LEN
        # A random start keeps a restarted sender's ids from colliding with partials still held by
        # the receiver under the same source address.
        self.next_id = int.from_bytes(os.urandom(4), "little") if first_id is None else first_id & 0xFFFFFFFF

    def max_message(self) -> int:
        return min(self.limits.max_message_bytes, self.payload_size * self.limits.max_fragments)

    def split(self, message: bytes) -> list[bytes]:
        """The datagrams for one message: ``[message]`` if it fits, else 2+ fragments."""
        n = len(message)
        if n <= self.limits.max_datagram and not is_fragment(message):
            return [message]
        if n > self.max_message():
            raise OversizeError(
                f"message of {n} bytes exceeds the sendable maximum {self.max_message()} "
                f"(max_message_bytes={self.limits.max_message_bytes}, "
                f"max_fragments={self.limits.max_fragments} x {self.payload_size} B)")
        ps = self.payload_size
        count = max(2, -(-n // ps))
        if count * ps - n >= ps:  # a tiny message that looked like a header: split it in two halves
            ps = -(-n // 2)
        msg_id = self.next_id
        self.next_id = (self.next_id + 1) & 0xFFFFFFFF
        mv = memoryview(message)
        out = []
        for i in range(count):
            off = i * ps
            out.append(HEADER.pack(MAGIC, msg_id, n, i, count, off) + mv[off:off + ps])
        return out


@dataclass
class ReassemblyStats:
    datagrams: int = 0
    whole: int = 0  # single-datagram messages passed through
    fragments: int = 0
    completed: int = 0  # fragmented messages reassembled
    duplicates: int = 0  # identical fragment received twice (ignored)
    expired: int = 0  # partial messages dropped for age
    evicted: int = 0  # partial messages dropped to stay under the count/byte caps
    errors: int = 0  # inconsistent fragments (FragmentError raised)
    spoiled: int = 0  # partial messages dropped because one of their fragments was inconsistent
    errors_by_reason: dict[str, int] = field(default_factory=dict)

    @property
    def dropped(self) -> int:
        """Messages lost in reassembly (expired, evicted, or spoiled by an inconsistent fragment)."""
        return self.expired + self.evicted + self.spoiled


class _Partial:
    __slots__ = ("total", "count", "first_t", "parts", "nbytes")

    def __init__(self, total: int, count: int, now: float) -> None:
        self.total = total
        self.count = count
        self.first_t = now
        self.parts: dict[int, tuple[int, bytes]] = {}  # index -> (offset, payload)
        self.nbytes = 0


class Reassembler:
    """Feeds datagrams in, gets whole messages out. Bounded in every dimension by ``limits``."""

    def __init__(self, limits: Limits = DEFAULT_LIMITS) -> None:
        self.limits = limits
        self.stats = ReassemblyStats()
        self._partials: OrderedDict[tuple[Hashable, int], _Partial] = OrderedDict()  # oldest first
        self.held_bytes = 0

    @property
    def partial_count(self) -> int:
        return len(self._partials)

    def _error(self, reason: str, text: str, key: tuple[Hashable, int] | None = None) -> FragmentError:
        self.stats.errors += 1
        self.stats.errors_by_reason[reason] = self.stats.errors_by_reason.get(reason, 0) + 1
        if key is not None and key in self._partials:
            self._drop(key)
            self.stats.spoiled += 1
        return FragmentError(text)

    def _drop(self, key: tuple[Hashable, int]) -> None:
        p = self._partials.pop(key)
        self.held_bytes -= p.nbytes

    def expire(self, now: float) -> int:
        """Drop partial messages older than ``reassembly_timeout_s``; returns how many."""
        n = 0
        limit = now - self.limits.reassembly_timeout_s
        while self._partials:
            key, p = next(iter(self._partials.items()))
            if p.first_t > limit:
                break
            self._drop(key)
            n += 1
        self.stats.expired += n
        return n

    def feed(self, datagram: bytes | bytearray | memoryview, src: Hashable, now: float) -> bytes | None:
        """One datagram from ``src`` at ``now`` (seconds, monotonic). Returns a whole message or None.

        Raises ``FragmentError`` (a ``ProtocolError``) for an inconsistent fragment, ``OversizeError``
        for an oversized datagram; either is counted and leaves the other partial messages intact.
        """
        st = self.stats
        st.datagrams += 1
        self.expire(now)
        n = len(datagram)
        lim = self.limits
        if n > lim.max_datagram:
            st.errors += 1
            st.errors_by_reason["datagram_size"] = st.errors_by_reason.get("datagram_size", 0) + 1
            raise OversizeError(f"datagram of {n} bytes > limit {lim.max_datagram}")
        if not is_fragment(datagram):
            st.whole += 1
            return bytes(datagram)
        st.fragments += 1
        if n < HEADER_LEN:
            raise self._error("short", f"fragment of {n} bytes is shorter than its {HEADER_LEN}-byte header")
        _, msg_id, total, index, count, offset = HEADER.unpack_from(datagram)
        key = (src, msg_id)
        size = n - HEADER_LEN
        if count < 2 or count > lim.max_fragments:
            raise self._error("count", f"fragment count {count} outside 2..{lim.max_fragments}", key)
        if index >= count:
            raise self._error("index", f"fragment index {index} >= count {count}", key)
        if total > lim.max_message_bytes:
            raise self._error("total", f"message length {total} > limit {lim.max_message_bytes}", key)
        if size == 0 or offset + size > total:
            raise self._error("range", f"fragment [{offset}, {offset + size}) outside message of {total}", key)
        p = self._partials.get(key)
        if p is None:
            if total > lim.max_reassembly_bytes:
                raise self._error("total", f"message length {total} > reassembly cap", key)
            while len(self._partials) >= lim.max_partial_messages:
                self._drop(next(iter(self._partials)))
                st.evicted += 1
            p = _Partial(total, count, now)
            self._partials[key] = p
        elif p.total != total or p.count != count:
            raise self._error("mismatch", f"fragment says {count} fragments / {total} B, "
                                          f"earlier ones said {p.count} / {p.total} B", key)
        old = p.parts.get(index)
        if old is not None:
            if old[0] == offset and len(old[1]) == size:
                st.duplicates += 1
                return None
            raise self._error("duplicate", f"fragment {index} received twice with different offset/size", key)
        if p.nbytes + size > total:
            raise self._error("overflow", f"fragments of message {msg_id} add up to more than {total} B", key)
        # Stay under the byte cap: evict the oldest *other* partials first.
        while self.held_bytes + size > lim.max_reassembly_bytes:
            victim = next(iter(self._partials))
            if victim == key:
                if len(self._partials) == 1:
                    self._drop(key)
                    st.evicted += 1
                    return None
                self._partials.move_to_end(key)
                continue
            self._drop(victim)
            st.evicted += 1
        p.parts[index] = (offset, bytes(datagram[HEADER_LEN:]))
        p.nbytes += size
        self.held_bytes += size
        if len(p.parts) < count:
            return None
        self._drop(key)
        pos = 0
        chunks = []
        for i in range(count):
            off, data = p.parts[i]
            if off != pos:
                st.spoiled += 1
                raise self._error("gap", f"fragment {i} starts at {off}, expected {pos}")
            chunks.append(data)
            pos += len(data)
        if pos != total:
            st.spoiled += 1
            raise self._error("length", f"fragments add up to {pos} B, header says {total}")
        st.completed += 1
        return b"".join(chunks)
