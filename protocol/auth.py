"""Keys and the per-sender replay window.

The codec checks a message's tag; only a receiver with state can tell a replayed or stale message,
so it keeps one sliding window of sequence numbers per (sender, epoch), as IPsec/DTLS do.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

from .errors import ReplayError


def load_key(path: str | os.PathLike[str]) -> bytes:
    """Read a key file: hex text (64+ hex digits) or raw bytes (≥ 16). Refuses world-readable keys."""
    p = Path(path)
    st = p.stat()
    if st.st_mode & 0o004:
        raise PermissionError(f"{p}: key file is world-readable; chmod 600 it")
    raw = p.read_bytes()
    text = raw.strip()
    try:
        key = bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        key = raw
    if len(key) < 16:
        raise ValueError(f"{p}: key is shorter than 16 bytes")
    return key


def generate_key(path: str | os.PathLike[str]) -> bytes:
    key = os.urandom(32)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    return key


class ReplayWindow:
    """Accept each (sender, epoch, seq) once; refuse sequence numbers older than ``size`` behind the newest.

    Keeps at most ``max_senders`` sender windows (least recently used dropped), so a flood of forged
    sender ids cannot grow memory without bound.
    """

    def __init__(self, size: int = 1024, max_senders: int = 256) -> None:
        self.size = size
        self.max_senders = max_senders
        self._win: OrderedDict[tuple[str, int], list[int]] = OrderedDict()  # -> [highest, bitmask]
        self.rejected = 0

    def check(self, sender: str, epoch: int, seq: int) -> None:
        """Raise ReplayError for a duplicate or stale sequence number, else record it."""
        k = (sender, epoch)
        w = self._win.get(k)
        if w is None:
            self._win[k] = [seq, 1]
            if len(self._win) > self.max_senders:
                self._win.popitem(last=False)
            return
        self._win.move_to_end(k)
        hi, mask = w
        if seq > hi:
            shift = seq - hi
            w[1] = ((mask << shift) | 1) & ((1 << self.size) - 1) if shift < self.size else 1
            w[0] = seq
            return
        back = hi - seq
        if back >= self.size:
            self.rejected += 1
            raise ReplayError(f"stale sequence {seq} from {sender!r} (newest {hi})")
        bit = 1 << back
        if mask & bit:
            self.rejected += 1
            raise ReplayError(f"replayed sequence {seq} from {sender!r}")
        w[1] = mask | bit
