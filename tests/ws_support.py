"""Helpers for the workstation tests (and the end-to-end ones that run the daemon): its config, a test
edge over real UDP, the daemon in a thread or as a real process under a notify socket, and a
comparison of two stores' episodes. Ports, waiting and processes: ``egoguide.hw.testing``."""

from __future__ import annotations

import hashlib
import threading
import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

from egoguide.hw.testing import EGOGUIDE, FRAME_NS, ServiceProcess, wait_until
from egoguide.protocol.transport import open_transport
from egoguide.workstation.config import from_dict
from egoguide.workstation.daemon import WorkstationDaemon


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
    wait_until(lambda: d.svc.is_ready or not th.is_alive(), 10)
    assert d.svc.is_ready, "daemon did not become ready"
    try:
        yield d
    finally:
        d.svc.request_stop("test done")
        th.join(timeout=20)


def daemon_process(config: Path, workdir: Path, name: str = "daemon", watchdog_usec: int = 0) -> ServiceProcess:
    """``egoguide workstation run --config CONFIG`` as a real process; its log is WORKDIR/NAME.log."""
    return ServiceProcess(EGOGUIDE + ["workstation", "run", "--config", str(config)], workdir, name,
                          watchdog_usec=watchdog_usec)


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


FRAME_S = FRAME_NS / 1e9
