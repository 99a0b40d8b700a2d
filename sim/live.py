"""The person at the rig, one step at a time: for the live system (the sim headset emulator), where
time runs in real time and the novelty of a start comes back as ``Guidance`` over the network.

Each episode: set up the start (unguided: the habitual one; guided: try candidate adjustments of the
hand pose, the object arrangement and the viewpoint, holding each for ``dwell_s`` while the live
guidance comes back, and keep the one whose Guidance was most novel, within ``budget_s``), press
record, demonstrate (the scripted demonstrator), stop recording, pause, and start over.

``LiveSession.step(dt)`` advances the world by dt seconds; ``sample()`` is what the headset reports
(head pose, controller/wrist pose, recording and partial flags, task). ``on_guidance(msg)`` feeds in
a Guidance message when it arrives. The session's own clock is the sum of the steps, so it runs the
same at any speed.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from egoguide.sim.demonstrator import (
    GuidedStarts,
    Habit,
    Scores,
    ScriptedDemonstrator,
    StartCandidate,
    combined_score,
)
from egoguide.sim.world import World

log = logging.getLogger(__name__)


@dataclass
class LiveSample:
    t: float  # session clock, s
    wrist_pose: np.ndarray
    head_pose: np.ndarray
    gripper_width: float
    recording: bool
    partial: bool
    task: str
    phase: str  # "trying", "ready", "recording", "idle", "done"
    episode: int
    progress: float


@dataclass
class EpisodeSummary:
    index: int
    start_stage: int
    success: bool
    progress: float
    duration_s: float
    scores: list[Scores] = field(default_factory=list)
    choice: int = 0
    adjusted: tuple[str, ...] = ()


class LiveSession:
    def __init__(self, task: str = "pick_cube", mode: str = "unguided", *, seed: int = 0, partial: float = 0.0,
                 episodes: int = 0, dwell_s: float = 1.0, settle_s: float = 0.6, budget_s: float = 4.3,
                 idle_s: float = 1.0, pre_s: float = 0.3, post_s: float = 0.3, max_episode_s: float = 40.0,
                 world: World | None = None, start_delay_s: float = 0.0) -> None:
        if mode not in ("unguided", "guided"):
            raise ValueError("mode must be 'unguided' or 'guided'")
        if not 0.0 < settle_s < dwell_s:
            raise ValueError("need 0 < settle_s < dwell_s: guidance is read after settling, before moving on")
        self.world = world or World(task, seed=seed)
        self.mode = mode
        self.seed = seed
        self.partial_p = partial
        self.episodes = episodes
        self.dwell_s, self.settle_s, self.budget_s = dwell_s, settle_s, budget_s
        self.idle_s, self.pre_s, self.post_s, self.max_episode_s = idle_s, pre_s, post_s, max_episode_s
        self.start_delay_s = start_delay_s  # stand still this long before the first episode
        self.demo = ScriptedDemonstrator()
        self.starts = GuidedStarts(lambda w, c: (None, None, None))  # its adjust()/habitual() only
        self.habit = Habit.draw(self.world, np.random.default_rng([seed, 7]))
        self.t = 0.0
        self.recording = False
        self.phase = "idle"
        self.episode = -1
        self.done = False
        self.summaries: list[EpisodeSummary] = []
        self.guidance: deque[tuple[float, Scores]] = deque(maxlen=64)
        self._dt = 0.0
        self._gen = self._run()

    # Inputs ---------------------------------------------------------------------------------------
    def on_guidance(self, msg) -> None:
        """A Guidance message reached the headset (any object with the three novelty fields)."""
        self.guidance.append((self.t, (msg.wrist_novelty, msg.head_novelty, msg.pose_novelty)))

    def step(self, dt: float) -> LiveSample:
        self._dt = dt
        next(self._gen)
        return self.sample()

    def sample(self) -> LiveSample:
        w = self.world
        return LiveSample(self.t, w.tool.copy(), w.head_pose(), w.width, self.recording,
                          w.partial and self.recording, w.task.name, self.phase, self.episode, w.progress())

    # The person's routine -------------------------------------------------------------------------
    def _advance(self, T: np.ndarray, width: float) -> None:
        self.world.step(T, width, self._dt)
        self.t += self._dt

    def _hold(self, seconds: float) -> Iterator[None]:
        end = self.t + seconds
        while self.t < end - 1e-9:
            w = self.world
            self._advance(w.tool, w.width)
            yield

    def _score_since(self, t0: float) -> Scores:
        got = [s for (t, s) in self.guidance if t >= t0]
        return got[-1] if got else (None, None, None)

    def _run(self) -> Iterator[None]:
        i = 0
        w = self.world
        if self.start_delay_s > 0:  # e.g. while the edge finds the world and syncs the headset clock
            yield from self._hold(self.start_delay_s)
        while not self.episodes or i < self.episodes:
            self.episode = i
            seed = int(np.random.SeedSequence([self.seed, i]).generate_state(1)[0])
            rng = np.random.default_rng([self.seed, i, 1])
            n = w.task.n_subgoals
            stage = int(rng.integers(1, n)) if (self.partial_p > 0 and rng.random() < self.partial_p) else 0
            base = self.starts.habitual(w, self.habit, rng, stage)
            scores: list[Scores] = []
            choice = 0
            chosen = base
            if self.mode == "guided":
                k = max(1, int(self.budget_s // self.dwell_s))
                cands: list[StartCandidate] = [base] + [self.starts.adjust(w, base, rng) for _ in range(k - 1)]
                self.phase = "trying"
                for c in cands:
                    c.apply(w, seed)
                    t0 = self.t
                    yield from self._hold(self.dwell_s)
                    scores.append(self._score_since(t0 + self.settle_s))
                choice = int(np.argmax([combined_score(s) for s in scores]))
                chosen = cands[choice]
                log.info("episode %d: tried %d starts, novelty %s, chose %d (%s)", i, len(cands),
                         [round(combined_score(s), 1) for s in scores], choice, ",".join(chosen.adjusted) or "habit")
            chosen.apply(w, seed)
            self.demo.reset(w, np.random.default_rng([self.seed, i, 2]))
            self.phase = "ready"
            yield from self._hold(self.pre_s)
            self.recording = True
            self.phase = "recording"
            t_start = self.t
            while (not self.demo.finished and self.t - t_start < self.max_episode_s
                   and w.termination() in (None, "success")):
                T, width = self.demo.act(w, self._dt)
                self._advance(T, width)
                yield
            yield from self._hold(self.post_s)
            self.recording = False
            self.summaries.append(EpisodeSummary(i, stage, w.success(), w.progress(), self.t - t_start, scores,
                                                 choice, chosen.adjusted))
            self.phase = "idle"
            yield from self._hold(self.idle_s)
            i += 1
        self.done = True
        self.phase = "done"
        while True:
            yield from self._hold(1.0)
