"""Helpers for tests/workstation/control/test_runner_*.py and tests/sim/test_eval_*.py: a lockstep cell
(sim arm + robot bridge on LCM memq, simulated clock), a runner on it, and tiny trained policies (base +
GERP) built once per run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from egoguide.hw.testing import one_thread
from egoguide.sim.eval import EvalConfig, SimCell
from egoguide.workstation.control.runner import PolicyRunner, RunnerConfig
from egoguide.workstation.control.sources import WorldFeed

_CKPTS: dict[str, Path] = {}


def tiny_policies(root: Path) -> dict[str, Path]:
    """A base (Wrist-Only) and a GERP checkpoint trained for a few steps on synthetic episodes whose task
    is called ``pick_cube`` (so the simulated task accepts them). Trained once per test session."""
    if _CKPTS:
        return _CKPTS
    from egoguide.workstation.policy import DataConfig, ModelConfig, PolicyConfig, TrainConfig
    from egoguide.workstation.policy.train import train

    def cfg(kind: str) -> PolicyConfig:
        return PolicyConfig(kind=kind, data=DataConfig(image_size=16, augment=False, num_workers=0, chunk=8),
                            model=ModelConfig(conv_channels=(8, 16), keypoints=8, feature_dim=16, hidden=32, blocks=1,
                                              state_hidden=16, task_dim=8, time_dim=16, gate_hidden=16, flow_steps=4),
                            train=TrainConfig(steps=4, batch_size=8, log_every=2, save_every=4, val_every=4,
                                              val_batches=1))

    data = "synthetic:gate?episodes=4&length=24&size=16&task=pick_cube"
    with one_thread():
        train("base", data, root / "base", cfg("base"), progress=False)
        train("gerp", data, root / "gerp", cfg("gerp"), base=str(root / "base"), progress=False)
    _CKPTS.update(base=root / "base", gerp=root / "gerp")
    return _CKPTS


class Rig:
    """One trial's worth of the simulated cell, with a runner on it (lockstep clock)."""

    def __init__(self, policy_fn: Any, task: str = "pick_cube", seed: int = 3, camera_size: int = 32,
                 recorder: Any = None, **runner_kw: Any) -> None:
        self.cell = SimCell(EvalConfig(task=task, control_hz=50.0))
        self.bridge, self.bt, self.rt = self.cell.open_trial(seed)
        self.policy = policy_fn(self.cell) if callable(policy_fn) and not hasattr(policy_fn, "predict") else policy_fn
        if hasattr(self.policy, "reset"):
            self.policy.reset(seed)
        clock = self.cell.clock
        self.wrist = WorldFeed(self.cell.world, "wrist", camera_size, clock.now_ns)
        self.ego = WorldFeed(self.cell.world, "ego", camera_size, clock.now_ns)
        kw = dict(inference_latency_s=0.03, task=task)
        kw.update(runner_kw)
        self.runner = PolicyRunner(self.policy, self.rt, clock, self.wrist, self.ego, self.cell.T_head,
                                   RunnerConfig(**kw), recorder, task=task)

    @property
    def clock(self):
        return self.cell.clock

    @property
    def world(self):
        return self.cell.world()

    def tool_position(self) -> np.ndarray:
        return np.array(self.cell.robot.get_state().tcp_pose.position)

    def close(self) -> None:
        self.bt.close()
        self.rt.close()
        self.cell.close()

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class GoTo:
    """A scripted policy for the termination tests: every chunk heads for one fixed tool position (in
    the learned policy's chunk format); ``fail_after`` predictions it starts refusing its input."""

    kind = "scripted"
    needs_head = False
    fps = 20.0
    frames = 2
    image_size = 16

    def __init__(self, position: tuple[float, float, float], fail_after: int | None = None) -> None:
        self.position = np.asarray(position, dtype=float)
        self.fail_after = fail_after
        self.calls = 0

    def reset(self, seed: int) -> None:
        self.calls = 0

    def predict(self, obs: Any) -> Any:
        from egoguide.workstation.policy import actions as act
        from egoguide.workstation.policy.inference import ActionChunk

        self.calls += 1
        if self.fail_after is not None and self.calls > self.fail_after:
            raise ValueError("scripted failure")
        cur = np.asarray(obs.wrist_pose[-1], dtype=float)
        dt = (1 + np.arange(8)) / self.fps
        P = np.repeat(cur[None], 8, axis=0)
        for k in range(8):  # 0.3 m/s towards the position
            d = self.position - cur[:3, 3]
            n = float(np.linalg.norm(d))
            P[k, :3, 3] = cur[:3, 3] + (d if n <= 0.3 * dt[k] else d / n * 0.3 * dt[k])
        W = np.full(8, 0.05)
        return ActionChunk(P, W, act.to_relative(cur, P, W), dt, None, int(obs.t_ns) + np.round(dt * 1e9).astype(np.int64))
