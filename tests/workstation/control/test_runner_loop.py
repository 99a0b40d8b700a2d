"""The policy runner's loop against the real robot bridge and the simulated arm, on LCM memq with
HMAC-tagged envelopes, in simulated lockstep time: the scripted oracle completes the task through the
bridge; stale observations are refused and send nothing; latency compensation drops due targets; a
tiny trained GERP checkpoint drives the inference API with α logged at every tick; the rollout lands in
the store and loads back."""

from __future__ import annotations

import re

import numpy as np
import pytest
from deploy_support import Rig, tiny_policies

from egoguide.common.geometry import pose_to_matrix, relative
from egoguide.hw.testing import one_thread
from egoguide.protocol import channels
from egoguide.protocol.messages import RobotCommand
from egoguide.protocol.transport.lcm import LcmTransport
from egoguide.sim.eval import oracle_for
from egoguide.workstation.control.rollout import RolloutRecorder, load_rollout
from egoguide.workstation.control.sources import Frame
from egoguide.workstation.store import Store, StoreConfig

MS = 1_000_000


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    return tiny_policies(tmp_path_factory.mktemp("deploy-ckpts"))


def test_oracle_completes_the_simulated_task_through_the_bridge():
    with Rig(oracle_for, task="pick_cube", seed=5) as rig:
        p0 = rig.tool_position()
        rig.runner.run(until=lambda info: rig.world.success(), max_ticks=250)
        assert rig.world.success(), f"oracle did not finish: stage {rig.world.stage}, {rig.runner.status_line()}"
        rig.clock.advance(30 * MS)  # the bridge's next cycles take in the last command
        rig.runner.poll_bus()
        b, c = rig.bridge.counters, rig.runner.counters
        # every command went through the bridge's checks (tag, replay, deadline) and was applied
        assert c.commands == b.accepted and rig.bridge.refused_total() == 0
        assert c.commands == c.ticks and not c.refused and rig.bridge.mode == "tracking"
        assert rig.runner.tracker.latest.last_seq == c.commands  # the bridge reports the last applied seq
        assert np.linalg.norm(rig.tool_position() - p0) > 0.05


def test_a_runner_without_the_key_moves_nothing():
    with Rig(oracle_for, seed=5) as rig:
        intruder = LcmTransport("memq://", lc=rig.rt.lcm, sender="policy-runner", clock="bridge",
                                subscribe=re.escape(channels.ROBOT_STATE), clock_ns=rig.clock.now_ns)
        rig.runner.transport = intruder  # same loop, same policy, no HMAC key
        p0 = rig.tool_position()
        rig.runner.run(max_ticks=10)
        rig.clock.advance(30 * MS)
        assert rig.runner.counters.commands == 10
        assert rig.bridge.counters.accepted == 0 and rig.bridge.refused_total() == 10
        assert np.allclose(rig.tool_position(), p0)
        intruder.close()


def test_a_stale_wrist_frame_is_refused_and_nothing_is_sent():
    with Rig(oracle_for, seed=5) as rig:
        r, b = rig.runner, rig.bridge
        r.run(max_ticks=3)
        rig.clock.advance(30 * MS)
        sent = b.counters.commands
        assert sent == 3
        # the camera keeps delivering one old frame (a frozen driver)
        rig.wrist.frozen = Frame(rig.clock.now_ns() - 400 * MS, rig.world.render("wrist", 32))
        info = r.tick()
        assert info.stale == "wrist_image" and info.seq == 0 and r.counters.refused["wrist_image"] == 1
        rig.clock.advance(20 * MS)
        assert b.counters.commands == sent  # nothing reached the bridge
        rig.wrist.frozen = None
        info = r.tick()
        assert not info.stale and info.inferred and info.seq > 0


def test_stale_robot_state_is_refused_and_the_bridge_watchdog_then_stops_the_arm():
    with Rig(oracle_for, seed=5) as rig:
        r = rig.runner
        r.run(max_ticks=3)
        # the bus goes quiet: no RobotState for 300 ms (the bridge process stalled, a cable pulled)
        rig.clock.clear_tickers()
        rig.clock.advance(300 * MS)
        info = r.tick()
        assert info.stale == "state" and r.counters.refused["state"] == 1 and info.seq == 0
        # the bridge resumes: the runner's silence has made it stop the arm, and new commands resume it
        rig.bridge.step(rig.clock.now_ns())
        assert rig.bridge.mode == "stopped" and rig.bridge.counters.watchdog_stops == 1


