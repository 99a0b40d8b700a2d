"""Helpers for the workstation tests: free ports, a test edge over real UDP, the daemon in a thread or
as a real subprocess with a notify socket, and a comparison of two stores' episodes."""

from __future__ import annotations

import hashlib
import os
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

from egoguide.hw.testing import FRAME_NS
from egoguide.protocol.transport import open_transport
from egoguide.workstation.config import from_dict
from egoguide.workstation.daemon import WorkstationDaemon


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def ws_config(tmp_path: Path, port: int, session: str = "t", **sections) -> dict:
    d = {
        "workstation": {"state_dir": str(tmp_path / "state"), "status_interval_s": 0.1},
        "ingest": {"urls": [f"udp://?bind=127.0.0.1:{port}"], "clock_sync": False},
        "recorder": {"session": session, "silence_timeout_s": 1.0},
        "store": {"reserve_mb": 0.5, "min_free_mb": 1},
    }
    for k, v in sections.items():
        d.setdefault(k, {}).update(v)
    return d


def write_toml(path: Path, d: dict) -> Path:
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f'"{k}" = {val(x)}' for k, x in v.items()) + "}"
        return repr(v)

    lines = []
    for sec, body in d.items():
        lines.append(f"[{sec}]")
        lines += [f"{k} = {val(v)}" for k, v in body.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


class EdgeSender:
    """A stand-in edge: real EdgeFrames over real UDP from its own socket, and what comes back."""

    def __init__(self, port: int, sender: str = "edge-01") -> None:
        self.t = open_transport(f"udp://127.0.0.1:{port}?bind=127.0.0.1:0", sender=sender, clock="edge")
        self.sent = 0

    def send(self, frames, on=lambda k: True, period_s: float = 0.0) -> None:
        for k, f in enumerate(frames):
            self.t.send(replace(f, recording=on(k)))
            self.sent += 1
            if period_s:
                time.sleep(period_s)

    def events(self, timeout: float = 0.5, until: str | None = None, n: int = 0):
        """RecorderEvents received (waiting until ``until`` was seen ``n`` times, or ``timeout``)."""
        out = []
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            r = self.t.recv(timeout=0.05)
            if r is not None and r.msg.TYPE == "RecorderEvent":
                out.append(r.msg)
                if until and sum(1 for e in out if e.event == until) >= max(1, n):
                    break
        return out

    def close(self) -> None:
        self.t.close()


@contextmanager
def daemon_thread(cfg_dict: dict, consumers=None):
    cfg = from_dict(cfg_dict)
    d = WorkstationDaemon(cfg, consumers=consumers)
    d.svc.install_signal_handlers = lambda: None  # signals belong to the test runner
    th = threading.Thread(target=d.run, name="daemon", daemon=True)
    th.start()
    end = time.monotonic() + 10
    while not d.svc.is_ready and th.is_alive() and time.monotonic() < end:
        time.sleep(0.02)
    assert d.svc.is_ready, "daemon did not become ready"
    try:
        yield d
    finally:
        d.svc.request_stop("test done")
        th.join(timeout=20)


class NotifySocket:
    """A fake systemd notify socket: collects what the daemon sends."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.s.bind(str(path))
        self.s.settimeout(0.1)
        self.lines: list[str] = []

    def wait_for(self, prefix: str, timeout: float = 15.0) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for ln in self.lines:
                if ln.startswith(prefix):
                    return ln
            try:
                data = self.s.recv(4096)
            except TimeoutError:
                continue
            self.lines += data.decode().split("\n")
        raise AssertionError(f"no {prefix!r} from the daemon; got {self.lines}")

    def close(self) -> None:
        self.s.close()


def start_daemon_process(config: Path, notify: NotifySocket, log: Path, watchdog_usec: int = 0,
                         extra: list[str] | None = None) -> subprocess.Popen:
    env = dict(os.environ, NOTIFY_SOCKET=str(notify.path), PYTHONUNBUFFERED="1")
    env.pop("WATCHDOG_USEC", None)
    if watchdog_usec:
        env["WATCHDOG_USEC"] = str(watchdog_usec)
    cmd = [sys.executable, "-m", "egoguide.cli.main", "workstation", "run", "--config", str(config), *(extra or [])]
    with open(log, "ab") as fh:
        return subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env)


def episode_digest(store, row) -> dict:
    """What must be equal between a live recording and its replay."""
    with store.load_episode(row.id) as ep:
        h = hashlib.sha256()
        for i in range(len(ep)):
            h.update(ep.wrist_jpeg(i) or b"-")
            h.update(ep.head_jpeg(i) or b"-")
        return {
            "id": row.id, "task": row.task, "partial": row.partial, "frames": row.frames, "status": row.status,
            "reasons": row.reason_codes, "end_reason": row.end_reason, "t_ns": ep.t_ns.tolist(),
            "index": ep.index.tolist(), "wrist_pose": ep.wrist_pose.tobytes(), "gripper": ep.gripper_width.tobytes(),
            "missing": ep.missing.tolist(), "jpegs": h.hexdigest(),
        }


def wait_until(pred, timeout: float = 10.0, step: float = 0.05) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return pred()


FRAME_S = FRAME_NS / 1e9
