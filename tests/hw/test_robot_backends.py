"""The robot interface, once per backend (python-can style contract tests), then what each real
adapter asks of its vendor SDK.

The Flexiv RDK and ur_rtde talk to physical arms, so the adapters get recording stand-ins of those
modules through their ``sdk=`` seam: the stand-ins keep the vendor's names, argument order and
units (the signatures of the released bindings flexivrdk 1.9.4.1, 2.0 and 2.1.0 and ur_rtde 1.6.5,
read by introspection) and echo commanded poses into the state, so the same contract runs against
every backend.
"""

from __future__ import annotations

import math
import time
import types

import numpy as np
import pytest

from egoguide.hw.robot import BACKENDS, RobotConfigError, RobotError, make_config, make_robot, robot_class
from egoguide.hw.robot.convert import quat_to_rotvec, rotvec_to_quat
from egoguide.hw.robot.flexiv import FlexivConfig, FlexivRobot
from egoguide.hw.robot.robotiq import RobotiqEmulator
from egoguide.hw.robot.ur import URConfig, URRobot
from egoguide.protocol.types import Pose
from egoguide.sim.robot import SimRobot

S2 = math.sqrt(0.5)


# --- stand-ins for the vendor SDKs ------------------------------------------------------------------
class FakeFlexivSDK:
    """``flexivrdk`` as far as the adapter uses it, in the API of ``version`` (1.9.4.1, 2.0 or 2.1.0)."""

    def __init__(self, version: str = "1.9.4.1", fault: bool = False, clears: bool = True, estop: bool = False,
                 operational_after: int = 2) -> None:
        self.calls: list[tuple] = []
        self.__version__ = version
        v2 = not version.startswith("1.")
        v21 = version.startswith("2.1")
        sdk = self
        self.Mode = types.SimpleNamespace(NRT_CARTESIAN_MOTION_FORCE="NRT_CARTESIAN_MOTION_FORCE", IDLE="IDLE")
        self.pose7 = [0.45, 0.0, 0.25, 0.0, 1.0, 0.0, 0.0]  # wxyz: tool down
        self.width = 0.05
        self.fault_flag = fault
        if v2:
            self.JointGroup = types.SimpleNamespace(ARMS="ARMS", ARM_1="ARM_1", ARM_2="ARM_2")

            class NrtCartesianCmd:
                def __init__(self, *args):
                    self.args = args

                def __eq__(self, other):
                    return isinstance(other, NrtCartesianCmd) and self.args == other.args

                def __repr__(self):
                    return f"NrtCartesianCmd{self.args}"

            self.NrtCartesianCmd = NrtCartesianCmd

        class States:
            @property
            def tcp_pose(self):
                return list(sdk.pose7)

            q = [0.0, -0.7, 0.0, 1.57, 0.0, 0.7, 0.0]

        class Robot:
            def __init__(self, serial, *whitelist):
                if v21 and whitelist:
                    raise TypeError("Robot(): incompatible constructor arguments")  # 2.1: (serial, verbose, lite)
                sdk.calls.append(("Robot", (serial, *whitelist)))
                self._polls = 0
                self.mode = "IDLE"

            def fault(self):
                return sdk.fault_flag

            def ClearFault(self):
                sdk.calls.append(("ClearFault", ()))
                if clears:
                    sdk.fault_flag = False
                return clears

            def estop_released(self):
                return not estop

            def _enable(self):
                sdk.calls.append(("ServoOn" if v21 else "Enable", ()))

            def operational(self):
                self._polls += 1
                return self._polls > operational_after

            def SwitchMode(self, mode):
                sdk.calls.append(("SwitchMode", (mode,)))
                self.mode = mode

            def SetForceControlAxis(self, *args):
                if len(args) != (2 if v2 else 1):
                    raise TypeError("SetForceControlAxis(): incompatible function arguments")
                sdk.calls.append(("SetForceControlAxis", args))

            def SendCartesianMotionForce(self, *args):
                sdk.calls.append(("SendCartesianMotionForce", args))
                if self.mode != sdk.Mode.NRT_CARTESIAN_MOTION_FORCE:
                    raise RuntimeError("[flexiv::rdk::Robot::SendCartesianMotionForce] robot is not in NRT mode")
                if v2:
                    (cmds,) = args
                    sdk.pose7 = list(cmds["ARMS"].args[0])
                else:
                    sdk.pose7 = list(args[0])

            def Stop(self):
                sdk.calls.append(("Stop", ()))
                self.mode = "IDLE"

            def states(self):
                return {"ARMS": States()} if v2 else States()

            def stopped(self):
                return True

            def all_stopped(self):
                return True

        if v21:
            Robot.ServoOn = Robot._enable
        else:
            Robot.Enable = Robot._enable
        ngroup = 1 if v21 else 0  # 2.1: the gripper's and tool's methods take the joint group first

        def _args(name, args, n):
            if len(args) != n + ngroup:
                raise TypeError(f"{name}(): incompatible function arguments")
            return args[ngroup:]

        class Gripper:
            def __init__(self, robot):
                sdk.calls.append(("Gripper", ()))

            def Enable(self, *args):
                sdk.calls.append(("Gripper.Enable", args))
                _args("Enable", args, 1)

            def Move(self, *args):
                sdk.calls.append(("Gripper.Move", args))
                width, _vel, _force = _args("Move", args, 3)
                sdk.width = width

            def states(self):
                st = types.SimpleNamespace(width=sdk.width)
                return {"ARMS": st} if v21 else st

        class Tool:
            def __init__(self, robot):
                pass

            def Switch(self, *args):
                sdk.calls.append(("Tool.Switch", args))
                _args("Switch", args, 1)

        self.Robot, self.Gripper, self.Tool = Robot, Gripper, Tool

    def names(self) -> list[str]:
        return [c[0] for c in self.calls]

    def last(self, name: str) -> tuple:
        return [c for c in self.calls if c[0] == name][-1][1]