def test_a_robot_in_estop_is_not_commanded():
    with Rig(oracle_for, seed=5) as rig:
        r = rig.runner
        r.run(max_ticks=2)
        r.seq += 1
        rig.rt.send(RobotCommand(r.seq, [], rig.clock.now_ns() + 100 * MS, "estop"))
        rig.clock.advance(60 * MS)
        info = r.tick()
        assert info.stale == "robot_estop" and info.seq == 0


def test_inference_latency_is_compensated_by_dropping_due_targets():
    with Rig(oracle_for, seed=5, inference_latency_s=0.12) as rig:
        sent: list[tuple[RobotCommand, int]] = []
        rig.runner.on_command = lambda cmd, info: sent.append((cmd, info.obs_t_ns))
        rig.runner.run(max_ticks=5)
        cmd, obs_t = sent[0]
        # observation at t, output at t + 120 ms: steps due at +50/+100 ms are dropped, +150 ms is first
        assert rig.runner.ticks[0].dropped == 2
        assert cmd.targets[0].t_ns == obs_t + 150 * MS and len(cmd.targets) == 14
        assert rig.bridge.counters.late_targets == 0  # nothing the bridge received was already due


def test_tiny_trained_gerp_drives_the_runner_and_alpha_is_logged_every_tick(ckpts):
    from egoguide.workstation.policy import load_policy

    with one_thread():
        policy = load_policy(ckpts["gerp"], seed=1)
        assert policy.kind == "gerp" and policy.needs_head
        with Rig(policy, seed=5, camera_size=16, steps_per_inference=2) as rig:
            seen = []
            rig.runner.on_command = lambda cmd, info: seen.append(cmd)
            rig.runner.run(max_ticks=12)
            rig.clock.advance(30 * MS)
            r = rig.runner
            assert r.counters.ticks == 12 and r.counters.inferences == 6 and not r.counters.refused
            assert len(r.alpha_log) == 12 and all(a is not None and 0.0 <= a <= 1.0 for _, a in r.alpha_log)
            assert rig.bridge.counters.accepted == 12
            # T^{H<-W} = (T^H)^-1 T^W of the observation was computed and matches the arm
            info = r.ticks[-1]
            T_w = pose_to_matrix(r.tracker.latest.tcp_pose)
            assert np.allclose(info.T_hw[:3, 3], relative(rig.cell.T_head, T_w)[:3, 3], atol=0.03)
            assert all(np.isfinite(t.pose.position).all() for c in seen for t in c.targets)


def test_rollout_is_recorded_in_the_store_and_loads_back(tmp_path, ckpts):
    from egoguide.workstation.policy import load_policy

    store = Store(tmp_path / "store", StoreConfig(reserve_mb=0, min_free_mb=1))
    rec = RolloutRecorder(store, rig="sim-robot", session="test")
    with one_thread():
        policy = load_policy(ckpts["gerp"], seed=1)
        with Rig(policy, seed=5, camera_size=16, recorder=rec) as rig:
            eid = rec.start("pick_cube", {"scene": "test"})
            rig.runner.run(max_ticks=8)
            row = rec.finish({"termination": "test"}, {"kind": "gerp"}, {"rate_hz": 10.0})
            T_head = rig.cell.T_head
    assert row.id == eid and row.frames == 8 and row.task == "pick_cube"
    ro = load_rollout(tmp_path / "store", eid)
    with ro.episode as ep:
        assert len(ep) == 8 and len(ro.alpha) == 8 and np.all((ro.alpha >= 0) & (ro.alpha <= 1))
        assert ep.wrist_image(0).shape == (16, 16, 3) and ep.head_image(7).shape == (16, 16, 3)
        assert np.all(np.diff(ep.t_ns) > 0)
        assert np.allclose(pose_to_matrix_row(ep.head_pose[3]), T_head, atol=1e-6)
        assert np.isfinite(ep.wrist_pose).all() and np.isfinite(ep.gripper_width).all()
    assert len(ro.commands) == 8 and ro.commands[0]["targets"].shape[1] == 9
    assert all(t["inferred"] for t in ro.ticks) and ro.result["termination"] == "test"
    store.close()


def pose_to_matrix_row(p7: np.ndarray) -> np.ndarray:
    from egoguide.common.geometry import make_pose

    return make_pose(p7[:3], p7[3:])
