"""A whole rig for the fault cases of issue 17, as a person uses it: the workstation daemon and the
edge as real processes (``egoguide workstation run`` / ``edge run`` under notify sockets), the
headset emulator in this process (its record button is ``record(on)``; what it receives is what the
person sees), the dashboard open on loopback. Faults are applied from outside: signals, deleted
device nodes, a pty closed, a silent or clock-stepped headset."""

from __future__ import annotations

import http.client
import json
import signal
import threading
import time
from pathlib import Path
from typing import Any

from ws_support import daemon_process, ws_config

from egoguide.hw.headset import HeadsetEmulator, HeadsetEmulatorConfig
from egoguide.hw.testing import (
    EGOGUIDE,
    RigPorts,
    ServiceProcess,
    edge_config,
    free_ports,
    wait_until,
    write_toml,
)
from egoguide.protocol import Guidance, RecorderEvent
from egoguide.workstation.store import Store

# The emulated headset shares two busy cores with everything else: head images are not what these
# cases are about, so none are sent; the rig has an encoder only where a case says so. The filters
# ask for what the rig has.
FILTERS = {"required": ["wrist_image", "wrist_pose", "head_pose"], "image_views": ["wrist"], "min_frames": 10,
           "max_missing_fraction": 0.5,  # a loaded machine costs pairings; not what these cases are about
           "min_duration_s": 0.5}
GUIDANCE = {"factory": "egoguide.workstation.guidance.service:create", "encoders": [{"name": "builtin"}],
            "rate_hz": 5.0, "min_items": 2}


