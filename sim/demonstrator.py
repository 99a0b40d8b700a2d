"""Demonstrators for the simulated world.

- ``ScriptedDemonstrator``: a human-like controller that completes the task from any reachable state.
  It plans one subgoal at a time from the world's current state (pick: open, reach above the object,
  descend, close, lift; place: carry above the container, lower, open, withdraw), moves along
  minimum-jerk segments (Flash & Hogan), adds smooth tremor and small aiming errors, sometimes
  hesitates (a pause, or a stop part-way through a reach), looks at what it reaches for, and replans
  after every phase, so a missed grasp or a dropped object is retried.
- Start distributions: ``UnguidedStarts`` draws every episode's start (hand pose, object arrangement,
  viewpoint) from a narrow, habitual distribution around one demonstrator's favourite start, as the
  paper observes people do without feedback; ``GuidedStarts`` samples candidate adjustments of that
  start, asks a scoring callback for the three novelty values (in the full system: the live Guidance
  that reaches the headset) and takes the most novel within a time budget. Either can begin some
  episodes mid-task (``partial`` > 0): a partial demonstration.
- ``Collector`` runs episodes and yields, per step, what the rig records: wrist pose, head pose, gripper
  width, wrist and head images, the recording flag, the partial flag and the task.
- ``start_pose_spread(episodes)``: how widely the recorded start poses spread (the paper's start-pose
  coverage).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from egoguide.common.geometry import matrix_to_quat, quat_angle, quat_to_matrix, slerp
from egoguide.sim.tasks import CYLINDER, Layout, sample_layout
from egoguide.sim.world import (
    HAND_HOME,
    HEAD_STANCE,
    MAX_WIDTH,
    MIN_TCP_Z,
    World,
    extent_along,
    grasp_psi,
    pose,
    tool_angles,
    tool_rotation,
    vertical_extent,
    wrap,
)

Scores = tuple[float | None, float | None, float | None]  # wrist, head (egocentric), pose novelty
ScoreFn = Callable[[World, "StartCandidate"], Scores]


def min_jerk(s: np.ndarray | float) -> np.ndarray | float:
    """Minimum-jerk time scaling: position fraction at time fraction s ∈ [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


@dataclass
class Segment:
    T0: np.ndarray
    T1: np.ndarray
    w0: float
    w1: float
    duration: float
    gaze: np.ndarray
    label: str = ""
    tremor: float = 1.0  # scale of the tremor during this segment

    _q: tuple[np.ndarray, np.ndarray] | None = None

    def at(self, t: float) -> tuple[np.ndarray, float]:
        s = float(min_jerk(t / self.duration)) if self.duration > 0 else 1.0
        p = (1 - s) * self.T0[:3, 3] + s * self.T1[:3, 3]
        if self._q is None:
            self._q = (matrix_to_quat(self.T0[:3, :3]), matrix_to_quat(self.T1[:3, :3]))
        q = slerp(self._q[0], self._q[1], s)
        return pose(quat_to_matrix(q), p), (1 - s) * self.w0 + s * self.w1


@dataclass
class DemoStyle:
    """How one person moves (drawn per episode from ``ScriptedDemonstrator``'s ranges)."""

    speed: float = 0.35  # m/s on free reaches
    tilt: float = math.radians(22)
    tremor_m: float = 0.0012
    tremor_rad: float = math.radians(0.35)
    aim_m: float = 0.0025  # aiming error at grasp and release points
    aim_yaw: float = math.radians(3.0)
    hesitation: float = 0.12  # probability of a hesitation per segment


class ScriptedDemonstrator:
    """``reset(world, rng)``, then ``act(world, dt) -> (target_tool_pose, gripper_width)`` per step;
    ``finished`` when the task is done and the hand has withdrawn (``failed`` if it gave up)."""

    def __init__(self, speed: tuple[float, float] = (0.40, 0.62), tilt_deg: tuple[float, float] = (12, 32),
                 hesitation: float = 0.12, max_attempts: int = 5) -> None:
        self.speed_range = speed
        self.tilt_range = tilt_deg
        self.hesitation = hesitation
        self.max_attempts = max_attempts

    def reset(self, world: World, rng: np.random.Generator) -> None:
        self.rng = rng
        self.style = DemoStyle(speed=float(rng.uniform(*self.speed_range)),
                               tilt=math.radians(float(rng.uniform(*self.tilt_range))),
                               hesitation=self.hesitation)
        if world.mode == "robot":
            # An oracle for the arm: no wrist tilt, and reaches slow enough for its velocity limits
            # (a minimum-jerk peak is 1.875× the mean speed).
            self.style.tilt = 0.0
            self.style.speed = min(self.style.speed, 0.8 * world.config.robot_max_linear / 1.875)
        # Tremor: a sum of a few sinusoids per axis (0.3-2.5 Hz), fixed per episode.
        self._tf = rng.uniform(0.3, 2.5, (6, 3))
        self._tp = rng.uniform(0, 2 * math.pi, (6, 3))
        self._ta = rng.uniform(0.5, 1.0, (6, 3)) / math.sqrt(3)
        self.queue: list[Segment] = []
        self.seg: Segment | None = None
        self.seg_t = 0.0
        self.time = 0.0
        self.finished = False
        self.failed = False
        self.attempts: dict[int, int] = {}
        self._withdrawn = False
        self.T_cmd = world.tool.copy()
        self.w_cmd = world.width

    # Execution ----------------------------------------------------------------------------------
    def act(self, world: World, dt: float) -> tuple[np.ndarray, float]:
        self.time += dt
        if self.seg is not None and self.seg_t >= self.seg.duration:
            self.T_cmd, self.w_cmd = self.seg.T1.copy(), self.seg.w1
            self.seg = None
        if self.seg is None:
            if not self.queue and not self.finished:
                self.queue = self._plan(world)
            if self.queue:
                self.seg = self.queue.pop(0)
                self.seg.T0, self.seg.w0 = self.T_cmd.copy(), self.w_cmd  # continue from where we are
                self.seg._q = None
                self.seg_t = 0.0
                world.set_gaze(self.seg.gaze)
        if self.seg is not None:
            self.seg_t += dt
            T, w = self.seg.at(self.seg_t)
            scale = self.seg.tremor
        else:
            T, w, scale = self.T_cmd.copy(), self.w_cmd, 0.5
        return self._tremor(T, scale), w

    def _tremor(self, T: np.ndarray, scale: float) -> np.ndarray:
        ph = 2 * math.pi * self._tf * self.time + self._tp
        n = (self._ta * np.sin(ph)).sum(axis=0)
        m = (self._ta * np.cos(1.3 * ph)).sum(axis=0)
        out = T.copy()
        out[:3, 3] += scale * self.style.tremor_m * n
        a = scale * self.style.tremor_rad * m
        cx, sx = math.cos(a[0]), math.sin(a[0])
        cy, sy = math.cos(a[1]), math.sin(a[1])
        cz, sz = math.cos(a[2]), math.sin(a[2])
        Rn = (np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1.0]]) @ np.array([[cy, 0, sy], [0, 1.0, 0], [-sy, 0, cy]])
              @ np.array([[1.0, 0, 0], [0, cx, -sx], [0, sx, cx]]))
        out[:3, :3] = Rn @ T[:3, :3]
        return out

    # Planning -----------------------------------------------------------------------------------
    def _duration(self, T0: np.ndarray, T1: np.ndarray, speed: float) -> float:
        d = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        a = float(quat_angle(matrix_to_quat(T0[:3, :3]), matrix_to_quat(T1[:3, :3])))
        return (0.15 + d / speed + a / 2.5) * float(self.rng.uniform(0.88, 1.18))

    def _move(self, T0: np.ndarray, T1: np.ndarray, w0: float, w1: float, speed: float, gaze: np.ndarray,
              label: str, tremor: float = 1.0, hesitate: bool = True) -> list[Segment]:
        """A reach, possibly with a hesitation: a pause before it, or a stop part-way."""
        out: list[Segment] = []
        r = self.rng.random()
        if hesitate and r < self.style.hesitation * 0.6:
            out.append(Segment(T0, T0, w0, w0, float(self.rng.uniform(0.15, 0.7)), gaze, "hesitate", 0.6))
        if hesitate and self.style.hesitation * 0.6 <= r < self.style.hesitation:
            f = float(self.rng.uniform(0.4, 0.7))
            q = slerp(matrix_to_quat(T0[:3, :3]), matrix_to_quat(T1[:3, :3]), f)
            Tm = pose(quat_to_matrix(q), (1 - f) * T0[:3, 3] + f * T1[:3, 3])
            Tm[:3, 3] += self.rng.normal(0, 0.01, 3) * np.array([1, 1, 0.5])
            wm = (1 - f) * w0 + f * w1
            out.append(Segment(T0, Tm, w0, wm, self._duration(T0, Tm, speed), gaze, label + " (part)", tremor))
            out.append(Segment(Tm, Tm, wm, wm, float(self.rng.uniform(0.2, 0.6)), gaze, "hesitate", 0.6))
            out.append(Segment(Tm, T1, wm, w1, self._duration(Tm, T1, speed), gaze, label, tremor))
            return out
        out.append(Segment(T0, T1, w0, w1, self._duration(T0, T1, speed), gaze, label, tremor))
        return out

    def _hold(self, T: np.ndarray, w0: float, w1: float, dur: float, gaze: np.ndarray, label: str) -> Segment:
        return Segment(T, T, w0, w1, dur, gaze, label, 0.4)

    def _plan(self, world: World) -> list[Segment]:
        st = self.style
        T, w = self.T_cmd, self.w_cmd
        sg = world.current_subgoal()
        held = world.held
        if sg is None:
            if self._withdrawn:
                self.finished = True
                return []
            self._withdrawn = True
            up = T.copy()
            up[:3, 3] = T[:3, 3] + np.array([-0.05, 0.0, 0.08])
            if held is not None:  # should not happen once the task is done, but never carry it away
                return [self._hold(T, w, min(MAX_WIDTH, w + 0.03), 0.3, T[:3, 3], "open")]
            return self._move(T, up, w, w, st.speed, up[:3, 3], "withdraw", hesitate=False)
        key = world.stage
        self.attempts[key] = self.attempts.get(key, 0) + 1
        if self.attempts[key] > self.max_attempts:
            self.finished = True
            self.failed = True
            return []
        if held is not None and held.spec.name != sg.obj:
            # Holding the wrong thing: put it down here and carry on.
            return [self._hold(T, w, min(MAX_WIDTH, w + 0.03), 0.35, T[:3, 3], "let go")]
        if sg.kind == "place" and held is not None:
            return self._plan_place(world, T, w, sg)
        return self._plan_pick(world, T, w, world.body(sg.obj))

    def _plan_pick(self, world: World, T: np.ndarray, w: float, b) -> list[Segment]:
        st, rng = self.style, self.rng
        if b.held:  # grasped but not lifted far enough yet
            up = T.copy()
            up[2, 3] += 0.1
            return self._move(T, up, w, w, st.speed, up[:3, 3], "lift", hesitate=False)
        psi = grasp_psi(b, T) + float(rng.normal(0, st.aim_yaw))
        tilt = st.tilt if world.mode == "hand" else 0.0
        R = tool_rotation(psi, tilt)
        c = b.pose[:3, 3].copy()
        c[:2] += rng.normal(0, st.aim_m, 2)
        c[2] = max(MIN_TCP_Z + 0.004, c[2] + float(rng.normal(0, 0.002)))
        grasp = pose(R, c)
        e = extent_along(b.spec, b.pose[:3, :3], R[:, 0])
        w_open = min(MAX_WIDTH, e + float(rng.uniform(0.022, 0.035)))
        top = b.pose[2, 3] + vertical_extent(b.spec, b.pose[:3, :3])
        pre = grasp.copy()
        pre[:3, 3] = c - R[:, 2] * float(rng.uniform(0.05, 0.08))
        pre[2, 3] = max(pre[2, 3], top + float(rng.uniform(0.06, 0.1)))
        lift = grasp.copy()
        lift[2, 3] = c[2] + float(rng.uniform(0.10, 0.16))
        segs = []
        if w < w_open - 0.005 and world.held is None:
            segs.append(self._hold(T, w, w_open, 0.25, c, "open"))
            w = w_open
        segs += self._move(T, pre, w, w_open, st.speed, c, "reach")
        segs += self._move(pre, grasp, w_open, w_open, st.speed * 0.6, c, "descend", tremor=0.5, hesitate=False)
        segs.append(self._hold(grasp, w_open, 0.0, 0.35, c, "close"))
        segs += self._move(grasp, lift, 0.0, 0.0, st.speed * 0.7, c, "lift", hesitate=False)
        return segs

    def _plan_place(self, world: World, T: np.ndarray, w: float, sg) -> list[Segment]:
        st, rng = self.style, self.rng
        b = world.body(sg.obj)
        cont = world.body(sg.container)
        assert b.grasp is not None  # _plan places only the object held
        T_obj_tool = np.linalg.inv(b.grasp)  # tool pose relative to the object
        # Where the object should go: over the container's centre (plus a small aiming error), its
        # long axis along the container's for objects that need it, a little above the floor/rim.
        cyaw = math.atan2(cont.pose[1, 0], cont.pose[0, 0])
        oyaw = math.atan2(b.pose[1, 0], b.pose[0, 0])
        if b.spec.shape == CYLINDER:
            options = [cyaw + k * math.pi for k in range(2)]
            want = min(options, key=lambda a: abs(wrap(a - oyaw)))
            dyaw = wrap(want - oyaw)
        else:
            dyaw = 0.0
        # Keep the wrist comfortable: the tool yaw after the turn stays near the person's 90°.
        psi_now = tool_angles(T[:3, :3])[0]
        step = math.pi if b.spec.shape == CYLINDER else math.pi / 2
        cands = [dyaw + k * step for k in range(-2, 3)]
        dyaw = min(cands, key=lambda d: abs(wrap(psi_now + d - math.pi / 2)) + 0.3 * abs(d))
        dyaw += float(rng.normal(0, st.aim_yaw))
        target = b.pose.copy()
        Rz = np.array([[math.cos(dyaw), -math.sin(dyaw), 0], [math.sin(dyaw), math.cos(dyaw), 0], [0, 0, 1.0]])
        target[:3, :3] = Rz @ b.pose[:3, :3]
        xy = cont.pose[:2, 3] + rng.normal(0, st.aim_m * 2, 2)
        floor = cont.pose[2, 3] - cont.spec.half[2] + cont.spec.wall
        rim = cont.pose[2, 3] + cont.spec.half[2]
        vext = vertical_extent(b.spec, target[:3, :3])
        release_z = floor + vext + float(rng.uniform(0.008, 0.02))
        above_z = max(rim + vext + float(rng.uniform(0.05, 0.09)), T[2, 3] + float(rng.uniform(-0.02, 0.02)))
        target[:3, 3] = [xy[0], xy[1], release_z]
        T_rel = target @ T_obj_tool
        T_above = T_rel.copy()
        T_above[2, 3] += above_z - release_z
        # Open relative to the width the hand feels (the object's), not the squeeze it commands.
        w_open = min(MAX_WIDTH, world.width + float(rng.uniform(0.02, 0.035)))
        gz = np.array([xy[0], xy[1], floor])
        retreat = T_rel.copy()
        retreat[2, 3] += float(rng.uniform(0.07, 0.11))
        segs = self._move(T, T_above, w, w, st.speed, gz, "carry")
        segs += self._move(T_above, T_rel, w, w, st.speed * 0.6, gz, "lower", tremor=0.6, hesitate=False)
        segs.append(self._hold(T_rel, w, w_open, 0.25, gz, "release"))
        segs += self._move(T_rel, retreat, w_open, w_open, st.speed * 0.7, gz, "withdraw", hesitate=False)
        return segs


