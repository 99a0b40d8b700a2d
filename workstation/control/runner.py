"""The 10 Hz policy runner: observations in, timed absolute targets out to the robot bridge.

    egoguide deploy run --ckpt runs/gerp --robot sim --config deploy/runner.example.toml

Every tick ``k`` starts at the absolute deadline ``t0 + k·period`` (``clock.py``), and:

1. takes in the robot states that arrived on the bus (``RobotState``, bridge clock) and the newest
   frame of the wrist camera and of the fixed egocentric camera (capture times);
2. refuses a stale observation: a robot state older than ``max_state_age_s``, a frame older than
   ``max_image_age_s`` (or missing), a robot in estop/fault. A refused tick sends nothing (the bridge's
   watchdog then holds and stops the arm) and is counted by reason;
3. every ``steps_per_inference`` ticks (0: ``execution_horizon``, half the policy's chunk), builds the policy's observation at the wrist frame's capture
   time: T^W history interpolated from the robot states to that instant, the gripper widths, the
   egocentric image with the camera's calibrated pose T^H (and T^{H←W} = (T^H)^{-1}·T^W, which the
   GERP branch sees and the rollout log keeps), and runs the policy;
4. turns the chunk into timed absolute targets anchored to the observation time, drops the ones
   already due (``schedule.py``: UMI's latency compensation) and sends them as one ``RobotCommand``
   (HMAC-tagged when a key is set; ``deadline_ns`` so the bridge knows when it is stale). Between
   inferences the rest of the current chunk is re-sent, so the bridge keeps a fresh command;
5. logs the gate value α of the chunk being executed, and records the tick into the rollout (store
   episode: images, T^W, T^H, gripper, α, the command; ``rollout.py``).

The runner never talks to the robot; the bridge clips and rate-limits whatever it is sent. Every time it
handles is on the bridge's clock: ``deploy run`` reads it through clock sync with the bridge
(``BridgeClock``, ``[runner] bridge_clock = "sync"``, so the runner may run on another host) and sends
nothing until synced. The same loop runs in real time (``deploy run``) and in simulated lockstep with the bridge and the
simulated world in one process (``LockstepClock``, ``egoguide eval``).
"""

from __future__ import annotations

import collections
import logging
import math
import os
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.common.config import ConfigError
from egoguide.common.config import load as load_config_file
from egoguide.common.geometry import relative
from egoguide.protocol import channels
from egoguide.protocol.messages import Heartbeat, RobotCommand, RobotState, RobotTarget
from egoguide.protocol.transport.base import Transport
from egoguide.protocol.transport.common import TransportError
from egoguide.protocol.types import Pose
from egoguide.workstation.control.clock import Clock
from egoguide.workstation.control.schedule import schedule_chunk, too_old
from egoguide.workstation.control.sources import CameraFeed, Frame, StateTracker

log = logging.getLogger(__name__)

STOP_MODES = ("estop", "fault")
POLL_SLICE_S = 0.002  # longest single wait on the bus while idling towards a deadline


class RunnerConfigError(ConfigError):
    """A bad runner config or setup (the common ``ConfigError``, so callers may catch either)."""


