"""The rotary-sensor interface: one absolute angle reading at a time, in device counts.

A backend reads one encoder; ``RotarySampler`` (sampler.py) runs it in its own thread into a ring
buffer, unwraps it and turns it into a gripper width through the calibration. Backends raise
``RotaryError`` for a bad reading (counted, the next read goes on) and ``RotaryError(fatal=True)``
when the device is gone (the sampler closes it and reopens it with a backoff).
"""

from __future__ import annotations

import abc
import enum
from dataclasses import dataclass

from egoguide.common.registry import DeviceError

AS5600_COUNTS = 4096  # 12-bit absolute encoder


class MagnetStatus(enum.IntFlag):
    """The AS5600 STATUS register bits; the serial and CAN framings carry the same byte."""

    TOO_STRONG = 0x08  # MH: AGC minimum gain overflow
    TOO_WEAK = 0x10  # ML: AGC maximum gain overflow
    DETECTED = 0x20  # MD


class RotaryError(DeviceError):
    """A bad or missing reading. Codes: magnet, checksum, garbage, truncated, format, wrong_id, length,
    timeout, bus_error, io, disconnected."""

    code = "rotary"


@dataclass(frozen=True, slots=True)
class RotaryReading:
    t_ns: int  # when the angle was sampled, time.monotonic_ns() of this machine
    raw: int  # 0 .. counts-1
    counts: int = AS5600_COUNTS
    seq: int | None = None  # the device's own sequence number, where the link carries one
    seq_modulus: int = 0  # seq wraps at this value (0: no seq)
    status: int = int(MagnetStatus.DETECTED)  # MagnetStatus bits
    agc: int | None = None  # AS5600 automatic gain (0..255 at 5 V), where read

    @property
    def magnet_warning(self) -> str:
        if self.status & MagnetStatus.TOO_WEAK:
            return "magnet_weak"
        if self.status & MagnetStatus.TOO_STRONG:
            return "magnet_strong"
        return ""


class RotarySensor(abc.ABC):
    """One absolute rotary encoder. ``streaming`` backends push readings at the device's rate and
    ``read`` waits for the next one; polled backends (I²C) are read when asked."""

    backend: str = ""
    counts: int = AS5600_COUNTS
    streaming: bool = False
    url: str = ""

    def open(self) -> None:  # noqa: B027 - optional for backends with nothing to open
        """Open the device (may raise RotaryError(fatal=True)); idempotent."""

    @abc.abstractmethod
    def read(self, timeout: float = 0.1) -> RotaryReading:
        """One reading. Raises RotaryError on a bad one; fatal=True when the device is gone."""

    def close(self) -> None:  # noqa: B027
        """Release the device; a later ``open`` starts again."""

    def __enter__(self) -> RotarySensor:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.url!r})"
