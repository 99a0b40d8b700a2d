"""The robot bridge as its own process on the real LCM udpm bus (inside the private network
namespace): READY/WATCHDOG/STATUS on a notify socket, authenticated commands move the simulated arm,
unauthenticated ones are refused, the watchdog stops the arm, SIGTERM stops the process cleanly.

Run with:  scripts/netns .venv/bin/python -m pytest -m lcm tests/workstation/control/test_bridge_lcm.py
"""

from __future__ import annotations

import os
import re
import time

import numpy as np
import pytest

from egoguide.hw.testing import EGOGUIDE, ServiceProcess
from egoguide.protocol import channels
from egoguide.protocol.auth import generate_key
from egoguide.protocol.messages import RobotCommand, RobotState, RobotTarget
from egoguide.protocol.transport import open_transport
from egoguide.protocol.types import Pose

pytestmark = pytest.mark.lcm


def _states(rx, timeout=0.3) -> list[RobotState]:
    return [r.msg for r in rx.drain(timeout) if isinstance(r.msg, RobotState)]


def test_bridge_process_over_udpm(tmp_path):
    port = 20000 + os.getpid() % 20000
    url = f"udpm://239.255.76.67:{port}?ttl=0"
    keyfile = tmp_path / "robot.key"
    key = generate_key(keyfile)
    proc = ServiceProcess(EGOGUIDE + ["robot-bridge", "run", "--robot", "sim", "--lcm", url, "--key-file", str(keyfile),
                                      "--state-dir", str(tmp_path / "state")], tmp_path, "bridge",
                          watchdog_usec=1_000_000)
    runner = open_transport(url, key=key, sender="policy-runner", clock="bridge",
                            subscribe=re.escape(channels.ROBOT_STATE))
    intruder = open_transport(url, sender="intruder", subscribe=None)  # no key
    try:
        proc.wait_ready(30)
        proc.wait_for("STATUS=sim connected", 1)
        s0 = _states(runner)[-1]
        assert s0.mode == "idle"
        p0 = np.array(s0.tcp_pose.position)
        q0 = s0.tcp_pose.orientation
        # an unauthenticated command moves nothing and is counted
        now = time.monotonic_ns()  # same host: the bridge clock is this CLOCK_MONOTONIC
        intruder.send(RobotCommand(1, [RobotTarget(now + 100_000_000, Pose(tuple(p0 + [0.05, 0, 0]), q0), 0.05)],
                                   now + 300_000_000))
        time.sleep(0.3)
        s = _states(runner)[-1]
        assert s.refused == 1 and s.mode == "idle" and np.allclose(s.tcp_pose.position, p0)
        # a 10 Hz authenticated stream moves it
        for i in range(8):
            now = time.monotonic_ns()
            tg = [RobotTarget(now + (k + 1) * 100_000_000, Pose(tuple(p0 + [0.004 * (i + k + 1), 0, 0]), q0), 0.04)
                  for k in range(4)]
            runner.send(RobotCommand(i + 1, tg, now + 300_000_000))
            time.sleep(0.1)
        moving = _states(runner, 0.05)
        assert moving[-1].mode in ("tracking", "holding") and moving[-1].last_seq == 8
        assert moving[-1].tcp_pose.position[0] > p0[0] + 0.02
        # commands stop: the watchdog stops the arm
        time.sleep(0.4)
        s = _states(runner)[-1]
        assert s.mode == "stopped" and "watchdog" in s.faults
        proc.wait_for(r"STATUS=stopped .*1 refused", 5)
        assert "WATCHDOG=1" in proc.notify.lines
        assert (tmp_path / "state" / "bridge-status.json").exists()
        assert proc.stop(timeout=10) == 0, proc.tail()
        proc.wait_for("STOPPING=1", 2)
    finally:
        proc.close()
        runner.close()
        intruder.close()
