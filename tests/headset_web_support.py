"""Shared by the headset-page tests and benchmark: a real edge service with the page enabled (synthetic
wrist camera, real UDP to a stand-in workstation), and a Python stand-in for the page that speaks the
WebSocket protocol (pairing hello, binary envelopes, clock-sync answers on its own clock)."""

from __future__ import annotations

import contextlib
import json
import threading
import time
from pathlib import Path
from typing import Any

from egoguide.edge.config import config_from_dict
from egoguide.edge.service import EdgeService
from egoguide.hw.testing import RigPorts, edge_config, wait_until
from egoguide.protocol import (
    DeviceStatus,
    EdgeFrame,
    Encoder,
    HeadsetPacket,
    Pose,
    TimeSyncRequest,
    decode_envelope,
)
from egoguide.protocol.transport import open_transport

BROWSER_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                "--disable-sync", "--no-first-run", "--disable-quic",
                # Chromium's fake camera (a moving test pattern) at the Quest's passthrough rate. Camera
                # permission is granted per browser context (Playwright), so a test can also refuse it.
                "--use-fake-device-for-media-stream=fps=30", "--autoplay-policy=no-user-gesture-required"]
CHROMIUM = "/usr/bin/chromium"


class WebRig:
    """An edge service with [web] on, run by a thread like `egoguide edge run`, and a workstation socket."""

    def __init__(self, tmp: Path, key: bytes | None = None, web: dict[str, Any] | None = None,
                 merge: dict[str, Any] | None = None, camera: str = "synthetic://?width=160&height=120&fps=20"):
        p = RigPorts.free()
        self.key = key
        self.cfg = config_from_dict(edge_config(
            p, camera=camera, exumi=False, edge={"sender": "edge-web", "status_interval_s": 0.5, "ready_timeout_s": 3.0},
            web={"enabled": True, "bind": "127.0.0.1:0", "tls": "off", "state_dir": str(tmp / "web"), **(web or {})},
            merge=merge or {}))
        self.ws = open_transport(f"udp://127.0.0.1:{p.control}?bind=127.0.0.1:{p.workstation}", key=key, sender="ws",
                                 clock="ws")
        self.edge = EdgeService(self.cfg, key).start()
        self.web = self.edge.web
        self.link = self.edge.headset
        self.frames: list[EdgeFrame] = []
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._loop, daemon=True),
                         threading.Thread(target=self._recv, daemon=True)]
        for t in self._threads:
            t.start()

    @property
    def port(self) -> int:
        return int(self.web.port)

    def url(self, query: str = "") -> str:
        return f"{self.web.scheme}://127.0.0.1:{self.port}/{query}"

    def _loop(self) -> None:
        while not self._stop.is_set():
            self.edge.step()
            self.edge.maybe_send_status()

    def _recv(self) -> None:
        while not self._stop.is_set():
            r = self.ws.recv(timeout=0.05)
            if r is not None and isinstance(r.msg, EdgeFrame):
                self.frames.append(r.msg)
            elif r is not None and isinstance(r.msg, DeviceStatus):
                self.last_status = r.msg

    def frames_after(self, t_ns: int, n: int, timeout: float = 5.0, pred: Any = None) -> list[EdgeFrame]:
        def ok(f: EdgeFrame) -> bool:
            return f.t_ns > t_ns and (pred is None or pred(f))

        assert wait_until(lambda: sum(1 for f in self.frames if ok(f)) >= n, timeout), \
            f"only {sum(1 for f in self.frames if ok(f))} of {n} frames"
        return [f for f in self.frames if ok(f)][:n]

    def to_workstation(self, msg: Any) -> None:
        """What the workstation daemon does: send to the edge's control port."""
        self.ws.send(msg)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=3)
        self.edge.close()
        self.ws.close()


class Closed(Exception):
    def __init__(self, code: int | None, reason: str) -> None:
        super().__init__(f"{code} {reason}")
        self.code = code
        self.reason = reason


class PageClient:
    """The page's side of the socket, in Python: pair or resume, then envelopes both ways.

    Its clock is ``monotonic_ns() + offset_ns`` (a headset whose clock is far from the edge's); it
    answers TimeSyncRequests from a reader thread with t2 at arrival and t3 just before sending.
    """

    def __init__(self, url: str, *, ssl: Any = None, offset_ns: int = 0) -> None:
        from websockets.sync.client import connect

        self.offset_ns = offset_ns
        self._stack = contextlib.ExitStack()
        self.conn = self._stack.enter_context(
            connect(url, ssl=ssl, max_size=None, compression=None, open_timeout=5, close_timeout=2))
        self.welcome: dict[str, Any] = {}
        self.encoder: Encoder | None = None
        self.received: list[Any] = []  # decoded envelopes other than TimeSyncRequest
        self.sync_answered = 0
        self._reader: threading.Thread | None = None
        self.closed: Closed | None = None

    def clock(self) -> int:
        return time.monotonic_ns() + self.offset_ns

    def hello(self, **fields: Any) -> dict[str, Any]:
        """Send the JSON hello; the welcome, or Closed(code, reason)."""
        from websockets.exceptions import ConnectionClosed

        try:
            self.conn.send(json.dumps(fields))
            first = self.conn.recv(timeout=5)
        except ConnectionClosed as e:
            rcvd = e.rcvd
            raise Closed(rcvd.code if rcvd else None, rcvd.reason if rcvd else "") from None
        w = json.loads(first)
        assert w["op"] == "welcome"
        self.welcome = w
        key = bytes.fromhex(w["key"]) if w["key"] else None
        self.key = key
        self.encoder = Encoder(w["sender"], "headset", key, clock_ns=self.clock)
        return w

    def pair(self, code: str) -> dict[str, Any]:
        return self.hello(op="pair", code=code, name="pytest page")

    def resume(self, token: str) -> dict[str, Any]:
        return self.hello(op="hello", token=token)

    def start_reader(self) -> PageClient:
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        return self

    def _read(self) -> None:
        from websockets.exceptions import ConnectionClosed

        while True:
            try:
                data = self.conn.recv()
            except ConnectionClosed as e:
                rcvd = e.rcvd
                self.closed = Closed(rcvd.code if rcvd else None, rcvd.reason if rcvd else "")
                return
            t2 = self.clock()
            if isinstance(data, str):
                self.received.append(json.loads(data))
                continue
            env = decode_envelope(data, self.key)
            if isinstance(env.msg, TimeSyncRequest):
                from egoguide.protocol.clocksync import make_reply

                assert self.encoder is not None
                self.conn.send(self.encoder.encode(make_reply(env.msg, t2, self.clock())))
                self.sync_answered += 1
            else:
                self.received.append(env)

    def send(self, msg: Any) -> bytes:
        assert self.encoder is not None
        data = self.encoder.encode(msg)
        self.conn.send(data)
        return data

    def send_raw(self, data: bytes | str) -> None:
        self.conn.send(data)

    def packet(self, head: Pose, wrist: Pose, **kw: Any) -> HeadsetPacket:
        return HeadsetPacket(t_ns=self.clock(), head=head, wrist=wrist, **kw)

    def close(self) -> None:
        try:
            self._stack.close()
        except Exception:  # noqa: BLE001 - already gone
            pass
        if self._reader is not None:
            self._reader.join(timeout=3)
