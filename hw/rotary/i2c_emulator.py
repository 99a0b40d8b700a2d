"""An in-process I²C bus with an AS5600 register map behind it, so the real AS5600 driver runs
unchanged without hardware. Buses are named (like python-can's virtual channels): a test attaches a
device to ``emulated_i2c_bus("t1")`` and drives it, and ``emulated-i2c://t1/0x36`` reads it."""

from __future__ import annotations

import errno
import threading
import time

from egoguide.hw.rotary.motion import EncoderMotion

_BUSES: dict[str, EmulatedI2CBus] = {}
_LOCK = threading.Lock()


def emulated_i2c_bus(name: str = "default") -> EmulatedI2CBus:
    with _LOCK:
        bus = _BUSES.get(name)
        if bus is None:
            bus = _BUSES[name] = EmulatedI2CBus(name)
        return bus


def remove_emulated_i2c_bus(name: str) -> None:
    with _LOCK:
        _BUSES.pop(name, None)


class EmulatedAS5600:
    """AS5600 registers computed from an ``EncoderMotion``. ZPOS/MPOS/CONF are writable and ANGLE
    honours ZPOS, as on the chip; RAW ANGLE is what the driver reads."""

    def __init__(self, motion: EncoderMotion | None = None) -> None:
        self.motion = motion or EncoderMotion()
        self.regs = bytearray(0x100)
        self.present = True  # False: the chip NAKs (unplugged, wrong address)
        self.reads = 0

    def _raw(self) -> int:
        return self.motion.raw_at(time.monotonic())

    def read(self, register: int, length: int) -> list[int]:
        self.reads += 1
        raw = self._raw()
        zpos = ((self.regs[0x01] & 0x0F) << 8) | self.regs[0x02]
        angle = (raw - zpos) % 4096
        live = {
            0x0B: self.motion.status(),
            0x0C: (raw >> 8) & 0x0F, 0x0D: raw & 0xFF,
            0x0E: (angle >> 8) & 0x0F, 0x0F: angle & 0xFF,
            0x1A: 0x80 if self.motion.magnet == "ok" else (0xFF if self.motion.magnet == "weak" else 0x00),
            0x1B: 0x06, 0x1C: 0x40,
        }
        return [live.get(r, self.regs[r]) for r in range(register, register + length) if r < 0x100]

    def write(self, register: int, values: list[int]) -> None:
        for i, v in enumerate(values):
            if register + i in (0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07, 0x08):
                self.regs[register + i] = v & 0xFF


class EmulatedI2CBus:
    def __init__(self, name: str) -> None:
        self.name = name
        self.devices: dict[int, EmulatedAS5600] = {}
        self.fail_next = 0  # this many transactions fail with EIO (a glitch on the wire)
        self._lock = threading.Lock()

    def attach(self, address: int, device: EmulatedAS5600) -> EmulatedAS5600:
        self.devices[address] = device
        return device

    def handle(self) -> _BusHandle:
        """What smbus2.SMBus(n) would be: one open file on the bus."""
        return _BusHandle(self)

    def _device(self, address: int) -> EmulatedAS5600:
        with self._lock:
            if self.fail_next > 0:
                self.fail_next -= 1
                raise OSError(errno.EIO, "Input/output error")
        dev = self.devices.get(address)
        if dev is None or not dev.present:
            raise OSError(errno.EREMOTEIO, "Remote I/O error")  # what Linux reports for a NAK
        return dev


class _BusHandle:
    def __init__(self, bus: EmulatedI2CBus) -> None:
        self.bus = bus
        self.closed = False

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]:
        if self.closed:
            raise OSError(errno.EBADF, "Bad file descriptor")
        return self.bus._device(i2c_addr).read(register, length)


    def close(self) -> None:
        self.closed = True
