"""Robotiq 2F grippers through the Robotiq URCap's ASCII socket (port 63352 on the UR controller),
which is how most UR + Robotiq rigs (UMI's UR5e with a 2F-85 among them) drive the gripper.

The protocol is line based: ``SET VAR value [VAR value ...]\n`` is answered ``ack``; ``GET VAR\n``
is answered ``VAR value``. Variables used: ``ACT`` (activate), ``GTO`` (go to), ``POS`` (0 = open,
255 = closed), ``SPE`` and ``FOR`` (0..255), ``STA`` (3 = activation complete), ``FLT`` (fault code),
``OBJ`` (object detection). Width maps linearly onto POS between the calibrated open and closed
positions, which the bring-up checklist has you measure.

``RobotiqEmulator`` is a stand-in for the gripper on loopback: a TCP server speaking the same protocol
with a finger position that moves at the commanded speed. It exists because the gripper is physical
hardware; the driver code it exercises is the one that runs on the rig.
"""

from __future__ import annotations

import logging
import socket
import socketserver
import threading
import time
from dataclasses import dataclass

log = logging.getLogger(__name__)

DEFAULT_PORT = 63352
MAX_LINE = 256  # replies are a few bytes; anything longer is not the URCap talking


class GripperError(RuntimeError):
    pass


@dataclass(frozen=True)
class RobotiqConfig:
    host: str
    port: int = DEFAULT_PORT
    open_pos: int = 0  # raw POS when fully open (calibrate: GET POS after opening)
    closed_pos: int = 255  # raw POS when fully closed on nothing
    width_open_m: float = 0.085  # 2F-85 stroke
    speed: int = 255
    force: int = 100
    timeout_s: float = 1.0
    activate_timeout_s: float = 5.0


class RobotiqGripper:
    """Blocking client; every call is one short request/answer on an open TCP connection."""

    def __init__(self, cfg: RobotiqConfig) -> None:
        self.cfg = cfg
        self.sock: socket.socket | None = None
        self._buf = b""
        self._lock = threading.Lock()

    def connect(self) -> None:
        try:
            self.sock = socket.create_connection((self.cfg.host, self.cfg.port), timeout=self.cfg.timeout_s)
        except OSError as e:
            raise GripperError(f"cannot reach the Robotiq URCap at {self.cfg.host}:{self.cfg.port} "
                               f"(is the gripper URCap installed and the gripper activated?): {e}") from None
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self.get("STA") != 3:
            self.set(ACT=1)
            deadline = time.monotonic() + self.cfg.activate_timeout_s
            while self.get("STA") != 3:
                if time.monotonic() > deadline:
                    raise GripperError("the Robotiq gripper did not finish activating")
                time.sleep(0.05)
        self.set(GTO=1)

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def _line(self) -> str:
        assert self.sock is not None
        while b"\n" not in self._buf:
            chunk = self.sock.recv(MAX_LINE)
            if not chunk:
                raise GripperError("the Robotiq URCap closed the connection")
            self._buf += chunk
            if len(self._buf) > MAX_LINE:
                raise GripperError("overlong reply from the Robotiq URCap")
        line, _, self._buf = self._buf.partition(b"\n")
        return line.decode("ascii", "replace").strip()

    def _ask(self, text: str) -> str:
        if self.sock is None:
            raise GripperError("the Robotiq gripper is not connected")
        with self._lock:
            try:
                self.sock.sendall(text.encode("ascii") + b"\n")
                return self._line()
            except OSError as e:
                raise GripperError(f"Robotiq socket error: {e}") from None

    def set(self, **values: int) -> None:
        cmd = "SET " + " ".join(f"{k} {int(v)}" for k, v in values.items())
        reply = self._ask(cmd)
        if reply != "ack":
            raise GripperError(f"Robotiq refused {cmd!r}: {reply!r}")

    def get(self, var: str) -> int:
        reply = self._ask(f"GET {var}")
        name, _, value = reply.partition(" ")
        if name != var:
            raise GripperError(f"unexpected Robotiq reply to GET {var}: {reply!r}")
        try:
            return int(value)
        except ValueError:
            raise GripperError(f"unexpected Robotiq reply to GET {var}: {reply!r}") from None

    # --- width in metres --------------------------------------------------------------------------
    def width_to_pos(self, width_m: float) -> int:
        c = self.cfg
        u = min(max(width_m / c.width_open_m, 0.0), 1.0)  # 1 = open
        return int(round(c.closed_pos + (c.open_pos - c.closed_pos) * u))

    def pos_to_width(self, pos: int) -> float:
        c = self.cfg
        span = c.open_pos - c.closed_pos
        u = (pos - c.closed_pos) / span if span else 0.0
        return min(max(u, 0.0), 1.0) * c.width_open_m

    def move(self, width_m: float) -> int:
        pos = self.width_to_pos(width_m)
        self.set(POS=pos, SPE=self.cfg.speed, FOR=self.cfg.force, GTO=1)
        return pos

    def width(self) -> float:
        return self.pos_to_width(self.get("POS"))


