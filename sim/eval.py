"""Evaluation in simulation: success rate and task-progress score over randomised layouts.

    egoguide eval --ckpt runs/gerp --ckpt runs/base --task occluded --trials 20 --seed 0 --out out.json

The paper's protocol (appendix, Task Details and Deployment), in the simulated cell:

- trial ``i`` uses layout seed ``trial_seed(seed, i)``: the task's objects drawn within its ranges
  without overlap (``sim.tasks``). Every method evaluated with the same ``--seed`` sees exactly the
  same layouts, in the same order;
- each trial starts from the same robot home pose; the policy runs at 10 Hz through the same runner
  loop as on the robot (``runner.PolicyRunner``) and the same robot bridge with its safety layer
  (``bridge.RobotBridge``: clipping to the cell's workspace, floor, step, speed and gripper limits,
  HMAC-checked commands, the watchdog), driving the simulated arm;
- a trial ends when the task succeeds, the end effector has been outside the regular working area
  for 5 s, an object is unrecoverable (fell off the table), the robot triggers a safety stop (a bridge
  fault, E-stop or watchdog stop; counted as a failure), or at the time limit (the paper gives none;
  ours is per task, ``TIME_LIMITS``, several times what the scripted oracle needs);
- success rate (SR) = share of trials that succeed; task progress score (TPS) = mean over trials of
  the share of subgoals achieved (pick_cube / occluded: 50 % picked, 100 % placed; sort: 25/50/75/100 %).
  Not in the paper, reported next to them: how close the tool point came to the first object
  ("closest cm"), which still tells policies apart when none of them grasps.

In-process, on purpose: bridge, simulated world and runner share one process and a ``LockstepClock``
(simulated time), talking over LCM ``memq://`` with HMAC-tagged envelopes. The bridge's control cycle
runs at its own period as the runner's ticks advance the clock, so the timing each part sees is what
it would see in real time, but a trial takes as long as the computation (a 30 s trial runs in a few
seconds here) and is exactly reproducible: the policy's noise is seeded per trial, the simulated
inference latency is a fixed setting rather than whatever the machine's load makes it. Cameras are
rendered from the bridge's world directly (no image transport: with ``deploy run`` the images travel
the sim link to ``sim://`` cameras instead, in real time).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import re
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.protocol import channels
from egoguide.sim.robot import ego_calibration
from egoguide.workstation.control.bridge import BridgeConfig, RobotBridge
from egoguide.workstation.control.clock import LockstepClock
from egoguide.workstation.control.runner import (
    PolicyRunner,
    RunnerConfig,
    TickInfo,
    load_policy_spec,
    policy_info,
)
from egoguide.workstation.control.safety import SafetyLimits
from egoguide.workstation.control.sources import WorldFeed

log = logging.getLogger(__name__)

TIME_LIMITS = {"pick_cube": 30.0, "occluded": 30.0, "sort": 60.0}
EVAL_KEY = bytes(range(7, 39))  # the in-process bus is keyed as in deployment (the key itself is moot)

# The simulated cell's safety limits: the box is the arm's reach (a little larger than the regular
# working area, so leaving that area is possible and ends a trial after 5 s), the floor is where the
# fingertips touch the table, the speeds the simulated arm's own.
SIM_LIMITS = SafetyLimits(workspace_min=(0.10, -0.50, 0.0), workspace_max=(0.92, 0.50, 0.60), table_z_m=0.0,
                          min_clearance_m=0.008, max_step_m=0.08, max_step_rad=0.5, max_speed_m_s=0.5,
                          max_speed_rad_s=2.0, gripper_min_m=0.0, gripper_max_m=0.085)


@dataclass
class EvalConfig:
    task: str = "pick_cube"
    trials: int = 20
    seed: int = 0
    time_limit_s: float = 0.0  # 0: TIME_LIMITS[task]
    camera_size: int = 0  # 0: the policy's input size
    ego_setting: int = 1  # which fixed egocentric camera placement
    control_hz: float = 50.0  # the bridge's control rate for the simulated arm
    rate_hz: float = 10.0
    steps_per_inference: int = 0  # 0: runner.execution_horizon (half the policy's chunk: 4 ticks of 16 steps)
    inference_latency_s: float = 0.03  # simulated time one policy call takes
    action_latency_s: float = 0.0
    exec_margin_s: float = 0.01
    store: str = ""  # record every rollout here
    limits: dict[str, Any] = field(default_factory=dict)  # SafetyLimits overrides of SIM_LIMITS

    def time_limit(self) -> float:
        return self.time_limit_s or TIME_LIMITS.get(self.task, 60.0)


@dataclass
class TrialResult:
    index: int
    seed: int
    layout: dict[str, list[float]]
    success: bool
    progress: float
    termination: str
    duration_s: float  # simulated
    ticks: int
    wall_s: float
    alpha_mean: float | None = None
    clipped_commands: int = 0
    refused_commands: int = 0
    stale_ticks: int = 0
    targets_dropped: int = 0
    # not in the paper: how close the tool point came to the first subgoal's object (m), a finer
    # reading of a policy that never grasps
    closest_m: float = float("nan")
    episode_id: str = ""


@dataclass
class EvalResult:
    method: str
    task: str
    trials: list[TrialResult]
    config: dict[str, Any]
    policy: dict[str, Any]
    traces: list[dict[str, list[Any]]] = field(default_factory=list)  # per trial: t, alpha, occluding, stage

    @property
    def success_rate(self) -> float:
        return float(np.mean([t.success for t in self.trials])) if self.trials else 0.0

    @property
    def progress_score(self) -> float:
        return float(np.mean([t.progress for t in self.trials])) if self.trials else 0.0

    def summary(self) -> dict[str, Any]:
        tr = self.trials
        return {"method": self.method, "task": self.task, "trials": len(tr), "success_rate": self.success_rate,
                "progress_score": self.progress_score,
                "terminations": dict(Counter(t.termination for t in tr)),
                "mean_duration_s": float(np.mean([t.duration_s for t in tr])) if tr else 0.0,
                "wall_s": float(sum(t.wall_s for t in tr)),
                "alpha_mean": _mean([t.alpha_mean for t in tr]),
                "mean_closest_m": _mean([t.closest_m for t in tr if math.isfinite(t.closest_m)])}

    def to_dict(self) -> dict[str, Any]:
        return {**self.summary(), "config": self.config, "policy": self.policy,
                "per_trial": [asdict(t) for t in self.trials]}

    def cell(self) -> str:
        """The paper's "SR / TPS"."""
        return f"{100 * self.success_rate:.0f}% / {100 * self.progress_score:.1f}%"


