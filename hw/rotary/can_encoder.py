"""A CAN encoder read through python-can. The frame id and the byte layout are configurable, since
every encoder vendor packs the angle differently:

    can://virtual/ch0?id=0x123                      python-can interface "virtual", channel "ch0"
    can://socketcan/can0?id=0x181&offset=0&size=2&endian=big&bits=12&seq=2&status=3&bitrate=500000

- ``id``: arbitration id of the encoder's frames (``extended=1`` for 29-bit ids).
- ``offset``/``size``/``endian``: where the angle sits in the data bytes; ``bits``: how many of its low
  bits count (the angle wraps at 2**bits).
- ``seq``/``status``: byte index of an 8-bit sequence counter / AS5600-style status byte (-1: none).
- ``dlc``: the frame length to insist on (default: the smallest that holds every field).
- ``filter=1`` lets the driver (the kernel, for socketcan) drop other ids; by default frames with
  another id are seen and counted as ``wrong_id``, which is what one wants on a dedicated encoder bus.

Frame time: the driver's timestamp (kernel receive time on socketcan) moved onto the monotonic clock;
python-can stamps with the wall clock.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal

from egoguide.common.registry import BackendUnavailable, DeviceURL
from egoguide.hw.rotary.base import MagnetStatus, RotaryError, RotaryReading, RotarySensor


@dataclass(frozen=True)
class CanLayout:
    can_id: int = 0x123
    extended: bool = False
    offset: int = 0
    size: int = 2
    endian: Literal["big", "little"] = "big"
    bits: int = 12
    seq: int = -1
    status: int = -1
    dlc: int = 0  # 0: derived

    @property
    def counts(self) -> int:
        return 1 << self.bits

    @property
    def min_dlc(self) -> int:
        return self.dlc or max(self.offset + self.size, self.seq + 1, self.status + 1)

    def pack(self, raw: int, seq: int = 0, status: int = int(MagnetStatus.DETECTED)) -> bytes:
        """The frame data an encoder with this layout sends (emulators and tests use it)."""
        data = bytearray(self.min_dlc)
        data[self.offset:self.offset + self.size] = (raw % self.counts).to_bytes(self.size, self.endian)
        if self.seq >= 0:
            data[self.seq] = seq & 0xFF
        if self.status >= 0:
            data[self.status] = status & 0xFF
        return bytes(data)

    def unpack(self, data: bytes) -> tuple[int, int | None, int]:
        if len(data) < self.min_dlc:
            raise RotaryError(f"CAN frame of {len(data)} bytes, layout needs {self.min_dlc}", code="length")
        raw = int.from_bytes(data[self.offset:self.offset + self.size], self.endian) & (self.counts - 1)
        seq = data[self.seq] if self.seq >= 0 else None
        status = data[self.status] if self.status >= 0 else int(MagnetStatus.DETECTED)
        return raw, seq, status

    @classmethod
    def from_url(cls, u: DeviceURL) -> CanLayout:
        ext = u.get_bool("extended", False)
        lay = cls(
            can_id=u.get_int("id", 0x123, 0, (1 << 29) - 1 if ext else 0x7FF) or 0,
            extended=ext,
            offset=u.get_int("offset", 0, 0, 63) or 0,
            size=u.get_int("size", 2, 1, 4) or 2,
            endian="little" if u.get_choice("endian", ("big", "little"), "big") == "little" else "big",
            bits=u.get_int("bits", 12, 1, 32) or 12,
            seq=u.get_int("seq", -1, -1, 63) if u.has("seq") else -1,
            status=u.get_int("status", -1, -1, 63) if u.has("status") else -1,
            dlc=u.get_int("dlc", 0, 0, 64) or 0,
        )
        if lay.bits > 8 * lay.size:
            raise RotaryError(f"{u.text}: bits={lay.bits} does not fit in size={lay.size} bytes", code="config")
        return lay


class CanRotary(RotarySensor):
    backend = "can"
    streaming = True

    def __init__(self, interface: str, channel: str, layout: CanLayout, bus_kwargs: dict[str, Any] | None = None,
                 use_filter: bool = False, url: str = "") -> None:
        self.interface = interface
        self.channel = channel
        self.layout = layout
        self.counts = layout.counts
        self.bus_kwargs = bus_kwargs or {}
        self.use_filter = use_filter
        self.url = url
        self.bus: Any = None

    def open(self) -> None:
        if self.bus is not None:
            return
        try:
            import can
        except ImportError as e:
            raise BackendUnavailable(f"can:// needs python-can (pip install python-can): {e}") from None
        kw = dict(self.bus_kwargs)
        if self.use_filter:
            mask = 0x1FFFFFFF if self.layout.extended else 0x7FF
            kw["can_filters"] = [{"can_id": self.layout.can_id, "can_mask": mask, "extended": self.layout.extended}]
        try:
            self.bus = can.Bus(interface=self.interface, channel=self.channel, **kw)
        except (can.CanError, OSError, ValueError, ImportError) as e:
            raise RotaryError(f"cannot open CAN {self.interface}:{self.channel}: {e}", code="disconnected",
                              fatal=True) from None

    def read(self, timeout: float = 0.1) -> RotaryReading:
        import can

        if self.bus is None:
            self.open()
        try:
            msg = self.bus.recv(timeout)
        except (can.CanError, OSError) as e:
            self.close()
            raise RotaryError(f"CAN {self.interface}:{self.channel} lost: {e}", code="disconnected", fatal=True) from None
        now_mono, now_wall = time.monotonic_ns(), time.time_ns()
        if msg is None:
            raise RotaryError(f"CAN: no frame from id 0x{self.layout.can_id:X} for {timeout:.2f} s", code="timeout")
        if msg.is_error_frame:
            raise RotaryError("CAN: error frame on the bus", code="bus_error")
        if msg.arbitration_id != self.layout.can_id or bool(msg.is_extended_id) != self.layout.extended \
                or msg.is_remote_frame:
            raise RotaryError(f"CAN: frame with id 0x{msg.arbitration_id:X} is not the encoder's "
                              f"0x{self.layout.can_id:X}", code="wrong_id")
        raw, seq, status = self.layout.unpack(bytes(msg.data))
        if not status & MagnetStatus.DETECTED:
            raise RotaryError(f"CAN encoder reports no magnet (status 0x{status:02X})", code="magnet")
        age = now_wall - int(msg.timestamp * 1e9) if msg.timestamp else 0
        t = now_mono - age if 0 <= age < 1_000_000_000 else now_mono  # trust the stamp only if sane
        return RotaryReading(t, raw, self.counts, seq, 256 if seq is not None else 0, status & 0x38)

    def close(self) -> None:
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception:  # noqa: BLE001 - a driver's shutdown error must not mask the original fault
                pass
            self.bus = None


def open_can(u: DeviceURL) -> CanRotary:
    interface = u.host
    channel = u.path[1:] if u.path.startswith("/") else u.path
    if not interface or not channel:
        raise RotaryError(f"{u.text}: expected can://INTERFACE/CHANNEL?id=0x123", code="config")
    layout = CanLayout.from_url(u)
    kw: dict[str, Any] = {}
    bitrate = u.get_int("bitrate", None, 1000, 8_000_000)
    if bitrate:
        kw["bitrate"] = bitrate
    return CanRotary(interface, channel, layout, kw, u.get_bool("filter", False), u.text)