class RobotiqEmulator:
    """The URCap socket on loopback with one simulated 2F gripper (0..255 at ``SPE``-scaled speed)."""

    FULL_STROKE_S = 0.75  # open-to-closed time at SPE 255

    def __init__(self, host: str = "127.0.0.1", port: int = 0) -> None:
        self.pos = 0.0
        self.target = 0
        self.speed = 255
        self.force = 0
        self.act = 0
        self.gto = 0
        self.requests: list[str] = []
        self._t = time.monotonic()
        self._lock = threading.Lock()
        emu = self

        class Handler(socketserver.StreamRequestHandler):
            def handle(self) -> None:
                for raw in self.rfile:
                    line = raw.decode("ascii", "replace").strip()
                    if not line:
                        continue
                    self.wfile.write((emu.answer(line) + "\n").encode())

        class Server(socketserver.ThreadingTCPServer):
            allow_reuse_address = True
            daemon_threads = True

        self.server = Server((host, port), Handler)
        self.address = self.server.server_address
        self._thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def __enter__(self) -> RobotiqEmulator:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.shutdown()
        self.server.server_close()

    def _advance(self) -> None:
        now = time.monotonic()
        dt, self._t = now - self._t, now
        if self.act and self.gto:
            rate = 255.0 / self.FULL_STROKE_S * max(self.speed, 1) / 255.0
            d = self.target - self.pos
            self.pos += max(-rate * dt, min(rate * dt, d))

    def answer(self, line: str) -> str:
        with self._lock:
            self.requests.append(line)
            self._advance()
            words = line.split()
            if words[0] == "SET" and len(words) >= 3 and len(words) % 2 == 1:
                for k, v in zip(words[1::2], words[2::2], strict=True):
                    try:
                        n = max(0, min(255, int(v)))
                    except ValueError:
                        return "?"
                    if k == "POS":
                        self.target = n
                    elif k == "SPE":
                        self.speed = n
                    elif k == "FOR":
                        self.force = n
                    elif k == "ACT":
                        self.act = n
                    elif k == "GTO":
                        self.gto = n
                    else:
                        return "?"
                return "ack"
            if words[0] == "GET" and len(words) == 2:
                k = words[1]
                values = {"POS": round(self.pos), "STA": 3 if self.act else 0, "ACT": self.act, "GTO": self.gto,
                          "FLT": 0, "SPE": self.speed, "FOR": self.force,
                          "OBJ": 3 if abs(self.pos - self.target) < 1 else 0}
                if k in values:
                    return f"{k} {values[k]}"
            return "?"


__all__ = ["RobotiqConfig", "RobotiqGripper", "RobotiqEmulator", "GripperError", "DEFAULT_PORT"]