class FakeRTDE:
    """``rtde_control.RTDEControlInterface`` and ``rtde_receive.RTDEReceiveInterface`` stand-ins."""

    def __init__(self, servo_ok: bool = True) -> None:
        self.calls: list[tuple] = []
        self.pose6 = [0.45, 0.0, 0.25, math.pi, 0.0, 0.0]
        self.protective = False
        fake = self

        class Control:
            def __init__(self, *args):
                fake.calls.append(("RTDEControlInterface", args))

            def servoL(self, *args):
                fake.calls.append(("servoL", args))
                if servo_ok:
                    fake.pose6 = list(args[0])
                return servo_ok

            def servoStop(self, *args):
                fake.calls.append(("servoStop", args))
                return True

            def stopScript(self):
                fake.calls.append(("stopScript", ()))

            def disconnect(self):
                fake.calls.append(("control.disconnect", ()))

            def setTcp(self, *args):
                fake.calls.append(("setTcp", args))
                return True

            def setPayload(self, mass, cog):  # both required by the binding
                fake.calls.append(("setPayload", (mass, cog)))
                return True

            def isProgramRunning(self):
                return not fake.protective

        class Receive:
            def __init__(self, *args):
                fake.calls.append(("RTDEReceiveInterface", args))

            def getActualTCPPose(self):
                return list(fake.pose6)

            def getActualQ(self):
                return [0.0, -1.57, 1.57, -1.57, -1.57, 0.0]

            def isProtectiveStopped(self):
                return fake.protective

            def isEmergencyStopped(self):
                return False

            def disconnect(self):
                fake.calls.append(("receive.disconnect", ()))

        self.RTDEControlInterface, self.RTDEReceiveInterface = Control, Receive

    def names(self) -> list[str]:
        return [c[0] for c in self.calls]

    def last(self, name: str) -> tuple:
        return [c for c in self.calls if c[0] == name][-1][1]


# --- one contract, every backend --------------------------------------------------------------------
def _sim():
    return SimRobot()


def _flexiv(version):
    return lambda: FlexivRobot({"serial": "Rizon4-062077", "gripper": "Flexiv-GN01", "tool": "Flexiv-GN01"},
                               sdk=FakeFlexivSDK(version), sleep=lambda s: None)


def _ur():
    return URRobot({"host": "192.168.1.10"}, sdk=FakeRTDE())


@pytest.fixture(params=["sim", "flexiv-1.9", "flexiv-2.0", "flexiv-2.1", "ur"])
def robot(request):
    make = {"sim": _sim, "flexiv-1.9": _flexiv("1.9.4.1"), "flexiv-2.0": _flexiv("2.0"),
            "flexiv-2.1": _flexiv("2.1.0"), "ur": _ur}[request.param]
    return make()


