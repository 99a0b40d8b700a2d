"""The simulated robot: a kinematic arm that tracks setpoints with a first-order lag under velocity
limits, and a gripper that moves at a bounded speed.

It stands in for a physical arm behind the same ``Robot`` interface, so the bridge, its safety
limits and watchdog run exactly the code paths they run on a Flexiv or UR arm. Time advances with
the bridge clock: every call integrates the motion since the previous one (in steps of at most
``max_step_s``), so the arm moves in real time whether it is polled at 10 Hz or 1 kHz.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from egoguide.hw.geometry import quat_angle, quat_normalize, slerp
from egoguide.protocol.types import Pose

from .base import ArmState, Robot, RobotConfig, RobotConfigError, check_range


@dataclass(frozen=True)
class SimConfig(RobotConfig):
    home_position: tuple[float, float, float] = (0.45, 0.0, 0.25)
    home_orientation: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)  # xyzw: tool pointing down
    home_gripper_m: float = 0.08
    tau_s: float = 0.03  # first-order tracking time constant
    max_speed_m_s: float = 1.0  # the arm's own limits (the bridge's safety limits are tighter)
    max_speed_rad_s: float = 3.0
    gripper_speed_m_s: float = 0.2
    max_step_s: float = 0.002  # integration step

    def validate(self) -> None:
        super().validate()
        check_range("tau_s", self.tau_s, 1e-4, 2.0, "s")
        check_range("max_speed_m_s", self.max_speed_m_s, 1e-3, 10.0, "m/s")
        check_range("max_speed_rad_s", self.max_speed_rad_s, 1e-3, 30.0, "rad/s")
        check_range("gripper_speed_m_s", self.gripper_speed_m_s, 1e-3, 5.0, "m/s")
        check_range("max_step_s", self.max_step_s, 1e-5, 0.05, "s")
        check_range("home_gripper_m", self.home_gripper_m, self.gripper_min_m, self.gripper_max_m, "m")
        n = math.sqrt(sum(x * x for x in self.home_orientation))
        if abs(n - 1.0) > 1e-3:
            raise RobotConfigError(f"home_orientation must be a unit quaternion (x, y, z, w); its norm is {n:.4f}")


class KinematicArm:
    """Tool pose and gripper width following a target; thread-safe; integrates on demand."""

    def __init__(self, cfg: SimConfig, t_ns: int) -> None:
        self.cfg = cfg
        self.p = np.array(cfg.home_position, dtype=float)
        self.q = quat_normalize(np.array(cfg.home_orientation, dtype=float))
        self.g = float(cfg.home_gripper_m)
        self.p_t, self.q_t, self.g_t = self.p.copy(), self.q.copy(), self.g
        self.t_ns = t_ns
        self.moving = False
        self.lock = threading.Lock()

    def advance(self, now_ns: int) -> None:
        cfg = self.cfg
        total = (now_ns - self.t_ns) / 1e9
        if total <= 0:
            return
        self.t_ns = now_ns
        total = min(total, 5.0)  # a long pause (debugger, suspend) must not integrate for ages
        n = max(1, math.ceil(total / cfg.max_step_s))
        dt = total / n
        moved = False
        for _ in range(n):
            d = self.p_t - self.p
            dist = float(np.linalg.norm(d))
            if dist > 1e-9:
                step = min(dist, dist / cfg.tau_s * dt, cfg.max_speed_m_s * dt)
                self.p = self.p + d / dist * step
                moved = True
            ang = float(quat_angle(self.q, self.q_t))
            if ang > 1e-9:
                step = min(ang, ang / cfg.tau_s * dt, cfg.max_speed_rad_s * dt)
                self.q = slerp(self.q, self.q_t, step / ang)
                moved = True
            dg = self.g_t - self.g
            if abs(dg) > 1e-9:
                self.g += math.copysign(min(abs(dg), cfg.gripper_speed_m_s * dt), dg)
                moved = True
            if not moved:
                break
        self.moving = moved

    def set_target(self, p: np.ndarray, q: np.ndarray, g: float) -> None:
        self.p_t, self.q_t, self.g_t = np.asarray(p, float), quat_normalize(np.asarray(q, float)), float(g)

    def halt(self) -> None:
        """Stop dead (a kinematic arm has no deceleration phase) and keep the gripper where it is."""
        self.p_t, self.q_t, self.g_t = self.p.copy(), self.q.copy(), self.g
        self.moving = False


class SimRobot(Robot):
    name = "sim"
    config_class = SimConfig
    is_real = False

    def __init__(self, config: SimConfig | Mapping[str, Any] | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        super().__init__(config, clock_ns)
        self.arm: KinematicArm | None = None
        self.stopped = False
        self.setpoints = 0  # setpoints received since connect

    def _connect(self) -> None:
        self.arm = KinematicArm(self.config, self.clock_ns())  # type: ignore[arg-type]
        self.stopped = False
        self.setpoints = 0

    def _disconnect(self) -> None:
        self.arm = None

    def _get_state(self) -> ArmState:
        arm = self.arm
        assert arm is not None
        with arm.lock:
            now = self.clock_ns()
            arm.advance(now)
            q = arm.q
            return ArmState(
                t_ns=now,
                tcp_pose=Pose(tuple(float(x) for x in arm.p),  # type: ignore[arg-type]
                              tuple(float(x) for x in q)),  # type: ignore[arg-type]
                gripper_width_m=arm.g,
                joints=(),
                moving=arm.moving,
                faults=(),
            )

    def _send_target(self, pose: Pose, gripper_width_m: float, t_ns: int) -> None:
        arm = self.arm
        assert arm is not None
        cfg: SimConfig = self.config  # type: ignore[assignment]
        g = min(max(gripper_width_m, cfg.gripper_min_m), cfg.gripper_max_m)  # the fingers' end stops
        with arm.lock:
            arm.advance(self.clock_ns())
            arm.set_target(np.array(pose.position), np.array(pose.orientation), g)
        self.stopped = False
        self.setpoints += 1

    def _stop(self) -> None:
        arm = self.arm
        assert arm is not None
        with arm.lock:
            arm.advance(self.clock_ns())
            arm.halt()
        self.stopped = True


__all__ = ["SimConfig", "SimRobot", "KinematicArm"]
