"""The value an emulated encoder reports: a deterministic grasp cycle, or a value a test holds."""

from __future__ import annotations

import math
import random
import threading
import time
from dataclasses import dataclass, field

from egoguide.common.registry import DeviceURL
from egoguide.hw.rotary.base import AS5600_COUNTS, MagnetStatus


@dataclass
class EncoderMotion:
    """Raw angle over time: closed -> open -> closed every ``period_s`` (a smooth cosine), in counts.

    The default closed position sits just below the wrap (3900 of 4096) and opening adds 1000 counts,
    so the sweep crosses 4095 -> 0 the way a real magnet glued at an arbitrary angle does.
    ``hold(raw)`` pins the value (tests and calibration drive it), ``release()`` resumes the cycle.
    ``magnet`` is "ok", "absent", "weak" or "strong", reported through the status bits.
    """

    closed: int = 3900
    span: int = 1000  # counts from closed to fully open; negative if the angle falls when opening
    period_s: float = 4.0
    noise: float = 0.0  # standard deviation in counts
    counts: int = AS5600_COUNTS
    seed: int = 0
    magnet: str = "ok"
    t0: float = 0.0  # monotonic time at which the cycle starts (closed)
    _held: int | None = None
    _rng: random.Random = field(default_factory=random.Random, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def __post_init__(self) -> None:
        self._rng.seed(self.seed)

    def hold(self, raw: int) -> None:
        with self._lock:
            self._held = int(raw) % self.counts

    def release(self) -> None:
        with self._lock:
            self._held = None

    def ideal(self, t_s: float) -> float:
        """Noise-free continuous angle (not wrapped) at time ``t_s``."""
        with self._lock:
            held = self._held
        if held is not None:
            return float(held)
        phase = 0.5 - 0.5 * math.cos(2 * math.pi * (t_s - self.t0) / self.period_s)
        return self.closed + self.span * phase

    def raw_at(self, t_s: float | None = None) -> int:
        t = time.monotonic() if t_s is None else t_s
        v = self.ideal(t)
        if self.noise > 0:
            with self._lock:
                v += self._rng.gauss(0.0, self.noise)
        return int(round(v)) % self.counts

    def status(self) -> int:
        m = self.magnet
        if m == "absent":
            return 0
        bits = MagnetStatus.DETECTED
        if m == "weak":
            bits |= MagnetStatus.TOO_WEAK
        elif m == "strong":
            bits |= MagnetStatus.TOO_STRONG
        return int(bits)

    @classmethod
    def from_url(cls, u: DeviceURL) -> EncoderMotion:
        """From device-URL options: closed=, span=, period=, noise=, hold=, magnet=, seed=."""
        m = cls(closed=u.get_int("closed", 3900, 0, AS5600_COUNTS - 1), span=u.get_int("span", 1000, -4095, 4095),
                period_s=u.get_float("period", 4.0, 0.05, 3600.0), noise=u.get_float("noise", 0.0, 0.0, 500.0),
                seed=u.get_int("seed", 0), magnet=u.get_choice("magnet", ("ok", "absent", "weak", "strong"), "ok"))
        held = u.get_int("hold", None, 0, AS5600_COUNTS - 1)
        if held is not None:
            m.hold(held)
        return m
