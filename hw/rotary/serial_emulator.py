"""An emulated encoder MCU on a pseudo-terminal: the host opens the pty's slave (or a stable symlink
to it, like /dev/serial/by-id/...) with the real serial backend and reads the real framing.

Faults on demand, for tests and demos: noise on the value, garbage bytes between frames, truncated
frames, corrupted checksums, and unplugging (``disconnect()`` closes the pty, so the host's reads
fail exactly as with a pulled USB cable; ``reconnect()`` makes a new pty behind the same symlink).
"""

from __future__ import annotations

import errno
import os
import random
import threading
import time
import tty
from dataclasses import dataclass

from egoguide.hw.rotary.motion import EncoderMotion
from egoguide.hw.rotary.serial_mcu import format_frame


@dataclass
class SerialFaults:
    garbage: float = 0.0  # probability per frame of a burst of random bytes before it
    truncate: float = 0.0  # probability per frame of cutting it short (no newline)
    corrupt: float = 0.0  # probability per frame of a flipped character (checksum error)
    drop: float = 0.0  # probability per frame of not sending it (seq gap)


class SerialEncoderEmulator:
    def __init__(self, motion: EncoderMotion | None = None, rate_hz: float = 200.0, link: str | None = None,
                 faults: SerialFaults | None = None, seed: int = 0) -> None:
        self.motion = motion or EncoderMotion()
        self.rate_hz = rate_hz
        self.link = link  # a symlink kept pointing at the current pty slave
        self.faults = faults or SerialFaults()
        self._rng = random.Random(seed)
        self._master: int | None = None
        self._slave: int | None = None
        self.port = ""
        self.seq = 0
        self.sent = 0
        self.overruns = 0  # frames dropped because nobody read and the pty buffer was full
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._open_pty()

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.port = os.ttyname(slave)
        if self.link:
            tmp = f"{self.link}.tmp{os.getpid()}"
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            os.symlink(self.port, tmp)
            os.replace(tmp, self.link)

    @property
    def path(self) -> str:
        """What the host should open."""
        return self.link or self.port

    def start(self) -> SerialEncoderEmulator:
        self._thread = threading.Thread(target=self._run, name="serial-encoder-emulator", daemon=True)
        self._thread.start()
        return self

    def write(self, data: bytes) -> None:
        """Put raw bytes on the line (a test's own garbage)."""
        with self._lock:
            if self._master is None:
                return
            try:
                os.write(self._master, data)
            except BlockingIOError:
                self.overruns += 1
            except OSError as e:
                if e.errno not in (errno.EIO, errno.EBADF):
                    raise

    def _frame(self) -> bytes:
        f, rng = self.faults, self._rng
        data = format_frame(self.seq, self.motion.raw_at(time.monotonic()), self.motion.status())
        self.seq = (self.seq + 1) % 65536
        out = b""
        if f.garbage and rng.random() < f.garbage:
            out += bytes(rng.choice(b"0123456789ABCDEF,*#@!\x00\xff\r") for _ in range(rng.randint(1, 12)))
        if f.drop and rng.random() < f.drop:
            return out
        if f.corrupt and rng.random() < f.corrupt:
            i = rng.randrange(5, len(data) - 4)
            data = data[:i] + bytes([data[i] ^ 0x01]) + data[i + 1:]
        if f.truncate and rng.random() < f.truncate:
            data = data[: rng.randrange(2, len(data) - 1)]
        return out + data

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        nxt = time.monotonic()
        while not self._stop.is_set():
            self.write(self._frame())
            self.sent += 1
            nxt += period
            delay = nxt - time.monotonic()
            if delay < -period:  # fell behind (machine busy): do not burst to catch up
                nxt = time.monotonic()
            elif delay > 0:
                self._stop.wait(delay)

    def disconnect(self) -> None:
        """Pull the cable: the host's next read fails."""
        with self._lock:
            for fd in (self._master, self._slave):
                if fd is not None:
                    os.close(fd)
            self._master = self._slave = None
            if self.link:
                try:
                    os.unlink(self.link)
                except FileNotFoundError:
                    pass

    def reconnect(self) -> None:
        """Plug it back in: a new pty, the symlink moved to it."""
        with self._lock:
            if self._master is None:
                self._open_pty()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        self.disconnect()

    def __enter__(self) -> SerialEncoderEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
