"""Demonstrators: the scripted human-like one completes the tasks, unguided starts are narrow, guided
starts pick the most novel candidate, partial starts begin mid-task; all reproducible per seed."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest

from egoguide.sim import TASKS, World
from egoguide.sim.demonstrator import (
    Collector,
    GuidedStarts,
    ScriptedDemonstrator,
    StartCandidate,
    combined_score,
    min_jerk,
    start_pose_spread,
)
from egoguide.sim.world import MAX_WIDTH


@pytest.mark.parametrize("task", list(TASKS))
def test_scripted_demonstrator_completes_the_task(task):
    c = Collector(task, "unguided", seed=3, images=False)
    eps = list(c.episodes(20))
    rate = np.mean([ep.success for ep in eps])
    assert rate >= 0.95, [(ep.index, ep.termination) for ep in eps if not ep.success]
    for ep in eps:
        rec = ep.recorded
        assert rec and all(s.task == task for s in rec)
        assert 1.0 < ep.duration_s < 30.0


def test_it_completes_from_awkward_reachable_states():
    """Objects moved, dropped mid-carry, the hand anywhere: it replans and finishes."""
    rng = np.random.default_rng(0)
    ok = drops = 0
    for trial in range(12):
        task = ("pick_cube", "sort")[trial % 2]
        w = World(task, seed=100 + trial)
        d = ScriptedDemonstrator()
        d.reset(w, np.random.default_rng(trial))
        t = 0.0
        dropped = False
        while not d.finished and t < 60:
            T, width = d.act(w, 0.05)
            # Once, mid-carry, the demonstrator's hand slips open: the object falls wherever it is.
            if w.held is not None and not dropped and w.tool[2, 3] > 0.1 and rng.random() < 0.3:
                width, dropped = MAX_WIDTH, True
            w.step(T, width, 0.05)
            t += 0.05
        ok += w.success()
        drops += dropped
    assert drops >= 6 and ok >= 11


def test_scripted_oracle_drives_the_robot_arm():
    for task in TASKS:
        w = World(task, seed=5, mode="robot")
        d = ScriptedDemonstrator()
        d.reset(w, np.random.default_rng(5))
        while not d.finished and w.t < 60:
            T, width = d.act(w, 0.1)
            w.step(T, width, 0.1)
        assert w.success(), task
        assert w.clipped_steps == 0  # its motions respect the arm's velocity limits


def test_motion_is_smooth_and_human_paced():
    c = Collector("pick_cube", "unguided", seed=1, images=False)
    ep = c.run_episode(0)
    P = np.array([s.wrist_pose[:3, 3] for s in ep.recorded])
    v = np.linalg.norm(np.diff(P, axis=0), axis=1) / c.dt
    assert v.max() < 1.5  # m/s: a person's reach, no jumps
    a = np.linalg.norm(np.diff(P, 2, axis=0), axis=1) / c.dt ** 2
    assert a.max() < 20.0
    assert float(min_jerk(0.0)) == 0.0 and float(min_jerk(1.0)) == 1.0 and float(min_jerk(0.5)) == 0.5


def test_per_step_outputs():
    c = Collector("occluded", "unguided", seed=2, images=True, image_size=48)
    ep = c.run_episode(0)
    flags = [s.recording for s in ep.steps]
    assert not flags[0] and not flags[-1] and any(flags)  # idle, recording, idle
    first = flags.index(True)
    last = len(flags) - 1 - flags[::-1].index(True)
    assert all(flags[first:last + 1])
    s = ep.recorded[0]
    assert s.wrist_pose.shape == (4, 4) and s.head_pose.shape == (4, 4)
    assert s.wrist_image.shape == (48, 48, 3) and s.head_image.dtype == np.uint8
    assert 0.0 <= s.gripper_width <= MAX_WIDTH and s.task == "occluded" and s.partial is False
    assert ep.recorded[-1].progress == 1.0


def _digest(ep) -> str:
    h = hashlib.sha256()
    for s in ep.steps:
        h.update(s.wrist_pose.tobytes())
        h.update(s.head_pose.tobytes())
        h.update(np.float64(s.gripper_width).tobytes())
        if s.wrist_image is not None:
            h.update(s.wrist_image.tobytes())
    return h.hexdigest()


def test_episodes_are_reproducible_per_seed():
    a = Collector("pick_cube", "unguided", seed=7, images=True, image_size=24, partial=0.5)
    b = Collector("pick_cube", "unguided", seed=7, images=True, image_size=24, partial=0.5)
    ea, eb = [a.run_episode(i) for i in range(3)], [b.run_episode(i) for i in range(3)]
    assert [_digest(x) for x in ea] == [_digest(x) for x in eb]
    # Out of order, too: episode 2 alone is the same as episode 2 after 0 and 1.
    again = Collector("pick_cube", "unguided", seed=7, images=True, image_size=24, partial=0.5)
    assert _digest(again.run_episode(2)) == _digest(ea[2])
    other = Collector("pick_cube", "unguided", seed=8, images=True, image_size=24).run_episode(0)
    assert _digest(other) != _digest(ea[0])


def test_guided_picks_the_most_novel_candidate():
    seen: list[StartCandidate] = []

    def score(world: World, cand: StartCandidate):
        # The world is set up in the candidate when we are asked: score what we see.
        assert np.allclose(world.tool, cand.tool_pose) if cand.tool_pose is not None else True
        seen.append(cand)
        x = float(world.tool[0, 3])
        return (100 * x, None, 50.0)

    starts = GuidedStarts(score, budget_s=4.3, seconds_per_candidate=1.0)
    c = Collector("pick_cube", "guided", seed=1, images=False, starts=starts)
    for i in range(3):
        seen.clear()
        ep = c.run_episode(i)
        assert len(seen) == 4  # 4.3 s of budget at 1 s per candidate
        vals = [combined_score(s) for s in ep.scores]
        assert ep.choice == int(np.argmax(vals))
        best = seen[ep.choice]
        assert np.allclose(ep.recorded[0].wrist_pose[:3, 3], best.tool_pose[:3, 3], atol=0.01)
        assert ep.start.layout == best.layout and ep.success


def test_guided_starts_spread_wider_than_unguided():
    """With a novelty score (distance to earlier starts), guided starts cover more than habitual ones."""
    history: list[np.ndarray] = []

    def novelty(world: World, cand: StartCandidate):
        p = np.concatenate([world.tool[:3, 3], [world.layout["cube"][0], world.layout["cube"][1]],
                            world.head_pose()[:3, 3]])
        if not history:
            return (50.0, 50.0, 50.0)
        d = min(float(np.linalg.norm(p - h)) for h in history)
        return (min(100.0, 400 * d),) * 3

    g = Collector("pick_cube", "guided", seed=4, images=False, score_fn=novelty)
    u = Collector("pick_cube", "unguided", seed=4, images=False)
    ge, ue = [], []
    for i in range(12):
        ep = g.run_episode(i)
        s = ep.recorded[0]
        history.append(np.concatenate([s.wrist_pose[:3, 3], ep.start.layout["cube"][:2], s.head_pose[:3, 3]]))
        ge.append(ep)
        ue.append(u.run_episode(i))
    gs, us = start_pose_spread(ge), start_pose_spread(ue)
    assert gs["position_rms_m"] > 2 * us["position_rms_m"]
    assert us["position_rms_m"] < 0.03  # habitual: a narrow distribution
    cubes_g = np.array([ep.start.layout["cube"][:2] for ep in ge])
    cubes_u = np.array([ep.start.layout["cube"][:2] for ep in ue])
    assert np.trace(np.cov(cubes_g.T)) > 2 * np.trace(np.cov(cubes_u.T))


def test_partial_episodes_start_mid_task_and_finish():
    for task in ("pick_cube", "sort"):
        c = Collector(task, "unguided", seed=5, images=False, partial=1.0)
        n = TASKS[task].n_subgoals
        stages = set()
        for i in range(8):
            ep = c.run_episode(i)
            assert ep.partial and 1 <= ep.start_stage < n
            stages.add(ep.start_stage)
            assert ep.recorded[0].progress >= ep.start_stage / n
            assert all(s.partial for s in ep.steps)
            assert ep.success
        assert len(stages) >= min(2, n - 1)
    full = Collector("pick_cube", "unguided", seed=5, images=False, partial=0.0).run_episode(0)
    assert not full.partial and full.recorded[0].progress == 0.0


def test_collector_arguments_are_checked():
    with pytest.raises(ValueError):
        Collector("pick_cube", "guided")  # guided needs a scoring function
    with pytest.raises(ValueError):
        Collector("pick_cube", "sometimes")
    with pytest.raises(ValueError):
        Collector("pick_cube", "unguided", partial=1.5)
    assert math.isclose(combined_score((None, None, None)), -1.0)