def _wait_close(robot, p, tol=1e-3, timeout=2.0):
    end = time.monotonic() + timeout
    while True:
        s = robot.get_state()
        if np.linalg.norm(np.subtract(s.tcp_pose.position, p)) < tol:
            return s
        if time.monotonic() > end:
            raise AssertionError(f"robot did not reach {p}: at {s.tcp_pose.position}")
        time.sleep(0.01)


class TestRobotContract:
    def test_not_connected_is_an_error(self, robot):
        assert not robot.is_connected
        with pytest.raises(RobotError, match="not connected"):
            robot.get_state()
        with pytest.raises(RobotError):
            robot.send_target(Pose(), 0.0)

    def test_state_is_a_valid_pose(self, robot):
        with robot:
            s = robot.get_state()
            assert s.tcp_matrix.shape == (4, 4)
            assert abs(np.linalg.norm(s.tcp_pose.orientation) - 1) < 1e-9
            assert all(math.isfinite(x) for x in s.tcp_pose.position)
            assert 0.0 <= s.gripper_width_m <= 0.2
            obs = robot.get_observation()
            assert obs["tcp_pose"].shape == (4, 4) and "gripper_width_m" in obs
        assert not robot.is_connected

    def test_tracks_a_target_and_stop_holds(self, robot):
        with robot:
            s0 = robot.get_state()
            p = np.add(s0.tcp_pose.position, [0.02, -0.01, 0.01])
            q = rotvec_to_quat(quat_to_rotvec(s0.tcp_pose.orientation) + [0.0, 0.0, 0.1])
            target = Pose(tuple(p), tuple(q))
            for _ in range(3):
                robot.send_target(target, 0.04)
            s = _wait_close(robot, p)
            assert np.allclose(np.abs(np.dot(s.tcp_pose.orientation, q)), 1.0, atol=1e-6)
            robot.stop()
            a = robot.get_state().tcp_pose.position
            time.sleep(0.05)
            assert robot.get_state().tcp_pose.position == a
            # streaming resumes after a stop
            p2 = np.add(p, [0.0, 0.01, 0.0])
            robot.send_target(Pose(tuple(p2), tuple(q)), 0.04)
            _wait_close(robot, p2)

    def test_connect_twice_is_an_error(self, robot):
        with robot, pytest.raises(RobotError, match="already connected"):
            robot.connect()

    def test_non_finite_targets_never_reach_the_robot(self, robot):
        with robot:
            s0 = robot.get_state()
            for bad in ((float("nan"), 0.0, 0.3), (0.4, float("inf"), 0.3)):
                with pytest.raises(ValueError):
                    robot.send_target(Pose(bad, (0.0, 0.0, 0.0, 1.0)), 0.04)
            with pytest.raises(ValueError):
                robot.send_target(s0.tcp_pose, float("nan"))
            assert robot.get_state().tcp_pose.position == pytest.approx(s0.tcp_pose.position)


# --- registry and configuration ---------------------------------------------------------------------
def test_registry_names_and_lazy_vendor_imports():
    assert set(BACKENDS) == {"sim", "flexiv", "ur"}
    assert robot_class("flexiv") is FlexivRobot and robot_class("ur") is URRobot
    with pytest.raises(RobotConfigError, match="unknown robot 'kuka'"):
        robot_class("kuka")
    assert robot_class("sim").is_real is False and FlexivRobot.is_real and URRobot.is_real
    # configuration works without the vendor SDKs installed; connecting says what to install
    r = make_robot("flexiv", {"serial": "Rizon4-1"})
    try:
        import flexivrdk  # noqa: F401
    except ImportError:
        with pytest.raises(RobotError, match="pip install flexivrdk"):
            r.connect()
    r = make_robot("ur", {"host": "127.0.0.1"})
    try:
        import rtde_control  # noqa: F401
    except ImportError:
        with pytest.raises(RobotError, match="pip install ur-rtde"):
            r.connect()


