"""Issue 17, defect 1: the robot bridge with ``--state-dir`` (what the shipped unit sets through
``StateDirectory=``) must keep running when safety does its job. Before the fix the first clip or
refusal turned the counters into tuple-keyed mappings (``dataclasses.asdict`` on a ``Counter``) and
``json.dumps`` raised ``TypeError`` out of the control loop: the process exited and systemd
crash-looped it.

What a user relies on: the bridge keeps serving; ``bridge-status.json`` names each refusal reason and
clip kind with its count; a state file that cannot be written is logged and counted, never fatal."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from egoguide.protocol import channels
from egoguide.protocol.messages import RobotCommand, RobotState, RobotTarget
from egoguide.protocol.transport import open_transport
from egoguide.protocol.transport.lcm import LcmTransport
from egoguide.protocol.types import Pose
from egoguide.sim.robot import SimRobot
from egoguide.workstation.control.bridge import BridgeConfig, RobotBridge

pytestmark = pytest.mark.faults


def _read_status(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _wait(pred, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


@pytest.mark.lcm
def test_bridge_process_survives_clips_and_refusals_with_a_state_dir(tmp_path):
    port = 20000 + (os.getpid() * 7) % 20000
    url = f"udpm://239.255.76.68:{port}?ttl=0"
    state = tmp_path / "state"
    proc = subprocess.Popen([sys.executable, "-m", "egoguide.cli.main", "robot-bridge", "run", "--robot", "sim",
                             "--lcm", url, "--state-dir", str(state)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    runner = open_transport(url, sender="policy-runner", clock="bridge", subscribe=re.escape(channels.ROBOT_STATE))
    try:
        states: list[RobotState] = []

        def got_state() -> bool:
            states.extend(r.msg for r in runner.drain(0.1) if isinstance(r.msg, RobotState))
            return bool(states) or proc.poll() is not None

        assert _wait(got_state, 60) and proc.poll() is None, proc.stderr.read()[-3000:] if proc.poll() else ""
        q = states[-1].tcp_pose.orientation
        now = time.monotonic_ns()  # same host: the bridge's clock is this CLOCK_MONOTONIC
        runner.send(RobotCommand(1, [], now + 300_000_000, "track"))  # refused: no_targets
        now = time.monotonic_ns()
        far = Pose((5.0, 0.0, 0.3), q)  # far outside the workspace box: clipped
        runner.send(RobotCommand(2, [RobotTarget(now + 100_000_000, far, 0.05)], now + 300_000_000, "track"))

        def counted() -> bool:
            d = _read_status(state / "bridge-status.json")
            return proc.poll() is not None or (
                d is not None and d["counters"]["refused"].get("no_targets") == 1 and bool(d["counters"]["clips"]))

        assert _wait(counted, 30)
        assert proc.poll() is None, "the bridge exited: " + proc.stderr.read()[-3000:]
        d = _read_status(state / "bridge-status.json")
        assert d["counters"]["refused"] == {"no_targets": 1}
        assert "workspace" in d["counters"]["clips"] and d["counters"]["clipped_commands"] == 1
        assert d["counters"]["status_file_errors"] == 0
        # and it keeps serving: RobotState still comes
        states.clear()
        assert _wait(got_state, 10) and proc.poll() is None
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(10)
        runner.close()


def test_a_state_file_that_cannot_be_written_is_counted_not_fatal(tmp_path, caplog):
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a file where the state directory should be")
    t = LcmTransport("memq://", sender="robot-bridge", subscribe=None)
    bridge = RobotBridge(SimRobot(), t, BridgeConfig(state_dir=str(blocker), status_interval_s=0.1))
    try:
        bridge.start()
        bridge._refuse("no_targets")  # a refusal is what used to break the JSON
        bridge.counters.clips.update(["workspace", "workspace"])
        with caplog.at_level("WARNING"):
            bridge.write_status_file()
            bridge.write_status_file()
        assert bridge.counters.status_file_errors == 2
        assert "cannot write" in caplog.text and "status file errors 2" in bridge.status_line()
        # the same bridge with a usable directory writes the counters by name
        ok = tmp_path / "state"
        bridge.config = BridgeConfig(state_dir=str(ok))
        bridge.write_status_file()
        d = json.loads((ok / "bridge-status.json").read_text())
        assert d["counters"]["refused"] == {"no_targets": 1} and d["counters"]["clips"] == {"workspace": 2}
        assert d["counters"]["status_file_errors"] == 2
    finally:
        bridge.close()
