"""Flexiv arms (the paper's Rizon 4 with a Grav gripper) through the Flexiv RDK Python package
``flexivrdk``, in non-real-time Cartesian motion-force mode with pure motion control.

Checked against the RDK's headers and examples (flexivrobotics/flexiv_rdk v1.9.1, v2.0) and the
signatures of the released Python bindings (flexivrdk 1.9.4.1 and 2.1.0, introspected):

- ``fault()``/``ClearFault()``; ``operational()``; ``estop_released()``;
  ``SwitchMode(Mode.NRT_CARTESIAN_MOTION_FORCE)``; ``SetForceControlAxis`` all False (pure motion
  control); ``Stop()`` (stops and goes to IDLE mode, so streaming re-enters NRT mode afterwards).
- Poses are ``[x, y, z, qw, qx, qy, qz]`` in metres, scalar-first quaternion, world (base) frame,
  for both ``states().tcp_pose`` and the Cartesian commands. NRT commands go at 1..100 Hz.
- 1.x: ``Robot(serial, network_interface_whitelist)``, ``Enable()``,
  ``SendCartesianMotionForce(pose, wrench, velocity, max_linear_vel, max_angular_vel,
  max_linear_acc, max_angular_acc)``, ``states()`` one ``RobotStates``, ``stopped()``;
  ``Gripper(robot).Enable(name)``, ``Move(width_m, velocity_m_s, force_limit_n)``,
  ``states().width``; ``Tool(robot).Switch(name)``.
- 2.0 adds joint groups (``flexivrdk.JointGroup``): ``SendCartesianMotionForce({group:
  NrtCartesianCmd(pose, wrench, twist, max_linear_vel, max_angular_vel, max_linear_acc,
  max_angular_acc)})``, ``states()[group]``, ``SetForceControlAxis(group, axes)``, ``all_stopped()``.
- 2.1 drops the NIC whitelist (``Robot(serial, verbose, lite)``), renames ``Enable`` to
  ``ServoOn``, and gives the gripper and tool a group: ``Gripper.Enable(group, name)``,
  ``Move(group, width, velocity, force)``, ``states()[group]``, ``Tool.Switch(group, name)``.

The adapter picks these from the installed package (``JointGroup``, ``__version__``, ``ServoOn``).
Note: flexivrdk wheels exist for Python 3.10, 3.12 and 3.13 (not 3.11): run the bridge of a Flexiv
rig in a 3.12 environment.

The vendor module is imported on ``connect`` (or passed in as ``sdk``), so configuration can be
checked on a machine without the RDK, and tests can hand in a recording stand-in for the hardware.
"""

from __future__ import annotations

import importlib
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from egoguide.hw.robot.base import ArmState, Robot, RobotConfig, RobotConfigError, RobotError, check_range
from egoguide.hw.robot.convert import flexiv_to_pose, pose_to_flexiv
from egoguide.protocol.types import Pose

log = logging.getLogger(__name__)

NRT_MAX_HZ = 100.0  # the RDK's NRT commands accept 1..100 Hz


@dataclass(frozen=True)
class FlexivConfig(RobotConfig):
    serial: str = ""  # robot serial number without spaces, e.g. "Rizon4-123456"
    network_interfaces: tuple[str, ...] = ()  # host NIC addresses the RDK may use (empty: any)
    control_hz: float = 50.0
    # Passed with every Cartesian command: the robot's own motion generator stays under these.
    max_linear_vel: float = 0.25  # m/s
    max_angular_vel: float = 1.0  # rad/s
    max_linear_acc: float = 1.0  # m/s²
    max_angular_acc: float = 3.0  # rad/s²
    clear_fault: bool = True  # try ClearFault() once at connect
    connect_timeout_s: float = 30.0  # to become operational after Enable()
    joint_group: str = "ARMS"  # RDK 2.x only: which joint group to command
    tool: str = ""  # Tool.Switch(tool) at connect, so the TCP and payload match the calibration
    gripper: str = ""  # gripper device name in Flexiv Elements (Settings > Device); "" = none
    gripper_velocity_m_s: float = 0.1
    gripper_force_n: float = 20.0
    gripper_deadband_m: float = 0.002  # re-command the gripper only for changes larger than this
    gripper_hz: float = 10.0  # at most this many gripper commands per second
    gripper_max_m: float = 0.1

    def validate(self) -> None:
        super().validate()
        if not self.serial or any(c.isspace() for c in self.serial):
            raise RobotConfigError("[robot.flexiv] serial is required, without spaces (e.g. \"Rizon4-123456\")")
        check_range("control_hz", self.control_hz, 1.0, NRT_MAX_HZ, "Hz (NRT mode)")
        check_range("max_linear_vel", self.max_linear_vel, 1e-3, 2.0, "m/s")
        check_range("max_angular_vel", self.max_angular_vel, 1e-3, 6.0, "rad/s")
        check_range("max_linear_acc", self.max_linear_acc, 1e-3, 10.0, "m/s²")
        check_range("max_angular_acc", self.max_angular_acc, 1e-3, 30.0, "rad/s²")
        check_range("connect_timeout_s", self.connect_timeout_s, 0.1, 600.0, "s")
        check_range("gripper_velocity_m_s", self.gripper_velocity_m_s, 1e-3, 1.0, "m/s")
        check_range("gripper_force_n", self.gripper_force_n, 0.1, 500.0, "N")
        check_range("gripper_deadband_m", self.gripper_deadband_m, 0.0, 0.02, "m")
        check_range("gripper_hz", self.gripper_hz, 0.1, 100.0, "Hz")