# Starts ---------------------------------------------------------------------------------------

@dataclass
class StartCandidate:
    """One way to begin an episode: object arrangement, hand pose, viewpoint, and the task stage."""

    layout: Layout
    tool_pose: np.ndarray | None
    head_stance: np.ndarray
    start_stage: int = 0
    adjusted: tuple[str, ...] = ()  # which aspects were changed from the habitual start

    def apply(self, world: World, seed: int) -> None:
        world.reset(seed, layout=self.layout, tool_pose=self.tool_pose, head_stance=self.head_stance,
                    start_stage=self.start_stage)


@dataclass
class Habit:
    """One demonstrator's favourite start."""

    layout: Layout
    hand: np.ndarray  # x, y, z
    psi: float
    tilt: float
    stance: np.ndarray

    @classmethod
    def draw(cls, world: World, rng: np.random.Generator) -> Habit:
        return cls(layout=sample_layout(world.task, rng),
                   hand=HAND_HOME + rng.normal(0, 0.02, 3),
                   psi=math.pi / 2 + float(rng.normal(0, math.radians(10))),
                   tilt=math.radians(float(rng.uniform(15, 30))),
                   stance=HEAD_STANCE + rng.normal(0, 0.01, 3))


class UnguidedStarts:
    """Starts from a narrow habitual distribution (no feedback): small jitter around one habit."""

    name = "unguided"

    def __init__(self, sigma_xy: float = 0.015, sigma_yaw_deg: float = 4.0, sigma_hand: float = 0.01,
                 sigma_hand_deg: float = 4.0, sigma_view: float = 0.008) -> None:
        self.sigma_xy, self.sigma_yaw = sigma_xy, math.radians(sigma_yaw_deg)
        self.sigma_hand, self.sigma_hand_rad = sigma_hand, math.radians(sigma_hand_deg)
        self.sigma_view = sigma_view
        self.last_scores: list[Scores] = []
        self.last_choice = 0

    def habitual(self, world: World, habit: Habit, rng: np.random.Generator, stage: int) -> StartCandidate:
        layout = sample_layout(world.task, rng, center=habit.layout, sigma_xy=self.sigma_xy,
                               sigma_yaw=self.sigma_yaw)
        hand = habit.hand + rng.normal(0, self.sigma_hand, 3)
        R = tool_rotation(habit.psi + float(rng.normal(0, self.sigma_hand_rad)),
                          habit.tilt + float(rng.normal(0, self.sigma_hand_rad)))
        stance = habit.stance + rng.normal(0, self.sigma_view, 3)
        return StartCandidate(layout, None if stage else pose(R, hand), stance, stage)

    def choose(self, world: World, habit: Habit, rng: np.random.Generator, stage: int, seed: int
               ) -> StartCandidate:
        self.last_scores, self.last_choice = [], 0
        return self.habitual(world, habit, rng, stage)


