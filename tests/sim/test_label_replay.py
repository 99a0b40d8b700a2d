"""Label replay, the first rung of the diagnosis ladder: each evaluation trial replays the stored
demonstration of its own layout (the training labels, normalised and denormalised as training does)
through the unchanged evaluation path — runner, bridge, safety layer, simulated arm — and succeeds.
It fails when the execution path breaks: the bridge running a control period behind, a grasp that
the recorded (saturated) gripper widths cannot reach, an anchoring or timing error in the runner."""

from __future__ import annotations

import numpy as np
import pytest

from egoguide.sim.collect import CollectConfig, collect
from egoguide.sim.eval import EvalConfig, evaluate_spec, trial_seed
from egoguide.sim.replay import trial_episodes
from egoguide.sim.world import World
from egoguide.workstation.control.replay import episode_labels
from egoguide.workstation.policy.config import DataConfig
from egoguide.workstation.policy.dataset import EpisodeFrames
from egoguide.workstation.policy.sources.store import StoreSource


def _collect(out, task="pick_cube", episodes=2, seed=0):
    return collect(CollectConfig(task=task, mode="unguided", episodes=episodes, out=str(out), seed=seed,
                                 image_size=(32, 32), layouts="trials", session="trials"))


def test_trial_layouts_are_the_evaluation_layouts_from_the_trial_start(tmp_path):
    res = _collect(tmp_path / "store", episodes=2, seed=7)
    by_seed = trial_episodes(tmp_path / "store")
    assert sorted(by_seed) == sorted(trial_seed(7, i) for i in range(2))
    src = StoreSource(tmp_path / "store", status="all")
    for i, t in enumerate(res.episodes):
        assert t.seed == trial_seed(7, i) and t.success
        robot = World("pick_cube", seed=t.seed, mode="robot")  # what the trial's simulated arm starts in
        a = src.arrays(t.episode_id)
        assert np.allclose(a.wrist_pose[0, :3], robot.tool[:3, 3], atol=1e-6)
        assert a.gripper_width[0] == pytest.approx(robot.width, abs=1e-6)


def test_labels_are_the_training_chunks_through_the_normalisation(tmp_path):
    _collect(tmp_path / "store", episodes=2)
    src = StoreSource(tmp_path / "store", status="all")
    cfg = DataConfig()
    labels = episode_labels(src, data=cfg)
    for info in src.episodes():
        lb = labels[info.id]
        f = EpisodeFrames.load(src, info).features(lb.frames, cfg)
        assert lb.actions.shape == f["actions"].shape == (len(lb.frames), cfg.chunk, 10)
        # float32 round trip, as the model's targets: equal to float32 precision, not bit-identical
        assert np.allclose(lb.actions, f["actions"], atol=1e-5) and not np.array_equal(lb.actions, f["actions"])
        assert np.array_equal(lb.mask, f["action_mask"])
        assert np.array_equal(lb.at(int(lb.frames[3])), lb.actions[3])


@pytest.mark.slow
def test_label_replay_succeeds_on_20_pick_cube_layouts(tmp_path):
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        res = _collect(tmp_path / "store", episodes=20, seed=0)
        assert all(t.success for t in res.episodes)
        r = evaluate_spec(f"replay:{tmp_path / 'store'}", EvalConfig(task="pick_cube", trials=20, seed=0))
    finally:
        torch.set_num_threads(n)
    assert [t.seed for t in r.trials] == [trial_seed(0, i) for i in range(20)]
    assert r.success_rate >= 0.95, r.summary()


def test_deploy_replay_spec_replays_one_episode_on_its_layout(tmp_path):
    """``deploy replay``'s policy (``episode:STORE?id=ID``), here on the lockstep cell of its layout."""
    from deploy_support import Rig

    from egoguide.workstation.control.runner import load_policy_spec

    res = _collect(tmp_path / "store", episodes=1, seed=3)
    t = res.episodes[0]
    policy, task = load_policy_spec(f"episode:{tmp_path / 'store'}?id={t.episode_id}")
    assert task == "pick_cube" and policy.episode == t.episode_id
    with Rig(policy, seed=t.seed, camera_size=16, steps_per_inference=0) as rig:
        rig.runner.run(until=lambda info: rig.world.success(), max_ticks=300)
        assert rig.world.success(), rig.runner.status_line()