@dataclass
class RunnerConfig:
    rate_hz: float = 10.0  # the paper's policy rate
    steps_per_inference: int = 1  # loop ticks per policy call (1: infer at every tick; 0: execution_horizon)
    max_state_age_s: float = 0.1  # robot state older than this: refuse the tick
    max_image_age_s: float = 0.25  # camera frame older than this: refuse the tick
    exec_margin_s: float = 0.01  # UMI action_exec_latency: targets due before now + this are dropped
    action_latency_s: float = 0.0  # UMI robot_action_latency: targets are sent this much earlier
    deadline_s: float = 0.15  # command stale after send + this (the bridge's hold_after_s)
    lcm_url: str = channels.DEFAULT_LCM_URL
    key_file: str = ""  # the bridge's HMAC key (required when the bridge has one)
    sender: str = "policy-runner"
    channel_prefix: str = ""
    task: str = ""  # "" = the policy's only task (or the sim robot's)
    wrist_camera: str = ""  # device URL; "" = the robot profile's default
    ego_camera: str = ""
    camera_size: int = 0  # sim cameras: square image side; 0 = the policy's input size
    ego_calibration: str = ""  # camera calibration file with T_ref_cam (ref "base") = T^H
    store: str = ""  # record every rollout here ("" = do not record)
    rig: str = "robot"
    duration_s: float = 0.0  # stop after this long (0: until stopped)
    device: str = "cpu"
    threads: int = 1  # torch threads for inference on the CPU (0: torch's default)
    seed: int = 0
    on_exit: str = "stop"  # what to send when the runner stops: stop | hold | none
    inference_latency_s: float = 0.0  # lockstep only: simulated time a policy call takes
    # Whose clock the runner reads: "sync" = the bridge's, through clock sync with it over the bus (the
    # runner may be on another host; on one host the offset is ~0); "local" = this host's monotonic clock
    # (only right on the bridge's host, or for a bridge that does not answer time sync).
    bridge_clock: str = "sync"
    bridge_sender: str = "robot-bridge"  # the bridge's sender id ([bridge] sender): time-sync replies from it only
    clock_offset_ms: float = 0.0  # tests: pretend this host's clock reads this much ahead (another host)

    def validate(self) -> None:
        if not (0.5 <= self.rate_hz <= 100.0):
            raise RunnerConfigError("rate_hz must be within 0.5..100 Hz")
        if not (0 <= self.steps_per_inference <= 100):
            raise RunnerConfigError("steps_per_inference must be within 0..100 (0: half the policy's chunk)")
        for name, top in (("max_state_age_s", 5.0), ("max_image_age_s", 5.0), ("deadline_s", 2.0)):
            v = getattr(self, name)
            if not (0.0 < v <= top):
                raise RunnerConfigError(f"{name} must be within (0, {top:g}] s")
        for name in ("exec_margin_s", "action_latency_s", "inference_latency_s"):
            if not (0.0 <= getattr(self, name) <= 1.0):
                raise RunnerConfigError(f"{name} must be within 0..1 s")
        if self.on_exit not in ("stop", "hold", "none"):
            raise RunnerConfigError("on_exit must be stop, hold or none")
        if self.duration_s < 0:
            raise RunnerConfigError("duration_s must be >= 0")
        if self.bridge_clock not in ("sync", "local"):
            raise RunnerConfigError('bridge_clock must be "sync" (clock sync with the bridge) or "local"')
        if not self.bridge_sender:
            raise RunnerConfigError("bridge_sender must be the bridge's sender id ([bridge] sender)")
        if not (abs(self.clock_offset_ms) <= 86_400_000.0):
            raise RunnerConfigError("clock_offset_ms must be within ±1 day")

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.rate_hz))


@dataclass
class RunnerCounters:
    ticks: int = 0
    inferences: int = 0
    commands: int = 0
    targets_sent: int = 0
    targets_dropped: int = 0  # already due when scheduled (latency compensation)
    fallbacks: int = 0  # chunks whose every target was due: only the last one sent
    refused: Counter[str] = field(default_factory=Counter)  # stale observation by reason
    late_ticks: int = 0  # ticks that woke more than half a period late
    skipped_ticks: int = 0  # deadlines missed entirely (a stall longer than a period): not made up
    bad_chunks: int = 0  # non-finite policy output
    send_errors: int = 0


@dataclass
class TickInfo:
    k: int
    t_sched_ns: int
    wake_ns: int
    obs_t_ns: int = 0
    stale: str = ""
    inferred: bool = False
    alpha: float | None = None
    seq: int = 0
    n_targets: int = 0
    dropped: int = 0
    predict_ms: float = 0.0
    out_ns: int = 0  # when the policy output was ready
    clock_offset_ns: int | None = None  # the runner clock's estimate of bridge − local (BridgeClock)
    sent_ns: int = 0
    T_hw: np.ndarray | None = None  # T^{H<-W} of the observation