def _mean(xs: list[float | None]) -> float | None:
    v = [x for x in xs if x is not None]
    return float(np.mean(v)) if v else None


def trial_seed(seed: int, i: int) -> int:
    """The layout seed of trial ``i``: the same for every method evaluated with ``seed``."""
    return int(np.random.SeedSequence([int(seed), int(i), 0xE7A1]).generate_state(1)[0] & 0x7FFFFFFF)


class SimCell:
    """The simulated robot cell for evaluation: the sim arm (world in robot mode with the fixed
    egocentric camera), a fresh robot bridge and bus per trial, and the lockstep clock."""

    def __init__(self, cfg: EvalConfig) -> None:
        from egoguide.sim.robot import SimConfig, SimRobot

        self.cfg = cfg
        self.clock = LockstepClock()
        self.robot = SimRobot(SimConfig(task=cfg.task, seed=cfg.seed, ego_setting=cfg.ego_setting,
                                        control_hz=cfg.control_hz, cameras=(), max_step_s=0.01),
                              clock_ns=self.clock.now_ns)
        self.robot.connect()
        self.limits = dataclasses.replace(SIM_LIMITS, **cfg.limits) if cfg.limits else SIM_LIMITS
        self.limits.validate()
        self.T_head = np.asarray(ego_calibration(cfg.ego_setting).T_ref_cam)

    def world(self) -> Any:
        self.robot.get_state()  # integrates the world up to the clock's now
        return self.robot.world

    def open_trial(self, seed: int) -> tuple[RobotBridge, Any, Any]:
        import lcm

        from egoguide.protocol.transport.lcm import LcmTransport

        self.clock.clear_tickers()
        self.robot.reset_world(seed)
        lc = lcm.LCM("memq://")
        now = self.clock.now_ns
        bt = LcmTransport("memq://", lc=lc, key=EVAL_KEY, sender="robot-bridge", clock="bridge",
                          subscribe=re.escape(channels.ROBOT_COMMAND), clock_ns=now)
        rt = LcmTransport("memq://", lc=lc, key=EVAL_KEY, sender="policy-runner", clock="bridge",
                          subscribe=re.escape(channels.ROBOT_STATE), clock_ns=now)
        bridge = RobotBridge(self.robot, bt, BridgeConfig(control_hz=self.cfg.control_hz), self.limits, keyed=True,
                             clock_ns=now)
        bridge.start()

        def cycle(t: int) -> None:
            bridge.poll(0.0)
            bridge.step(t)

        self.clock.add_ticker(bridge.period_ns, cycle)
        self.clock.advance(bridge.period_ns)  # the first state reaches the bus
        return bridge, bt, rt

    def close(self) -> None:
        self.robot.disconnect()


