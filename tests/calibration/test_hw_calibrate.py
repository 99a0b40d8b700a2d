"""Gripper calibration: the wrap-aware fit, its file, and the guided ``egoguide calibrate gripper``
run against each emulated encoder with the test moving the emulated gripper at each prompt."""

from __future__ import annotations

import itertools
import json
import time

import pytest

from egoguide.cli.main import build_parser
from egoguide.hw.rotary import CalibrationError, EncoderMotion, GripperCalibration, RotarySampler, open_rotary
from egoguide.hw.rotary.can_emulator import CanEncoderEmulator
from egoguide.hw.rotary.can_encoder import CanLayout
from egoguide.hw.rotary.i2c_emulator import EmulatedAS5600, emulated_i2c_bus, remove_emulated_i2c_bus
from egoguide.hw.rotary.serial_emulator import SerialEncoderEmulator
from egoguide.hw.testing import wait_until

_ids = itertools.count()


def test_fit_across_the_wrap():
    cal = GripperCalibration.fit([(3900, 0.0), (804, 0.1)])  # opening adds 1000 counts, crossing 4095 -> 0
    assert cal.direction == 1 and cal.travel == 1000
    assert cal.width(3900) == pytest.approx(0.0)
    assert cal.width(804) == pytest.approx(0.1)
    assert cal.width(0) == pytest.approx(0.0196)  # 196 counts past closed
    assert cal.width(4095) == pytest.approx(0.0195)
    assert cal.width(3890) == 0.0  # squeezed slightly past closed: never negative, never a full turn
    assert cal.width(900) == pytest.approx(0.1096)  # a little beyond the captured open: extrapolated


def test_fit_when_the_angle_falls_as_the_gripper_opens():
    cal = GripperCalibration.fit([(100, 0.002), (3196, 0.09)])  # 100 -> 0 -> 4095 -> 3196
    assert cal.direction == -1 and cal.travel == 1000
    assert cal.width(100) == pytest.approx(0.002)
    assert cal.width(4000) == pytest.approx(0.002 + 0.088 * 196 / 1000)


def test_piecewise_points_and_bad_captures():
    cal = GripperCalibration.fit([(1000, 0.0), (1500, 0.05), (1600, 0.06), (2000, 0.08)])
    assert cal.width(1250) == pytest.approx(0.025) and cal.width(1800) == pytest.approx(0.07)
    with pytest.raises(CalibrationError, match="do not grow"):
        GripperCalibration.fit([(1000, 0.0), (1500, 0.05), (1400, 0.07), (2000, 0.08)])
    with pytest.raises(CalibrationError, match="moved only"):
        GripperCalibration.fit([(1000, 0.0), (1005, 0.08)])
    with pytest.raises(CalibrationError, match="at least two"):
        GripperCalibration.fit([(1000, 0.0)])


def test_file_round_trip_and_corrupt_files(tmp_path):
    cal = GripperCalibration.fit([(3900, 0.0), (804, 0.1)], source="serial:///dev/ttyACM0")
    p = cal.save(tmp_path / "g.json")
    back = GripperCalibration.load(p)
    assert back.width(300) == pytest.approx(cal.width(300)) and back.source == "serial:///dev/ttyACM0"
    d = json.loads(p.read_text())
    d["points"] = [[0, 0.05], [100, 0.01]]
    p.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="inconsistent"):
        GripperCalibration.load(p)
    p.write_text("{")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        GripperCalibration.load(p)
    p.write_text('{"format": "something else"}')
    with pytest.raises(CalibrationError, match="not a gripper calibration"):
        GripperCalibration.load(p)


class SerialEnc:
    def __init__(self, tmp_path, motion):
        self.emu = SerialEncoderEmulator(motion, 300, str(tmp_path / "enc.tty")).start()
        self.url = f"serial://{self.emu.path}"

    def close(self):
        self.emu.stop()


class I2CEnc:
    def __init__(self, tmp_path, motion):
        self.name = f"cal{next(_ids)}"
        emulated_i2c_bus(self.name).attach(0x36, EmulatedAS5600(motion))
        self.url = f"emulated-i2c://{self.name}/0x36"

    def close(self):
        remove_emulated_i2c_bus(self.name)


