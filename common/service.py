"""Service plumbing shared by the edge, workstation and robot-bridge daemons.

- ``Notifier``: sd_notify (``READY=1``, ``WATCHDOG=1``, ``STATUS=``, ``STOPPING=1``) through
  systemd-python where it is installed, else by writing the datagram to ``$NOTIFY_SOCKET`` ourselves
  (a path, or an abstract socket when it starts with ``@``). Outside systemd it does nothing.
- ``watchdog_interval_s()``: how often to ping, half of ``$WATCHDOG_USEC`` as sd_watchdog_enabled(3)
  advises, or None when the watchdog is off or meant for another process (``$WATCHDOG_PID``).
- ``Service``: a stop event set by SIGTERM/SIGINT, watchdog pacing from the main loop, and ``STATUS=``
  lines sent only when they change (and at most a few per second), so a daemon's main loop is::

      svc = Service("edge")
      svc.install_signal_handlers()
      ... bring devices up ...
      svc.ready("streaming to 10.0.0.2:7720")
      while not svc.stopping:
          ... one iteration ...
          svc.tick(status_line)
      svc.stop("shutting down")

- ``ErrorCounter``: counts errors per kind and logs them at a bounded rate, so a flood of bad packets
  is visible in the journal without filling it.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger(__name__)

_MAX_STATUS = 200  # systemctl status shows one line; keep it short enough to read


def _systemd_notify() -> Callable[[str], bool] | None:
    try:
        from systemd import daemon
    except ImportError:
        return None
    return daemon.notify


class Notifier:
    """Sends sd_notify state lines. ``backend`` is "systemd" (systemd-python), "socket" (our own
    datagram writer) or "auto" (systemd-python if importable). With no socket it is a no-op."""

    def __init__(self, backend: str = "auto", socket_path: str | None = None) -> None:
        if backend not in ("auto", "systemd", "socket"):
            raise ValueError(f"notify backend must be auto, systemd or socket, not {backend!r}")
        self._path = socket_path if socket_path is not None else os.environ.get("NOTIFY_SOCKET", "")
        self._lib = _systemd_notify() if backend in ("auto", "systemd") else None
        if backend == "systemd" and self._lib is None:
            raise ImportError("systemd-python is not installed (pip install 'egoguide[systemd]')")
        # systemd-python reads $NOTIFY_SOCKET itself; use it only when we talk to that same socket.
        if self._lib is not None and socket_path is not None and socket_path != os.environ.get("NOTIFY_SOCKET"):
            self._lib = None
        self.backend = "systemd" if self._lib is not None else "socket"
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self.sent = 0
        self.failed = 0

    @property
    def enabled(self) -> bool:
        return bool(self._path)

    def notify(self, *lines: str) -> bool:
        """Send ``KEY=VALUE`` lines as one notification. Returns False when nothing was sent.
        Never raises: a lost notification must not take the daemon down (the man page says the same)."""
        if not self._path or not lines:
            return False
        payload = "\n".join(lines)
        with self._lock:
            try:
                ok = self._lib(payload) if self._lib is not None else self._send(payload.encode())
            except OSError as e:
                self.failed += 1
                log.debug("sd_notify failed: %s", e)
                return False
        if ok:
            self.sent += 1
        else:
            self.failed += 1
        return bool(ok)

    def _send(self, data: bytes) -> bool:
        path = self._path
        if path[0] not in ("/", "@"):
            return False  # vsock: and other schemes are not ours to speak
        addr = "\0" + path[1:] if path[0] == "@" else path
        if self._sock is None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self._sock.sendto(data, addr)
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.notify("READY=1", *([f"STATUS={_line(status)}"] if status else []))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={_line(text)}")

    def stopping(self, status: str | None = None) -> bool:
        return self.notify("STOPPING=1", *([f"STATUS={_line(status)}"] if status else []))

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None


def _line(text: str) -> str:
    one = " ".join(str(text).split())
    return one if len(one) <= _MAX_STATUS else one[: _MAX_STATUS - 1] + "…"


def watchdog_interval_s(environ: dict[str, str] | None = None) -> float | None:
    """Seconds between WATCHDOG=1 pings (half of WATCHDOG_USEC), or None when the watchdog is off."""
    env = os.environ if environ is None else environ
    usec = env.get("WATCHDOG_USEC", "")
    pid = env.get("WATCHDOG_PID", "")
    if pid:
        try:
            if int(pid) != os.getpid():
                return None
        except ValueError:
            return None
    try:
        n = int(usec)
    except ValueError:
        return None
    return n / 2e6 if n > 0 else None


def die_with_parent() -> Callable[[], None] | None:
    """A ``preexec_fn`` asking Linux to SIGTERM the child when its parent dies, SIGKILL included (for
    children in their own session or process group, which nothing else would stop): ``egoguide demo``,
    ``egoguide emulate rig``. None where prctl is not available."""
    import ctypes

    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    parent = os.getpid()

    def fn() -> None:
        prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the parent died between fork and prctl
            os.kill(os.getpid(), signal.SIGTERM)

    return fn


class Service:
    """Lifecycle of one daemon: signals, readiness, watchdog, status. Thread-safe ``request_stop``."""

    def __init__(self, name: str, notifier: Notifier | None = None, status_interval_s: float = 0.5,
                 environ: dict[str, str] | None = None) -> None:
        self.name = name
        self.notifier = notifier or Notifier()
        self.watchdog_s = watchdog_interval_s(environ)
        self.status_interval_s = status_interval_s
        self._stop = threading.Event()
        self.stop_reason = ""
        self.started = time.monotonic()
        self._last_ping = 0.0
        self._last_status = ""
        self._last_status_t = 0.0
        self.is_ready = False
        self._old_handlers: dict[int, Any] = {}

    # --- stopping -------------------------------------------------------------------------------
    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    @property
    def stop_event(self) -> threading.Event:
        """Set when a stop was requested (for threads that wait on it)."""
        return self._stop

    def request_stop(self, reason: str = "stop requested") -> None:
        if not self._stop.is_set():
            self.stop_reason = reason
            self._stop.set()

    def wait(self, seconds: float) -> bool:
        """Sleep up to ``seconds``; True if a stop was requested meanwhile."""
        return self._stop.wait(max(0.0, seconds))

    def install_signal_handlers(self) -> None:
        """SIGTERM (systemctl stop) and SIGINT (Ctrl-C) ask the main loop to finish cleanly."""
        if threading.current_thread() is not threading.main_thread():
            return  # signal handlers can only be installed from the main thread

        def handler(signum: int, _frame: Any) -> None:
            name = signal.Signals(signum).name
            if self._stop.is_set():  # a second Ctrl-C: the user means it
                raise KeyboardInterrupt
            log.info("%s: received %s, shutting down", self.name, name)
            self.request_stop(name)

        for sig in (signal.SIGTERM, signal.SIGINT):
            self._old_handlers[sig] = signal.signal(sig, handler)

    def restore_signal_handlers(self) -> None:
        for sig, h in self._old_handlers.items():
            signal.signal(sig, h)
        self._old_handlers.clear()

    # --- notifications --------------------------------------------------------------------------
    def ready(self, status: str = "") -> None:
        self.is_ready = True
        self._last_status = status
        self._last_status_t = time.monotonic()
        self.notifier.ready(status or f"{self.name} ready")
        self._last_ping = time.monotonic()
        log.info("%s ready%s", self.name, f": {status}" if status else "")

    def tick(self, status: str | None = None, now: float | None = None) -> None:
        """Call once per main-loop iteration: pings the watchdog when due and sends a changed status
        (at most every ``status_interval_s``). Pinging here, not from a helper thread, is the point:
        a stuck main loop must let the watchdog fire."""
        now = time.monotonic() if now is None else now
        if self.watchdog_s is not None and now - self._last_ping >= self.watchdog_s:
            self.notifier.watchdog()
            self._last_ping = now
        if status is not None and status != self._last_status \
                and now - self._last_status_t >= self.status_interval_s:
            self.notifier.status(status)
            self._last_status = status
            self._last_status_t = now

    def stop(self, status: str = "") -> None:
        self.notifier.stopping(status or f"{self.name} stopping ({self.stop_reason or 'done'})")
        self.notifier.close()
        self.restore_signal_handlers()

    @property
    def uptime_s(self) -> float:
        return time.monotonic() - self.started


@dataclass
class ErrorCounter:
    """Counts errors by kind and logs each kind at most ``burst`` times per ``interval_s`` seconds,
    then one summary line with how many were suppressed. Thread-safe."""

    name: str = ""
    interval_s: float = 10.0
    burst: int = 3
    logger: logging.Logger = field(default_factory=lambda: log)
    level: int = logging.WARNING
    counts: dict[str, int] = field(default_factory=dict)
    last_error: str = ""
    _window: dict[str, tuple[float, int, int]] = field(default_factory=dict)  # kind -> (start, logged, suppressed)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, kind: str, message: str = "", now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        text = f"{kind}: {message}" if message else kind
        with self._lock:
            self.counts[kind] = self.counts.get(kind, 0) + 1
            self.last_error = text
            start, logged, suppressed = self._window.get(kind, (now, 0, 0))
            if now - start >= self.interval_s:
                if suppressed:
                    self.logger.log(self.level, "%s%s: %d more suppressed in the last %.0f s", self._prefix(),
                                    kind, suppressed, now - start)
                start, logged, suppressed = now, 0, 0
            if logged < self.burst:
                self.logger.log(self.level, "%s%s", self._prefix(), text)
                logged += 1
            else:
                suppressed += 1
            self._window[kind] = (start, logged, suppressed)

    def _prefix(self) -> str:
        return f"{self.name}: " if self.name else ""

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def get(self, kind: str) -> int:
        with self._lock:
            return self.counts.get(kind, 0)

    def as_dict(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)


__all__ = ["Notifier", "Service", "ErrorCounter", "watchdog_interval_s"]