class Rig:
    def __init__(self, tmp: Path, *, camera: str = "synthetic://?width=160&height=120&fps=20", encoder: str | dict = "",
                 guidance: bool = False, edge_sections: dict | None = None, **ws_sections: Any) -> None:
        self.tmp = Path(tmp)
        self.ports = ports = RigPorts.free()
        (self.dash_port,) = free_ports(1, "tcp")
        cfg = ws_config(self.tmp, ports.workstation, session="faults", filters=FILTERS,
                        dashboard={"enabled": True, "bind": f"127.0.0.1:{self.dash_port}"}, **ws_sections)
        self.ws_cfg = write_toml(self.tmp / "ws.toml", cfg)
        if guidance:  # an array of tables, which write_toml does not write
            with open(self.ws_cfg, "a") as fh:
                fh.write("[[consumers]]\n" + "".join(f"{k} = {_toml(v)}\n" for k, v in GUIDANCE.items()))
        self.edge_cfg = write_toml(self.tmp / "edge.toml", edge_config(
            ports, camera=camera, encoder=encoder, edge={"sender": "edge-01", "status_interval_s": 0.5},
            **(edge_sections or {})))
        self.received: list[Any] = []
        self._lock = threading.Lock()
        self.ws: ServiceProcess | None = None
        self.edge: ServiceProcess | None = None
        self.emu: HeadsetEmulator | None = None
        self.ws_runs = 0
        # The notify sockets are read all the time, as systemd does: a service whose notify socket
        # fills up blocks in sd_notify (a datagram queue of a few entries), which no rig ever sees.
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read_notify, daemon=True, name="notify-reader")

    # -- processes -------------------------------------------------------------------------------
    def start(self) -> Rig:
        self.start_ws()
        self.edge = ServiceProcess(EGOGUIDE + ["edge", "run", "--config", str(self.edge_cfg)], self.tmp, "edge")
        self.edge.wait_ready(60)
        self.emu = HeadsetEmulator(HeadsetEmulatorConfig(
            edge=("127.0.0.1", self.ports.headset), bind=("127.0.0.1", self.ports.guidance), recording="off",
            task="pick", head_image_hz=0, quiet=True), on_message=self._got).start()
        self._reader.start()
        assert wait_until(lambda: "1 rig(s)" in self.ws_status(), 60), self.ws_status()
        return self

    def _read_notify(self) -> None:
        while not self._stop.is_set():
            for p in (self.ws, self.edge):
                if p is not None:
                    with self._lock:
                        try:
                            p.notify.receive()
                        except OSError:
                            pass
                        del p.notify.lines[:-100]
            self._stop.wait(0.02)

    def start_ws(self) -> ServiceProcess:
        self.ws_runs += 1
        ws = daemon_process(self.ws_cfg, self.tmp, f"ws{self.ws_runs}")
        try:
            ws.wait_ready(90)
        except BaseException:
            ws.close()
            raise
        self.ws = ws  # the notify reader takes it over once it is ready
        return ws

    def kill_ws(self) -> None:
        assert self.ws is not None
        self.ws.send_signal(signal.SIGKILL)
        self.ws.proc.wait(30)

    def close(self) -> None:
        if self.emu is not None:
            self.emu.stop()
        errors = []
        for p in (self.edge, self.ws):
            if p is not None and p.returncode is None:
                try:
                    p.stop()
                except Exception as e:  # noqa: BLE001 - stop the rest, then say so
                    errors.append(e)
        self._stop.set()
        if self._reader.is_alive():
            self._reader.join(5)
        for p in (self.edge, self.ws):
            if p is not None:
                p.close()
        if errors:
            raise errors[0]

    def __enter__(self) -> Rig:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the person ------------------------------------------------------------------------------
    def record(self, on: bool) -> None:
        assert self.emu is not None
        self.emu.cfg.recording = "on" if on else "off"

    def _got(self, msg: Any) -> None:
        with self._lock:
            self.received.append(msg)

    def events(self, since: int = 0) -> list[RecorderEvent]:
        with self._lock:
            return [m for m in self.received[since:] if isinstance(m, RecorderEvent)]

    def kinds(self, since: int = 0) -> list[str]:
        return [e.event for e in self.events(since)]

    def mark(self) -> int:
        with self._lock:
            return len(self.received)

    def guidance(self, since: int = 0) -> list[Guidance]:
        with self._lock:
            return [m for m in self.received[since:] if isinstance(m, Guidance)]

    def wait_event(self, kind: str | tuple[str, ...], since: int = 0, n: int = 1, timeout: float = 60) -> RecorderEvent:
        kinds = (kind,) if isinstance(kind, str) else kind
        assert wait_until(lambda: sum(1 for k in self.kinds(since) if k in kinds) >= n, timeout), \
            f"the person did not see {kind} x{n}: {self.kinds(since)}; workstation: {self.ws_status()}"
        return [e for e in self.events(since) if e.event in kinds][n - 1]

    def episode(self, since: int = 0, timeout: float = 60) -> list[RecorderEvent]:
        """Record until the person sees 'started', wait for the decision; the events in between."""
        self.wait_event("started", since, timeout=timeout)
        return self.events(since)

    # -- what the user sees ------------------------------------------------------------------------
    def ws_status(self) -> str:
        """The daemon's latest STATUS= line (what systemctl status shows)."""
        return self._status(self.ws)

    def _status(self, p: ServiceProcess | None) -> str:
        if p is None:
            return ""
        with self._lock:
            if not self._reader.is_alive():
                p.notify.receive()
            lines = [ln for ln in p.notify.lines if ln.startswith("STATUS=")]
        return lines[-1] if lines else ""

    def edge_status(self) -> str:
        return self._status(self.edge)

    def dashboard(self, path: str = "/api/state") -> Any:
        c = http.client.HTTPConnection("127.0.0.1", self.dash_port, timeout=20)
        try:
            c.request("GET", path)
            r = c.getresponse()
            body = r.read()
            assert r.status == 200, (r.status, body[:200])
            return json.loads(body)
        finally:
            c.close()

    def dash_devices(self) -> dict[str, str]:
        """name -> state of the edge's devices, as the dashboard shows them."""
        try:
            st = self.dashboard()
        except (OSError, AssertionError, ValueError):
            return {}
        for r in st.get("rigs", []):
            devs = (r.get("devices") or {}).get("devices") or []
            return {d["name"]: d["state"] for d in devs}
        return {}

    def rows(self) -> list:
        store = Store(self.tmp / "state" / "store", readonly=True)
        try:
            return store.catalog.episodes(finalized=False)
        finally:
            store.close()

    def load(self, episode_id: str) -> dict[str, Any]:
        store = Store(self.tmp / "state" / "store", readonly=True)
        try:
            ok, why = store.verify(episode_id)
            with store.load_episode(episode_id) as ep:
                return {"verified": ok, "why": why, "index": [int(x) for x in ep.index],
                        "missing": [int(x) for x in ep.missing], "t_ns": [int(x) for x in ep.t_ns]}
        finally:
            store.close()


def _toml(v: Any) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + "}"
    return json.dumps(v)


def settle(seconds: float) -> None:
    """Let the rig run (record) for a while: a duration of the person's action, not a wait for a result."""
    time.sleep(seconds)
