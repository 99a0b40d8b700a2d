"""An encoder on python-can's bus (the in-process ``virtual`` interface in tests): sends the angle in
the configured layout at a fixed rate, plus whatever bad frames a test asks for."""

from __future__ import annotations

import threading
import time
from typing import Any

from egoguide.hw.rotary.base import MagnetStatus
from egoguide.hw.rotary.can_encoder import CanLayout
from egoguide.hw.rotary.motion import EncoderMotion


class CanEncoderEmulator:
    def __init__(self, channel: str = "ch0", layout: CanLayout | None = None, motion: EncoderMotion | None = None,
                 rate_hz: float = 200.0, interface: str = "virtual", **bus_kwargs: Any) -> None:
        import can

        self.layout = layout or CanLayout()
        self.motion = motion or EncoderMotion(counts=self.layout.counts)
        self.rate_hz = rate_hz
        self.bus = can.Bus(interface=interface, channel=channel, **bus_kwargs)
        self.seq = 0
        self.sent = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def send_frame(self, data: bytes, can_id: int | None = None, extended: bool | None = None) -> None:
        import can

        self.bus.send(can.Message(arbitration_id=self.layout.can_id if can_id is None else can_id,
                                  is_extended_id=self.layout.extended if extended is None else extended,
                                  data=data))

    def send_reading(self) -> None:
        status = self.motion.status() if self.layout.status >= 0 else int(MagnetStatus.DETECTED)
        self.send_frame(self.layout.pack(self.motion.raw_at(time.monotonic()), self.seq, status))
        self.seq = (self.seq + 1) % 256
        self.sent += 1

    def start(self) -> CanEncoderEmulator:
        self._thread = threading.Thread(target=self._run, name="can-encoder-emulator", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        nxt = time.monotonic()
        while not self._stop.is_set():
            self.send_reading()
            nxt += period
            delay = nxt - time.monotonic()
            if delay < -period:
                nxt = time.monotonic()
            elif delay > 0:
                self._stop.wait(delay)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        self.bus.shutdown()

    def __enter__(self) -> CanEncoderEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