class CanEnc:
    def __init__(self, tmp_path, motion):
        ch = f"cal{next(_ids)}"
        self.emu = CanEncoderEmulator(ch, CanLayout(can_id=0x181), motion, rate_hz=300).start()
        self.url = f"can://virtual/{ch}?id=0x181"

    def close(self):
        self.emu.stop()


@pytest.fixture(params=[SerialEnc, I2CEnc, CanEnc], ids=["serial-pty", "emulated-i2c", "can-virtual"])
def encoder(request, tmp_path):
    motion = EncoderMotion(noise=1.0)
    e = request.param(tmp_path, motion)
    e.motion = motion
    yield e
    e.close()


def run_cli(argv, ask):
    args = build_parser().parse_args(argv)
    lines: list[str] = []
    rc = args.func(args, ask=ask, out=lines.append)
    return rc, "\n".join(lines)


def test_guided_gripper_calibration(encoder, tmp_path):
    # the user closes the gripper (raw 3950), opens it fully (raw 3950+1100 = 954, across the wrap),
    # then holds it on a 40 mm gauge block (raw 3950+500 = 354)
    positions = {"Close": 3950, "Open": 954, "Hold": 354}

    def ask(prompt):
        for word, raw in positions.items():
            if prompt.startswith(word):
                encoder.motion.hold(raw)
                time.sleep(0.05)  # let the line carry the new value
        return ""

    out_file = tmp_path / "gripper.json"
    rc, text = run_cli(["calibrate", "gripper", "--device", encoder.url, "--open-mm", "88", "--width-mm", "40",
                        "--samples", "30", "--out", str(out_file)], ask)
    assert rc == 0, text
    assert "written to" in text and "travel 1100 counts" in text
    cal = GripperCalibration.load(out_file)
    assert cal.width(3950) == pytest.approx(0.0, abs=3e-4)
    assert cal.width(354) == pytest.approx(0.040, abs=3e-4)
    assert cal.width(954) == pytest.approx(0.088, abs=3e-4)
    # and the edge's sampler reads widths through it
    encoder.motion.hold(154)  # 300 counts open
    sm = RotarySampler(open_rotary(encoder.url), 200, cal).start()
    try:
        assert wait_until(lambda: sm.samples >= 20, 3)
        g = sm.width_at(sm.ring.latest()[0])
        assert g.width_m == pytest.approx(0.040 * 300 / 500, abs=5e-4)
    finally:
        sm.stop()


def test_a_moving_gripper_is_refused_then_retried(tmp_path):
    motion = EncoderMotion(noise=0.0)
    enc = I2CEnc(tmp_path, motion)
    tries = {"n": 0}

    def ask(prompt):
        if prompt.startswith("Close"):
            tries["n"] += 1
            if tries["n"] == 1:
                motion.release()  # the user is still moving it: the cycle runs
                motion.period_s = 0.2
            else:
                motion.hold(100)
        elif prompt.startswith("Open"):
            motion.hold(900)
        return ""

    try:
        rc, text = run_cli(["calibrate", "gripper", "--device", enc.url, "--open-mm", "80", "--samples", "40",
                            "--out", str(tmp_path / "g.json")], ask)
    finally:
        enc.close()
    assert rc == 0 and "hold the gripper still" in text and tries["n"] == 2


def test_calibration_errors_are_reported(tmp_path):
    rc, text = run_cli(["calibrate", "gripper", "--device", "serial:///dev/nonexistent-tty", "--open-mm", "80",
                        "--out", str(tmp_path / "g.json")], lambda p: "")
    assert rc == 1 and "cannot use the encoder" in text
    motion = EncoderMotion()
    motion.hold(2000)
    enc = I2CEnc(tmp_path, motion)
    try:  # the gripper never moves between "closed" and "open"
        rc, text = run_cli(["calibrate", "gripper", "--device", enc.url, "--open-mm", "80", "--samples", "5",
                            "--out", str(tmp_path / "g.json")], lambda p: "")
    finally:
        enc.close()
    assert rc == 1 and "moved only" in text and not (tmp_path / "g.json").exists()