def execution_horizon(policy: Any, rate_hz: float) -> int:
    """Loop ticks each chunk is executed for when ``steps_per_inference`` is 0: half the chunk's
    duration (16 steps at 20 Hz: 0.4 s, 4 ticks at 10 Hz), as Diffusion Policy executes 8 of its 16
    predicted steps. Why not every tick: each new chunk is anchored on the measured pose, so a policy
    whose chunks are a few mm off per step re-plans from its own error ten times a second, and a grasp
    (close, then lift) never sees the closing finished before the next chunk moves on (issue 14: a
    Wrist-Only policy fitted to two demonstrations, 0/2 at every tick, 2/2 at 3-4 ticks, 0/2 at 6).
    Why not the whole chunk: its far end is the least accurate part and runs blind for 0.8 s."""
    k = int(getattr(policy, "chunk", 0) or 0)
    fps = float(getattr(policy, "fps", 20.0) or 20.0)
    if k <= 1:
        return 1
    return max(1, int(round(k / 2 / fps * rate_hz)))


def alpha_at(alpha: Any, index: int) -> float | None:
    """The gate value for chunk step ``index``: a scalar gate, or the per-step gate's entry."""
    if alpha is None:
        return None
    a = np.asarray(alpha, dtype=np.float64).reshape(-1)
    if a.size == 0:
        return None
    return float(a[min(max(index, 0), a.size - 1)])