@pytest.mark.parametrize("name,values,match", [
    ("flexiv", {}, "serial is required"),
    ("flexiv", {"serial": "Rizon4 123"}, "without spaces"),
    ("flexiv", {"serial": "R", "control_hz": 500.0}, "control_hz"),  # NRT accepts at most 100 Hz
    ("flexiv", {"serial": "R", "max_linear_vel": 0.0}, "max_linear_vel"),
    ("flexiv", {"serial": "R", "sreial": "x"}, "unknown key"),
    ("flexiv", {"serial": "R", "gripper_force_n": "20"}, "must be a number"),
    ("ur", {}, "host is required"),
    ("ur", {"host": "h", "lookahead_time": 0.5}, "lookahead_time"),
    ("ur", {"host": "h", "gain": 50}, "gain"),
    ("ur", {"host": "h", "gripper": "wsg"}, "gripper must be one of"),
    ("ur", {"host": "h", "tcp_offset": [0, 0, 0.2]}, "tcp_offset"),
    ("ur", {"host": "h", "gripper": "robotiq", "gripper_open_pos": 3, "gripper_closed_pos": 3}, "must differ"),
    ("sim", {"home_orientation": [0, 0, 0, 2]}, "unit quaternion"),
    ("sim", {"gripper_min_m": 0.1, "gripper_max_m": 0.05}, "gripper range"),
])
def test_bad_configs_name_the_field(name, values, match):
    with pytest.raises(RobotConfigError, match=match):
        make_config(name, values)


def test_config_types_from_toml_values():
    cfg = make_config("ur", {"host": "10.0.0.2", "gain": 500, "tcp_offset": [0, 0, 0.2, 0, 0, 0]})
    assert isinstance(cfg, URConfig) and cfg.gain == 500.0 and cfg.tcp_offset == (0.0, 0.0, 0.2, 0.0, 0.0, 0.0)
    cfg = make_config("flexiv", {"serial": "Rizon4-1", "network_interfaces": ["192.168.2.100"]})
    assert isinstance(cfg, FlexivConfig) and cfg.network_interfaces == ("192.168.2.100",)


# --- Flexiv: the exact RDK calls ---------------------------------------------------------------------
def test_flexiv_v1_connect_sequence_and_command_units():
    sdk = FakeFlexivSDK()
    r = FlexivRobot({"serial": "Rizon4-062077", "network_interfaces": ["192.168.2.100"], "tool": "Grav-Tool",
                     "gripper": "Flexiv-GN01", "max_linear_vel": 0.2}, sdk=sdk, sleep=lambda s: None)
    r.connect()
    assert sdk.calls[0] == ("Robot", ("Rizon4-062077", ["192.168.2.100"]))
    names = sdk.names()
    assert names.index("Enable") < names.index("SwitchMode") and "ClearFault" not in names
    assert sdk.last("SwitchMode") == ("NRT_CARTESIAN_MOTION_FORCE",)
    assert sdk.last("SetForceControlAxis") == ([False] * 6,)  # pure motion control on every axis
    assert sdk.last("Tool.Switch") == ("Grav-Tool",) and sdk.last("Gripper.Enable") == ("Flexiv-GN01",)
    # ours is xyzw; the RDK wants [x, y, z, qw, qx, qy, qz] in metres
    r.send_target(Pose((0.5, 0.1, 0.3), (0.0, S2, 0.0, S2)), 0.03)
    pose7, wrench, vel, lin_v, ang_v, lin_a, ang_a = sdk.last("SendCartesianMotionForce")
    assert pose7 == pytest.approx([0.5, 0.1, 0.3, S2, 0.0, S2, 0.0])
    assert wrench == [0.0] * 6 and vel == [0.0] * 6
    assert (lin_v, ang_v, lin_a, ang_a) == (0.2, 1.0, 1.0, 3.0)
    assert sdk.last("Gripper.Move") == (0.03, 0.1, 20.0)  # width m, velocity m/s, force N
    # the state comes back as our Pose
    s = r.get_state()
    assert s.tcp_pose.orientation == pytest.approx((0.0, S2, 0.0, S2))
    assert len(s.joints) == 7 and s.faults == ()
    r.disconnect()
    assert sdk.names()[-1] == "Stop"


@pytest.mark.parametrize("version", ["2.0", "2.1.0"])
def test_flexiv_v2_uses_joint_group_commands(version):
    sdk = FakeFlexivSDK(version)
    r = FlexivRobot({"serial": "Rizon4-1", "network_interfaces": ["192.168.2.100"], "gripper": "Flexiv-GN01"},
                    sdk=sdk, sleep=lambda s: None)
    with r:
        assert r.api == 2
        # 2.1 has no NIC whitelist and calls Enable ServoOn
        assert sdk.calls[0] == (("Robot", ("Rizon4-1", ["192.168.2.100"])) if version == "2.0"
                                else ("Robot", ("Rizon4-1",)))
        assert ("ServoOn" if version == "2.1.0" else "Enable") in sdk.names()
        assert sdk.last("SetForceControlAxis") == ("ARMS", [False] * 6)
        r.send_target(Pose((0.5, 0.0, 0.3), (1.0, 0.0, 0.0, 0.0)), 0.03)
        (cmds,) = sdk.last("SendCartesianMotionForce")
        assert cmds == {"ARMS": sdk.NrtCartesianCmd([0.5, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0], [0.0] * 6, [0.0] * 6,
                                                    0.25, 1.0, 1.0, 3.0)}
        group = ("ARMS",) if version == "2.1.0" else ()
        assert sdk.last("Gripper.Enable") == (*group, "Flexiv-GN01")
        assert sdk.last("Gripper.Move") == (*group, 0.03, 0.1, 20.0)
        assert r.get_state().gripper_width_m == 0.03


