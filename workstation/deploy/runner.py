"""The 10 Hz policy runner: observations in, timed absolute targets out to the robot bridge.

    egoguide deploy run --ckpt runs/gerp --robot sim --config deploy/runner.example.toml

Every tick ``k`` starts at the absolute deadline ``t0 + k·period`` (``clock.py``), and:

1. takes in the robot states that arrived on the bus (``RobotState``, bridge clock) and the newest
   frame of the wrist camera and of the fixed egocentric camera (capture times);
2. refuses a stale observation: a robot state older than ``max_state_age_s``, a frame older than
   ``max_image_age_s`` (or missing), a robot in estop/fault. A refused tick sends nothing (the bridge's
   watchdog then holds and stops the arm) and is counted by reason;
3. every ``steps_per_inference`` ticks, builds the policy's observation at the wrist frame's capture
   time: T^W history interpolated from the robot states to that instant, the gripper widths, the
   egocentric image with the camera's calibrated pose T^H (and T^{H←W} = (T^H)^{-1}·T^W, which the
   GERP branch sees and the rollout log keeps), and runs the policy;
4. turns the chunk into timed absolute targets anchored to the observation time, drops the ones
   already due (``schedule.py``: UMI's latency compensation) and sends them as one ``RobotCommand``
   (HMAC-tagged when a key is set; ``deadline_ns`` so the bridge knows when it is stale). Between
   inferences the rest of the current chunk is re-sent, so the bridge keeps a fresh command;
5. logs the gate value α of the chunk being executed, and records the tick into the rollout (store
   episode: images, T^W, T^H, gripper, α, the command; ``rollout.py``).

The runner never talks to the robot; the bridge clips and rate-limits whatever it is sent. The same
loop runs in real time (``RealClock``, ``deploy run``) and in simulated lockstep with the bridge and the
simulated world in one process (``LockstepClock``, ``egoguide eval``).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import logging
import math
import os
import re
import sys
import time
import tomllib
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.hw.geometry import relative
from egoguide.protocol import channels
from egoguide.protocol.messages import Heartbeat, RobotCommand, RobotState, RobotTarget
from egoguide.protocol.transport.base import Transport
from egoguide.protocol.transport.common import TransportError
from egoguide.protocol.types import Pose

from .clock import Clock, RealClock
from .schedule import schedule_chunk, too_old
from .sources import CameraFeed, Frame, StateTracker

log = logging.getLogger(__name__)

STOP_MODES = ("estop", "fault")
POLL_SLICE_S = 0.002  # longest single wait on the bus while idling towards a deadline


class RunnerConfigError(ValueError):
    pass


@dataclass
class RunnerConfig:
    rate_hz: float = 10.0  # the paper's policy rate
    steps_per_inference: int = 1  # loop ticks per policy call (1: infer at every tick)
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

    def validate(self) -> None:
        if not (0.5 <= self.rate_hz <= 100.0):
            raise RunnerConfigError("rate_hz must be within 0.5..100 Hz")
        if not (1 <= self.steps_per_inference <= 100):
            raise RunnerConfigError("steps_per_inference must be within 1..100")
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
    sent_ns: int = 0
    T_hw: np.ndarray | None = None  # T^{H<-W} of the observation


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
        from egoguide.workstation.policy import inference  # noqa: F401  (torch loads now, not in tick 0)

    # --- the bus --------------------------------------------------------------------------------
    def poll_bus(self, timeout_s: float = 0.0) -> int:
        """Take in what arrives within ``timeout_s`` (at least what is queued): robot states."""
        n = 0
        end = time.monotonic() + max(0.0, timeout_s)
        while True:
            rem = end - time.monotonic()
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
            else:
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
        if self.chunk is None or self.chunk_age >= c.steps_per_inference:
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
                                                   "n_targets": info.n_targets, "dropped": info.dropped})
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
        parts = [f"ticks {c.ticks}, inferences {c.inferences}, commands {c.commands}",
                 f"targets {c.targets_sent} sent, {c.targets_dropped} dropped as due"]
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
                "alpha_mean": float(np.mean(alphas)) if alphas else None}


# --- configuration --------------------------------------------------------------------------------
def load_runner_config(path: str | os.PathLike[str] | None, overrides: dict[str, Any] | None = None) -> RunnerConfig:
    """``[runner]`` of a TOML file (deploy/runner.example.toml), then the command line's overrides.
    Unknown keys and wrong types are errors naming the key."""
    from egoguide.hw.robot.base import RobotConfigError, config_from_dict

    data: dict[str, Any] = {}
    if path:
        try:
            data = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise RunnerConfigError(f"{path}: {e}") from None
    unknown = set(data) - {"runner"}
    if unknown:
        raise RunnerConfigError(f"{path}: unknown table(s) {', '.join(sorted(unknown))}; known: runner")
    values = dict(data.get("runner", {}))
    values.update({k: v for k, v in (overrides or {}).items() if v is not None})
    try:
        cfg = config_from_dict(RunnerConfig, values, "runner")
    except RobotConfigError as e:
        raise RunnerConfigError(str(e)) from None
    cfg.validate()
    return cfg


def head_pose_from_calibration(path: str) -> np.ndarray:
    """T^H: the fixed egocentric camera's pose in the robot base frame, from its calibration file
    (``egoguide calibrate ego-camera`` writes ``T_ref_cam`` with ``ref = "base"``)."""
    from egoguide.hw.camera_model import load_calibration

    cal = load_calibration(path)
    if cal.T_ref_cam is None:
        raise RunnerConfigError(f"{path}: no extrinsics (T_ref_cam); run `egoguide calibrate ego-camera`")
    if cal.ref not in ("base", "world"):
        raise RunnerConfigError(f"{path}: extrinsics are in frame {cal.ref!r}, the runner needs the robot base")
    return np.asarray(cal.T_ref_cam, dtype=np.float64)


def sim_ego_calibration(ego_setting: int = 1, size: int = 480) -> Any:
    """The simulated rig's egocentric camera as a calibration file would describe it: the world's
    pinhole model and its fixed pose (the sim's robot base frame is the world frame)."""
    from egoguide.hw.camera_model import CameraCalibration, look_at
    from egoguide.hw.sim.world import EGO_SETTINGS, default_head_camera

    eye, tgt = EGO_SETTINGS[ego_setting]
    cam = default_head_camera()
    if size != cam.width:
        cam = cam.resized(size, size)
    cal = CameraCalibration(camera=cam)
    cal.T_ref_cam = look_at(np.array(eye), np.array(tgt))
    cal.ref = "base"
    cal.name = "ego"
    return cal


def load_policy_spec(spec: str, device: str = "cpu", seed: int = 0, world_fn: Callable[[], Any] | None = None,
                     max_speed_m_s: float = 0.25, lock: Any = None) -> Any:
    """``oracle`` (needs ``world_fn``: the simulated world) or a checkpoint / run folder."""
    if spec == "oracle":
        if world_fn is None:
            raise RunnerConfigError("the oracle policy needs the simulated world (robot sim)")
        from .oracle import OraclePolicy

        return OraclePolicy(world_fn, max_speed_m_s=max_speed_m_s, lock=lock, seed=seed)
    from egoguide.workstation.policy import load_policy

    return load_policy(spec, device=device, seed=seed)


def policy_info(policy: Any, spec: str) -> dict[str, Any]:
    return {"name": Path(spec).name if spec != "oracle" else "oracle", "ckpt": spec,
            "kind": getattr(policy, "kind", "?"), "tasks": list(getattr(policy, "tasks", []) or [])}


# --- CLI ------------------------------------------------------------------------------------------
def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("deploy", help="run a policy on a robot through the robot bridge (10 Hz loop)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    s2 = p.add_subparsers(dest="action", metavar="ACTION")
    q = s2.add_parser("run", help="the policy runner: observations -> policy -> timed targets to the bridge")
    q.add_argument("--ckpt", required=True, help="policy run/checkpoint folder, or 'oracle' (sim only)")
    q.add_argument("--robot", default="sim", help="robot profile: sim, flexiv or ur (camera defaults)")
    q.add_argument("--config", help="runner TOML ([runner] table; see deploy/runner.example.toml)")
    q.add_argument("--lcm", dest="lcm_url", help="LCM URL of the bridge's bus")
    q.add_argument("--key-file", dest="key_file", help="the bridge's HMAC key file")
    q.add_argument("--task", help="task name (default: the policy's only task)")
    q.add_argument("--wrist-camera", dest="wrist_camera", help="wrist camera device URL")
    q.add_argument("--ego-camera", dest="ego_camera", help="fixed egocentric camera device URL")
    q.add_argument("--ego-calibration", dest="ego_calibration", help="ego camera calibration with T_ref_cam")
    q.add_argument("--store", help="record each rollout into this store")
    q.add_argument("--duration", dest="duration_s", type=float, help="seconds to run (default: until stopped)")
    q.add_argument("--steps-per-inference", dest="steps_per_inference", type=int)
    q.add_argument("--sim-link", default="127.0.0.1:7790",
                   help="sim: where the bridge publishes the world (robot-bridge [bridge] sim_link)")
    q.set_defaults(func=cmd_run)
    q = s2.add_parser("sim-calibration", help="write the simulated ego camera's calibration file (T^H)")
    q.add_argument("out")
    q.add_argument("--ego-setting", type=int, default=1)
    q.set_defaults(func=cmd_sim_calibration)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def cmd_sim_calibration(args: argparse.Namespace) -> int:
    from egoguide.hw.camera_model import save_calibration
    from egoguide.hw.sim.world import EGO_SETTINGS

    if args.ego_setting not in EGO_SETTINGS:
        print(f"deploy: --ego-setting must be one of {sorted(EGO_SETTINGS)}", file=sys.stderr)
        return 2
    save_calibration(args.out, sim_ego_calibration(args.ego_setting))
    print(f"wrote {args.out}")
    return 0


def _sim_mirror(link: str, task: str) -> tuple[Callable[[], Any], str]:
    """For the oracle in a process of its own: the world rebuilt from the bridge's sim link. Returns
    the world getter and the task the bridge's world is running (which wins over an empty ``task``)."""
    from egoguide.hw.sim import World
    from egoguide.hw.sim.link import SimStateSubscriber

    host, _, port = link.rpartition(":")
    sub = SimStateSubscriber((host or "127.0.0.1", int(port)))
    first = sub.poll(5.0)
    if first is None:
        sub.close()
        raise RunnerConfigError(f"no simulated world publishing at {link} (robot-bridge run --robot sim "
                                f"--sim-link {link})")
    live = str(first.state.get("task", ""))
    if task and task != live:
        sub.close()
        raise RunnerConfigError(f"the bridge's simulated world runs task {live!r}, not {task!r}")
    world = World(live, seed=0, mode="robot")

    def get() -> Any:
        st = sub.poll(0.0)
        if st is None:
            raise ValueError(f"no simulated world state from {link}")
        world.apply_render_state(st.state)
        h = world.held
        if h is not None and h.grasp is None:  # the grasp is not on the link: it is where the fingers hold it
            h.grasp = np.linalg.inv(world.tool) @ h.pose
            h.grip_extent = float(world.width)
        for b in world.bodies:
            if not b.held:
                b.grasp = None
        return world

    return get, live


def cmd_run(args: argparse.Namespace) -> int:
    from egoguide.hw.service import Service
    from egoguide.protocol.auth import load_key
    from egoguide.protocol.transport import open_transport

    ov = {k: getattr(args, k) for k in ("lcm_url", "key_file", "task", "wrist_camera", "ego_camera",
                                         "ego_calibration", "store", "duration_s", "steps_per_inference")}
    try:
        cfg = load_runner_config(args.config, ov)
        key = load_key(cfg.key_file) if cfg.key_file else None
    except (RunnerConfigError, OSError, ValueError) as e:
        print(f"deploy: {e}", file=sys.stderr)
        return 2
    robot = args.robot
    if robot != "sim" and key is None:
        print(f"deploy: a real robot ({robot}) needs the bridge's key (key_file)", file=sys.stderr)
        return 2
    if cfg.threads > 0 and args.ckpt != "oracle":
        import torch

        torch.set_num_threads(cfg.threads)
    world_fn = None
    try:
        if args.ckpt == "oracle":
            if robot != "sim":
                raise RunnerConfigError("the oracle policy runs on the simulated robot only")
            world_fn, cfg.task = _sim_mirror(args.sim_link, cfg.task)
        policy = load_policy_spec(args.ckpt, cfg.device, cfg.seed, world_fn)
    except (RunnerConfigError, FileNotFoundError, ValueError) as e:
        print(f"deploy: {e}", file=sys.stderr)
        return 2
    size = cfg.camera_size or int(getattr(policy, "image_size", 96))
    wrist_url, ego_url = cfg.wrist_camera, cfg.ego_camera
    if robot == "sim":
        host, _, port = args.sim_link.rpartition(":")
        base = f"sim://{host or '127.0.0.1'}:{port}?width={size}&height={size}&fps={max(cfg.rate_hz * 2, 20):g}&wait=5"
        wrist_url = wrist_url or base + "&camera=wrist"
        ego_url = ego_url or base + "&camera=ego"
    if not wrist_url:
        print("deploy: set wrist_camera (a camera device URL)", file=sys.stderr)
        return 2
    try:
        T_head = head_pose_from_calibration(cfg.ego_calibration) if cfg.ego_calibration else (
            np.asarray(sim_ego_calibration().T_ref_cam) if robot == "sim" else None)
    except (RunnerConfigError, ValueError) as e:
        print(f"deploy: {e}", file=sys.stderr)
        return 2
    from .sources import StreamFeed

    svc = Service("policy-runner")
    try:
        transport = open_transport(cfg.lcm_url, key=key, sender=cfg.sender, clock="bridge",
                                   subscribe=re.escape(cfg.channel_prefix + channels.ROBOT_STATE),
                                   channel_prefix=cfg.channel_prefix)
    except TransportError as e:
        print(f"deploy: {e}", file=sys.stderr)
        return 1
    feeds: list[Any] = []
    recorder = None
    runner = None
    try:
        wrist = StreamFeed(wrist_url, "wrist")
        feeds.append(wrist)
        ego = StreamFeed(ego_url, "ego") if ego_url else None
        if ego is not None:
            feeds.append(ego)
        if cfg.store:
            from .rollout import RolloutRecorder

            recorder = RolloutRecorder(cfg.store, rig=cfg.rig)
        runner = PolicyRunner(policy, transport, RealClock(), wrist, ego, T_head, cfg, recorder)
        if recorder is not None:
            recorder.start(runner.task, {"policy": policy_info(policy, args.ckpt)})
        svc.install_signal_handlers()
        svc.ready(f"policy {getattr(policy, 'kind', '?')} on {robot}, {cfg.rate_hz:g} Hz, bus {cfg.lcm_url}")
        runner.run(should_stop=lambda: svc.stopping, service=svc)
    except (RunnerConfigError, OSError) as e:
        print(f"deploy: {e}", file=sys.stderr)
        return 1
    finally:
        if runner is not None:
            runner.finish()
            if recorder is not None:
                recorder.finish({"termination": svc.stop_reason or "stopped", **runner.stats()},
                                policy_info(policy, args.ckpt), dataclasses.asdict(cfg))
        if recorder is not None:
            recorder.close()
        for f in feeds:
            f.close()
        transport.close()
        svc.stop(f"policy runner stopped: {runner.status_line() if runner else ''}")
    if runner is not None:
        print(json.dumps(runner.stats()))
    return 0


__all__ = ["PolicyRunner", "RunnerConfig", "RunnerConfigError", "RunnerCounters", "TickInfo", "alpha_at",
           "load_runner_config", "head_pose_from_calibration", "sim_ego_calibration", "load_policy_spec",
           "register"]
