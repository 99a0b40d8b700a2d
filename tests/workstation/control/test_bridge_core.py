"""The robot bridge in-process over LCM memq: a runner-side transport sends RobotCommands, the bridge
runs its real loop in a thread and drives the simulated robot, RobotState comes back on the bus.

What a user relies on: tracking follows the timed targets; the watchdog holds and then stops the
robot when commands stop (within two 10 Hz periods + 50 ms); unauthenticated, replayed, stale or
out-of-order commands move nothing; estop latches until reset; every clip and refusal is counted in
RobotState and in STATUS=."""

from __future__ import annotations

import os
import re
import socket
import threading
import time

import lcm
import numpy as np
import pytest

from egoguide.common.service import Notifier, Service
from egoguide.hw.robot import RobotError
from egoguide.hw.robot.flexiv import FlexivRobot
from egoguide.hw.testing import wait_until
from egoguide.protocol import channels
from egoguide.protocol.messages import RobotCommand, RobotState, RobotTarget
from egoguide.protocol.transport.lcm import LcmTransport
from egoguide.protocol.types import Pose
from egoguide.sim.robot import SimRobot
from egoguide.workstation.control.bridge import BridgeConfig, BridgeConfigError, RobotBridge
from egoguide.workstation.control.safety import SafetyLimits

KEY = bytes(range(32))
MS = 1_000_000


class Rig:
    def __init__(self, key=None, runner_key="same", robot=None, config=None, limits=None, service=None):
        self.lc = lcm.LCM("memq://")
        self.bt = LcmTransport("memq://", lc=self.lc, key=key, sender="robot-bridge", clock="bridge",
                               subscribe=re.escape(channels.ROBOT_COMMAND))
        self.robot = robot or SimRobot()
        # A slow watchdog unless a test is about the watchdog: single commands then run to their end.
        config = config or BridgeConfig(hold_after_s=1.0, stop_after_s=1.2)
        self.bridge = RobotBridge(self.robot, self.bt, config, limits, keyed=key is not None,
                                  service=service)
        self.runners: dict[str, LcmTransport] = {}
        self.default_key = key if runner_key == "same" else runner_key
        self.state_rx = LcmTransport("memq://", lc=self.lc, sender="observer",
                                     subscribe=re.escape(channels.ROBOT_STATE))
        self.seq = 0
        self._stop = False
        self.bridge.start()
        self.q = self.robot.get_state().tcp_pose.orientation  # keep the tool's orientation in targets
        self.thread = threading.Thread(target=self.bridge.run, kwargs={"should_stop": lambda: self._stop},
                                       daemon=True)
        self.thread.start()

    def runner(self, name="runner", key="default"):
        k = (name, key if key != "default" else "default")
        if k not in self.runners:
            self.runners[k] = LcmTransport("memq://", lc=self.lc, sender=name, clock="bridge",
                                           key=self.default_key if key == "default" else key, subscribe=None)
        return self.runners[k]

    def command(self, targets=(), mode="track", deadline_s=0.3, runner=None, now=None):
        now = time.monotonic_ns() if now is None else now
        self.seq += 1
        return RobotCommand(self.seq, list(targets), now + int(deadline_s * 1e9), mode)

    def track(self, positions, dt_s=0.1, g=0.05, runner=None, deadline_s=0.3, start_s=0.1):
        now = time.monotonic_ns()
        tg = [RobotTarget(now + int((start_s + i * dt_s) * 1e9), Pose(tuple(p), self.q), g)
              for i, p in enumerate(positions)]
        cmd = self.command(tg, deadline_s=deadline_s, now=now)
        (runner or self.runner()).send(cmd)
        return cmd

    def send(self, cmd, runner=None):
        (runner or self.runner()).send(cmd)

    def pos(self):
        return np.array(self.robot.get_state().tcp_pose.position)

    def wait(self, cond, timeout=2.0, what="condition"):
        if not wait_until(cond, timeout, step=0.005):
            raise AssertionError(f"timed out waiting for {what}; bridge: {self.bridge.status_line()}")

    def last_state(self) -> RobotState:
        got = [r.msg for r in self.state_rx.drain(0.05) if isinstance(r.msg, RobotState)]
        assert got, "no RobotState published"
        return got[-1]

    def close(self):
        self._stop = True
        self.thread.join(5)
        self.bridge.close()
        for t in [*self.runners.values(), self.bt, self.state_rx]:
            t.close()


@pytest.fixture
def rig():
    made = []

    def make(**kw):
        r = Rig(**kw)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()