def _terminate(world: Any, bridge: RobotBridge, elapsed_s: float, limit_s: float) -> str | None:
    if world.success():
        return "success"
    term = world.termination()
    if term in ("out_of_workspace", "object_lost"):
        return term
    if bridge.mode in ("fault", "estop") or bridge.counters.watchdog_stops > 0:
        return "safety_stop"
    if elapsed_s >= limit_s:
        return "timeout"
    return None


def run_trial(policy: Any, cell: SimCell, i: int, recorder: Any = None, method: str = "",
              trace: bool = False, policy_meta: dict[str, Any] | None = None) -> tuple[TrialResult, dict[str, Any]]:
    cfg = cell.cfg
    seed = trial_seed(cfg.seed, i)
    t_wall = time.perf_counter()
    bridge, bt, rt = cell.open_trial(seed)
    world = cell.robot.world
    layout = {k: [float(x) for x in v] for k, v in world.layout.items()}
    if hasattr(policy, "reset"):
        policy.reset(seed)
    size = cfg.camera_size or int(getattr(policy, "image_size", 64))
    wrist = WorldFeed(cell.world, "wrist", size, cell.clock.now_ns)
    ego = WorldFeed(cell.world, "ego", size, cell.clock.now_ns)
    rc = RunnerConfig(rate_hz=cfg.rate_hz, steps_per_inference=cfg.steps_per_inference,
                      exec_margin_s=cfg.exec_margin_s, action_latency_s=cfg.action_latency_s,
                      inference_latency_s=cfg.inference_latency_s, task=cfg.task, on_exit="stop")
    runner = PolicyRunner(policy, rt, cell.clock, wrist, ego, cell.T_head, rc, recorder, task=cfg.task)
    if recorder is not None:
        recorder.start(cfg.task, {"scene": f"eval-{cfg.task}-seed{cfg.seed}", "operator": method or "policy",
                                  "trial": i, "layout_seed": seed})
    t0 = cell.clock.now_ns()
    limit = cfg.time_limit()
    tr: dict[str, list[Any]] = {"t": [], "alpha": [], "occluding": [], "stage": []}
    ended: list[str] = []
    first = world.task.subgoals[0].obj
    closest = [math.inf]

    def until(info: TickInfo) -> bool:
        w = cell.world()
        closest[0] = min(closest[0], float(np.linalg.norm(w.tool[:3, 3] - w.body(first).pose[:3, 3])))
        if trace:
            tr["t"].append((info.t_sched_ns - t0) / 1e9)
            tr["alpha"].append(info.alpha)
            tr["occluding"].append(bool(w.occluding()))
            tr["stage"].append(int(w.stage))
        why = _terminate(w, bridge, (cell.clock.now_ns() - t0) / 1e9, limit)
        if why:
            ended.append(why)
            return True
        return False

    try:
        runner.run(until=until)
    finally:
        runner.finish()
        cell.clock.advance(2 * bridge.period_ns)
    w = cell.world()
    term = ended[0] if ended else "timeout"
    st = runner.stats()
    res = TrialResult(index=i, seed=seed, layout=layout, success=bool(w.success()), progress=float(w.progress()),
                      termination=term, duration_s=(cell.clock.now_ns() - t0) / 1e9, ticks=st["ticks"],
                      wall_s=time.perf_counter() - t_wall, alpha_mean=st["alpha_mean"],
                      clipped_commands=bridge.counters.clipped_commands, refused_commands=bridge.refused_total(),
                      stale_ticks=sum(st["refused"].values()), targets_dropped=st["targets_dropped"],
                      closest_m=closest[0])
    if recorder is not None:
        row = recorder.finish({k: v for k, v in asdict(res).items() if k != "layout"} | {"layout": layout},
                              policy_meta or {}, asdict(rc))
        res.episode_id = row.id if row is not None else ""
    bt.close()
    rt.close()
    return res, tr