def test_flexiv_gripper_commands_are_deadbanded_and_rate_limited():
    sdk = FakeFlexivSDK()
    now = [0]
    r = FlexivRobot({"serial": "R", "gripper": "G", "gripper_hz": 10.0, "gripper_deadband_m": 0.002},
                    sdk=sdk, sleep=lambda s: None, clock_ns=lambda: now[0])
    with r:
        pose = Pose((0.5, 0.0, 0.3), (1.0, 0.0, 0.0, 0.0))
        r.send_target(pose, 0.05, t_ns=0)
        r.send_target(pose, 0.051, t_ns=0)  # within the deadband
        now[0] = 50_000_000
        r.send_target(pose, 0.02, t_ns=0)  # too soon after the last Move
        now[0] = 120_000_000
        r.send_target(pose, 0.02, t_ns=0)
        r.send_target(pose, 0.5, t_ns=0)  # beyond the gripper's range: clamped, and too soon anyway
        now[0] = 300_000_000
        r.send_target(pose, 0.5, t_ns=0)
    moves = [c[1][0] for c in sdk.calls if c[0] == "Gripper.Move"]
    assert moves == [0.05, 0.02, 0.1]


def test_flexiv_resumes_nrt_mode_after_stop():
    sdk = FakeFlexivSDK()
    with FlexivRobot({"serial": "R"}, sdk=sdk, sleep=lambda s: None) as r:
        r.stop()
        assert sdk.names()[-1] == "Stop"
        r.send_target(Pose((0.5, 0.0, 0.3), (1.0, 0.0, 0.0, 0.0)), 0.0)
        assert sdk.names()[-3:] == ["SwitchMode", "SetForceControlAxis", "SendCartesianMotionForce"]


def test_flexiv_faults_and_estop():
    with pytest.raises(RobotError, match="E-stop"):
        FlexivRobot({"serial": "R"}, sdk=FakeFlexivSDK(estop=True), sleep=lambda s: None).connect()
    with pytest.raises(RobotError, match="could not clear"):
        FlexivRobot({"serial": "R"}, sdk=FakeFlexivSDK(fault=True, clears=False), sleep=lambda s: None).connect()
    with pytest.raises(RobotError, match="clear_fault = false"):
        FlexivRobot({"serial": "R", "clear_fault": False}, sdk=FakeFlexivSDK(fault=True),
                    sleep=lambda s: None).connect()
    sdk = FakeFlexivSDK(fault=True)
    with FlexivRobot({"serial": "R"}, sdk=sdk, sleep=lambda s: None) as r:
        assert "ClearFault" in sdk.names()
        sdk.fault_flag = True  # a fault while running: commands stop, the state says why
        with pytest.raises(RobotError, match="fault"):
            r.send_target(Pose((0.5, 0.0, 0.3), (1.0, 0.0, 0.0, 0.0)), 0.0)
        assert "robot_fault" in r.get_state().faults
    with pytest.raises(RobotError, match="operational"):
        FlexivRobot({"serial": "R", "connect_timeout_s": 0.1}, sdk=FakeFlexivSDK(operational_after=10**9),
                    sleep=lambda s: time.sleep(0.01)).connect()


