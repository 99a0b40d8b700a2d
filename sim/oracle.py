"""A scripted oracle policy: the simulated world's privileged state in, action chunks out, in exactly
the format of the learned policy (``ActionChunk``: K absolute wrist targets, widths, wrist-relative
actions, step times). It exists to check the deployment loop itself (observation, scheduling, latency
compensation, the bridge, the arm), independently of learning.

Inside it is the simulator's scripted demonstrator (``sim.ScriptedDemonstrator``) in robot mode,
without tremor, aiming errors or hesitations, at a speed the arm and the safety limits allow (a
minimum-jerk reach peaks at 1.875× its mean speed). The demonstrator advances with the observation
times, so its plan runs in step with the world; each chunk is the next K steps of its plan, read from
a copy so that looking ahead changes nothing. It replans from the world's true state after every
phase, so a missed grasp is retried.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import numpy as np

from egoguide.sim import TASKS, ScriptedDemonstrator

MIN_JERK_PEAK = 1.875


class OraclePolicy:
    kind = "oracle"
    needs_head = False

    def __init__(self, world_fn: Callable[[], Any], *, chunk: int = 16, fps: float = 20.0, action_offset: int = 1,
                 max_speed_m_s: float = 0.25, lock: Any = None, image_size: int = 64, seed: int = 0) -> None:
        if chunk < 1 or fps <= 0 or action_offset < 0:
            raise ValueError("chunk >= 1, fps > 0, action_offset >= 0")
        self.world_fn = world_fn
        self.chunk, self.fps, self.offset = int(chunk), float(fps), int(action_offset)
        self.dt_s = (self.offset + np.arange(self.chunk)) / self.fps
        self.image_size = int(image_size)
        self.tasks = list(TASKS)
        self.speed = 0.8 * float(max_speed_m_s) / MIN_JERK_PEAK
        self.lock = lock
        self.meta: dict[str, Any] = {"kind": "oracle", "fps": self.fps}
        self.reset(seed)

    def reset(self, seed: int) -> None:
        self.seed = int(seed)
        self._demo: ScriptedDemonstrator | None = None
        self._t_ns = 0

    def _new_demo(self, world: Any) -> ScriptedDemonstrator:
        d = ScriptedDemonstrator(speed=(0.95 * self.speed, self.speed), hesitation=0.0)
        d.reset(world, np.random.default_rng([self.seed, 11]))
        st = d.style
        st.tremor_m = st.tremor_rad = st.aim_m = st.aim_yaw = 0.0
        return d

    def predict(self, obs: Any, seed: int | None = None) -> Any:
        from egoguide.workstation.policy import actions as act
        from egoguide.workstation.policy.inference import ActionChunk, _as_matrix, _history

        if obs.t_ns is None:
            raise ValueError("the oracle needs the observation time (Observation.t_ns)")
        t_cur = _history(obs.wrist_pose, 1, "wrist_pose")[-1]
        step_ns = int(round(1e9 / self.fps))
        if self.lock is not None:
            self.lock.acquire()
        try:
            world = self.world_fn()
            if self._demo is None:
                self._demo = self._new_demo(world)
                self._demo.T_cmd = _as_matrix(t_cur).copy()
                self._t_ns = int(obs.t_ns)
            demo = self._demo
            while self._t_ns + step_ns <= int(obs.t_ns):  # the plan keeps pace with the world
                demo.act(world, 1.0 / self.fps)
                self._t_ns += step_ns
            ahead = copy.deepcopy(demo)
            ahead._plan = lambda world: []  # type: ignore[method-assign]  # look ahead along this plan only
            for _ in range(max(0, self.offset - 1)):
                ahead.act(world, 1.0 / self.fps)
            poses, widths = [], []
            for _ in range(self.chunk):
                T, w = ahead.act(world, 1.0 / self.fps)
                poses.append(T)
                widths.append(w)
        finally:
            if self.lock is not None:
                self.lock.release()
        P, W = np.stack(poses), np.asarray(widths, dtype=np.float64)
        rel = act.to_relative(t_cur, P, W)
        t_ns = int(obs.t_ns) + np.round(self.dt_s * 1e9).astype(np.int64)
        return ActionChunk(poses=P, widths=W, relative=rel, dt_s=self.dt_s.copy(), alpha=None, t_ns=t_ns)

    @property
    def finished(self) -> bool:
        return self._demo is not None and self._demo.finished


__all__ = ["OraclePolicy", "open_oracle"]


def open_oracle(spec: str, *, link: str, task: str = "", seed: int = 0, max_speed_m_s: float = 0.25,
                lock: Any = None, **_: Any) -> tuple[OraclePolicy, str]:
    """``deploy run --ckpt oracle`` in a process of its own: the oracle on a mirror of the world that
    the simulated robot publishes at ``link`` (HOST:PORT). Returns the policy and the task the
    robot's world runs (which wins over an empty ``task``)."""
    from egoguide.sim import World
    from egoguide.sim.link import SimStateSubscriber

    host, _sep, port = link.rpartition(":")
    sub = SimStateSubscriber((host or "127.0.0.1", int(port)))
    first = sub.poll(5.0)
    if first is None:
        sub.close()
        raise ValueError(f"no simulated world publishing at {link} (robot-bridge run --robot sim --sim-link {link})")
    live = str(first.state.get("task", ""))
    if task and task != live:
        sub.close()
        raise ValueError(f"the simulated robot's world runs task {live!r}, not {task!r}")
    world = World(live, seed=0, mode="robot")

    def get() -> Any:
        st = sub.poll(0.0)
        if st is None:
            raise ValueError(f"no simulated world state from {link}")
        world.apply_render_state(st.state)
        h = world.held
        if h is not None and h.grasp is None:  # the grasp is not on the link: it is where the fingers hold it
            h.grasp = np.linalg.inv(world.tool) @ h.pose
            h.grip_extent = float(world.width)
        for b in world.bodies:
            if not b.held:
                b.grasp = None
        return world

    return OraclePolicy(get, max_speed_m_s=max_speed_m_s, lock=lock, seed=seed), live
