"""Robot arms behind one interface (``Robot``), chosen by name like python-can's ``interface=``.

    from egoguide.hw.robot import make_robot
    with make_robot("sim") as robot:
        s = robot.get_state()
        robot.send_target(s.tcp_pose, gripper_width_m=0.05)

Backends (imported lazily, and their vendor SDKs only on ``connect``):

- ``sim``: a kinematic arm and gripper (``sim.py``), no hardware;
- ``flexiv``: Flexiv RDK (``flexivrdk``), NRT Cartesian motion-force streaming, Grav gripper;
- ``ur``: Universal Robots through ur_rtde, ``servoL`` streaming, Robotiq gripper optional.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from egoguide.hw.robot.base import (
    ArmState,
    Robot,
    RobotConfig,
    RobotConfigError,
    RobotError,
    config_from_dict,
)

# name -> (module, class)
BACKENDS: dict[str, tuple[str, str]] = {
    "sim": ("egoguide.sim.robot", "SimRobot"),
    "flexiv": ("egoguide.hw.robot.flexiv", "FlexivRobot"),
    "ur": ("egoguide.hw.robot.ur", "URRobot"),
}


def robot_class(name: str) -> type[Robot]:
    try:
        module, cls = BACKENDS[name]
    except KeyError:
        raise RobotConfigError(f"unknown robot {name!r}; known: {', '.join(BACKENDS)}") from None
    return getattr(importlib.import_module(module), cls)


def make_config(name: str, values: Mapping[str, Any] | None = None) -> RobotConfig:
    """The typed, validated config of backend ``name`` from a mapping (e.g. a ``[robot.NAME]`` table)."""
    return config_from_dict(robot_class(name).config_class, values, f"robot.{name}")


def make_robot(name: str, config: RobotConfig | Mapping[str, Any] | None = None, **kwargs: Any) -> Robot:
    """An unconnected robot of backend ``name``. ``kwargs`` go to the backend (``clock_ns``, ``sdk``)."""
    return robot_class(name)(config, **kwargs)


__all__ = ["BACKENDS", "Robot", "RobotConfig", "ArmState", "RobotError", "RobotConfigError", "robot_class",
           "make_config", "make_robot"]
