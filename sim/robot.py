"""The simulated robot: the simulated world's arm and gripper (``sim.World`` in robot mode), with
its fixed egocentric camera and the wrist camera.

It stands in for a physical arm behind the same ``Robot`` interface, so the bridge, its safety
limits and watchdog run exactly the code paths they run on a Flexiv or UR arm. The world's arm is
kinematic: it follows the latest setpoint under linear and angular velocity limits. Time advances
with the bridge clock: every call integrates the world since the previous one (in steps of at most
``max_step_s``), so the arm moves in real time whether it is polled at 10 Hz or 1 kHz.

The robot base frame is the world (table) frame: z up, the table top at z = 0.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from egoguide.common.geometry import matrix_to_pose, pose_to_matrix
from egoguide.hw.robot.base import ArmState, Robot, RobotConfig, RobotConfigError, check_range
from egoguide.protocol.types import Pose

CAMERAS = ("ego", "wrist", "head")


@dataclass(frozen=True)
class SimConfig(RobotConfig):
    task: str = "pick_cube"  # a task of sim.tasks (pick_cube, sort, occluded)
    seed: int = 0  # the layout drawn at connect (reset_world draws others)
    ego_setting: int = 1  # which fixed egocentric camera placement (sim.world.EGO_SETTINGS)
    home_position: tuple[float, ...] = ()  # empty: the world's robot home
    home_orientation: tuple[float, ...] = ()  # unit quaternion xyzw; empty: the world's
    home_gripper_m: float = -1.0  # < 0: the world's
    max_speed_m_s: float = 0.5  # the arm's own limits (the bridge's safety limits are tighter)
    max_speed_rad_s: float = 2.0
    gripper_speed_m_s: float = 0.1
    max_step_s: float = 0.01  # world integration step
    camera_size: int = 96  # pixels (square) for get_observation's images
    cameras: tuple[str, ...] = ("ego", "wrist")
    gripper_max_m: float = 0.085
    # Publish the world on this loopback HOST:PORT (sim/link.py) at link_hz, so sim:// cameras in other
    # processes (the policy runner's) render what the arm is doing: the simulated robot's own camera
    # traffic, the way a real arm's cameras are wired to the rig. "" = no link.
    link: str = ""
    link_hz: float = 50.0

    def validate(self) -> None:
        super().validate()
        import re

        if self.link and not re.fullmatch(r"[\w.\-]*:\d{1,5}", self.link):
            raise RobotConfigError("[robot.sim] link must be HOST:PORT (loopback), e.g. 127.0.0.1:7790")
        check_range("link_hz", self.link_hz, 1.0, 1000.0, "Hz")
        from egoguide.sim import TASKS
        from egoguide.sim.world import EGO_SETTINGS

        if self.task not in TASKS:
            raise RobotConfigError(f"[robot.sim] task must be one of {', '.join(TASKS)}, not {self.task!r}")
        if self.ego_setting not in EGO_SETTINGS:
            raise RobotConfigError(f"[robot.sim] ego_setting must be one of {sorted(EGO_SETTINGS)}")
        check_range("max_speed_m_s", self.max_speed_m_s, 1e-3, 10.0, "m/s")
        check_range("max_speed_rad_s", self.max_speed_rad_s, 1e-3, 30.0, "rad/s")
        check_range("gripper_speed_m_s", self.gripper_speed_m_s, 1e-3, 5.0, "m/s")
        check_range("max_step_s", self.max_step_s, 1e-4, 0.1, "s")
        check_range("camera_size", self.camera_size, 8, 1024, "px")
        if self.home_position and len(self.home_position) != 3:
            raise RobotConfigError("home_position must be [x, y, z] or empty")
        if self.home_orientation:
            n = math.sqrt(sum(x * x for x in self.home_orientation))
            if len(self.home_orientation) != 4 or abs(n - 1.0) > 1e-3:
                raise RobotConfigError("home_orientation must be a unit quaternion [x, y, z, w] or empty")
        if self.home_gripper_m >= 0:
            check_range("home_gripper_m", self.home_gripper_m, self.gripper_min_m, self.gripper_max_m, "m")
        bad = [c for c in self.cameras if c not in CAMERAS]
        if bad:
            raise RobotConfigError(f"[robot.sim] unknown camera(s) {bad}; cameras: {', '.join(CAMERAS)}")


class SimRobot(Robot):
    name = "sim"
    config_class = SimConfig
    config: SimConfig
    is_real = False

    def __init__(self, config: SimConfig | Mapping[str, Any] | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        super().__init__(config, clock_ns)
        self.world: Any = None  # sim.World, once connected
        self.lock = threading.RLock()
        self.stopped = False
        self.setpoints = 0  # setpoints received since connect
        self._target: np.ndarray | None = None  # 4×4 the arm is heading for
        self._width = 0.0
        self._t_ns = 0
        self._moving = False
        self._link: Any = None  # SimStatePublisher while connected with a link
        self._link_ns = 0

    @classmethod
    def runner_defaults(cls, link: str, image_size: int, fps: float) -> dict[str, Any]:
        """The simulated rig's cameras, on the world this robot publishes at ``link``, and the fixed
        egocentric camera's pose (the base frame is the world frame)."""
        host, _, port = link.rpartition(":")
        base = f"sim://{host or '127.0.0.1'}:{port}?width={image_size}&height={image_size}&fps={fps:g}&wait=5"
        return {"wrist_camera": base + "&camera=wrist", "ego_camera": base + "&camera=ego",
                "T_head": np.asarray(ego_calibration().T_ref_cam)}

    # --- the world --------------------------------------------------------------------------------
    def _connect(self) -> None:
        from egoguide.sim import World, WorldConfig

        c: SimConfig = self.config
        wc = WorldConfig(ego_setting=c.ego_setting, robot_max_linear=c.max_speed_m_s,
                         robot_max_angular=c.max_speed_rad_s, gripper_speed_robot=c.gripper_speed_m_s)
        self.world = World(c.task, seed=c.seed, mode="robot", config=wc)
        self.reset_world(c.seed)
        self.stopped = False
        self.setpoints = 0
        if c.link and self._link is None:
            from egoguide.sim.link import SimStatePublisher

            host, _, port = c.link.rpartition(":")
            self._link = SimStatePublisher((host or "127.0.0.1", int(port)))

    def reset_world(self, seed: int | None = None, **kwargs: Any) -> Any:
        """A new episode of the world (a fresh layout for ``seed``), the arm at home, holding still.
        ``kwargs`` go to ``World.reset`` (layout, start_stage...). Returns the ``WorldState``."""
        c: SimConfig = self.config
        with self.lock:
            home = kwargs.pop("tool_pose", None)
            if home is None and (c.home_position or c.home_orientation):
                st0 = self.world.reset(seed)
                p = c.home_position or tuple(st0.tool_pose[:3, 3])
                q = c.home_orientation or matrix_to_pose(st0.tool_pose).orientation
                home = pose_to_matrix(Pose(tuple(p), tuple(q)))  # type: ignore[arg-type]  # 3 + 4 numbers (config checked)
            if "gripper_width" not in kwargs and c.home_gripper_m >= 0:
                kwargs["gripper_width"] = c.home_gripper_m
            st = self.world.reset(seed, tool_pose=home, **kwargs)
            self._target = st.tool_pose.copy()
            self._width = float(st.gripper_width)
            self._t_ns = self.clock_ns()
            self._moving = False
            return st

    def _disconnect(self) -> None:
        if self._link is not None:
            self._link.close()
            self._link = None
        self.world = None

    def _advance(self, now: int) -> None:
        """Integrate the world up to ``now`` towards the current setpoint."""
        total = (now - self._t_ns) / 1e9
        if total <= 0 or self._target is None:
            return
        self._t_ns = now
        total = min(total, 1.0)  # a long pause (debugger, suspend) must not integrate for ages
        n = max(1, math.ceil(total / self.config.max_step_s))
        dt = total / n
        before = self.world.tool.copy(), self.world.width
        for _ in range(n):
            self.world.step(self._target, self._width, dt)
        self._moving = not (np.allclose(before[0], self.world.tool, atol=1e-9)
                            and abs(before[1] - self.world.width) < 1e-9)

    # --- the Robot interface ----------------------------------------------------------------------
    def _get_state(self) -> ArmState:
        with self.lock:
            now = self.clock_ns()
            self._advance(now)
            w = self.world
            if self._link is not None and now - self._link_ns >= 1e9 / self.config.link_hz:
                self._link_ns = now
                self._link.publish(w.render_state(), now)  # the world as of this state
            return ArmState(t_ns=now, tcp_pose=matrix_to_pose(w.tool), gripper_width_m=float(w.width),
                            joints=(), moving=self._moving, faults=())

    def _send_target(self, pose: Pose, gripper_width_m: float, t_ns: int) -> None:
        with self.lock:
            self._advance(self.clock_ns())
            self._target = pose_to_matrix(pose)
            self._width = float(gripper_width_m)
            self.stopped = False
            self.setpoints += 1

    def _stop(self) -> None:
        with self.lock:
            self._advance(self.clock_ns())
            # The world's arm has no deceleration phase: holding the current pose stops it dead.
            self._target = self.world.tool.copy()
            self._width = float(self.world.width)
            self._moving = False
            self.stopped = True

    def cameras(self) -> dict[str, Any]:
        """RGB images (``<name>_image``, uint8 H×W×3) of the configured cameras and their poses
        (``<name>_pose``, 4×4 in the base frame): ``ego`` is the fixed egocentric camera T^H."""
        c: SimConfig = self.config
        out: dict[str, Any] = {}
        with self.lock:
            self._advance(self.clock_ns())
            for cam in c.cameras:
                out[f"{cam}_image"] = self.world.render(cam, c.camera_size)
                out[f"{cam}_pose"] = self.world.camera_pose(cam)
            out["task"] = self.world.task.name
            out["progress"] = self.world.progress()
            out["success"] = self.world.success()
        return out


def ego_calibration(ego_setting: int = 1, size: int = 480) -> Any:
    """The simulated rig's egocentric camera as a calibration file would describe it: the world's
    pinhole model and its fixed pose (the sim's robot base frame is the world frame)."""
    from egoguide.common.camera_model import CameraCalibration, CameraModel, look_at
    from egoguide.sim.world import EGO_SETTINGS, default_head_camera

    eye, tgt = EGO_SETTINGS[ego_setting]
    cam: CameraModel = default_head_camera()
    if size != cam.width:
        cam = cam.resized(size, size)
    cal = CameraCalibration(camera=cam)
    cal.T_ref_cam = look_at(np.array(eye), np.array(tgt))
    cal.ref = "base"
    cal.name = "ego"
    return cal


__all__ = ["SimConfig", "SimRobot", "CAMERAS", "ego_calibration"]