def evaluate(policy: Any, cfg: EvalConfig, method: str = "", trace: bool = False,
             progress: Callable[[TrialResult], None] | None = None, policy_meta: dict[str, Any] | None = None,
             recorder: Any = None) -> EvalResult:
    """``cfg.trials`` trials of ``policy`` on ``cfg.task`` (layouts from ``cfg.seed``). ``policy`` is
    a policy (``predict``), or a function of the ``SimCell`` that makes one (the oracle needs the
    cell's world)."""
    from egoguide.workstation.control.rollout import RolloutRecorder

    cell = SimCell(cfg)
    if not hasattr(policy, "predict"):
        policy = policy(cell)
    own = None
    if recorder is None and cfg.store:
        recorder = own = RolloutRecorder(cfg.store, rig="sim-robot", session=f"eval-{method or 'policy'}-{cfg.task}")
    meta = policy_meta or {"kind": getattr(policy, "kind", "?")}
    results, traces = [], []
    try:
        for i in range(cfg.trials):
            r, tr = run_trial(policy, cell, i, recorder, method, trace, meta)
            results.append(r)
            if trace:
                traces.append(tr)
            log.info("eval %s %s trial %d: %s, progress %.2f, %.1f s sim, %.1f s wall", method, cfg.task, i,
                     r.termination, r.progress, r.duration_s, r.wall_s)
            if progress is not None:
                progress(r)
    finally:
        cell.close()
        if own is not None:
            own.close()
    return EvalResult(method or meta.get("kind", "policy"), cfg.task, results, asdict(cfg), meta, traces)


def oracle_for(cell: SimCell) -> Any:
    """The scripted oracle on a cell's world, at the speed the cell's limits allow."""
    from egoguide.sim.oracle import OraclePolicy

    return OraclePolicy(cell.world, max_speed_m_s=cell.limits.max_speed_m_s, image_size=cell.cfg.camera_size or 64)


def evaluate_spec(spec: str, cfg: EvalConfig, method: str = "", device: str = "cpu", trace: bool = False,
                  progress: Callable[[TrialResult], None] | None = None) -> EvalResult:
    """Evaluate ``oracle`` or a checkpoint folder."""
    if spec == "oracle":
        return evaluate(oracle_for, cfg, method or "oracle", trace, progress, {"kind": "oracle", "name": "oracle"})
    policy, _ = load_policy_spec(spec, device, cfg.seed)
    return evaluate(policy, cfg, method or Path(spec).name, trace, progress, policy_info(policy, spec))


# --- output ---------------------------------------------------------------------------------------
def table(results: list[EvalResult]) -> str:
    rows = [("method", "task", "trials", "SR / TPS", "mean s", "closest cm", "terminations")]
    for r in results:
        s = r.summary()
        c = s["mean_closest_m"]
        rows.append((r.method, r.task, str(s["trials"]), r.cell(), f"{s['mean_duration_s']:.1f}",
                     "-" if c is None else f"{100 * c:.1f}",
                     ", ".join(f"{k} {v}" for k, v in sorted(s["terminations"].items()))))
    w = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w[i]) for i, c in enumerate(row)) for row in rows)


def same_layouts(results: list[EvalResult]) -> bool:
    """True when every result saw the same layouts, trial by trial."""
    if not results:
        return True
    ref = [(t.seed, t.layout) for t in results[0].trials]
    return all([(t.seed, t.layout) for t in r.trials] == ref for r in results[1:])


__all__ = ["EvalConfig", "EvalResult", "TrialResult", "SimCell", "SIM_LIMITS", "TIME_LIMITS", "trial_seed",
           "run_trial", "evaluate", "evaluate_spec", "oracle_for", "table", "same_layouts"]