def stream(r: Rig, n: int, step=(0.005, 0.0, 0.0), period_s=0.1, horizon=4):
    """A 10 Hz runner: every period, targets for the next ``horizon`` steps along ``step``."""
    start = r.pos()
    for i in range(n):
        r.track([start + np.multiply(step, i + k + 1) for k in range(horizon)])
        time.sleep(period_s)
    return start + np.multiply(step, n + horizon)


def test_tracks_timed_targets_and_publishes_state(rig):
    r = rig()
    p0 = r.pos()
    r.track([p0 + [0.01, 0, 0], p0 + [0.02, 0, 0], p0 + [0.03, 0, -0.01]], g=0.03, deadline_s=1.0)
    r.wait(lambda: np.linalg.norm(r.pos() - (p0 + [0.03, 0, -0.01])) < 1e-3, what="the last target")
    s = r.last_state()
    assert s.mode in ("tracking", "holding") and s.last_seq == r.seq
    assert s.clipped == 0 and s.refused == 0
    assert s.gripper_width_m == pytest.approx(0.03, abs=1e-3)
    assert np.allclose(s.tcp_pose.position, r.pos(), atol=2e-3)


def test_watchdog_holds_then_stops_within_two_periods_plus_50ms(rig):
    r = rig(config=BridgeConfig())  # the defaults: hold after 0.15 s, stop after 0.2 s
    final = stream(r, 5)  # the last command's targets reach 0.4 s beyond it
    b = r.bridge
    r.wait(lambda: b.mode == "stopped", timeout=1.0, what="the watchdog stop")
    assert b.counters.watchdog_holds == 1 and b.counters.watchdog_stops == 1
    assert (b.stopped_at_ns - b.last_cmd_ns) / 1e6 <= 2 * 100 + 50
    assert r.robot.stopped
    a = r.pos()
    time.sleep(0.1)
    assert np.array_equal(r.pos(), a), "the robot still moves after the watchdog stop"
    assert a[0] < final[0] - 0.005, "the bridge kept executing the stale command's later targets"
    s = r.last_state()
    assert s.mode == "stopped" and "watchdog" in s.faults
    # a fresh command resumes from where the arm is, and clears the watchdog flag
    r.track([a + [0.005, 0, 0]], deadline_s=0.5)
    r.wait(lambda: r.pos()[0] > a[0] + 0.004, what="resume after the watchdog")
    assert "watchdog" not in r.last_state().faults


def test_deadline_earlier_than_the_watchdog_holds_early(rig):
    r = rig(config=BridgeConfig())
    p0 = r.pos()
    r.track([p0 + [0.05 * k / 10, 0, 0] for k in range(1, 11)], dt_s=0.05, deadline_s=0.05, start_s=0.05)
    r.wait(lambda: r.bridge.mode == "stopped", timeout=1.0, what="stop after the command's deadline")
    assert r.bridge.counters.watchdog_holds == 1
    assert r.pos()[0] < p0[0] + 0.03  # held at about the deadline, far short of the last target


@pytest.mark.parametrize("runner_key", [None, b"x" * 32], ids=["no-tag", "wrong-key"])
def test_unauthenticated_command_moves_nothing(rig, runner_key):
    r = rig(key=KEY, runner_key=runner_key)
    p0 = r.pos()
    for _ in range(3):
        r.track([p0 + [0.01, 0, 0], p0 + [0.02, 0, 0]])
    time.sleep(0.3)
    assert np.allclose(r.pos(), p0, atol=1e-12) and r.bridge.mode == "idle"
    s = r.last_state()
    assert s.refused == 3 and r.bt.stats.unauthenticated == 3
    assert "unauth 3" in r.bridge.status_line()


@pytest.mark.parametrize("key", [KEY, None], ids=["keyed", "unkeyed-sim"])
def test_replayed_command_moves_nothing(rig, key):
    r = rig(key=key)
    p0 = r.pos()
    rt = r.runner()
    away = r.command([RobotTarget(time.monotonic_ns() + 100 * MS, Pose(tuple(p0 + [0.02, 0, 0]), r.q), 0.05)],
                     deadline_s=2.0)
    data = rt.encoder.encode(away)
    rt.send_encoded(data, channels.ROBOT_COMMAND)
    r.wait(lambda: r.pos()[0] > p0[0] + 0.019, what="the first command")
    r.track([p0], deadline_s=1.0)
    r.wait(lambda: abs(r.pos()[0] - p0[0]) < 1e-4, what="the return")
    rt.send_encoded(data, channels.ROBOT_COMMAND)  # the same bytes again, still before their deadline
    time.sleep(0.2)
    assert abs(r.pos()[0] - p0[0]) < 1e-4, "a replayed command moved the robot"
    assert r.last_state().refused == 1
    if key is None:
        assert r.bridge.counters.refused["replayed"] == 1
    else:
        assert r.bt.stats.replayed == 1