class PolicyRunner:
    """``tick()`` runs one loop iteration; ``run()`` loops until told to stop."""

    def __init__(self, policy: Any, transport: Transport, clock: Clock, wrist: CameraFeed,
                 ego: CameraFeed | None = None, T_head: np.ndarray | None = None,
                 config: RunnerConfig | None = None, recorder: Any = None, task: str | None = None) -> None:
        self.config = config or RunnerConfig()
        self.config.validate()
        self.policy = policy
        self.transport = transport
        self.clock = clock
        self.wrist, self.ego = wrist, ego
        self.needs_head = bool(getattr(policy, "needs_head", False))
        if self.needs_head and (ego is None or T_head is None):
            raise RunnerConfigError(f"a {getattr(policy, 'kind', '?')} policy needs the egocentric camera and its "
                                    "calibrated pose T^H (ego_camera and ego_calibration)")
        self.T_head = None if T_head is None else np.asarray(T_head, dtype=np.float64)
        self.recorder = recorder
        tasks = list(getattr(policy, "tasks", []) or [])
        self.task = task or self.config.task or (tasks[0] if len(tasks) == 1 else "")
        self.frames = int(getattr(policy, "frames", 2))
        self.fps = float(getattr(policy, "fps", 20.0))
        self.tracker = StateTracker()
        self.counters = RunnerCounters()
        self.period_ns = self.config.period_ns
        self.steps_per_inference = self.config.steps_per_inference or execution_horizon(policy, self.config.rate_hz)
        self.seq = 0
        self.k = 0
        self.t0_ns: int | None = None
        self.chunk: Any = None
        self.chunk_obs_t = 0
        self.chunk_age = 0  # ticks since the current chunk was inferred
        self.alpha_log: list[tuple[int, float | None]] = []  # (obs time, α) per executed tick
        self.ticks: collections.deque[TickInfo] = collections.deque(maxlen=100_000)
        self.on_command: Callable[[RobotCommand, TickInfo], None] | None = None  # benchmark hook
        self.other_messages = 0
        # A BridgeClock takes the time-sync replies from the bus and sends its requests as we poll.
        self._clock_msg: Callable[[Any], bool] | None = getattr(clock, "on_message", None)
        self._clock_poll: Callable[[], None] | None = getattr(clock, "poll", None)
        from egoguide.workstation.policy import inference  # noqa: F401  (torch loads now, not in tick 0)

    # --- the bus --------------------------------------------------------------------------------
    def poll_bus(self, timeout_s: float = 0.0) -> int:
        """Take in what arrives within ``timeout_s`` (at least what is queued): robot states."""
        n = 0
        end = time.monotonic() + max(0.0, timeout_s)
        while True:
            rem = end - time.monotonic()
            if self._clock_poll is not None:
                self._clock_poll()
            try:
                # Short slices: a transport that shares its LCM handle with another thread (memq, or a
                # bridge in this process) may first wait for that thread's handle call, and a long
                # wait would overshoot the tick's deadline.
                r = self.transport.recv(timeout=max(0.0, min(rem, POLL_SLICE_S)))
            except TransportError as e:
                log.warning("runner: bus error: %s", e)
                return n
            if r is None:
                if rem <= POLL_SLICE_S:
                    return n
                continue
            if isinstance(r.msg, RobotState):
                self.tracker.add(r.msg)
                n += 1
            elif self._clock_msg is None or not self._clock_msg(r):
                self.other_messages += 1
            if time.monotonic() >= end and n >= 64:
                return n

    def _send(self, cmd: RobotCommand) -> bool:
        try:
            self.transport.send(cmd)
        except Exception as e:  # a full socket buffer or a vanished interface: count, go on
            self.counters.send_errors += 1
            log.warning("runner: send failed: %s", e)
            return False
        return True

    # --- observation ----------------------------------------------------------------------------
    def _check(self, now: int, state: RobotState | None, wrist: Frame | None, ego: Frame | None) -> str:
        c = self.config
        if not getattr(self.clock, "synced", True):
            return "clock"  # lost the bridge's clock (a restarted bridge): nothing is sent until resynced
        if state is None or too_old(state.t_ns, now, c.max_state_age_s):
            return "state"
        if state.mode in STOP_MODES:
            return f"robot_{state.mode}"
        if wrist is None or too_old(wrist.t_ns, now, c.max_image_age_s):
            return "wrist_image"
        if (self.needs_head or self.recorder is not None) and self.ego is not None and (
                ego is None or too_old(ego.t_ns, now, c.max_image_age_s)):
            return "ego_image"
        return ""

    def observation(self, wrist: Frame, ego: Frame | None) -> tuple[Any, np.ndarray, float]:
        """The policy's observation at the wrist frame's capture time; also T^W and the width then."""
        from egoguide.workstation.policy.inference import Observation

        t = wrist.t_ns
        step = int(round(1e9 / self.fps))
        hist = [self.tracker.at(t - (self.frames - 1 - i) * step) for i in range(max(1, self.frames))]
        poses = [h[0] for h in hist]
        widths = [h[1] for h in hist]
        obs = Observation(wrist_image=wrist.rgb, wrist_pose=poses, gripper_width=widths,
                          head_image=ego.rgb if (ego is not None and self.needs_head) else None,
                          head_pose=self.T_head if self.needs_head else None, task=self.task or None, t_ns=t)
        return obs, poses[-1], widths[-1]

    # --- one tick -------------------------------------------------------------------------------
    def tick(self) -> TickInfo:
        c = self.config
        if self.t0_ns is None:
            self.t0_ns = self.clock.now_ns()
        t_sched = self.t0_ns + self.k * self.period_ns
        behind = self.clock.now_ns() - t_sched
        if behind < -2 * self.period_ns:
            # The grid is far ahead: the clock stepped back (a restarted bridge's clock starts afresh).
            log.warning("runner: the clock moved back by %.0f ms; the tick grid starts again now", -behind / 1e6)
            self.t0_ns += behind
            t_sched += behind
        if behind > self.period_ns:
            # A stall (a slow inference, the machine paused us): skip the deadlines already missed
            # rather than run a burst of ticks on stale timing; the grid keeps its phase.
            n = behind // self.period_ns
            self.k += n
            self.counters.skipped_ticks += n
            t_sched += n * self.period_ns
        wake = self.clock.wait_until(t_sched, idle=self.poll_bus)
        self.poll_bus(0.0)
        info = TickInfo(self.k, t_sched, wake)
        off = getattr(self.clock, "offset_ns", None)
        info.clock_offset_ns = None if off is None else int(off)
        self.k += 1
        self.counters.ticks += 1
        if wake - t_sched > self.period_ns // 2:
            self.counters.late_ticks += 1
        now = self.clock.now_ns()
        state = self.tracker.latest
        wrist = self.wrist.latest()
        ego = self.ego.latest() if self.ego is not None else None
        why = self._check(now, state, wrist, ego)
        if why:
            self.counters.refused[why] += 1
            info.stale = why
            self.chunk = None  # infer afresh from the next good observation
            if self.counters.refused[why] in (1, 10, 100) or self.counters.refused[why] % 1000 == 0:
                log.warning("runner: refused a stale observation (%s; %d so far)", why, self.counters.refused[why])
            self.ticks.append(info)
            return info
        assert wrist is not None
        obs, T_w, width = self.observation(wrist, ego)
        info.obs_t_ns = wrist.t_ns
        if self.T_head is not None:
            info.T_hw = relative(self.T_head, T_w)  # T^{H<-W} = (T^H)^-1 T^W
        if self.chunk is None or self.chunk_age >= self.steps_per_inference:
            t_in = time.perf_counter()
            try:
                chunk = self.policy.predict(obs)
            except ValueError as e:
                self.counters.refused["policy_input"] += 1
                info.stale = "policy_input"
                log.warning("runner: the policy refused the observation: %s", e)
                self.chunk = None
                self.ticks.append(info)
                return info
            info.predict_ms = (time.perf_counter() - t_in) * 1e3
            if c.inference_latency_s > 0 and not self.clock.realtime:
                self.clock.advance(int(c.inference_latency_s * 1e9))
            self.counters.inferences += 1
            info.inferred = True
            if not (np.all(np.isfinite(chunk.poses)) and np.all(np.isfinite(chunk.widths))):
                self.counters.bad_chunks += 1
                info.stale = "bad_chunk"
                self.chunk = None
                self.ticks.append(info)
                return info
            self.chunk, self.chunk_obs_t, self.chunk_age = chunk, wrist.t_ns, 0
        info.out_ns = self.clock.now_ns()
        self.chunk_age += 1
        self._command(info)
        self.alpha_log.append((info.obs_t_ns, info.alpha))
        if info.inferred:
            log.debug("runner: tick %d alpha %s", info.k, "-" if info.alpha is None else f"{info.alpha:.3f}")
        if self.recorder is not None:
            self.recorder.frame(info.obs_t_ns, wrist.rgb, ego.rgb if ego is not None else None, T_w, self.T_head,
                                width, self.task, {"alpha": info.alpha, "inferred": info.inferred, "seq": info.seq,
                                                   "n_targets": info.n_targets, "dropped": info.dropped,
                                                   "clock_offset_ns": info.clock_offset_ns})
        self.ticks.append(info)
        return info

    def _command(self, info: TickInfo) -> None:
        c, ch = self.config, self.chunk
        now = self.clock.now_ns()
        sch = schedule_chunk(self.chunk_obs_t, ch.dt_s, now, exec_margin_s=c.exec_margin_s,
                             action_latency_s=c.action_latency_s, period_ns=self.period_ns)
        if info.inferred:  # on a re-send, the steps before now were executed, not dropped
            info.dropped = sch.dropped
            self.counters.targets_dropped += sch.dropped
        self.counters.fallbacks += int(sch.fallback)
        info.alpha = alpha_at(ch.alpha, int(sch.indices[0]))
        targets = []
        for i, t in zip(sch.indices, sch.t_ns, strict=True):
            w = float(min(max(float(ch.widths[i]), 0.0), 1.0))  # the message's range; the bridge clips to the gripper
            targets.append(RobotTarget(int(t), Pose.from_matrix(ch.poses[i]), w))
        self.seq += 1
        cmd = RobotCommand(self.seq, targets, now + int(c.deadline_s * 1e9), "track")
        info.sent_ns = self.clock.now_ns()
        if self._send(cmd):
            info.seq = self.seq
            info.n_targets = len(targets)
            self.counters.commands += 1
            self.counters.targets_sent += len(targets)
            if self.recorder is not None:
                self.recorder.command(cmd, info.sent_ns)
            if self.on_command is not None:
                self.on_command(cmd, info)

    # --- the loop -------------------------------------------------------------------------------
    def run(self, until: Callable[[TickInfo], bool] | None = None, max_ticks: int | None = None,
            should_stop: Callable[[], bool] | None = None, service: Any = None) -> RunnerCounters:
        dur_ticks = int(math.ceil(self.config.duration_s * self.config.rate_hz)) if self.config.duration_s else None
        limit = min(x for x in (max_ticks, dur_ticks, 2**62) if x is not None)
        last_status = 0.0
        if not self.wait_for_clock(should_stop, service):
            return self.counters
        while self.counters.ticks < limit:
            if should_stop is not None and should_stop():
                break
            info = self.tick()
            if service is not None and time.monotonic() - last_status > 0.5:
                last_status = time.monotonic()
                service.tick(self.status_line())
                self._heartbeat()
            if until is not None and until(info):
                break
        return self.counters

    def wait_for_clock(self, should_stop: Callable[[], bool] | None = None, service: Any = None) -> bool:
        """Before the first tick: until the clock is synced with the bridge's (``BridgeClock``; other
        clocks are), take in the bus and say so in the status. False if told to stop meanwhile."""
        t_start = last_status = time.monotonic()
        warn_at = 5.0
        while not getattr(self.clock, "synced", True):
            if should_stop is not None and should_stop():
                return False
            self.poll_bus(0.05)
            now = time.monotonic()
            if service is not None and now - last_status > 0.5:
                last_status = now
                service.tick(self.status_line())
            if now - t_start > warn_at:
                warn_at += 30.0
                log.warning("runner: no time-sync reply from %r after %.0f s: is the bridge running on this bus "
                            "(channel prefix, key) and answering time sync? (bridge_clock = \"local\" only "
                            "on the bridge's host)", self.config.bridge_sender, now - t_start)
        return True

    def finish(self) -> None:
        """What the runner sends when it stops (``on_exit``): the arm stops or holds at once instead of
        waiting for the bridge's watchdog."""
        mode = self.config.on_exit
        if mode == "none":
            return
        now = self.clock.now_ns()
        self.seq += 1
        self._send(RobotCommand(self.seq, [], now + int(self.config.deadline_s * 1e9), mode))

    def _heartbeat(self) -> None:
        try:
            self.transport.send(Heartbeat("runner", 0.0, self.status_line()))
        except Exception:
            pass

    def status_line(self) -> str:
        c = self.counters
        a = next((x for _, x in reversed(self.alpha_log) if x is not None), None)
        clock_status = getattr(self.clock, "status", None)
        if clock_status is not None and not getattr(self.clock, "synced", True):
            return clock_status()  # "waiting for the bridge's clock (...)"
        parts = [f"ticks {c.ticks}, inferences {c.inferences}, commands {c.commands}",
                 f"targets {c.targets_sent} sent, {c.targets_dropped} dropped as due"]
        if clock_status is not None:
            parts.append(clock_status())
        if a is not None:
            parts.append(f"alpha {a:.2f}")
        if c.refused:
            parts.append("refused: " + ", ".join(f"{k} {v}" for k, v in c.refused.most_common(3)))
        if c.late_ticks or c.skipped_ticks:
            parts.append(f"late ticks {c.late_ticks}, skipped {c.skipped_ticks}")
        s = self.tracker.latest
        if s is not None:
            parts.append(f"robot {s.mode}, clipped {s.clipped}, refused {s.refused}")
        return " | ".join(parts)

    def periods_ms(self) -> np.ndarray:
        """Loop periods (wake to wake) of the ticks so far, ms."""
        w = np.array([t.wake_ns for t in self.ticks], dtype=np.int64)
        return np.diff(w) / 1e6 if len(w) > 1 else np.zeros(0)

    def stats(self) -> dict[str, Any]:
        c = self.counters
        alphas = [a for _, a in self.alpha_log if a is not None]
        return {"ticks": c.ticks, "inferences": c.inferences, "commands": c.commands, "targets_sent": c.targets_sent,
                "targets_dropped": c.targets_dropped, "fallbacks": c.fallbacks, "refused": dict(c.refused),
                "late_ticks": c.late_ticks, "skipped_ticks": c.skipped_ticks, "bad_chunks": c.bad_chunks, "send_errors": c.send_errors,
                "alpha_mean": float(np.mean(alphas)) if alphas else None,
                "clock": self.clock_stats()}

    def clock_stats(self) -> dict[str, Any] | None:
        """The clock's summary (mode, offset, uncertainty, ...) and, over the ticks that sent a command,
        the estimated offset bridge − local (ms: min, p50, max), for a clock that estimates one."""
        summary = getattr(self.clock, "summary", None)
        if summary is None:
            return None
        d = dict(summary())
        offs = np.array([t.clock_offset_ns for t in self.ticks if t.seq and t.clock_offset_ns is not None],
                        dtype=np.float64)
        if offs.size:
            d["offset_ms_over_commands"] = {"min": round(float(offs.min()) / 1e6, 6),
                                            "p50": round(float(np.median(offs)) / 1e6, 6),
                                            "max": round(float(offs.max()) / 1e6, 6)}
        return d


