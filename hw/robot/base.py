"""The robot interface, in LeRobot's manner: ``connect``, ``get_state`` (and ``get_observation``),
``send_target``, ``stop``, ``disconnect``, usable as a context manager, one typed config per backend.

A backend streams *setpoints*: the robot bridge calls ``send_target`` at the backend's control rate
with poses it has already checked against the safety limits and interpolated between the policy's
timed targets. Backends convert units and representations and talk to the vendor SDK; they make no
safety decisions of their own beyond what the vendor controller does.

Times are the bridge's monotonic clock in nanoseconds (``time.monotonic_ns``).
"""

from __future__ import annotations

import abc
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import numpy as np

from egoguide.common.config import ConfigError, from_dict
from egoguide.common.geometry import pose_to_matrix
from egoguide.hw.robot.convert import PoseLike, as_pose
from egoguide.protocol.types import Pose


class RobotError(RuntimeError):
    """The robot (or its SDK) failed or refused: not connected, faulted, a vendor call raised."""


class RobotConfigError(ConfigError):
    """A robot configuration is invalid. The message names the field and what is allowed."""


@dataclass(frozen=True)
class ArmState:
    """One sample of the arm: tool-point pose in the robot base frame, gripper width, joints."""

    t_ns: int  # bridge monotonic clock, when sampled
    tcp_pose: Pose
    gripper_width_m: float = 0.0
    joints: tuple[float, ...] = ()
    moving: bool = False
    faults: tuple[str, ...] = ()

    @property
    def tcp_matrix(self) -> np.ndarray:
        """The tool pose as a 4×4 homogeneous transform (base ← tool)."""
        return pose_to_matrix(self.tcp_pose)


@dataclass(frozen=True)
class RobotConfig:
    """What every backend has. Subclasses add their own fields; all are checked by ``validate``."""

    id: str = ""  # which arm, free text (logged and shown in the bridge status)
    control_hz: float = 100.0  # how often the bridge streams setpoints to this backend
    gripper_min_m: float = 0.0  # the gripper's mechanical range
    gripper_max_m: float = 0.09

    def validate(self) -> None:
        if not (1.0 <= self.control_hz <= 1000.0):
            raise RobotConfigError(f"control_hz must be within 1..1000 Hz, not {self.control_hz}")
        if not (0.0 <= self.gripper_min_m < self.gripper_max_m <= 0.5):
            raise RobotConfigError(
                f"gripper range must satisfy 0 <= gripper_min_m < gripper_max_m <= 0.5 m, "
                f"got {self.gripper_min_m}..{self.gripper_max_m}")


def check_range(name: str, value: float, lo: float, hi: float, unit: str = "") -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and lo <= value <= hi):
        raise RobotConfigError(f"{name} must be within {lo:g}..{hi:g}{(' ' + unit) if unit else ''}, not {value!r}")


C = TypeVar("C")


def config_from_dict(cls: type[C], values: Mapping[str, Any] | None, section: str = "", file: str = "") -> C:
    """Build config dataclass ``cls`` from a mapping (a TOML table) through the common loader: unknown
    keys and wrong types are errors that name the key, so a typo in ``robot-bridge.toml`` never silently
    falls back to a default; the config's ``validate`` runs."""
    return from_dict(cls, values, table=section, file=file, error=RobotConfigError)


class Robot(abc.ABC):
    """One arm with its gripper. Subclasses set ``name``, ``config_class`` and ``is_real``."""

    name: ClassVar[str] = ""
    config_class: ClassVar[type[RobotConfig]] = RobotConfig
    #: True for physical hardware: the bridge refuses to drive it without an authentication key.
    is_real: ClassVar[bool] = True
    config: RobotConfig  # a subclass narrows it to its config_class

    @classmethod
    def runner_defaults(cls, link: str, image_size: int, fps: float) -> dict[str, Any]:
        """What the policy runner uses for this kind of robot when its config leaves it open:
        ``wrist_camera``, ``ego_camera`` (device URLs) and ``T_head`` (4x4, the fixed egocentric
        camera in the base frame). A real arm has none (its cameras and calibration are the rig's);
        a backend whose cameras come with it (the simulated one) says where they are. ``link`` is
        the backend's own address for them (``deploy run --sim-link``)."""
        return {}

    def __init__(self, config: RobotConfig | Mapping[str, Any] | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        if config is None or isinstance(config, Mapping):
            config = config_from_dict(self.config_class, config, f"robot.{self.name}")
        elif not isinstance(config, self.config_class):
            raise RobotConfigError(f"{type(self).__name__} needs a {self.config_class.__name__}, "
                                   f"not {type(config).__name__}")
        else:
            config.validate()
        self.config = config
        self.clock_ns = clock_ns
        self._connected = False

    # --- lifecycle ------------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        if self._connected:
            raise RobotError(f"{self.name} robot is already connected")
        self._connect()
        self._connected = True

    def disconnect(self) -> None:
        if not self._connected:
            return
        try:
            self._disconnect()
        finally:
            self._connected = False

    def __enter__(self) -> Robot:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    # --- streaming ------------------------------------------------------------------------------
    def get_state(self) -> ArmState:
        self._require()
        return self._get_state()

    def send_target(self, pose: PoseLike, gripper_width_m: float, t_ns: int | None = None) -> None:
        """Stream one setpoint: the tool should be at ``pose`` (base frame) with the gripper at
        ``gripper_width_m``, by ``t_ns`` (default: one control period from now). Resumes streaming
        after ``stop``."""
        self._require()
        w = float(gripper_width_m)
        if not math.isfinite(w):
            raise ValueError("gripper width is not finite")
        p = as_pose(pose)
        if not all(math.isfinite(x) for x in p.to_list()):
            raise ValueError("target pose is not finite")
        if t_ns is None:
            t_ns = self.clock_ns() + int(1e9 / self.config.control_hz)
        self._send_target(p, w, int(t_ns))

    def stop(self) -> None:
        """Stop the arm where it is (decelerating as the vendor controller does) and stop streaming.
        The gripper keeps its width, so a held object is not dropped."""
        self._require()
        self._stop()

    def get_observation(self) -> dict[str, Any]:
        """LeRobot-style observation: the state as arrays, plus any camera this backend owns."""
        s = self.get_state()
        obs: dict[str, Any] = {
            "t_ns": s.t_ns,
            "tcp_pose": s.tcp_matrix,
            "gripper_width_m": s.gripper_width_m,
            "joints": np.asarray(s.joints, dtype=float),
        }
        obs.update(self.cameras())
        return obs

    def cameras(self) -> dict[str, Any]:
        """Images this backend can render or grab itself (the simulator's egocentric camera)."""
        return {}

    def _require(self) -> None:
        if not self._connected:
            raise RobotError(f"{self.name} robot is not connected; call connect() first")

    # --- for subclasses -------------------------------------------------------------------------
    @abc.abstractmethod
    def _connect(self) -> None: ...

    @abc.abstractmethod
    def _disconnect(self) -> None: ...

    @abc.abstractmethod
    def _get_state(self) -> ArmState: ...

    @abc.abstractmethod
    def _send_target(self, pose: Pose, gripper_width_m: float, t_ns: int) -> None: ...

    @abc.abstractmethod
    def _stop(self) -> None: ...


__all__ = ["Robot", "RobotConfig", "ArmState", "RobotError", "RobotConfigError", "config_from_dict",
           "check_range"]