def test_stale_and_insane_commands_move_nothing(rig):
    r = rig()
    p0 = r.pos()
    now = time.monotonic_ns()
    t = RobotTarget(now + 100 * MS, Pose(tuple(p0 + [0.02, 0, 0]), r.q), 0.05)
    r.send(RobotCommand(1, [t], now - 1))  # deadline already passed
    r.send(RobotCommand(2, [t], now + 10**10))  # deadline 10 s ahead would defeat the watchdog
    r.send(RobotCommand(3, [t, RobotTarget(now + 50 * MS, t.pose, 0.05)], now + 300 * MS))  # time goes back
    r.send(RobotCommand(4, [], now + 300 * MS))  # track without targets
    time.sleep(0.25)
    assert np.allclose(r.pos(), p0, atol=1e-12)
    ref = r.bridge.counters.refused
    assert (ref["stale"], ref["deadline_too_far"], ref["targets_not_increasing"], ref["no_targets"]) == (1, 1, 1, 1)
    assert r.last_state().refused == 4


def test_out_of_order_command_is_not_applied(rig):
    r = rig()
    p0 = r.pos()
    rt = r.runner()
    now = time.monotonic_ns()
    older = RobotCommand(1, [RobotTarget(now + 100 * MS, Pose(tuple(p0 + [0.02, 0, 0]), r.q), 0.05)], now + 10**9)
    newer = RobotCommand(2, [RobotTarget(now + 100 * MS, Pose(tuple(p0 + [0, 0.02, 0]), r.q), 0.05)], now + 10**9)
    d_old, d_new = rt.encoder.encode(older), rt.encoder.encode(newer)
    rt.send_encoded(d_new, channels.ROBOT_COMMAND)  # reordered on the wire: the newer arrives first
    rt.send_encoded(d_old, channels.ROBOT_COMMAND)
    r.wait(lambda: r.pos()[1] > p0[1] + 0.019, what="the newer command")
    assert abs(r.pos()[0] - p0[0]) < 1e-6
    assert r.bridge.counters.refused["out_of_order"] == 1 and r.bridge.last_seq == 2


def test_estop_latches_until_reset(rig):
    r = rig()
    p0 = r.pos()
    r.track([p0 + [0.01 * k, 0, 0] for k in range(1, 5)], deadline_s=1.0)
    r.wait(lambda: r.pos()[0] > p0[0] + 0.005, what="motion")
    r.send(r.command(mode="estop", deadline_s=-1.0))  # honoured even though its deadline has passed
    r.wait(lambda: r.bridge.mode == "estop", what="estop")
    a = r.pos()
    r.track([a + [0.02, 0, 0]], deadline_s=1.0)
    time.sleep(0.2)
    assert np.array_equal(r.pos(), a)
    s = r.last_state()
    assert s.mode == "estop" and "estop" in s.faults and r.bridge.counters.refused["estopped"] == 1
    r.send(r.command(mode="reset"))
    r.wait(lambda: r.bridge.mode == "idle", what="reset")
    r.track([a + [0.01, 0, 0]], deadline_s=1.0)
    r.wait(lambda: r.pos()[0] > a[0] + 0.009, what="motion after reset")
    assert r.last_state().faults == []


def test_stop_and_hold_modes(rig):
    r = rig(config=BridgeConfig(hold_after_s=0.5, stop_after_s=0.6))
    p0 = r.pos()
    r.track([p0 + [0.02, 0, 0], p0 + [0.04, 0, 0]], dt_s=0.2, deadline_s=1.0)
    r.wait(lambda: r.pos()[0] > p0[0] + 0.005, what="motion")
    r.send(r.command(mode="hold", deadline_s=1.0))
    r.wait(lambda: r.bridge.mode == "holding", what="hold")
    time.sleep(0.05)
    a = r.pos()
    time.sleep(0.1)
    assert np.linalg.norm(r.pos() - a) < 1e-3 and a[0] < p0[0] + 0.035
    r.send(r.command(mode="stop"))
    r.wait(lambda: r.bridge.mode == "stopped", what="stop")
    assert r.robot.stopped


