"""``egoguide eval``: the same randomised layouts for every method (seeded), reproducible results, the
appendix's termination rules, SR / TPS, table + JSON, rollouts recorded in the store."""

from __future__ import annotations

import json

import numpy as np
import pytest
from deploy_support import GoTo, tiny_policies

from egoguide.hw.testing import one_thread
from egoguide.sim import World
from egoguide.sim.eval import (
    EvalConfig,
    evaluate,
    evaluate_spec,
    same_layouts,
    table,
    trial_seed,
)
from egoguide.workstation.control.rollout import load_rollout


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    return tiny_policies(tmp_path_factory.mktemp("eval-ckpts"))


def _key(r):
    return [(t.seed, t.layout, t.success, t.progress, t.termination, t.duration_s, t.ticks, t.clipped_commands)
            for t in r.trials]


def test_oracle_eval_is_reproducible_per_seed_and_succeeds():
    cfg = EvalConfig(task="pick_cube", trials=2, seed=4, time_limit_s=20)
    a, b = evaluate_spec("oracle", cfg), evaluate_spec("oracle", cfg)
    assert _key(a) == _key(b)
    assert a.success_rate == 1.0 and a.progress_score == 1.0
    assert {t.termination for t in a.trials} == {"success"}
    assert all(t.closest_m < 0.02 for t in a.trials)  # it grasped the cube
    # another seed: other layouts
    other = [World("pick_cube", seed=trial_seed(5, i), mode="robot").layout for i in range(2)]
    assert [{k: list(v) for k, v in lay.items()} for lay in other] != [t.layout for t in a.trials]
    assert "100% / 100.0%" in table([a])


def test_every_method_sees_the_same_layouts_and_a_checkpoint_reproduces(ckpts):
    cfg = EvalConfig(task="pick_cube", trials=2, seed=9, time_limit_s=1.5, camera_size=16)
    with one_thread():
        learned = evaluate_spec(str(ckpts["base"]), cfg)
        again = evaluate_spec(str(ckpts["base"]), cfg)
    scripted = evaluate(GoTo((0.4, 0.0, 0.2)), cfg, "scripted")
    assert same_layouts([learned, again, scripted])
    assert _key(learned) == _key(again)  # seeded flow noise per trial, simulated time: bit-for-bit the same
    # the layouts are the task's own draws for the trial seeds
    for t in learned.trials:
        w = World("pick_cube", seed=trial_seed(9, t.index), mode="robot")
        assert t.seed == trial_seed(9, t.index)
        assert {k: list(v) for k, v in w.layout.items()} == t.layout
    assert all(t.termination == "timeout" and t.duration_s >= 1.5 for t in learned.trials)


def test_leaving_the_working_area_for_5_s_ends_the_trial():
    cfg = EvalConfig(task="pick_cube", trials=1, seed=1, time_limit_s=30)
    r = evaluate(GoTo((0.91, 0.0, 0.2)), cfg, "wanderer")  # inside the safety box, outside the work area
    t = r.trials[0]
    assert t.termination == "out_of_workspace" and not t.success and t.progress == 0.0
    assert 5.0 <= t.duration_s < 12.0


def test_a_safety_stop_ends_the_trial_as_a_failure():
    cfg = EvalConfig(task="pick_cube", trials=1, seed=1, time_limit_s=30)
    # the policy stops producing commands: the bridge's watchdog stops the arm -> a safety stop
    r = evaluate(GoTo((0.4, 0.1, 0.2), fail_after=5), cfg, "quitter")
    t = r.trials[0]
    assert t.termination == "safety_stop" and not t.success and t.duration_s < 2.0
    assert t.stale_ticks >= 1
    assert r.success_rate == 0.0 and r.summary()["terminations"] == {"safety_stop": 1}


def test_eval_cli_compares_methods_on_the_same_layouts_and_writes_json(tmp_path, capsys):
    from egoguide.cli.main import main

    out = tmp_path / "eval.json"
    rc = main(["eval", "--ckpt", "oracle", "--ckpt", "oracle", "--name", "a", "--name", "b", "--task", "occluded",
               "--trials", "1", "--seed", "2", "--out", str(out), "--store", str(tmp_path / "rollouts")])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["same_layouts"] and [r["method"] for r in doc["results"]] == ["a", "b"]
    assert all(r["success_rate"] == 1.0 for r in doc["results"])
    assert "SR / TPS" in capsys.readouterr().out
    # each rollout went into the store, with the trial's result
    eid = doc["results"][0]["per_trial"][0]["episode_id"]
    ro = load_rollout(tmp_path / "rollouts", eid)
    with ro.episode as ep:
        assert len(ep) == len(ro.ticks) > 10 and ep.head_image(0) is not None
        assert ro.result["termination"] == "success" and ro.result["layout"] == doc["results"][0]["per_trial"][0]["layout"]
        assert np.isnan(ro.alpha).all()  # the oracle has no gate
