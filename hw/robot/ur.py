"""Universal Robots arms through ur_rtde (``pip install ur-rtde``; modules ``rtde_control`` and
``rtde_receive``), streaming ``servoL`` the way UMI's RTDE controller does.

Names and argument order checked against the ur_rtde 1.6.5 bindings (introspected) and UMI's use:

- ``RTDEControlInterface(host, frequency)``: ``servoL(pose, speed, acceleration, time,
  lookahead_time, gain) -> bool`` with ``pose = [x, y, z, rx, ry, rz]`` (metres, rotation vector in
  radians, base frame); ``time`` is the period the command controls the robot for (one bridge
  control period); ``lookahead_time`` 0.03..0.2 s smooths the path; ``gain`` 100..2000. Speed and
  acceleration are required arguments that current URSoftware ignores for servoL. ``servoStop(a)``
  decelerates; ``stopScript()``, ``disconnect()``; ``setTcp(pose6)``, ``setPayload(mass, cog)``.
- ``RTDEReceiveInterface(host, frequency)``: ``getActualTCPPose()``, ``getActualQ()``,
  ``isProtectiveStopped()``, ``isEmergencyStopped()``.
- The gripper is separate on a UR: ``gripper = "robotiq"`` drives a Robotiq 2F through its URCap
  socket (see ``robotiq.py``); ``"none"`` reports width 0.

The vendor modules are imported on ``connect`` (or passed in as ``sdk``, an object with
``RTDEControlInterface`` and ``RTDEReceiveInterface`` attributes).
"""

from __future__ import annotations

import importlib
import logging
import time
import types
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from egoguide.hw.robot.base import ArmState, Robot, RobotConfig, RobotConfigError, RobotError, check_range
from egoguide.hw.robot.convert import pose_to_ur, ur_to_pose
from egoguide.hw.robot.robotiq import DEFAULT_PORT, GripperError, RobotiqConfig, RobotiqGripper
from egoguide.protocol.types import Pose

log = logging.getLogger(__name__)

GRIPPERS = ("none", "robotiq")


@dataclass(frozen=True)
class URConfig(RobotConfig):
    host: str = ""  # controller address, e.g. "192.168.1.10"
    control_hz: float = 125.0  # servoL call rate: up to 500 on e-Series, 125 on CB3
    rtde_frequency: float = -1.0  # RTDE data rate; -1 = the controller's default
    lookahead_time: float = 0.1  # s, 0.03..0.2 (UMI: 0.1)
    gain: float = 300.0  # 100..2000 (UMI: 300)
    servo_speed: float = 0.5  # servoL speed/acceleration arguments (ignored by URSoftware, required by the API)
    servo_acceleration: float = 0.5
    stop_deceleration: float = 2.0  # servoStop(a), m/s²
    tcp_offset: tuple[float, ...] = ()  # [x, y, z, rx, ry, rz] flange -> tool point; empty: as set on the pendant
    payload_kg: float = -1.0  # < 0: leave the pendant's payload
    payload_cog: tuple[float, ...] = ()
    gripper: str = "none"
    gripper_host: str = ""  # default: the robot's host (the URCap runs on the controller)
    gripper_port: int = DEFAULT_PORT
    gripper_open_pos: int = 0
    gripper_closed_pos: int = 255
    gripper_max_m: float = 0.085
    gripper_speed: int = 255
    gripper_force: int = 100
    gripper_deadband_m: float = 0.002
    gripper_hz: float = 10.0

    def validate(self) -> None:
        super().validate()
        if not self.host or any(c.isspace() for c in self.host):
            raise RobotConfigError("[robot.ur] host is required (the controller's address, e.g. \"192.168.1.10\")")
        check_range("control_hz", self.control_hz, 1.0, 500.0, "Hz")
        if self.rtde_frequency != -1.0:
            check_range("rtde_frequency", self.rtde_frequency, 1.0, 500.0, "Hz")
        check_range("lookahead_time", self.lookahead_time, 0.03, 0.2, "s")
        check_range("gain", self.gain, 100.0, 2000.0)
        check_range("servo_speed", self.servo_speed, 1e-3, 3.0, "m/s")
        check_range("servo_acceleration", self.servo_acceleration, 1e-3, 10.0, "m/s²")
        check_range("stop_deceleration", self.stop_deceleration, 0.1, 10.0, "m/s²")
        if self.tcp_offset and len(self.tcp_offset) != 6:
            raise RobotConfigError("tcp_offset must be [x, y, z, rx, ry, rz] (metres, rotation vector) or empty")
        if self.payload_cog and len(self.payload_cog) != 3:
            raise RobotConfigError("payload_cog must be [x, y, z] in metres or empty")
        if self.payload_kg >= 0:
            check_range("payload_kg", self.payload_kg, 0.0, 35.0, "kg")
        if self.gripper not in GRIPPERS:
            raise RobotConfigError(f"[robot.ur] gripper must be one of {', '.join(GRIPPERS)}, not {self.gripper!r}")
        for n in ("gripper_open_pos", "gripper_closed_pos", "gripper_speed", "gripper_force"):
            check_range(n, getattr(self, n), 0, 255)
        if self.gripper == "robotiq" and self.gripper_open_pos == self.gripper_closed_pos:
            raise RobotConfigError("gripper_open_pos and gripper_closed_pos must differ")
        check_range("gripper_port", self.gripper_port, 1, 65535)
        check_range("gripper_deadband_m", self.gripper_deadband_m, 0.0, 0.02, "m")
        check_range("gripper_hz", self.gripper_hz, 0.1, 100.0, "Hz")


