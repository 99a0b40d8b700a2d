"""The runner's view of the bridge's clock (``BridgeClock``): a time-sync client of the bridge on the bus,
taking replies from the bridge's sender id only, converting local stamps, waiting on the bridge's clock.
The clocks differ by known offsets: the "bridge" answers with its clock shifted, the runner's clock is
shifted by its injected ``clock_offset_ms``, and a decoy daemon answers on the same bus with another."""

from __future__ import annotations

import re
import time

import lcm
import pytest

from egoguide.hw.robot.base import ArmState
from egoguide.protocol import channels
from egoguide.protocol.clocksync import TimeSyncServer
from egoguide.protocol.messages import RobotCommand, RobotTarget
from egoguide.protocol.transport.lcm import LcmTransport
from egoguide.protocol.types import Pose
from egoguide.workstation.control.bridge import BridgeConfig, RobotBridge
from egoguide.workstation.control.clock import BridgeClock, RealClock
from egoguide.workstation.control.runner import RunnerConfig, RunnerConfigError

KEY = bytes(range(32))
SYNC = re.escape(channels.TIME_SYNC)
BRIDGE_AHEAD_NS = 3_600_000_000_000  # the bridge host's clock reads an hour ahead of true monotonic
INJECT_MS = -250.0  # and the runner's own clock 250 ms behind it


def _pump(clock: BridgeClock, ct: LcmTransport, servers: list[tuple[LcmTransport, TimeSyncServer]],
          until: float) -> None:
    while time.monotonic() < until and not clock.synced:
        clock.poll()
        for t, srv in servers:
            while (r := t.recv(timeout=0.0)) is not None:
                srv.on_message(r)
        while (r := ct.recv(timeout=0.002)) is not None:
            clock.on_message(r)


def test_the_clock_follows_the_bridge_and_ignores_other_servers():
    shared = lcm.LCM("memq://")
    bridge_t = LcmTransport("memq://", lc=shared, key=KEY, sender="robot-bridge", subscribe=SYNC)
    decoy_t = LcmTransport("memq://", lc=shared, key=KEY, sender="workstation", subscribe=SYNC)
    runner_t = LcmTransport("memq://", lc=shared, key=KEY, sender="policy-runner", subscribe=SYNC)
    try:
        bridge = TimeSyncServer(bridge_t, clock_ns=lambda: time.monotonic_ns() + BRIDGE_AHEAD_NS)
        decoy = TimeSyncServer(decoy_t, clock_ns=lambda: time.monotonic_ns() - 7 * BRIDGE_AHEAD_NS)
        clock = BridgeClock(runner_t, "robot-bridge", clock_offset_ms=INJECT_MS)
        assert not clock.synced and "waiting for the bridge's clock" in clock.status()
        _pump(clock, runner_t, [(bridge_t, bridge), (decoy_t, decoy)], time.monotonic() + 10.0)
        assert clock.synced, clock.summary()
        assert clock.foreign_replies > 0  # the decoy answered every request too, and was ignored
        # bridge - runner-local: the hour, plus the 250 ms the runner's clock is behind
        truth = BRIDGE_AHEAD_NS - int(INJECT_MS * 1e6)
        # memq in one process: within a millisecond is what a user needs (loaded 2-core box: lenient)
        assert abs(clock.offset_ns - truth) < 1_000_000, clock.summary()
        assert clock.uncertainty_ns is not None and clock.uncertainty_ns < 5_000_000
        t_true = time.monotonic_ns()
        assert abs(clock.now_ns() - (t_true + BRIDGE_AHEAD_NS)) < 2_000_000
        # a camera stamp taken in this process lands on the bridge's clock
        assert abs(clock.from_local(t_true) - (t_true + BRIDGE_AHEAD_NS)) < 1_000_000
        # waits are on the bridge's clock: return at the target bridge time, not an hour later or at once
        target = clock.now_ns() + 30_000_000
        t0 = time.monotonic()
        woke = clock.wait_until(target)
        assert woke >= target and 0.025 < time.monotonic() - t0 < 1.0
        assert f"bridge clock offset {truth / 1e6:+.0f}"[:-2] in clock.status()
        s = clock.summary()
        assert s["mode"] == "sync" and s["synced"] and s["injected_offset_ns"] == -250_000_000
    finally:
        for t in (bridge_t, decoy_t, runner_t):
            t.close()


def test_the_local_clock_injects_its_offset_too():
    c = RealClock(clock_offset_ms=250.0)
    t = time.monotonic_ns()
    assert c.synced and 249_000_000 < c.now_ns() - t < 300_000_000 and c.from_local(t) == t + 250_000_000
    assert RealClock().from_local(t) == t


class _Robot:
    """Just enough robot for the bridge's time-sync service."""

    is_real = False
    is_connected = True
    name = "stub"

    class config:  # noqa: N801
        control_hz = 100.0

    def get_state(self) -> ArmState:
        return ArmState(t_ns=time.monotonic_ns(), tcp_pose=Pose(), gripper_width_m=0.05)


def test_the_bridge_answers_time_sync_with_its_clock_and_takes_commands_in_it():
    shared = lcm.LCM("memq://")
    bt = LcmTransport("memq://", lc=shared, key=KEY, sender="robot-bridge",
                      subscribe=f"({re.escape(channels.ROBOT_COMMAND)}|{SYNC})")
    rt = LcmTransport("memq://", lc=shared, key=KEY, sender="policy-runner",
                      subscribe=f"({re.escape(channels.ROBOT_STATE)}|{SYNC})")
    try:
        bridge = RobotBridge(_Robot(), bt, BridgeConfig(), keyed=True)  # type: ignore[arg-type]
        clock = BridgeClock(rt, clock_offset_ms=-400.0)  # the runner's host 400 ms behind the bridge's
        end = time.monotonic() + 10.0
        while time.monotonic() < end and not clock.synced:
            clock.poll()
            bridge.poll(0.002)
            while (r := rt.recv(timeout=0.0)) is not None:
                clock.on_message(r)
        assert clock.synced and bridge.counters.time_sync >= 5 and bridge.counters.ignored == 0
        assert abs(clock.offset_ns - 400_000_000) < 1_000_000, clock.summary()
        # a command timed on the runner's synced clock is on time at the bridge
        now = clock.now_ns()
        rt.send(RobotCommand(1, [RobotTarget(now + 50_000_000, Pose(), 0.05)], now + 150_000_000, "track"))
        end = time.monotonic() + 2.0
        while time.monotonic() < end and not bridge.counters.commands:
            bridge.poll(0.01)
        assert bridge.counters.accepted == 1, bridge.status_line()
        # the same command timed on the runner's own clock (400 ms behind) is refused as stale
        local = clock.local_ns()
        rt.send(RobotCommand(2, [RobotTarget(local + 50_000_000, Pose(), 0.05)], local + 150_000_000, "track"))
        end = time.monotonic() + 2.0
        while time.monotonic() < end and bridge.counters.commands < 2:
            bridge.poll(0.01)
        assert bridge.counters.refused["stale"] == 1 and bridge.counters.accepted == 1, bridge.status_line()
    finally:
        bt.close()
        rt.close()


@pytest.mark.parametrize("key, value", [("bridge_clock", "ntp"), ("bridge_sender", ""), ("clock_offset_ms", 1e12)])
def test_clock_options_are_checked(key, value):
    with pytest.raises(RunnerConfigError, match=key):
        RunnerConfig(**{key: value}).validate()
