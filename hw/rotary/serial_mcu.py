"""A microcontroller that streams encoder readings over USB serial, and the framing it speaks.

Framing (v1), one ASCII line per reading, NMEA-style so it is easy to emit from an Arduino and to
read in a terminal:

    $ENC,<seq>,<raw>,<status>*<ck>\\n            e.g.  $ENC,17,2048,20*6E

- ``seq``: decimal 0..65535, +1 per reading, wrapping; a gap tells the host how many were lost.
- ``raw``: decimal angle in counts, 0..counts-1 (4095 for an AS5600).
- ``status``: two hex digits, the AS5600 STATUS byte (0x20 magnet detected, 0x10 too weak, 0x08 too
  strong); an MCU without one sends 20.
- ``ck``: two hex digits (either case), XOR of every byte strictly between ``$`` and ``*``.
- A line ends with ``\\n`` (a ``\\r`` before it is ignored) and is at most 48 bytes.

Resynchronisation: the host discards bytes until a ``$``; a ``$`` inside a frame starts a new frame
(the cut one is counted as truncated); a line longer than the limit, or without ``*``, is discarded.
Each discarded run is counted once, by cause, and reading goes on with the next frame.

    serial:///dev/ttyACM0?baud=115200&counts=4096&latency_ms=0

The port goes to pyserial's ``serial_for_url`` (so a by-id path or a pty works the same way).
"""

from __future__ import annotations

import collections
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

from egoguide.common.registry import BackendUnavailable, DeviceURL
from egoguide.hw.rotary.base import AS5600_COUNTS, MagnetStatus, RotaryError, RotaryReading, RotarySensor

if TYPE_CHECKING:
    import serial

MAX_LINE = 48
SEQ_MODULUS = 65536
_TAG = b"ENC"


def checksum(body: bytes) -> int:
    c = 0
    for b in body:
        c ^= b
    return c


def format_frame(seq: int, raw: int, status: int = 0x20) -> bytes:
    body = b"ENC,%d,%d,%02X" % (seq % SEQ_MODULUS, raw, status & 0xFF)
    return b"$" + body + b"*%02X\n" % checksum(body)


@dataclass(frozen=True, slots=True)
class Frame:
    seq: int
    raw: int
    status: int


class FrameParser:
    """Incremental parser: ``feed(bytes)`` yields ``Frame`` or ``RotaryError`` items in order."""

    def __init__(self, counts: int = AS5600_COUNTS) -> None:
        self.counts = counts
        self._buf = bytearray()
        self._in_frame = False
        self._garbage = False
        self._skipping = False  # after an over-long line: drop bytes up to its end, counted once

    def feed(self, data: bytes) -> Iterator[Frame | RotaryError]:
        for byte in data:
            if not self._in_frame:
                if self._skipping:
                    if byte not in (0x0A, 0x24):
                        continue
                    self._skipping = False
                if byte == 0x24:  # '$'
                    self._in_frame = True
                    self._buf.clear()
                    if self._garbage:
                        self._garbage = False
                        yield RotaryError("serial: garbage bytes between frames skipped", code="garbage")
                elif byte not in (0x0A, 0x0D):
                    self._garbage = True
                continue
            if byte == 0x24:  # a new frame began before this one ended
                yield RotaryError("serial: frame cut short by a new '$'", code="truncated")
                self._buf.clear()
                continue
            if byte == 0x0A:
                self._in_frame = False
                yield self._parse(bytes(self._buf).rstrip(b"\r"))
                continue
            self._buf.append(byte)
            if len(self._buf) > MAX_LINE:
                self._in_frame = False
                self._garbage = False
                self._skipping = True
                yield RotaryError(f"serial: line longer than {MAX_LINE} bytes discarded", code="garbage")

    def _parse(self, line: bytes) -> Frame | RotaryError:
        body, star, ck = line.partition(b"*")
        if not star or len(ck) != 2:
            return RotaryError(f"serial: frame without checksum: {line[:MAX_LINE]!r}", code="truncated")
        try:
            want = int(ck, 16)
        except ValueError:
            return RotaryError(f"serial: checksum {ck!r} is not hex", code="format")
        if checksum(body) != want:
            return RotaryError(f"serial: checksum mismatch in {line!r}", code="checksum")
        parts = body.split(b",")
        if len(parts) != 4 or parts[0] != _TAG:
            return RotaryError(f"serial: expected ENC,seq,raw,status, got {body!r}", code="format")
        try:
            seq, raw, status = int(parts[1]), int(parts[2]), int(parts[3], 16)
        except ValueError:
            return RotaryError(f"serial: non-numeric field in {body!r}", code="format")
        if not (0 <= seq < SEQ_MODULUS and 0 <= raw < self.counts and 0 <= status <= 0xFF):
            return RotaryError(f"serial: field out of range in {body!r}", code="format")
        return Frame(seq, raw, status)