def combined_score(s: Scores) -> float:
    vals = [float(v) for v in s if v is not None]
    return sum(vals) / len(vals) if vals else -1.0


class GuidedStarts(UnguidedStarts):
    """Tries candidate adjustments of the habitual start (hand pose, object arrangement, viewpoint),
    scores each with ``score_fn(world, candidate) -> (wrist, head, pose)`` novelty (0-100) while the
    world is set up in that candidate, and keeps the most novel (mean of the three). It tries as
    many as fit in ``budget_s`` of the demonstrator's time at ``seconds_per_candidate`` each (the
    paper: about 4.3 s per sample), and never more than ``max_candidates`` or ``wall_budget_s`` of
    real time."""

    name = "guided"

    def __init__(self, score_fn: ScoreFn, budget_s: float = 4.3, seconds_per_candidate: float = 1.0,
                 max_candidates: int = 16, wall_budget_s: float | None = None, p_adjust: float = 0.75,
                 **kw) -> None:
        super().__init__(**kw)
        self.score_fn = score_fn
        self.budget_s = budget_s
        self.seconds_per_candidate = seconds_per_candidate
        self.max_candidates = max_candidates
        self.wall_budget_s = wall_budget_s
        self.p_adjust = p_adjust
        self.last_candidates: list[StartCandidate] = []

    def adjust(self, world: World, base: StartCandidate, rng: np.random.Generator) -> StartCandidate:
        layout, tool, stance, what = base.layout, base.tool_pose, base.head_stance, []
        if rng.random() < self.p_adjust:
            layout = sample_layout(world.task, rng)
            what.append("objects")
        if base.start_stage == 0 and rng.random() < self.p_adjust:
            p = np.array([rng.uniform(0.18, 0.60), rng.uniform(-0.30, 0.30), rng.uniform(0.10, 0.32)])
            R = tool_rotation(math.pi / 2 + float(rng.uniform(-1.0, 1.0)), math.radians(float(rng.uniform(0, 40))))
            tool = pose(R, p)
            what.append("hand")
        if rng.random() < self.p_adjust:
            stance = HEAD_STANCE + np.array([rng.uniform(-0.08, 0.06), rng.uniform(-0.16, 0.16),
                                             rng.uniform(-0.07, 0.06)])
            what.append("viewpoint")
        return StartCandidate(layout, tool, stance, base.start_stage, tuple(what))

    def choose(self, world: World, habit: Habit, rng: np.random.Generator, stage: int, seed: int
               ) -> StartCandidate:
        base = self.habitual(world, habit, rng, stage)
        n = max(1, min(self.max_candidates, int(self.budget_s // self.seconds_per_candidate)))
        cands = [base] + [self.adjust(world, base, rng) for _ in range(n - 1)]
        scores: list[Scores] = []
        t0 = time.monotonic()
        for c in cands:
            if self.wall_budget_s is not None and scores and time.monotonic() - t0 > self.wall_budget_s:
                break
            c.apply(world, seed)
            scores.append(self.score_fn(world, c))
        best = int(np.argmax([combined_score(s) for s in scores]))
        self.last_scores, self.last_choice, self.last_candidates = scores, best, cands[:len(scores)]
        return cands[best]


# Collection -----------------------------------------------------------------------------------

@dataclass
class StepRecord:
    t: float
    wrist_pose: np.ndarray  # T^W, 4×4
    head_pose: np.ndarray  # T^H, 4×4
    gripper_width: float
    wrist_image: np.ndarray | None
    head_image: np.ndarray | None
    recording: bool
    partial: bool
    task: str
    progress: float
    episode: int


@dataclass
class Episode:
    index: int
    seed: int
    task: str
    mode: str
    partial: bool
    start_stage: int
    start: StartCandidate
    steps: list[StepRecord] = field(default_factory=list)
    success: bool = False
    progress: float = 0.0
    termination: str | None = None
    duration_s: float = 0.0
    scores: list[Scores] = field(default_factory=list)
    choice: int = 0

    @property
    def recorded(self) -> list[StepRecord]:
        return [s for s in self.steps if s.recording]


class Collector:
    """Runs demonstrations in a world, as fast as it can (simulated time): ``episodes(n)``,
    ``run_episode(i)``, or ``stream(i)`` to get the per-step records as they are produced. Episode i
    is the same whatever ran before it (its seeds derive from ``seed`` and i; a guided collector's
    choices also depend on what its score function has learnt). For the live rig, where
    time is real and guidance arrives over the network, see live.py."""

    def __init__(self, task: str = "pick_cube", mode: str = "unguided", *, seed: int = 0,
                 partial: float = 0.0, score_fn: ScoreFn | None = None, rate_hz: float = 20.0,
                 images: bool = True, image_size: int | tuple[int, int] = 96, world: World | None = None,
                 demonstrator: ScriptedDemonstrator | None = None, starts: UnguidedStarts | None = None,
                 pre_s: float = 0.25, post_s: float = 0.3, max_episode_s: float = 40.0) -> None:
        if mode not in ("unguided", "guided"):
            raise ValueError("mode must be 'unguided' or 'guided'")
        if mode == "guided" and score_fn is None and starts is None:
            raise ValueError("guided collection needs a score_fn (the novelty of a candidate start)")
        if not 0.0 <= partial <= 1.0:
            raise ValueError("partial must be a probability in [0, 1]")
        self.world = world or World(task, seed=seed)
        self.task = self.world.task.name
        self.mode = mode
        self.seed = seed
        self.partial = partial
        self.dt = 1.0 / rate_hz
        self.images = images
        self.image_size = image_size
        self.demo = demonstrator or ScriptedDemonstrator()
        self.starts = starts or (GuidedStarts(score_fn) if mode == "guided" else UnguidedStarts())  # type: ignore[arg-type]  # guided: score_fn checked above
        self.pre_s, self.post_s, self.max_episode_s = pre_s, post_s, max_episode_s
        self.habit = Habit.draw(self.world, np.random.default_rng([seed, 7]))

    def _episode_seed(self, i: int) -> int:
        return int(np.random.SeedSequence([self.seed, i]).generate_state(1)[0])

    def stream(self, i: int) -> Iterator[StepRecord | Episode]:
        """Set up episode i's start, then yield one StepRecord per step and finally the Episode."""
        seed = self._episode_seed(i)
        rng = np.random.default_rng([self.seed, i, 1])
        n = self.world.task.n_subgoals
        stage = int(rng.integers(1, n)) if (self.partial > 0 and rng.random() < self.partial) else 0
        start = self.starts.choose(self.world, self.habit, rng, stage, seed)
        start.apply(self.world, seed)
        w = self.world
        self.demo.reset(w, np.random.default_rng([self.seed, i, 2]))
        ep = Episode(i, seed, self.task, self.starts.name, stage > 0, stage, start,
                     scores=list(self.starts.last_scores), choice=self.starts.last_choice)
        t_rec = None
        t_end = None
        t = 0.0
        while True:
            recording = t >= self.pre_s and (t_end is None or t < t_end)
            if recording and t_rec is None:
                t_rec = t
            rec = self._record(i, recording)
            ep.steps.append(rec)
            yield rec
            if t_end is not None and t >= t_end + self.pre_s:
                break
            T, width = self.demo.act(w, self.dt) if t >= self.pre_s else (w.tool.copy(), w.width)
            w.step(T, width, self.dt)
            t += self.dt
            if t_end is None and (self.demo.finished or w.termination() not in (None, "success")
                                  or t > self.max_episode_s):
                t_end = t + (self.post_s if self.demo.finished else 0.0)
        ep.success = w.success()
        ep.progress = w.progress()
        ep.termination = w.termination() or ("timeout" if not w.success() else "success")
        ep.duration_s = (t_end or t) - (t_rec or 0.0)
        yield ep

    def _record(self, i: int, recording: bool) -> StepRecord:
        w = self.world
        wi = hi = None
        if self.images:
            wi = w.render("wrist", self.image_size)
            hi = w.render("head", self.image_size)
        return StepRecord(w.t, w.tool.copy(), w.head_pose(), w.width, wi, hi, recording, w.partial, self.task,
                          w.progress(), i)

    def run_episode(self, i: int) -> Episode:
        ep = None
        for item in self.stream(i):
            if isinstance(item, Episode):
                ep = item
        assert ep is not None
        return ep

    def episodes(self, n: int, start: int = 0) -> Iterator[Episode]:
        for i in range(start, start + n):
            yield self.run_episode(i)


def start_pose_spread(episodes: list[Episode]) -> dict[str, float]:
    """Spread of the recorded start wrist poses: the trace of the position covariance (m²), its
    square root (m), and the mean geodesic angle (rad) of start orientations from their mean."""
    starts = [ep.recorded[0].wrist_pose for ep in episodes if ep.recorded]
    if len(starts) < 2:
        return {"position_trace_m2": 0.0, "position_rms_m": 0.0, "rotation_mean_rad": 0.0}
    P = np.array([T[:3, 3] for T in starts])
    tr = float(np.trace(np.cov(P.T)))
    Q = np.array([matrix_to_quat(T[:3, :3]) for T in starts])
    Q[Q @ Q[0] < 0] *= -1
    qm = Q.mean(axis=0)
    qm /= np.linalg.norm(qm)
    ang = float(np.mean(quat_angle(Q, qm)))
    return {"position_trace_m2": tr, "position_rms_m": math.sqrt(tr), "rotation_mean_rad": ang}