def _version(text: str) -> tuple[int, ...]:
    out = []
    for part in str(text).split("."):
        digits = "".join(c for c in part if c.isdigit())
        if not digits:
            break
        out.append(int(digits))
    return tuple(out) or (0,)


def load_sdk() -> Any:
    try:
        return importlib.import_module("flexivrdk")
    except ImportError as e:
        raise RobotError("the flexiv backend needs the Flexiv RDK: pip install flexivrdk "
                         f"(a version matching the robot's software; see docs/robot-bringup.md): {e}") from None


class FlexivRobot(Robot):
    name = "flexiv"
    config_class = FlexivConfig
    config: FlexivConfig
    is_real = True

    def __init__(self, config: FlexivConfig | Mapping[str, Any] | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns, sdk: Any = None,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        super().__init__(config, clock_ns)
        self._sdk = sdk
        self._sleep = sleep
        self.sdk: Any = None
        self.robot: Any = None
        self.gripper: Any = None
        self.api = 0  # RDK generation, 1 or 2
        self.version: tuple[int, ...] = ()
        self.device_groups = False  # 2.1+: the gripper and tool take a joint group too
        self.group: Any = None
        self.streaming = False
        self._g_sent: float | None = None
        self._g_sent_t = -1 << 62

    # --- lifecycle ------------------------------------------------------------------------------
    def _connect(self) -> None:
        cfg: FlexivConfig = self.config
        sdk = self.sdk = self._sdk if self._sdk is not None else load_sdk()
        self.api = 2 if hasattr(sdk, "JointGroup") else 1
        self.version = _version(getattr(sdk, "__version__", ""))
        self.device_groups = self.api == 2 and self.version >= (2, 1)
        whitelist_ok = self.version < (2, 1)
        log.info("flexiv: flexivrdk %s (API generation %d)", getattr(sdk, "__version__", "?"), self.api)
        if cfg.network_interfaces and not whitelist_ok:
            log.warning("flexiv: network_interfaces is not supported by flexivrdk %s; ignored",
                        getattr(sdk, "__version__", "?"))
        try:
            robot = sdk.Robot(cfg.serial, list(cfg.network_interfaces)) if cfg.network_interfaces and whitelist_ok \
                else sdk.Robot(cfg.serial)
        except Exception as e:
            raise RobotError(f"cannot connect to Flexiv robot {cfg.serial!r}: {e}") from e
        self.robot = robot
        if self.api == 2:
            try:
                self.group = getattr(sdk.JointGroup, cfg.joint_group)
            except AttributeError:
                raise RobotConfigError(f"[robot.flexiv] joint_group {cfg.joint_group!r} is not a "
                                       "flexivrdk.JointGroup (ARMS, ARM_1, ARM_2)") from None
        if hasattr(robot, "estop_released") and not robot.estop_released():
            raise RobotError("the Flexiv E-stop is pressed; release it and restart the bridge")
        if robot.fault():
            if not cfg.clear_fault:
                raise RobotError("the Flexiv robot has a fault (clear_fault = false); clear it in Elements")
            log.warning("flexiv: robot reports a fault, trying ClearFault()")
            if not robot.ClearFault():
                raise RobotError("the Flexiv robot has a fault that ClearFault() could not clear")
        (robot.ServoOn if hasattr(robot, "ServoOn") else robot.Enable)()  # renamed in 2.1
        deadline = time.monotonic() + cfg.connect_timeout_s
        while not robot.operational():
            if time.monotonic() > deadline:
                raise RobotError(f"the Flexiv robot did not become operational within {cfg.connect_timeout_s:g} s "
                                 "after Enable() (E-stop, enabling button, or a fault?)")
            self._sleep(0.05)
        if cfg.tool:
            tool = sdk.Tool(robot)
            tool.Switch(self.group, cfg.tool) if self.device_groups else tool.Switch(cfg.tool)
        if cfg.gripper:
            self.gripper = sdk.Gripper(robot)
            if self.device_groups:
                self.gripper.Enable(self.group, cfg.gripper)
            else:
                self.gripper.Enable(cfg.gripper)
        self._start_streaming()

    def _disconnect(self) -> None:
        try:
            if self.streaming and self.robot is not None:
                self.robot.Stop()
        finally:
            self.streaming = False
            self.robot = self.gripper = None

    def _start_streaming(self) -> None:
        sdk, robot = self.sdk, self.robot
        robot.SwitchMode(sdk.Mode.NRT_CARTESIAN_MOTION_FORCE)
        axes = [False] * 6  # every Cartesian axis motion-controlled: pure motion control
        if self.api == 2:
            robot.SetForceControlAxis(self.group, axes)
        else:
            robot.SetForceControlAxis(axes)
        self.streaming = True

    # --- streaming ------------------------------------------------------------------------------
    def _send_target(self, pose: Pose, gripper_width_m: float, t_ns: int) -> None:
        cfg: FlexivConfig = self.config
        robot, sdk = self.robot, self.sdk
        if robot.fault():
            self.streaming = False
            raise RobotError("the Flexiv robot reports a fault; not sending")
        try:
            if not self.streaming:
                self._start_streaming()
            p7 = pose_to_flexiv(pose)
            zero6 = [0.0] * 6
            if self.api == 2:
                cmd = sdk.NrtCartesianCmd(p7, zero6, zero6, cfg.max_linear_vel, cfg.max_angular_vel,
                                          cfg.max_linear_acc, cfg.max_angular_acc)
                robot.SendCartesianMotionForce({self.group: cmd})
            else:
                robot.SendCartesianMotionForce(p7, zero6, zero6, cfg.max_linear_vel, cfg.max_angular_vel,
                                               cfg.max_linear_acc, cfg.max_angular_acc)
            self._gripper_move(gripper_width_m)
        except RobotError:
            raise
        except Exception as e:  # the RDK raises logic_error/runtime_error as RuntimeError
            raise RobotError(f"flexiv: command failed: {e}") from e

    def _gripper_move(self, width: float) -> None:
        if self.gripper is None:
            return
        cfg: FlexivConfig = self.config
        w = min(max(width, cfg.gripper_min_m), cfg.gripper_max_m)
        now = self.clock_ns()
        if self._g_sent is not None and abs(w - self._g_sent) <= cfg.gripper_deadband_m:
            return
        if now - self._g_sent_t < 1e9 / cfg.gripper_hz:
            return  # the Grav takes commands at a modest rate; the next setpoint will carry the change
        if self.device_groups:
            self.gripper.Move(self.group, w, cfg.gripper_velocity_m_s, cfg.gripper_force_n)
        else:
            self.gripper.Move(w, cfg.gripper_velocity_m_s, cfg.gripper_force_n)
        self._g_sent, self._g_sent_t = w, now

    def _stop(self) -> None:
        try:
            self.robot.Stop()
        except Exception as e:
            raise RobotError(f"flexiv: Stop() failed: {e}") from e
        finally:
            self.streaming = False

    def _get_state(self) -> ArmState:
        robot = self.robot
        try:
            st = robot.states()
            if self.api == 2:
                st = st[self.group]
            pose = flexiv_to_pose(st.tcp_pose)
            joints = tuple(float(x) for x in st.q)
            width = 0.0
            if self.gripper is not None:
                gs = self.gripper.states()
                width = float((gs[self.group] if self.device_groups else gs).width)
            faults = []
            if robot.fault():
                faults.append("robot_fault")
            if hasattr(robot, "estop_released") and not robot.estop_released():
                faults.append("estop_pressed")
            if self.streaming and not robot.operational():  # after Stop() it may legitimately not be
                faults.append("not_operational")
            # v2 returns a per-group map from stopped(); all_stopped() is its one-flag form
            moving = not (robot.all_stopped() if self.api == 2 else robot.stopped())
        except Exception as e:
            raise RobotError(f"flexiv: cannot read the robot state: {e}") from e
        return ArmState(self.clock_ns(), pose, width, joints, moving=bool(moving), faults=tuple(faults))


__all__ = ["FlexivConfig", "FlexivRobot", "load_sdk"]
