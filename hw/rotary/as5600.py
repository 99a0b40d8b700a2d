"""AS5600 magnetic encoder read directly over I²C (what the exUMI gripper does on its Pi).

Registers (AS5600 datasheet): STATUS 0x0B (bit 5 MD magnet detected, bit 4 ML too weak, bit 3 MH too
strong), RAW ANGLE 0x0C (bits 11:8) / 0x0D (bits 7:0), AGC 0x1A, MAGNITUDE 0x1B/0x1C. One 3-byte
block read from 0x0B returns status and raw angle together, so a reading is one bus transaction.

    as5600://1/0x36             /dev/i2c-1, address 0x36 (smbus2)
    emulated-i2c://rig/0x36     the same driver on an in-process register map (i2c_emulator.py)

An absent magnet is an error (no angle is trusted); a weak or strong magnet still yields an angle
and is reported through ``RotaryReading.status`` so the sampler can count and show it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol

from egoguide.common.registry import BackendUnavailable, DeviceURL
from egoguide.hw.rotary.base import AS5600_COUNTS, MagnetStatus, RotaryError, RotaryReading, RotarySensor

DEFAULT_ADDRESS = 0x36
REG_STATUS = 0x0B
REG_RAW_ANGLE = 0x0C
REG_ANGLE = 0x0E
REG_AGC = 0x1A
REG_MAGNITUDE = 0x1B


class I2CBus(Protocol):
    """The part of smbus2.SMBus the driver uses; the emulated bus implements the same."""

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]: ...

    def close(self) -> None: ...


class AS5600(RotarySensor):
    backend = "as5600"
    counts = AS5600_COUNTS
    streaming = False

    def __init__(self, bus_factory: Callable[[], I2CBus], address: int = DEFAULT_ADDRESS, agc_every: int = 50,
                 url: str = "") -> None:
        self._factory = bus_factory
        self.address = address
        self.agc_every = agc_every  # AGC is diagnostic: read it every N readings, not every time
        self.url = url
        self.bus: I2CBus | None = None
        self._n = 0
        self._agc: int | None = None

    def open(self) -> None:
        if self.bus is not None:
            return
        try:
            self.bus = self._factory()
            self.bus.read_i2c_block_data(self.address, REG_STATUS, 1)  # is anything answering?
        except OSError as e:
            self.close()
            raise RotaryError(f"AS5600 at 0x{self.address:02X} not answering: {e.strerror or e}",
                              code="io", fatal=True) from None

    def read(self, timeout: float = 0.1) -> RotaryReading:
        if self.bus is None:
            self.open()
        assert self.bus is not None
        t0 = time.monotonic_ns()
        try:
            b = self.bus.read_i2c_block_data(self.address, REG_STATUS, 3)
            if self.agc_every and self._n % self.agc_every == 0:
                self._agc = self.bus.read_i2c_block_data(self.address, REG_AGC, 1)[0]
        except OSError as e:
            # A transient NAK is common on a long cable; the sampler reopens after repeated ones.
            raise RotaryError(f"I²C read from 0x{self.address:02X} failed: {e.strerror or e}", code="io") from None
        t1 = time.monotonic_ns()
        self._n += 1
        if len(b) != 3:
            raise RotaryError(f"I²C read returned {len(b)} bytes, expected 3", code="io")
        status = b[0] & 0x38
        if not status & MagnetStatus.DETECTED:
            raise RotaryError(f"AS5600: no magnet detected (STATUS 0x{b[0]:02X})", code="magnet")
        raw = ((b[1] & 0x0F) << 8) | b[2]
        return RotaryReading((t0 + t1) // 2, raw, AS5600_COUNTS, status=status, agc=self._agc)

    def close(self) -> None:
        if self.bus is not None:
            try:
                self.bus.close()
            except OSError:
                pass
            self.bus = None


def _address(u: DeviceURL) -> int:
    p = u.path.strip("/")
    if not p:
        return DEFAULT_ADDRESS
    try:
        a = int(p, 0)
    except ValueError:
        raise RotaryError(f"{u.text}: I²C address {p!r} is not a number (e.g. 0x36)", code="config") from None
    if not 0x03 <= a <= 0x77:
        raise RotaryError(f"{u.text}: I²C address 0x{a:02X} outside 0x03..0x77", code="config")
    return a


def open_as5600(u: DeviceURL) -> AS5600:
    """``as5600://BUS/ADDRESS?agc_every=50``: BUS is the number N of /dev/i2c-N."""
    try:
        bus_no = int(u.host or "1")
    except ValueError:
        raise RotaryError(f"{u.text}: I²C bus must be a number (the N of /dev/i2c-N)", code="config") from None
    agc = u.get_int("agc_every", 50, 0, 1_000_000) or 0
    addr = _address(u)

    def factory() -> I2CBus:
        try:
            import smbus2
        except ImportError as e:
            raise BackendUnavailable(f"as5600:// needs smbus2 (pip install smbus2): {e}") from None
        return smbus2.SMBus(bus_no)

    return AS5600(factory, addr, agc, u.text)


def open_emulated_i2c(u: DeviceURL) -> AS5600:
    """``emulated-i2c://NAME/ADDRESS?closed=&span=&period=&noise=&hold=&magnet=`` — the AS5600 driver on
    the in-process bus NAME. On a bus with no device yet, an emulated AS5600 with that motion is attached
    at ADDRESS (tests attach their own first and drive it); on a populated bus a wrong address NAKs."""
    from egoguide.hw.rotary.i2c_emulator import EmulatedAS5600, emulated_i2c_bus
    from egoguide.hw.rotary.motion import EncoderMotion

    name = u.host or "default"
    addr = _address(u)
    agc = u.get_int("agc_every", 50, 0, 1_000_000) or 0
    motion = EncoderMotion.from_url(u)
    bus = emulated_i2c_bus(name)
    if not bus.devices:
        bus.attach(addr, EmulatedAS5600(motion))
    return AS5600(lambda: bus.handle(), addr, agc, u.text)
