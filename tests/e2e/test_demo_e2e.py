"""``egoguide demo`` end to end: the workstation daemon, the edge and the simulated person as real processes
on loopback, a short guided collection, the dataset table, and clean-up (also when a part dies)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

EGOGUIDE = [sys.executable, "-m", "egoguide.cli.main"]
# Short episodes. The emulated devices share this machine's CPU with everything else running, so the
# missing-data tolerances are widened: the test is of the pipeline, not of the machine's load.
SHORT = ["--seconds-per-episode", "3", "--dwell", "0.5", "--budget", "2.1", "--idle", "0.3", "--start-delay", "1.5",
         "--set", "max_missing_fraction=0.3", "--set", "missing_fraction={head_image=0.5}"]


def _children(pid: int) -> dict[int, str]:
    """Processes whose parent is ``pid``: {pid: command line}."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            if ppid == pid and cmd:  # (a zombie's command line is empty)
                out[int(d.name)] = cmd
        except (OSError, ValueError, IndexError):
            continue
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


class Run:
    """The demo as a subprocess: its output line by line and every child it started."""

    def __init__(self, *args: str) -> None:
        self.p = subprocess.Popen([*EGOGUIDE, "demo", *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.lines: list[str] = []
        self.children: dict[int, str] = {}
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, text: str, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end and self.p.poll() is None:
            self.children.update(_children(self.p.pid))
            if any(text in ln for ln in self.lines):
                return True
            time.sleep(0.1)
        return any(text in ln for ln in self.lines)

    def finish(self, timeout: float) -> int:
        end = time.monotonic() + timeout
        while self.p.poll() is None and time.monotonic() < end:
            self.children.update(_children(self.p.pid))
            time.sleep(0.1)
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait()
            pytest.fail("egoguide demo did not finish in time:\n" + "\n".join(self.lines[-30:]))
        time.sleep(0.2)
        return self.p.returncode

    @property
    def text(self) -> str:
        return "\n".join(self.lines)


@pytest.mark.slow
def test_demo_collects_filters_stores_and_reports(tmp_path):
    from egoguide.workstation.store import Store

    out = tmp_path / "demo"
    run = Run("--episodes", "2", "--out", str(out), *SHORT)
    rc = run.finish(150)
    text = run.text
    assert rc == 0, text
    assert "workstation ready" in text and "edge ready" in text
    # the live line, from the Guidance the headset receives, while trying starts and while recording
    for phase in ("trying starts", "recording"):
        assert re.search(rf"\d/2 {phase} +wrist +(--|\d+) +head +(--|\d+) +pose +(--|\d+) \|", text), text
    for k in (1, 2):
        assert any(f"episode  {k}/2 accepted" in ln or f"episode  {k}/2 rejected" in ln for ln in run.lines), text
    assert "# Episodes" in text and "pick_cube" in text and "egoguide demo: done" in text
    # the headset received Guidance while the person was recording, stamped with the recorder's state
    assert "recorder=recording" in (out / "logs" / "headset.log").read_text()
    store = Store(out / "store", readonly=True)
    rows = store.catalog.episodes()
    assert len(rows) == 2 and all(r.guided for r in rows) and all(r.task == "pick_cube" for r in rows)
    assert any(r.status == "accepted" for r in rows) and all(r.status in ("accepted", "rejected") for r in rows)
    acc = next(r for r in rows if r.status == "accepted")
    with store.load_episode(acc.id) as ep:
        assert len(ep) > 20 and ep.wrist_image(len(ep) // 2).shape == (120, 160, 3)
    store.close()
    assert (out / "stats.txt").read_text().startswith("Task")
    assert (out / "episode-lengths.png").stat().st_size > 1000 and (out / "coverage.png").stat().st_size > 1000
    assert list((out / "sessions").glob("*.lcmlog")), "the workstation's session log"
    # three processes, all gone
    kinds = sorted(next((k for k in ("workstation run", "edge run", "sim headset") if k in c), c)
                   for c in run.children.values())
    assert kinds == ["edge run", "sim headset", "workstation run"], run.children
    assert not [pid for pid in run.children if _alive(pid)]


@pytest.mark.slow
def test_a_process_that_dies_fails_the_demo_clearly_and_the_rest_is_stopped(tmp_path):
    run = Run("--episodes", "3", "--out", str(tmp_path / "demo"), *SHORT)
    assert run.wait_for("edge ready", 60), run.text
    edge = [pid for pid, c in run.children.items() if "edge run" in c]
    assert edge, run.children
    os.kill(edge[0], signal.SIGKILL)  # a pulled plug
    rc = run.finish(60)
    assert rc == 1, run.text
    assert "FAILED: the edge process exited with status -9" in run.text
    assert "edge.log" in run.text  # where to look
    assert not [pid for pid in run.children if _alive(pid)], "children left running"


def test_bad_options_are_refused_before_anything_starts(tmp_path, capsys):
    from egoguide.cli.main import main

    assert main(["demo", "--task", "juggle", "--out", str(tmp_path / "x")]) == 1
    assert "unknown task 'juggle'" in capsys.readouterr().out
    assert main(["demo", "--set", "blur=3", "--out", str(tmp_path / "y")]) == 1
    assert "unknown filter settings: blur" in capsys.readouterr().out
    assert not (tmp_path / "y").exists()  # refused before anything was made
