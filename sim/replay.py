"""Label replay in simulation: the first rung of the diagnosis ladder (``workstation/policy/README.md``).

    egoguide sim collect --task pick_cube --mode unguided --layouts trials --episodes 20 --seed 0 --out /tmp/replay
    egoguide eval --policy replay:/tmp/replay --task pick_cube --trials 20 --seed 0

``--layouts trials`` collects, for episode i, the scripted demonstration of evaluation trial i's layout
(layout seed ``eval.trial_seed(seed, i)``: the same objects, head motion and occluder phase the trial
will have), started where every trial starts (the arm's home pose and gripper opening), through the
same recorder, filters and store as any collection. ``replay:STORE`` then replays, in trial i, the
stored demonstration of that trial's layout (``workstation/control/replay.py``: the training labels,
normalised and denormalised as training does, anchored on the measured pose) through the unchanged
evaluation path (runner → bridge → safety → simulated arm). What it measures is the execution path
alone: a policy that reproduced its labels exactly would score this.

The demonstrator of these episodes moves within what the arm can follow, as the scripted oracle does:
its reaches peak at 0.8 × the arm's speed limit (the demonstrator's human speeds, 0.40–0.62 m/s on
average, peak at 0.75–1.16 m/s, beyond the simulated arm's and the bridge's 0.5 m/s), and the hand
closes the gripper no faster than the robot's gripper moves. Everything else — tremor, aiming errors,
hesitations, wrist tilt, the recorded (saturated) gripper width — is the ordinary demonstrator's.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from egoguide.sim.demonstrator import (
    Collector,
    Habit,
    ScriptedDemonstrator,
    StartCandidate,
    UnguidedStarts,
)
from egoguide.sim.eval import trial_seed
from egoguide.sim.oracle import MIN_JERK_PEAK
from egoguide.sim.world import HEAD_STANCE, World, WorldConfig

ROBOT_SPEED_SHARE = 0.8  # the oracle's margin below the arm's speed limit


class TrialStarts(UnguidedStarts):
    """Every episode starts as an evaluation trial does: the layout its seed draws, the tool at the
    arm's home pose (the robot world's reset), the gripper at the arm's home opening."""

    name = "trials"

    def __init__(self, task: str) -> None:
        super().__init__()
        self.home = World(task, seed=0, mode="robot").tool.copy()  # the gripper opening is the same in both modes

    def choose(self, world: World, habit: Habit, rng: np.random.Generator, stage: int, seed: int
               ) -> StartCandidate:
        self.last_scores, self.last_choice = [], 0
        world.reset(seed)  # the layout the trial's seed draws, exactly as the robot world draws it
        return StartCandidate(dict(world.layout), self.home.copy(), HEAD_STANCE.copy(), 0)


class TrialCollector(Collector):
    """Episode i is evaluation trial i's layout (``trial_seed(seed, i)``), demonstrated from the trial's
    start within the arm's limits."""

    def __init__(self, task: str, seed: int = 0, **kw: Any) -> None:
        robot_cfg = WorldConfig()
        cfg = WorldConfig(gripper_speed_hand=min(robot_cfg.gripper_speed_hand, robot_cfg.gripper_speed_robot))
        peak = ROBOT_SPEED_SHARE * robot_cfg.robot_max_linear / MIN_JERK_PEAK
        demo = ScriptedDemonstrator(speed=(0.95 * peak, peak))
        starts = TrialStarts(task)
        super().__init__(task, "unguided", seed=seed, world=World(task, seed=seed, config=cfg),
                         demonstrator=demo, starts=starts, **kw)

    def _episode_seed(self, i: int) -> int:
        return trial_seed(self.seed, i)


def trial_episodes(store: str | Path) -> dict[int, str]:
    """Layout seed -> stored episode id, from the simulator's ground truth of a store collected with
    ``--layouts trials`` (``sim/episodes.jsonl``); the newest episode of a seed wins."""
    path = Path(store) / "sim" / "episodes.jsonl"
    if not path.is_file():
        raise ValueError(f"{store} has no sim/episodes.jsonl: collect it with "
                         "`egoguide sim collect --layouts trials ...` first")
    out: dict[int, str] = {}
    for line in path.read_text().splitlines():
        try:
            d = json.loads(line)
        except ValueError:
            continue
        if d.get("episode_id") and d.get("frames", 0) > 0:
            out[int(d["seed"])] = str(d["episode_id"])
    return out


def open_replay(spec: str, *, seed: int = 0, task: str = "", **_: Any) -> tuple[Any, str]:
    """``replay:STORE``: in each trial (``reset(layout seed)``), the stored demonstration of that
    trial's layout. Returns the policy and the task of the store's demonstrations."""
    from egoguide.workstation.control.replay import ReplayPolicy, episode_labels
    from egoguide.workstation.policy.sources.store import StoreSource

    store = spec.split(":", 1)[1]
    if not store:
        raise ValueError("replay:STORE needs the store folder")
    by_seed = trial_episodes(store)
    src = StoreSource(store, status="all")
    try:
        ref: Any = StoreSource(store, status="accepted")
        ref.episodes()
    except ValueError:
        ref = src
    labels = episode_labels(src, sorted(set(by_seed.values())), stats_source=ref)
    tasks = sorted({lb.task for lb in labels.values()})
    if task and tasks and task not in tasks:
        raise ValueError(f"{store} holds demonstrations of {tasks}, not {task!r}")

    def select(layout_seed: int) -> str:
        eid = by_seed.get(int(layout_seed))
        if eid is None:
            raise ValueError(f"{store} has no demonstration of layout seed {layout_seed}: collect the trials' "
                             "layouts with the same --seed and at least as many --episodes as --trials")
        return eid

    policy = ReplayPolicy(labels, select=select, episode=next(iter(labels)))
    return policy, tasks[0] if len(tasks) == 1 else ""


__all__ = ["TrialStarts", "TrialCollector", "trial_episodes", "open_replay"]