def test_clipped_targets_are_counted_and_kept_inside_limits(rig):
    lim = SafetyLimits(workspace_max=(0.8, 0.45, 0.3))
    r = rig(limits=lim)
    p0 = r.pos()
    for _ in range(2):  # slow enough for the speed limit; the 2nd target is above the 0.3 m ceiling
        r.track([p0 + [0.0, 0.0, 0.02], p0 + [0.0, 0.0, 0.06]], dt_s=0.2, deadline_s=1.0)
    time.sleep(0.45)
    assert r.pos()[2] == pytest.approx(0.3, abs=1e-3) and r.pos()[2] <= 0.3 + 1e-9
    s = r.last_state()
    assert s.clipped == 2 and dict(r.bridge.counters.clips) == {"workspace": 2}
    assert "clips: workspace 2" in r.bridge.status_line()


def test_a_second_runner_cannot_take_over_a_fresh_stream(rig):
    r = rig()
    p0 = r.pos()
    r.track([p0 + [0.01, 0, 0]], deadline_s=1.0)
    time.sleep(0.03)
    r.track([p0 + [0.0, 0.03, 0]], runner=r.runner("intruder"))
    time.sleep(0.2)
    assert abs(r.pos()[1] - p0[1]) < 1e-9
    assert r.bridge.counters.refused["other_sender_active"] == 1


def test_a_real_robot_is_never_driven_without_a_key():
    lc = lcm.LCM("memq://")
    t = LcmTransport("memq://", lc=lc, sender="robot-bridge")
    robot = FlexivRobot({"serial": "Rizon4-1"})  # never connected: the refusal comes first
    with pytest.raises(BridgeConfigError, match="without an authentication key"):
        RobotBridge(robot, t, keyed=False)
    t.close()


class FlakySim(SimRobot):
    """The simulated arm with a controller fault on the n-th setpoint (what a Flexiv fault looks like)."""

    fail_at = 5

    def _send_target(self, pose, g, t_ns):
        if self.setpoints + 1 == self.fail_at:
            self.setpoints += 1
            raise RobotError("simulated controller fault")
        super()._send_target(pose, g, t_ns)


def test_robot_error_faults_and_reset_recovers(rig):
    r = rig(robot=FlakySim())
    p0 = r.pos()
    r.track([p0 + [0.02, 0, 0]], deadline_s=1.0)
    r.wait(lambda: r.bridge.mode == "fault", what="the fault")
    s = r.last_state()
    assert s.mode == "fault" and any("simulated controller fault" in f for f in s.faults)
    r.track([p0 + [0.02, 0, 0]], deadline_s=1.0)
    time.sleep(0.05)
    assert r.bridge.counters.refused["faulted"] == 1
    r.send(r.command(mode="reset"))
    r.wait(lambda: r.bridge.mode == "idle", what="reset")
    r.track([r.pos() + [0.01, 0, 0]], deadline_s=1.0)
    r.wait(lambda: r.bridge.mode == "tracking", what="tracking after reset")


def test_status_reaches_the_notify_socket(rig, tmp_path):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2.0)
    svc = Service("robot-bridge", notifier=Notifier(backend="socket", socket_path=path), status_interval_s=0.05,
                  environ={"WATCHDOG_USEC": "100000", "WATCHDOG_PID": str(os.getpid())})
    svc.ready("test")
    assert sock.recv(4096).decode().startswith("READY=1")
    r = rig(key=KEY, runner_key=None, service=svc)
    r.track([r.pos() + [0.01, 0, 0]])
    lines, end = [], time.monotonic() + 2.0
    while time.monotonic() < end and not any("refused: unauth 1" in x for x in lines):
        lines += sock.recv(4096).decode().split("\n")
    assert "WATCHDOG=1" in lines
    assert any(x.startswith("STATUS=idle") and "1 refused" in x and "unauth 1" in x for x in lines), lines
    sock.close()


class FaultReportingSim(SimRobot):
    """The simulated arm whose controller reports a fault in its state (an E-stop press) on demand."""

    fault: tuple[str, ...] = ()

    def _get_state(self):
        import dataclasses

        return dataclasses.replace(super()._get_state(), faults=self.fault)


def test_a_fault_in_the_robot_state_stops_streaming_until_reset(rig):
    robot = FaultReportingSim()
    r = rig(robot=robot)
    p0 = r.pos()
    r.track([p0 + [0.01 * k, 0, 0] for k in range(1, 5)], deadline_s=1.0)
    r.wait(lambda: r.bridge.mode == "tracking", what="tracking")
    robot.fault = ("estop_pressed",)
    r.wait(lambda: r.bridge.mode == "fault", what="the fault")
    assert robot.stopped
    r.send(r.command(mode="reset"))  # still pressed: reset is refused
    time.sleep(0.1)
    assert r.bridge.mode == "fault" and any("still reports estop_pressed" in f for f in r.bridge.faults)
    robot.fault = ()
    r.send(r.command(mode="reset"))
    r.wait(lambda: r.bridge.mode == "idle", what="reset after release")
