"""The robot bridge: the one process that talks to the arm, and the last line of safety.

    egoguide robot-bridge run --robot sim --config deploy/robot-bridge.example.toml

It subscribes to ``RobotCommand`` (timed absolute targets from the policy runner) and publishes
``RobotState`` on the LCM bus, and it streams setpoints to the robot at the backend's control rate:

1. Every command is checked before it can move anything: authenticated when a key is set (a key is
   required for a real robot; the bridge refuses to start without one), not replayed or older than
   one already applied, from the sender in control, deadline not passed, target times sane. Refused
   commands are counted by reason and change nothing.
2. Accepted targets are clipped (``safety.clip_target``: gripper range, workspace box and table
   floor, per-step and per-second translation/rotation limits) and form a trajectory from the
   current setpoint, interpolated (linear + SLERP) at each control cycle, then rate-limited again
   (``safety.rate_limit``) so nothing, not even a resume after a stop, jumps. ``Robot.send_target``
   means "be at this pose by t", so the cycle at ``now`` sends the trajectory's pose at
   ``now + period`` with that due time: the arm is where the trajectory says when the trajectory says
   (sampling at ``now`` would leave it one control period behind every command, which a runner that
   re-anchors each relative chunk on the measured pose turns into covering only part of every chunk).
3. The watchdog: when no fresh command has arrived for ``hold_after_s`` (or the last command's
   deadline passed) the bridge holds the last safe setpoint; after ``stop_after_s`` it stops the
   robot. Defaults, 0.15 s and 0.2 s, are 1.5 and 2 periods of the 10 Hz runner.
4. ``mode = "estop"`` stops the robot and latches until ``reset``; ``stop`` stops, ``hold`` holds.
5. Time sync: ``TimeSyncRequest`` on the bus (the time-sync channel) is answered with this clock, so a
   runner on another host can read the clock every target time and ``RobotState.t_ns`` is on
   (``clock.BridgeClock``). The reply carries our sender id, which the runner checks.

Everything counted is in ``STATUS=`` (systemctl status), in ``RobotState.clipped/refused/faults``,
and, with ``--state-dir``, in ``bridge-status.json``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.common.config import ConfigError, check_tables, read_toml
from egoguide.common.config import from_dict as config_from_dict
from egoguide.common.geometry import interpolate_pose
from egoguide.common.service import Service
from egoguide.hw.robot import Robot, RobotConfigError, RobotError, robot_class
from egoguide.hw.robot.base import ArmState
from egoguide.protocol import channels
from egoguide.protocol.auth import ReplayWindow, load_key
from egoguide.protocol.clocksync import TimeSyncServer
from egoguide.protocol.errors import ReplayError
from egoguide.protocol.messages import Heartbeat, RobotCommand, RobotState, TimeSyncReply, TimeSyncRequest
from egoguide.protocol.transport.base import Received, Transport
from egoguide.protocol.transport.common import TransportError
from egoguide.protocol.types import Pose
from egoguide.workstation.control.safety import (
    SafetyLimits,
    Setpoint,
    check_command_times,
    clip_target,
    rate_limit,
)

log = logging.getLogger(__name__)

MODES_STOPPED = ("idle", "stopped", "estop", "fault")
TRANSPORT_GIVE_UP_S = 5.0  # a transport failing this long ends the process (systemd restarts it)


class BridgeConfigError(ConfigError):
    """A bad robot-bridge config or setup (the common ``ConfigError``, so callers may catch either)."""


@dataclass(frozen=True)
class BridgeConfig:
    robot: str = "sim"
    lcm_url: str = channels.DEFAULT_LCM_URL
    key_file: str = ""  # HMAC key; required for a real robot
    sender: str = "robot-bridge"
    channel_prefix: str = ""
    control_hz: float = 0.0  # 0: the robot backend's control_hz
    state_hz: float = 50.0  # RobotState publication rate
    command_period_s: float = 0.1  # the runner's period; only for status and defaults
    hold_after_s: float = 0.15  # no fresh command for this long: hold the last safe setpoint
    stop_after_s: float = 0.2  # ... and for this long: stop the robot
    allowed_senders: tuple[str, ...] = ()  # if set, only these sender ids may command
    state_dir: str = ""  # write bridge-status.json here (systemd StateDirectory)
    status_interval_s: float = 1.0

    def validate(self) -> None:
        if not (0.0 < self.hold_after_s <= self.stop_after_s <= 5.0):
            raise BridgeConfigError("need 0 < hold_after_s <= stop_after_s <= 5 s")
        if self.control_hz and not (1.0 <= self.control_hz <= 1000.0):
            raise BridgeConfigError("control_hz must be 0 (the robot's) or within 1..1000 Hz")
        if not (0.5 <= self.state_hz <= 1000.0):
            raise BridgeConfigError("state_hz must be within 0.5..1000 Hz")
        if not (0.001 <= self.command_period_s <= 5.0):
            raise BridgeConfigError("command_period_s must be within 0.001..5 s")


@dataclass
class Counters:
    commands: int = 0  # RobotCommands seen (after the transport's own checks)
    accepted: int = 0
    clipped_commands: int = 0  # accepted commands with at least one clipped target
    refused: Counter[str] = field(default_factory=Counter)  # reason -> n (ours)
    clips: Counter[str] = field(default_factory=Counter)  # kind -> n (targets and cycles)
    late_targets: int = 0  # targets due before the setpoint already sent is, dropped (not a refusal)
    watchdog_holds: int = 0
    watchdog_stops: int = 0
    estops: int = 0
    robot_errors: int = 0
    cycles: int = 0
    overruns: int = 0  # control cycles that started more than a period late
    ignored: int = 0  # other message types on the command channel
    time_sync: int = 0  # TimeSyncRequests answered (a runner syncing to our clock)
    transport_errors: int = 0
    status_file_errors: int = 0  # bridge-status.json writes that failed (logged; never fatal)


class Trajectory:
    """Timed setpoints, interpolated linearly (position, gripper) and by SLERP (orientation).
    Before the first waypoint it holds the first; after the last, the last."""

    def __init__(self, t0_ns: int, sp0: Setpoint) -> None:
        self.t: list[int] = [t0_ns]
        self.sp: list[Setpoint] = [sp0]

    def append(self, t_ns: int, sp: Setpoint) -> None:
        self.t.append(t_ns)
        self.sp.append(sp)

    @property
    def end_ns(self) -> int:
        return self.t[-1]

    def at(self, t_ns: int) -> Setpoint:
        t, sp = self.t, self.sp
        if t_ns <= t[0]:
            return sp[0]
        if t_ns >= t[-1]:
            return sp[-1]
        i = int(np.searchsorted(t, t_ns, side="right"))
        a, b = sp[i - 1], sp[i]
        u = (t_ns - t[i - 1]) / (t[i] - t[i - 1])
        p, q = interpolate_pose(a.p, a.q, b.p, b.q, u)
        return Setpoint(p, q, (1 - u) * a.g + u * b.g)


def arm_faults(state: ArmState) -> list[str]:
    """The faults of the arm itself (gripper read errors are reported, not acted on)."""
    return [f for f in state.faults if not f.startswith("gripper")]


def setpoint_of(state: ArmState) -> Setpoint:
    return Setpoint.of(state.tcp_pose.position, state.tcp_pose.orientation, state.gripper_width_m)


def pose_of(sp: Setpoint) -> Pose:
    return Pose((float(sp.p[0]), float(sp.p[1]), float(sp.p[2])),
                (float(sp.q[0]), float(sp.q[1]), float(sp.q[2]), float(sp.q[3])))


class RobotBridge:
    """One robot, one transport. ``step`` runs one control cycle; ``run`` loops until stopped.

    ``keyed``: the transport verifies tags with a key (required when ``robot.is_real``)."""

    def __init__(self, robot: Robot, transport: Transport, config: BridgeConfig | None = None,
                 limits: SafetyLimits | None = None, *, keyed: bool = False,
                 clock_ns: Callable[[], int] = time.monotonic_ns, service: Service | None = None) -> None:
        self.config = config or BridgeConfig()
        self.config.validate()
        self.limits = limits or SafetyLimits()
        self.limits.validate()
        if robot.is_real and not keyed:
            raise BridgeConfigError(
                f"refusing to drive a real robot ({robot.name}) without an authentication key: set key_file "
                "in the config (`egoguide robot-bridge keygen --out FILE` writes one) "
                "and give the same key to the policy runner")
        self.robot = robot
        self.transport = transport
        self.keyed = keyed
        self.clock_ns = clock_ns
        self.service = service
        hz = self.config.control_hz or robot.config.control_hz
        self.period_ns = int(1e9 / hz)
        self.control_hz = hz
        self.counters = Counters()
        self.replay = ReplayWindow()
        self.mode = "idle"
        self.faults: list[str] = []  # latched until reset
        self.last_seq = 0
        self.watchdog_tripped = False
        self.stopped_at_ns = 0  # when the robot was last told to stop (watchdog, stop, estop)
        self.held_at_ns = 0  # when the watchdog last switched to holding
        self.setpoint: Setpoint | None = None  # the last setpoint sent (or the measured pose when idle)
        self.setpoint_due_ns = 0  # when the arm is to be at ``setpoint`` (send_target's t; 0: now)
        self.traj: Trajectory | None = None
        self.last_cmd_ns = 0  # receive time of the last accepted command
        self.last_deadline_ns = 0
        self.controller: tuple[str, int] | None = None  # (sender, epoch) in control
        self.newest: dict[tuple[str, int], int] = {}  # highest applied envelope seq per (sender, epoch)
        self._last_cycle_ns = 0
        self._transport_failing_since: float | None = None
        self._last_state_ns = 0
        self._last_status_ns = 0
        self._last_heartbeat_ns = 0
        self.state: ArmState | None = None
        self.on_setpoint: Callable[[int, Setpoint], None] | None = None  # benchmark/diagnostic hook
        self.started_ns = clock_ns()
        # t2 from the transport's receive stamp when our clock is the transport's (time.monotonic_ns)
        self.sync_server = TimeSyncServer(transport, clock_ns=clock_ns)

    # --- lifecycle ------------------------------------------------------------------------------
    def start(self) -> None:
        if not self.robot.is_connected:
            self.robot.connect()
        self.state = self.robot.get_state()
        self.setpoint = setpoint_of(self.state)
        self.mode = "idle"
        self._last_cycle_ns = self.clock_ns()

    def close(self) -> None:
        try:
            if self.robot.is_connected and self.mode not in MODES_STOPPED:
                self.robot.stop()
        except RobotError as e:
            log.warning("robot-bridge: stop on exit failed: %s", e)
        finally:
            self.robot.disconnect()

    def run(self, should_stop: Callable[[], bool] | None = None) -> None:
        """Fixed-rate loop: wait for commands until the next cycle is due, then run it."""
        svc = self.service
        stop = should_stop or (lambda: svc is not None and svc.stopping)
        next_ns = self.clock_ns()
        while not stop():
            self.poll(max(0, next_ns - self.clock_ns()) / 1e9)
            now = self.clock_ns()
            if now - next_ns > self.period_ns:
                self.counters.overruns += 1
                next_ns = now  # late: do not try to catch up with a burst of cycles
            self.step(now)
            next_ns += self.period_ns
            if svc is not None:
                svc.tick(self.status_line())

    def poll(self, timeout_s: float) -> int:
        """Handle every message that arrives within ``timeout_s`` (at least what is queued)."""
        n = 0
        end = time.monotonic() + timeout_s
        while True:
            try:
                r = self.transport.recv(timeout=max(0.0, end - time.monotonic()))
            except TransportError as e:
                # e.g. LCM's handle interrupted by a signal (SIGTERM), or a vanished interface. No
                # command can arrive meanwhile, so the watchdog stops the arm; if it lasts, give up
                # and let systemd restart us.
                self.counters.transport_errors += 1
                now = time.monotonic()
                if self._transport_failing_since is None:
                    self._transport_failing_since = now
                    log.warning("robot-bridge: transport error: %s", e)
                elif now - self._transport_failing_since > TRANSPORT_GIVE_UP_S:
                    raise
                time.sleep(min(max(0.0, end - now), 0.01))
                return n
            self._transport_failing_since = None
            if r is None:
                return n
            self.handle(r)
            n += 1
            if n >= 256 and time.monotonic() >= end:
                return n

    # --- commands -------------------------------------------------------------------------------
    def _refuse(self, reason: str, detail: str = "") -> None:
        self.counters.refused[reason] += 1
        log.log(logging.INFO if reason in ("out_of_order",) else logging.WARNING,
                "robot-bridge: refused command: %s%s", reason, f" ({detail})" if detail else "")

    def handle(self, r: Received, now_ns: int | None = None) -> bool:
        """Apply one received message. Returns True if it was an accepted command."""
        msg = r.msg
        if not isinstance(msg, RobotCommand):
            if isinstance(msg, TimeSyncRequest):
                try:
                    self.sync_server.on_message(r)
                    self.counters.time_sync += 1
                except Exception as e:  # a full socket buffer: the client asks again
                    log.debug("robot-bridge: time-sync reply failed: %s", e)
            elif not isinstance(msg, TimeSyncReply):  # replies are for the clients on the bus
                self.counters.ignored += 1
            return False
        now = self.clock_ns() if now_ns is None else now_ns
        c = self.counters
        c.commands += 1
        env = r.env
        if self.keyed and not env.authenticated:
            self._refuse("unauthenticated", f"from {env.sender!r}")
            return False
        if self.config.allowed_senders and env.sender not in self.config.allowed_senders:
            self._refuse("sender_not_allowed", env.sender)
            return False
        try:
            self.replay.check(env.sender, env.epoch, env.seq)
        except ReplayError as e:
            self._refuse("replayed", str(e))
            return False
        src = (env.sender, env.epoch)
        if env.seq <= self.newest.get(src, 0):
            self._refuse("out_of_order", f"seq {env.seq} after {self.newest[src]}")
            return False
        mode = msg.mode
        if mode in ("estop", "stop"):
            # Stopping is always safe: honoured even when late, but only from an authenticated sender.
            self.newest[src] = env.seq
            self._accept_meta(msg, now)
            self._do_stop("estop" if mode == "estop" else "stopped", now)
            if mode == "estop":
                c.estops += 1
                self._latch("estop")
            return True
        if mode == "reset":
            self.newest[src] = env.seq
            self._accept_meta(msg, now)
            self._reset(now)
            return True
        if self.mode == "estop":
            self._refuse("estopped", "send mode=reset first")
            return False
        if self.mode == "fault":
            self._refuse("faulted", "; ".join(self.faults)[:120])
            return False
        if self.controller is not None and src != self.controller and not self._stale(now):
            self._refuse("other_sender_active", f"{env.sender!r} while {self.controller[0]!r} is in control")
            return False
        why = check_command_times([t.t_ns for t in msg.targets], now, msg.deadline_ns, self.limits)
        if why is not None:
            self._refuse(why)
            return False
        if mode == "track" and not msg.targets:
            self._refuse("no_targets")
            return False
        self.newest[src] = env.seq
        self.controller = src
        self._accept_meta(msg, now)
        if mode == "hold":
            self._hold(now)
            self.mode = "holding"
            return True
        self._track(msg, now)
        return True

    def _accept_meta(self, msg: RobotCommand, now: int) -> None:
        self.counters.accepted += 1
        self.last_seq = msg.seq
        self.last_cmd_ns = now
        self.last_deadline_ns = msg.deadline_ns
        self.watchdog_tripped = False  # reported in faults until the next accepted command

    def _start_setpoint(self, now: int) -> tuple[Setpoint, int]:
        """Where a new trajectory starts, and when: the setpoint already sent at its due time (up to
        one period ahead: that much is committed), or the measured pose now when not streaming."""
        if self.mode in MODES_STOPPED or self.setpoint is None:
            # Not streaming: start from where the arm is, not from where it was last told to be.
            st = self.robot.get_state()
            self.state = st
            return setpoint_of(st), now
        return self.setpoint, max(now, self.setpoint_due_ns)

    def _track(self, msg: RobotCommand, now: int) -> None:
        sp0, t0 = self._start_setpoint(now)
        traj = Trajectory(t0, sp0)
        prev, prev_t = sp0, t0
        kinds: list[str] = []
        for t in msg.targets:
            if t.t_ns <= t0:
                self.counters.late_targets += 1
                continue
            want = Setpoint.of(t.pose.position, t.pose.orientation, t.gripper_width_m)
            cl = clip_target(prev, want, (t.t_ns - prev_t) / 1e9, self.limits)
            kinds += cl.kinds
            traj.append(t.t_ns, cl.setpoint)
            prev, prev_t = cl.setpoint, t.t_ns
        if kinds:
            self.counters.clipped_commands += 1
            self.counters.clips.update(kinds)
        self.traj = traj
        self.setpoint, self.setpoint_due_ns = sp0, t0
        self.mode = "tracking"

    def _hold(self, now: int) -> None:
        sp, _ = self._start_setpoint(now)
        self.traj = Trajectory(now, sp)
        self.setpoint = sp

    def _do_stop(self, mode: str, now: int) -> None:
        self.traj = None
        try:
            self.robot.stop()
        except RobotError as e:
            self._fault(f"stop failed: {e}")
            return
        self.mode = mode
        self.controller = None
        self.stopped_at_ns = now

    def _latch(self, fault: str) -> None:
        if fault not in self.faults:
            self.faults.append(fault)

    def _fault(self, text: str) -> None:
        self.counters.robot_errors += 1
        log.error("robot-bridge: robot error: %s", text)
        self._latch(text[:120])
        self.traj = None
        try:  # stop first: whoever sees "fault" (state, status, a test) sees an arm already told to stop
            self.robot.stop()
        except RobotError as e:
            log.error("robot-bridge: stop after the error failed too: %s", e)
        self.mode = "fault"

    def _reset(self, now: int) -> None:
        try:
            self.robot.stop()
            st = self.robot.get_state()
        except RobotError as e:
            self._fault(f"reset failed: {e}")
            return
        self.state = st
        self.setpoint = setpoint_of(st)
        self.faults.clear()
        self.traj = None
        self.controller = None
        self.mode = "idle"
        if arm_faults(st):
            self._fault("reset refused: the robot still reports " + ", ".join(arm_faults(st)))

    def _stale(self, now: int) -> bool:
        return now - self.last_cmd_ns > int(self.config.hold_after_s * 1e9) or now > self.last_deadline_ns

    # --- control cycle --------------------------------------------------------------------------
    def step(self, now_ns: int | None = None) -> None:
        now = self.clock_ns() if now_ns is None else now_ns
        c = self.counters
        c.cycles += 1
        dt_s = min(max(now - self._last_cycle_ns, 0), 2 * self.period_ns) / 1e9
        self._last_cycle_ns = now
        self._watchdog(now)
        if self.mode in ("tracking", "holding") and self.traj is not None and self.setpoint is not None:
            # The pose due one period from now, sent with that due time (send_target's contract);
            # the step from the previous setpoint (due one cycle earlier) is what the limits bound.
            due = now + self.period_ns
            desired = self.traj.at(due)
            if self.setpoint_due_ns:  # the step spans the two setpoints' due times
                dt_s = min(max(due - self.setpoint_due_ns, 0), 2 * self.period_ns) / 1e9
            cl = rate_limit(self.setpoint, desired, dt_s, self.limits)
            if cl.kinds:
                c.clips.update(cl.kinds)
            sp = cl.setpoint
            try:
                self.robot.send_target(pose_of(sp), sp.g, due)
            except RobotError as e:
                self._fault(str(e))
            else:
                self.setpoint = sp
                self.setpoint_due_ns = due
                if self.on_setpoint is not None:
                    self.on_setpoint(now, sp)
        if now - self._last_state_ns >= 1e9 / self.config.state_hz:
            self._last_state_ns = now
            self.publish_state()
        if now - self._last_heartbeat_ns >= 1e9:
            self._last_heartbeat_ns = now
            self._send(Heartbeat("robot-bridge", (now - self.started_ns) / 1e9, self.status_line()))
        if self.config.state_dir and now - self._last_status_ns >= self.config.status_interval_s * 1e9:
            self._last_status_ns = now
            self.write_status_file()

    def _watchdog(self, now: int) -> None:
        if self.mode not in ("tracking", "holding"):
            return
        cfg = self.config
        since = now - self.last_cmd_ns
        past_deadline = now - self.last_deadline_ns  # > 0 once the command is stale by its own deadline
        grace = int((cfg.stop_after_s - cfg.hold_after_s) * 1e9)
        if since > int(cfg.stop_after_s * 1e9) or past_deadline > grace:
            self.counters.watchdog_stops += 1
            log.warning("robot-bridge: no fresh command for %.0f ms: stopping the robot", since / 1e6)
            self._do_stop("stopped", now)
            self.watchdog_tripped = True
            return
        if self.mode == "tracking" and (since > int(cfg.hold_after_s * 1e9) or past_deadline > 0):
            self.counters.watchdog_holds += 1
            self.held_at_ns = now
            self.traj = Trajectory(now, self.setpoint) if self.setpoint is not None else None
            self.mode = "holding"

    # --- outputs --------------------------------------------------------------------------------
    def refused_total(self) -> int:
        st = self.transport.stats
        return sum(self.counters.refused.values()) + st.unauthenticated + st.replayed

    def robot_state(self) -> RobotState:
        try:
            s: ArmState | None = self.robot.get_state()
            self.state = s
        except RobotError as e:
            if self.mode != "fault":
                self._fault(f"state read failed: {e}")
            s = self.state
        if s is not None and arm_faults(s) and self.mode not in ("fault", "estop"):
            # An E-stop press, a protective stop or a controller fault seen in the state: stop
            # streaming until someone has looked at it and sent reset.
            self._fault("robot reports " + ", ".join(arm_faults(s)))
        faults = list(self.faults)
        if self.watchdog_tripped:
            faults.append("watchdog")
        if s is not None:
            faults += [f for f in s.faults if f not in faults]
        pose = s.tcp_pose if s is not None else Pose()
        return RobotState(
            t_ns=s.t_ns if s is not None else self.clock_ns(), tcp_pose=pose,
            gripper_width_m=float(min(max(s.gripper_width_m, 0.0), 1.0)) if s is not None else 0.0,
            joints=[float(j) for j in (s.joints if s is not None else ())], mode=self.mode,
            last_seq=self.last_seq, clipped=self.counters.clipped_commands, refused=self.refused_total(),
            faults=[f[:200] for f in faults[:16]])

    def publish_state(self) -> None:
        self._send(self.robot_state())

    def _send(self, msg: Any) -> None:
        try:
            self.transport.send(msg)
        except Exception as e:  # a full socket buffer or a vanished interface must not stop control
            log.debug("robot-bridge: publish failed: %s", e)

    def status_line(self) -> str:
        c = self.counters
        st = self.transport.stats
        refused = Counter(c.refused)
        if st.unauthenticated:
            refused["unauth"] += st.unauthenticated
        if st.replayed:
            refused["replayed"] += st.replayed
        parts = [f"{self.mode} seq {self.last_seq}",
                 f"cmds {c.accepted} ok, {c.clipped_commands} clipped, {sum(refused.values())} refused"]
        if refused:
            parts.append("refused: " + ", ".join(f"{k} {v}" for k, v in refused.most_common(4)))
        if c.clips:
            parts.append("clips: " + ", ".join(f"{k} {v}" for k, v in c.clips.most_common(4)))
        if c.watchdog_stops or c.estops:
            parts.append(f"watchdog stops {c.watchdog_stops}, estops {c.estops}")
        if c.transport_errors or st.malformed:
            parts.append(f"bus errors {c.transport_errors}, malformed {st.malformed}")
        if c.status_file_errors:
            parts.append(f"status file errors {c.status_file_errors}")
        if self.faults:
            parts.append("faults: " + "; ".join(self.faults)[:60])
        return " | ".join(parts)

    def status_dict(self) -> dict[str, Any]:
        c = self.counters
        return {
            "mode": self.mode, "robot": self.robot.name, "last_seq": self.last_seq, "faults": list(self.faults),
            # Not dataclasses.asdict: it rebuilds a Counter from (key, value) pairs, so every
            # reason became a tuple key ({("stale", 3): 1}) and json.dumps raised TypeError.
            "counters": {f.name: (dict(v) if isinstance(v := getattr(c, f.name), Counter) else v)
                         for f in fields(c)},
            "transport": self.transport.stats.as_dict(), "control_hz": self.control_hz,
            "uptime_s": (self.clock_ns() - self.started_ns) / 1e9,
        }

    def write_status_file(self) -> None:
        """Best effort: the status file is for people and monitoring, so no failure to build or write
        it may stop control (under Restart=on-failure that was a crash loop the moment safety acted).
        Failures are counted (``status_file_errors``, in STATUS= via the counters) and logged, the
        first one and then every 100th at WARNING so a full disk does not flood the journal."""
        d = Path(self.config.state_dir)
        try:
            text = json.dumps(self.status_dict(), indent=1)
            d.mkdir(parents=True, exist_ok=True)
            tmp = d / ".bridge-status.json.tmp"
            tmp.write_text(text)
            os.replace(tmp, d / "bridge-status.json")
        except Exception as e:  # OSError, TypeError/ValueError from json: all the same here
            self.counters.status_file_errors += 1
            n = self.counters.status_file_errors
            log.log(logging.WARNING if n == 1 or n % 100 == 0 else logging.DEBUG,
                    "robot-bridge: cannot write %s (%d failures so far): %s: %s",
                    d / "bridge-status.json", n, type(e).__name__, e)


# --- configuration file -------------------------------------------------------------------------
@dataclass(frozen=True)
class LoadedConfig:
    bridge: BridgeConfig
    limits: SafetyLimits
    robot_name: str
    robot_config: Any
    key: bytes | None


def load_config(path: str | os.PathLike[str] | None, robot: str | None = None,
                overrides: Mapping[str, Any] | None = None,
                robot_overrides: Mapping[str, Any] | None = None) -> LoadedConfig:
    """Read ``robot-bridge.toml``: ``[bridge]``, ``[safety]``, ``[robot.NAME]``, through the common loader:
    unknown tables and keys and wrong types are errors naming the key, its table and the file. ``overrides``
    (``[bridge]`` keys; ``None`` = not given), ``robot`` and ``robot_overrides`` are the command line's.
    The key file is read (and checked: not world-readable)."""
    data = read_toml(path, BridgeConfigError) if path else {}
    file = str(path or "")
    check_tables(data, ("bridge", "safety", "robot"), file, BridgeConfigError)
    bridge = config_from_dict(BridgeConfig, data.get("bridge"), table="bridge", file=file,
                              overrides={**(overrides or {}), "robot": robot}, error=BridgeConfigError)
    limits = config_from_dict(SafetyLimits, data.get("safety"), table="safety", file=file, error=BridgeConfigError)
    robots = data.get("robot", {})
    if not isinstance(robots, dict) or not all(isinstance(v, dict) for v in robots.values()):
        raise BridgeConfigError(f"{file}: [robot] must hold [robot.NAME] tables", file=file, key="robot")
    try:
        rcls = robot_class(bridge.robot)  # a clear error for an unknown name before anything else
    except RobotConfigError as e:
        raise BridgeConfigError(f"{file + ': ' if file else ''}[bridge] robot: {e}", file=file,
                                key="bridge.robot") from None
    rcfg = config_from_dict(rcls.config_class, robots.get(bridge.robot), table=f"robot.{bridge.robot}", file=file,
                            overrides=robot_overrides, error=BridgeConfigError)
    if rcfg.gripper_max_m < limits.gripper_max_m:
        # the safety range must not exceed what the gripper can do; narrower is fine
        limits = dataclasses.replace(limits, gripper_max_m=rcfg.gripper_max_m)
    key = None
    if bridge.key_file:
        try:
            key = load_key(bridge.key_file)
        except (OSError, ValueError) as e:
            raise BridgeConfigError(f"key_file: {e}") from None
    return LoadedConfig(bridge, limits, bridge.robot, rcfg, key)


__all__ = ["RobotBridge", "BridgeConfig", "BridgeConfigError", "Counters", "Trajectory", "load_config",
           "LoadedConfig"]
