"""The bridge keeps ``Robot.send_target``'s contract, "be at this pose by t": the arm is where a timed
command says when it says, so a runner that re-anchors every relative chunk on the measured pose gets
the whole commanded motion, not a share of it (the bridge once sampled its trajectory at ``now`` and
sent it due one control period later: the arm trailed every command by a period and covered ~0.8 of
each chunk at 10 Hz)."""

from __future__ import annotations

import numpy as np
from deploy_support import Rig

from egoguide.protocol.messages import RobotCommand, RobotTarget
from egoguide.protocol.types import Pose

MS = 1_000_000


class ConstantVelocity:
    """Every chunk: keep moving along ``v`` (m/s) from the measured pose, in the learned policy's
    wrist-relative chunk format; the runner re-anchors each chunk on the pose it observes."""

    kind = "scripted"
    needs_head = False
    fps = 20.0
    frames = 2
    image_size = 16

    def __init__(self, v: tuple[float, float, float], chunk: int = 16) -> None:
        self.v = np.asarray(v, dtype=float)
        self.chunk = chunk

    def reset(self, seed: int) -> None:
        pass

    def predict(self, obs):
        from egoguide.workstation.policy import actions as act
        from egoguide.workstation.policy.inference import ActionChunk

        cur = np.asarray(obs.wrist_pose[-1], dtype=float)
        dt = (1 + np.arange(self.chunk)) / self.fps
        P = np.repeat(cur[None], self.chunk, axis=0)
        P[:, :3, 3] += dt[:, None] * self.v[None]
        W = np.full(self.chunk, 0.05)
        return ActionChunk(P, W, act.to_relative(cur, P, W), dt, None,
                           int(obs.t_ns) + np.round(dt * 1e9).astype(np.int64))


def test_a_timed_command_is_reached_at_each_target_time():
    with Rig(ConstantVelocity((0, 0, 0))) as rig:
        clock, bridge = rig.clock, rig.bridge
        p0 = rig.tool_position()
        q = rig.cell.robot.get_state().tcp_pose.orientation
        now = clock.now_ns()
        # 0.29 m/s, inside the limits; due times on the 50 Hz control grid, where the simulated arm
        # (which heads for each setpoint at its top speed) must be exactly at them
        step = np.array([0.010, 0.006, -0.004])
        times = [now + (k + 2) * 40 * MS for k in range(8)]  # the bridge takes it in at its next cycle
        targets = [RobotTarget(t, Pose(tuple(p0 + (k + 1) * step), q), 0.05) for k, t in enumerate(times)]
        errors = []
        for k, t in enumerate(times):
            if k % 2 == 0:  # re-sent every 80 ms, as a runner does, so the watchdog stays quiet
                rig.rt.send(RobotCommand(k + 1, targets[k:], clock.now_ns() + 150 * MS, "track"))
            clock.wait_until(t)
            errors.append(float(np.linalg.norm(rig.tool_position() - (p0 + (k + 1) * step))))
        assert bridge.counters.accepted == 4 and bridge.counters.clipped_commands == 0
        # one 50 Hz period behind would be 6 mm at this speed
        assert max(errors) < 1e-3, f"the arm is not at the targets when they are due: errors {errors}"


def test_relative_chunks_re_anchored_each_tick_cover_the_commanded_motion():
    v = np.array([0.10, -0.05, 0.0])
    with Rig(ConstantVelocity(tuple(v))) as rig:
        p0 = rig.tool_position()
        t0 = rig.clock.now_ns()
        rig.runner.run(max_ticks=30)
        moved = rig.tool_position() - p0
        elapsed_s = (rig.clock.now_ns() - t0) / 1e9
        c = rig.runner.counters
        # only the first chunk may be clipped: it asks the resting arm to be 5 mm on 50 ms after the
        # observation, and it arrives 40 ms after it
        assert c.commands == 30 and not c.refused and rig.bridge.counters.clipped_commands <= 1
        along = float(moved @ v / (v @ v))  # share of the commanded displacement v·t actually covered
        assert along / elapsed_s > 0.95, f"covered {along / elapsed_s:.2f} of the commanded motion"
        assert along / elapsed_s < 1.05
