"""The first structural (MessagePack-level) problem of a message, in byte order: SPEC.md §10.1, stage 3.

msgpack-python finds structural problems in an order of its own (a string's length limit after its
bytes, an array's before them, ...). So that every implementation reports the same code, the codec asks
this walker *when msgpack refuses a message* which problem a reader going front to back meets first.
It is on the error path only; the accepting path never runs it. Iterative (no recursion), O(n).

At each value's header, in this order:

1. the byte 0xc1 (never used) -> ``invalid``; a map key whose type is neither str nor bin -> ``invalid``;
2. the header itself, or the length a str/bin/ext declares, or the count an array (1 byte per item at
   least) or map (2 bytes per entry) declares, more than the bytes left -> ``truncated``;
3. an array or map opened 1025 levels deep -> ``invalid``;
4. an extension type -> ``field``; a str longer than ``max_string`` bytes, an array longer than
   ``max_list``, a map larger than ``max_map`` -> ``oversize``;
5. a str that is not UTF-8 -> ``invalid``.

After the top-level value: bytes left over -> ``invalid``.
"""

from __future__ import annotations

from egoguide.protocol.errors import FieldError, OversizeError, ProtocolError, TruncatedError
from egoguide.protocol.limits import Limits

MAX_DEPTH = 1024  # containers open at once (msgpack-python's stack)

# first byte -> (kind, header length, width of the length field); kinds: s scalar, str, bin, ext, arr, map
_FIXED = {0xC0: 1, 0xC2: 1, 0xC3: 1, 0xCA: 5, 0xCB: 9, 0xCC: 2, 0xCD: 3, 0xCE: 5, 0xCF: 9,
          0xD0: 2, 0xD1: 3, 0xD2: 5, 0xD3: 9}
_LEN = {0xC4: ("bin", 1), 0xC5: ("bin", 2), 0xC6: ("bin", 4), 0xC7: ("ext", 1), 0xC8: ("ext", 2),
        0xC9: ("ext", 4), 0xD9: ("str", 1), 0xDA: ("str", 2), 0xDB: ("str", 4), 0xDC: ("arr", 2),
        0xDD: ("arr", 4), 0xDE: ("map", 2), 0xDF: ("map", 4)}
_FIXEXT = {0xD4: 1, 0xD5: 2, 0xD6: 4, 0xD7: 8, 0xD8: 16}


def first_error(data: bytes, limits: Limits) -> ProtocolError | None:
    """The structural error a front-to-back reader meets first in ``data``, or None if there is none."""
    n = len(data)
    i = 0
    stack: list[list[int]] = []  # per open container: [values still to read, 1 if a map else 0]
    while True:
        if i >= n:
            return TruncatedError(f"truncated message: ends at byte {n} inside a value")
        b = data[i]
        is_key = bool(stack) and stack[-1][1] == 1 and stack[-1][0] % 2 == 0
        kind, hl, length = "s", 1, 0
        if b <= 0x7F or b >= 0xE0:
            pass
        elif b <= 0x8F:
            kind, length = "map", b & 0x0F
        elif b <= 0x9F:
            kind, length = "arr", b & 0x0F
        elif b <= 0xBF:
            kind, length = "str", b & 0x1F
        elif b == 0xC1:
            return ProtocolError(f"byte 0xc1 (never used in MessagePack) at offset {i}")
        elif b in _FIXED:
            hl = _FIXED[b]
        elif b in _FIXEXT:
            kind, hl, length = "ext", 2, _FIXEXT[b]
        else:
            kind, w = _LEN[b]
            hl = 1 + w + (1 if kind == "ext" else 0)
            if i + 1 + w > n:
                return TruncatedError(f"truncated message: a header at offset {i} runs past the end")
            length = int.from_bytes(data[i + 1:i + 1 + w], "big")
        if is_key and kind not in ("str", "bin"):
            return ProtocolError(f"a map key at offset {i} is not a string")
        if i + hl > n:
            return TruncatedError(f"truncated message: a header at offset {i} runs past the end")
        left = n - i - hl
        if kind in ("str", "bin", "ext"):
            if length > left:
                return TruncatedError(f"truncated message: a {kind} at offset {i} declares {length} bytes, "
                                      f"{left} left")
            if kind == "ext":
                return FieldError(f"msgpack extension type at offset {i} is not used by this protocol")
            if kind == "str":
                if length > limits.max_string:
                    return OversizeError(f"a string of {length} bytes > limit {limits.max_string}")
                try:
                    data[i + hl:i + hl + length].decode("utf-8")
                except UnicodeDecodeError:
                    return ProtocolError(f"a string at offset {i} is not UTF-8")
            i += hl + length
        elif kind in ("arr", "map"):
            per = 2 if kind == "map" else 1
            if length * per > left:
                return TruncatedError(f"truncated message: a {'map' if per == 2 else 'array'} at offset {i} "
                                      f"declares {length} entries, {left} bytes left")
            if len(stack) >= MAX_DEPTH:
                return ProtocolError(f"nesting deeper than {MAX_DEPTH} levels at offset {i}")
            cap = limits.max_map if per == 2 else limits.max_list
            if length > cap:
                return OversizeError(f"a {'map' if per == 2 else 'list'} of {length} > limit {cap}")
            i += hl
            if length:
                stack.append([length * per, per - 1])
                continue
        else:
            i += hl
        # a value is complete: count it off its container(s)
        while stack:
            stack[-1][0] -= 1
            if stack[-1][0]:
                break
            stack.pop()
        if not stack:
            break
    if i < n:
        return ProtocolError(f"{n - i} trailing bytes after the message")
    return None