def load_sdk() -> Any:
    try:
        control = importlib.import_module("rtde_control")
        receive = importlib.import_module("rtde_receive")
    except ImportError as e:
        raise RobotError(f"the ur backend needs ur_rtde: pip install ur-rtde ({e})") from None
    return types.SimpleNamespace(RTDEControlInterface=control.RTDEControlInterface,
                                 RTDEReceiveInterface=receive.RTDEReceiveInterface)


class URRobot(Robot):
    name = "ur"
    config_class = URConfig
    config: URConfig
    is_real = True

    def __init__(self, config: URConfig | Mapping[str, Any] | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns, sdk: Any = None) -> None:
        super().__init__(config, clock_ns)
        self._sdk = sdk
        self.ctrl: Any = None
        self.recv: Any = None
        self.gripper: RobotiqGripper | None = None
        self.streaming = False
        self._g_sent: float | None = None
        self._g_sent_t = -1 << 62
        self._g_width = 0.0
        self._g_read_t = -1 << 62

    def _connect(self) -> None:
        cfg: URConfig = self.config
        sdk = self._sdk if self._sdk is not None else load_sdk()
        try:
            self.ctrl = sdk.RTDEControlInterface(cfg.host, cfg.rtde_frequency)
            self.recv = sdk.RTDEReceiveInterface(cfg.host, cfg.rtde_frequency)
        except Exception as e:  # ur_rtde raises RuntimeError when the controller is unreachable
            raise RobotError(f"cannot connect to the UR controller at {cfg.host}: {e} "
                             "(remote control mode on e-Series? External Control URCap not running?)") from e
        if cfg.tcp_offset:
            self._check(self.ctrl.setTcp(list(cfg.tcp_offset)), "setTcp")
        if cfg.payload_kg >= 0:
            # the binding requires both arguments; an empty COG list means "the controller's default"
            self._check(self.ctrl.setPayload(cfg.payload_kg, list(cfg.payload_cog)), "setPayload")
        if cfg.gripper == "robotiq":
            self.gripper = RobotiqGripper(RobotiqConfig(
                host=cfg.gripper_host or cfg.host, port=cfg.gripper_port, open_pos=cfg.gripper_open_pos,
                closed_pos=cfg.gripper_closed_pos, width_open_m=cfg.gripper_max_m, speed=cfg.gripper_speed,
                force=cfg.gripper_force))
            try:
                self.gripper.connect()
            except GripperError as e:
                raise RobotError(str(e)) from None
        self.streaming = True

    @staticmethod
    def _check(ok: Any, what: str) -> None:
        if ok is False:
            raise RobotError(f"ur: {what} was refused by the controller")

    def _disconnect(self) -> None:
        try:
            if self.ctrl is not None:
                self.ctrl.servoStop(self.config.stop_deceleration)
                self.ctrl.stopScript()
                self.ctrl.disconnect()
            if self.recv is not None:
                self.recv.disconnect()
        finally:
            if self.gripper is not None:
                self.gripper.close()
            self.ctrl = self.recv = self.gripper = None
            self.streaming = False

    def _send_target(self, pose: Pose, gripper_width_m: float, t_ns: int) -> None:
        cfg: URConfig = self.config
        dt = 1.0 / cfg.control_hz
        try:
            ok = self.ctrl.servoL(pose_to_ur(pose), cfg.servo_speed, cfg.servo_acceleration, dt,
                                  cfg.lookahead_time, cfg.gain)
        except Exception as e:
            raise RobotError(f"ur: servoL failed: {e}") from e
        if ok is False:
            raise RobotError("ur: servoL was refused (protective stop, or the control script stopped)")
        self.streaming = True
        self._gripper_move(gripper_width_m)

    def _gripper_move(self, width: float) -> None:
        if self.gripper is None:
            return
        cfg: URConfig = self.config
        w = min(max(width, cfg.gripper_min_m), cfg.gripper_max_m)
        now = self.clock_ns()
        if self._g_sent is not None and abs(w - self._g_sent) <= cfg.gripper_deadband_m:
            return
        if now - self._g_sent_t < 1e9 / cfg.gripper_hz:
            return
        try:
            self.gripper.move(w)
        except GripperError as e:
            raise RobotError(f"ur: gripper: {e}") from None
        self._g_sent, self._g_sent_t = w, now

    def _stop(self) -> None:
        try:
            self.ctrl.servoStop(self.config.stop_deceleration)
        except Exception as e:
            raise RobotError(f"ur: servoStop failed: {e}") from e
        finally:
            self.streaming = False

    def _get_state(self) -> ArmState:
        cfg: URConfig = self.config
        try:
            pose = ur_to_pose(self.recv.getActualTCPPose())
            joints = tuple(float(x) for x in self.recv.getActualQ())
            faults = []
            if self.recv.isProtectiveStopped():
                faults.append("protective_stop")
            if self.recv.isEmergencyStopped():
                faults.append("emergency_stop")
            if self.streaming and not self.ctrl.isProgramRunning():
                faults.append("control_script_stopped")  # e.g. after a protective stop or a pendant stop
        except Exception as e:
            raise RobotError(f"ur: cannot read the robot state: {e}") from e
        now = self.clock_ns()
        if self.gripper is not None and now - self._g_read_t >= 1e9 / cfg.gripper_hz:
            try:
                self._g_width = self.gripper.width()
            except GripperError as e:
                faults.append(f"gripper: {e}")
            self._g_read_t = now
        return ArmState(now, pose, self._g_width, joints, moving=self.streaming, faults=tuple(faults))


__all__ = ["URConfig", "URRobot", "load_sdk", "GRIPPERS"]