# --- configuration --------------------------------------------------------------------------------
def load_runner_config(path: str | os.PathLike[str] | None, overrides: dict[str, Any] | None = None) -> RunnerConfig:
    """``[runner]`` of a TOML file (deploy/runner.example.toml), then the command line's overrides (``None``:
    not given), through the common loader: unknown tables and keys and wrong types are errors naming the
    key, its table and the file."""
    return load_config_file(RunnerConfig, path or None, table="runner", overrides=overrides, error=RunnerConfigError)


def head_pose_from_calibration(path: str) -> np.ndarray:
    """T^H: the fixed egocentric camera's pose in the robot base frame, from its calibration file
    (``egoguide calibrate ego-camera`` writes ``T_ref_cam`` with ``ref = "base"``)."""
    from egoguide.common.camera_model import load_calibration

    cal = load_calibration(path)
    if cal.T_ref_cam is None:
        raise RunnerConfigError(f"{path}: no extrinsics (T_ref_cam); run `egoguide calibrate ego-camera`")
    if cal.ref not in ("base", "world"):
        raise RunnerConfigError(f"{path}: extrinsics are in frame {cal.ref!r}, the runner needs the robot base")
    return np.asarray(cal.T_ref_cam, dtype=np.float64)


# Policies that are not checkpoint folders, by name -> "module:factory". The factory takes the spec and the
# runner's options (device, seed, link, task, max_speed_m_s, lock) and returns ``(policy, task)``; the
# runner knows the name only. "oracle" is the simulated world's scripted demonstrator, reading the world
# the simulated robot publishes on its link.
# "replay:STORE" replays, in each evaluation trial, the stored demonstration of that trial's layout;
# "episode:STORE?id=ID" one recorded episode's labels on any robot (``deploy replay``).
POLICY_LOADERS: dict[str, str] = {"oracle": "egoguide.sim.oracle:open_oracle", "replay": "egoguide.sim.replay:open_replay",
                                  "episode": "egoguide.workstation.control.replay:open_episode_spec"}


