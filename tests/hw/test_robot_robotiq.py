"""The Robotiq URCap socket driver against its loopback stand-in, and what it does with bad replies."""

from __future__ import annotations

import socket
import threading

import pytest

from egoguide.hw.robot.robotiq import GripperError, RobotiqConfig, RobotiqEmulator, RobotiqGripper
from egoguide.hw.testing import free_ports


def test_width_maps_onto_calibrated_positions():
    g = RobotiqGripper(RobotiqConfig(host="x", open_pos=3, closed_pos=228, width_open_m=0.085))
    assert g.width_to_pos(0.085) == 3 and g.width_to_pos(0.0) == 228
    assert g.width_to_pos(1.0) == 3 and g.width_to_pos(-1.0) == 228  # clamped to the stroke
    for pos in (3, 100, 228):
        assert g.width_to_pos(g.pos_to_width(pos)) == pos


def test_activates_moves_and_reads_back():
    with RobotiqEmulator() as emu:
        host, port = emu.address
        g = RobotiqGripper(RobotiqConfig(host=host, port=port))
        g.connect()
        assert emu.act == 1 and emu.gto == 1
        assert g.move(0.0) == 255
        assert emu.target == 255 and emu.speed == 255 and emu.force == 100
        assert g.get("STA") == 3
        g.close()


def _one_shot_server(reply: bytes):
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    def serve():
        c, _ = srv.accept()
        c.recv(64)
        c.sendall(reply)
        c.close()
        srv.close()

    threading.Thread(target=serve, daemon=True).start()
    return srv.getsockname()


@pytest.mark.parametrize("reply,match", [
    (b"STA x\n", "unexpected"),
    (b"FOO 3\n", "unexpected"),
    (b"", "closed the connection"),
    (b"A" * 300, "overlong"),
])
def test_bad_replies_are_clear_errors(reply, match):
    host, port = _one_shot_server(reply)
    g = RobotiqGripper(RobotiqConfig(host=host, port=port, timeout_s=1.0))
    with pytest.raises(GripperError, match=match):
        g.connect()
    g.close()


def test_unreachable_gripper_says_what_to_check():
    (port,) = free_ports(1, "tcp")  # nothing listens there
    with pytest.raises(GripperError, match="URCap"):
        RobotiqGripper(RobotiqConfig(host="127.0.0.1", port=port)).connect()
