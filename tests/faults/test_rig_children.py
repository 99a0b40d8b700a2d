"""Issue 17, minor: ``egoguide emulate rig`` killed with SIGKILL must not leave its emulators running.
Its children run in their own sessions (so a Ctrl-C reaches only the rig, which stops them in
order); before the fix nothing stopped them when the rig died without running its cleanup."""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

import pytest

from egoguide.hw.testing import ServiceProcess, free_ports

pytestmark = pytest.mark.faults
EGOGUIDE = [sys.executable, "-m", "egoguide.cli.main"]


def children(pid: int) -> set[int]:
    out: set[int] = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out |= {int(x) for x in (task / "children").read_text().split()}
        except OSError:
            pass
    return out


def alive(pid: int) -> bool:
    """Running, not a zombie nobody reaped yet (in a container PID 1 may never reap)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rpartition(")")[2].split()[0] != "Z"


def test_a_killed_rig_takes_its_emulators_with_it(tmp_path):
    (ws,) = free_ports(1)
    rig = ServiceProcess(EGOGUIDE + ["emulate", "rig", "--ports", "auto", "--dir", str(tmp_path / "rig"),
                                     "--workstation", f"127.0.0.1:{ws}"], tmp_path, "rig")
    kids: set[int] = set()
    try:
        rig.wait_ready(60)
        kids = children(rig.proc.pid)
        assert len(kids) == 3, kids  # encoder, headset, edge
        rig.proc.send_signal(signal.SIGKILL)
        rig.proc.wait(30)
        end = time.monotonic() + 60
        while time.monotonic() < end and any(alive(k) for k in kids):
            time.sleep(0.1)
        left = [k for k in kids if alive(k)]
        assert not left, f"emulators still running after the rig was killed: {left}"
    finally:
        for k in kids:  # never leave them behind, whatever happened
            if alive(k):
                os.kill(k, signal.SIGKILL)
        rig.close()