def load_policy_spec(spec: str, device: str = "cpu", seed: int = 0, **options: Any) -> tuple[Any, str]:
    """A checkpoint / run folder, or a name in ``POLICY_LOADERS``. Returns ``(policy, task)``, where
    ``task`` is the task the policy says it runs ("" when it does not say)."""
    name = spec.split(":", 1)[0]
    if name in POLICY_LOADERS:
        import importlib

        module, _, factory = POLICY_LOADERS[name].partition(":")
        try:
            fn = getattr(importlib.import_module(module), factory)
        except ImportError as e:
            raise RunnerConfigError(f"policy {spec!r} needs {module}, which cannot be imported: {e}") from None
        return fn(spec, device=device, seed=seed, **options)
    from egoguide.workstation.policy import load_policy

    return load_policy(spec, device=device, seed=seed), ""


def policy_info(policy: Any, spec: str) -> dict[str, Any]:
    return {"name": spec if spec.split(":", 1)[0] in POLICY_LOADERS else Path(spec).name, "ckpt": spec,
            "kind": getattr(policy, "kind", "?"), "tasks": list(getattr(policy, "tasks", []) or [])}


__all__ = ["PolicyRunner", "RunnerConfig", "RunnerConfigError", "RunnerCounters", "TickInfo", "alpha_at",
           "execution_horizon",
           "load_runner_config", "head_pose_from_calibration", "load_policy_spec", "POLICY_LOADERS"]