# --- UR: the exact ur_rtde calls ---------------------------------------------------------------------
def test_ur_connect_servol_and_disconnect():
    rt = FakeRTDE()
    r = URRobot({"host": "192.168.1.10", "control_hz": 500.0, "lookahead_time": 0.05, "gain": 600.0,
                 "tcp_offset": [0, 0, 0.2, 0, 0, 0], "payload_kg": 1.2, "payload_cog": [0, 0, 0.05]}, sdk=rt)
    r.connect()
    assert rt.calls[0] == ("RTDEControlInterface", ("192.168.1.10", -1.0))
    assert rt.calls[1] == ("RTDEReceiveInterface", ("192.168.1.10", -1.0))
    assert rt.last("setTcp") == ([0.0, 0.0, 0.2, 0.0, 0.0, 0.0],)
    assert rt.last("setPayload") == (1.2, [0.0, 0.0, 0.05])
    # 90 degrees about z -> rotation vector (0, 0, pi/2); time = one control period
    r.send_target(Pose((0.4, -0.1, 0.2), (0.0, 0.0, S2, S2)), 0.0)
    pose6, speed, acc, t, lookahead, gain = rt.last("servoL")
    assert pose6 == pytest.approx([0.4, -0.1, 0.2, 0.0, 0.0, math.pi / 2])
    assert (speed, acc, t, lookahead, gain) == (0.5, 0.5, pytest.approx(0.002), 0.05, 600.0)
    s = r.get_state()
    assert s.tcp_pose.orientation == pytest.approx((0.0, 0.0, S2, S2)) and len(s.joints) == 6
    r.stop()
    assert rt.last("servoStop") == (2.0,)
    r.disconnect()
    assert rt.names()[-4:] == ["servoStop", "stopScript", "control.disconnect", "receive.disconnect"]


def test_ur_refused_servol_and_protective_stop():
    rt = FakeRTDE(servo_ok=False)
    with URRobot({"host": "h"}, sdk=rt) as r:
        with pytest.raises(RobotError, match="servoL was refused"):
            r.send_target(Pose((0.4, 0.0, 0.2), (1.0, 0.0, 0.0, 0.0)), 0.0)
        rt.protective = True
        assert "protective_stop" in r.get_state().faults


def test_ur_with_robotiq_gripper_over_its_socket():
    with RobotiqEmulator() as emu:
        host, port = emu.address
        rt = FakeRTDE()
        cfg = {"host": "192.168.1.10", "gripper": "robotiq", "gripper_host": host, "gripper_port": port,
               "gripper_open_pos": 3, "gripper_closed_pos": 228, "gripper_max_m": 0.085, "gripper_hz": 50.0}
        with URRobot(cfg, sdk=rt) as r:
            assert "SET ACT 1" in emu.requests and emu.requests[-1] == "SET GTO 1"
            r.send_target(Pose((0.4, 0.0, 0.2), (1.0, 0.0, 0.0, 0.0)), 0.0425)  # half open
            assert emu.requests[-1] == "SET POS 116 SPE 255 FOR 100 GTO 1"
            end = time.monotonic() + 2.0
            while abs(r.get_state().gripper_width_m - 0.0425) > 0.001:
                assert time.monotonic() < end, "the gripper never got there"
                time.sleep(0.03)


# --- sim: the world's arm and its cameras ----------------------------------------------------------
def test_sim_drives_the_world_arm_and_renders_its_fixed_egocentric_camera():
    with SimRobot({"task": "pick_cube", "seed": 3, "camera_size": 64}) as r:
        obs = r.get_observation()
        assert obs["ego_image"].shape == (64, 64, 3) and obs["ego_image"].dtype == np.uint8
        assert obs["wrist_image"].shape == (64, 64, 3)
        ego_pose = obs["ego_pose"]
        assert np.allclose(ego_pose, r.world.T_world_ego) and ego_pose[2, 3] > 0.5  # ~70 cm above the table
        s0 = r.get_state()
        assert np.allclose(s0.tcp_matrix, r.world.tool)
        p = np.add(s0.tcp_pose.position, [0.15, 0.1, -0.1])
        r.send_target(Pose(tuple(p), s0.tcp_pose.orientation), 0.02)
        _wait_close(r, p)
        obs2 = r.get_observation()
        assert np.allclose(obs2["ego_pose"], ego_pose)  # fixed camera
        assert np.abs(obs2["ego_image"].astype(int) - obs["ego_image"].astype(int)).sum() > 0  # the arm moved in view
        assert np.allclose(r.world.tool[:3, 3], p, atol=1e-3) and r.world.width == pytest.approx(0.02, abs=1e-3)
        layout = dict(r.world.layout)
        r.reset_world(4)
        assert r.world.layout != layout
        assert np.allclose(r.get_state().tcp_matrix, s0.tcp_matrix, atol=1e-9)  # back at home


def test_sim_config_checks_task_and_cameras():
    with pytest.raises(RobotConfigError, match="task must be one of"):
        make_config("sim", {"task": "juggle"})
    with pytest.raises(RobotConfigError, match="unknown camera"):
        make_config("sim", {"cameras": ["thermal"]})
