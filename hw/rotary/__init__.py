"""Rotary sensors (the gripper-width encoder): one interface, backends by device string.

    from egoguide.hw.rotary import open_rotary, RotarySampler, GripperCalibration
    sensor = open_rotary("serial:///dev/ttyACM0?baud=115200")
    sampler = RotarySampler(sensor, rate_hz=200, calibration=GripperCalibration.load(path)).start()
    sampler.width_at(frame_t_ns)   # GripperSample(width_m=..., raw=..., age_ns=...) or None

Backends: ``as5600://BUS/ADDR`` (smbus2), ``serial://PORT`` (pyserial, framing in serial_mcu.py),
``can://INTERFACE/CHANNEL?id=`` (python-can), ``emulated-i2c://NAME/ADDR`` (the AS5600 driver on an
in-process register map). Add one with ``ROTARY.register(scheme, "module:factory")``.
"""

from __future__ import annotations

from egoguide.common.registry import DeviceURL, Registry
from egoguide.hw.rotary.base import AS5600_COUNTS, MagnetStatus, RotaryError, RotaryReading, RotarySensor
from egoguide.hw.rotary.calibration import CalibrationError, GripperCalibration, circular_mean, wrapped_diff
from egoguide.hw.rotary.motion import EncoderMotion
from egoguide.hw.rotary.sampler import GripperSample, RotarySampler

ROTARY: Registry[RotarySensor] = Registry("rotary", {
    "as5600": "egoguide.hw.rotary.as5600:open_as5600",
    "emulated-i2c": "egoguide.hw.rotary.as5600:open_emulated_i2c",
    "serial": "egoguide.hw.rotary.serial_mcu:open_serial",
    "can": "egoguide.hw.rotary.can_encoder:open_can",
    "sim": "egoguide.sim.devices:open_sim_rotary",
}, needs={"as5600": "smbus2", "serial": "pyserial", "can": "python-can"})


def open_rotary(url: str | DeviceURL) -> RotarySensor:
    """The sensor a device string names (not yet opened; the sampler opens it)."""
    return ROTARY.open(url)


__all__ = [
    "ROTARY", "open_rotary", "RotarySensor", "RotaryReading", "RotaryError", "MagnetStatus", "AS5600_COUNTS",
    "RotarySampler", "GripperSample", "GripperCalibration", "CalibrationError", "EncoderMotion",
    "circular_mean", "wrapped_diff",
]
