"""Keys and the per-sender replay window.

The codec checks a message's tag; only a receiver with state can tell a replayed or stale message,
so it keeps one sliding window of sequence numbers per sender, as IPsec/DTLS do, reset when the
sender's epoch (its start time) moves forward.
"""

from __future__ import annotations

import os
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

from egoguide.protocol.errors import ReplayError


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
    """Accept each (sender, epoch, seq) once; refuse duplicates, stale sequence numbers and old epochs.

    Per sender id it keeps the newest epoch seen, the highest sequence number in it and a bit mask of
    the ``size`` numbers below that (the IPsec/DTLS anti-replay window, RFC 4303 §3.4.3):

    - same epoch, ``seq`` above the highest: accepted, the window slides;
    - same epoch, within ``size`` below the highest and not seen: accepted (UDP reordering);
    - same epoch, seen before, or ``size`` or more below the highest: ``ReplayError``;
    - higher epoch: the sender restarted; a fresh window starts at this ``seq``;
    - lower epoch: ``ReplayError`` (a replay from before a restart), unless nothing has been accepted
      from that sender for ``forget_after_s`` seconds, in which case it counts as a restart too. That
      lets a sender whose clock went backwards across a reboot back in, after a pause longer than
      a reboot takes, while replays during live traffic stay refused.

    At most ``max_senders`` senders are tracked (least recently accepted dropped first), so a flood of
    forged sender ids cannot grow memory without bound; memory is O(max_senders * size / 8) bytes.
    """

    def __init__(self, size: int = 1024, max_senders: int = 256, forget_after_s: float = 10.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if size < 1 or max_senders < 1:
            raise ValueError("size and max_senders must be positive")
        self.size = size
        self.max_senders = max_senders
        self.forget_after_s = forget_after_s
        self._clock = clock
        self._full = (1 << size) - 1
        # sender -> [epoch, highest seq, mask (bit i = highest - i seen), last accepted time]
        self._win: OrderedDict[str, list[Any]] = OrderedDict()
        self.rejected = 0
        self.duplicates = 0
        self.stale = 0
        self.stale_epochs = 0
        self.restarts = 0
        self.evicted = 0

    def __len__(self) -> int:
        return len(self._win)

    def check(self, sender: str, epoch: int, seq: int, now: float | None = None) -> None:
        """Raise ReplayError for a duplicate, stale or old-epoch message, else record it as seen."""
        t = self._clock() if now is None else now
        w = self._win.get(sender)
        if w is None:
            self._win[sender] = [epoch, seq, 1, t]
            if len(self._win) > self.max_senders:
                self._win.popitem(last=False)
                self.evicted += 1
            return
        cur = w[0]
        if epoch != cur:
            if epoch < cur and t - w[3] < self.forget_after_s:
                self.rejected += 1
                self.stale_epochs += 1
                raise ReplayError(f"message from an earlier epoch of {sender[:64]!r} ({epoch} < {cur})")
            w[0], w[1], w[2], w[3] = epoch, seq, 1, t
            self.restarts += 1
            self._win.move_to_end(sender)
            return
        hi = w[1]
        if seq > hi:
            shift = seq - hi
            w[2] = ((w[2] << shift) | 1) & self._full if shift < self.size else 1
            w[1] = seq
        else:
            back = hi - seq
            if back >= self.size:
                self.rejected += 1
                self.stale += 1
                raise ReplayError(f"stale sequence {seq} from {sender[:64]!r} (newest {hi}, window {self.size})")
            bit = 1 << back
            if w[2] & bit:
                self.rejected += 1
                self.duplicates += 1
                raise ReplayError(f"replayed sequence {seq} from {sender[:64]!r}")
            w[2] |= bit
        w[3] = t
        self._win.move_to_end(sender)
