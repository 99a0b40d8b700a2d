"""``egoguide sim`` as real processes: tasks, snapshots, and the simulated person at the headset."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import cv2

from egoguide.hw.testing import free_udp_port
from egoguide.protocol import HeadsetPacket
from egoguide.protocol.transport import open_transport
from egoguide.sim.link import SimStateSubscriber

EGOGUIDE = [sys.executable, "-m", "egoguide.cli.main"]


def run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([*EGOGUIDE, *args], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"})


def test_tasks_and_snapshot(tmp_path):
    r = run("sim", "tasks", "--json")
    assert r.returncode == 0, r.stderr
    tasks = {t["task"]: t for t in json.loads(r.stdout)}
    assert set(tasks) == {"pick_cube", "sort", "occluded"}
    assert tasks["sort"]["subgoals"][-1].endswith("(100 %)")
    r = run("sim", "snapshot", "--task", "occluded", "--seed", "4", "--size", "64", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    for cam in ("wrist", "head", "ego"):
        img = cv2.imread(str(tmp_path / f"{cam}.png"))
        assert img is not None and img.shape == (64, 64, 3) and img.std() > 5
    r = run("sim", "snapshot", "--task", "juggling", "--out", str(tmp_path))
    assert r.returncode == 2 and "unknown task" in r.stderr


def test_sim_headset_process_streams_and_publishes_the_world():
    rx = open_transport("udp://127.0.0.1:0?bind=127.0.0.1:0", sender="edge-test", clock="edge")
    state_port = free_udp_port()  # for the world state
    p = subprocess.Popen([*EGOGUIDE, "sim", "headset", "--task", "pick_cube", "--mode", "unguided",
                          "--episodes", "1", "--idle", "0.2", "--edge", f"127.0.0.1:{rx.local_addr[1]}",
                          "--bind", "127.0.0.1:0", "--state-port", str(state_port), "--quiet",
                          "--duration", "25"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        sub = None
        packets, recording = 0, 0
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and p.poll() is None:
            r = rx.recv(timeout=0.1)
            if r is not None and isinstance(r.msg, HeadsetPacket):
                packets += 1
                recording += r.msg.recording
                if sub is None:
                    sub = SimStateSubscriber(("127.0.0.1", state_port))
            if sub is not None:
                sub.poll(0.0)
        out, err = p.communicate(timeout=10)
        assert p.returncode == 0, err
        assert "episode 0: success" in out
        assert packets > 100 and recording > 50
        assert sub is not None and sub.stats.received > 50  # the world state was published too
        assert sub.latest().state["task"] == "pick_cube"
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        rx.close()