class SerialRotary(RotarySensor):
    backend = "serial"
    streaming = True

    def __init__(self, port: str, baud: int = 115200, counts: int = AS5600_COUNTS, latency_ns: int = 0,
                 url: str = "") -> None:
        self.port = port
        self.baud = baud
        self.counts = counts
        self.latency_ns = latency_ns  # USB-serial delivery latency to subtract from the receive time
        self.url = url
        self.parser = FrameParser(counts)
        self._ser: serial.Serial | None = None
        self._pending: collections.deque[tuple[int, Frame | RotaryError]] = collections.deque()

    def open(self) -> None:
        if self._ser is not None:
            return
        try:
            import serial
        except ImportError as e:
            raise BackendUnavailable(f"serial:// needs pyserial (pip install pyserial): {e}") from None
        try:
            self._ser = serial.serial_for_url(self.port, baudrate=self.baud, timeout=0.05)
            # Whatever queued up while nobody read is stale: its receive time would be wrong.
            self._ser.reset_input_buffer()
        except (serial.SerialException, OSError, ValueError) as e:
            self._ser = None
            raise RotaryError(f"cannot open serial port {self.port}: {e}", code="disconnected", fatal=True) from None
        self.parser = FrameParser(self.counts)
        self._pending.clear()

    def read(self, timeout: float = 0.1) -> RotaryReading:
        import serial

        if self._ser is None:
            self.open()
        deadline = time.monotonic() + timeout
        while not self._pending:
            left = deadline - time.monotonic()
            if left <= 0:
                raise RotaryError(f"serial: no frame from {self.port} for {timeout:.2f} s", code="timeout")
            assert self._ser is not None  # open() set it or raised
            try:
                self._ser.timeout = min(left, 0.05)
                data = self._ser.read(max(1, min(self._ser.in_waiting, 4096)))
            except (serial.SerialException, OSError, TypeError) as e:
                self.close()
                raise RotaryError(f"serial port {self.port} lost: {e}", code="disconnected", fatal=True) from None
            if data:
                now = time.monotonic_ns() - self.latency_ns
                for item in self.parser.feed(data):
                    self._pending.append((now, item))
        t, item = self._pending.popleft()
        if isinstance(item, RotaryError):
            raise item
        if not item.status & MagnetStatus.DETECTED:
            raise RotaryError(f"serial encoder reports no magnet (status 0x{item.status:02X})", code="magnet")
        return RotaryReading(t, item.raw, self.counts, item.seq, SEQ_MODULUS, item.status & 0x38)

    def close(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            except OSError:
                pass
            self._ser = None


def open_serial(u: DeviceURL) -> SerialRotary:
    port = u.target
    if not port:
        raise RotaryError(f"{u.text}: needs a port, e.g. serial:///dev/ttyACM0", code="config")
    baud = u.get_int("baud", 115200, 300, 12_000_000) or 115200
    counts = u.get_int("counts", AS5600_COUNTS, 2, 1 << 24) or AS5600_COUNTS
    lat = u.get_float("latency_ms", 0.0, 0.0, 1000.0) or 0.0
    return SerialRotary(port, baud, counts, int(lat * 1e6), u.text)
