"""The runner's configuration file and the egocentric camera's pose T^H from a calibration file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from egoguide.common.camera_model import CameraCalibration, look_at, save_calibration
from egoguide.sim.world import EGO_SETTINGS, default_head_camera
from egoguide.workstation.control.runner import (
    RunnerConfigError,
    head_pose_from_calibration,
    load_runner_config,
)

EXAMPLE = Path(__file__).resolve().parents[3] / "deploy" / "runner.example.toml"


def test_the_example_config_loads_and_flags_override_it():
    cfg = load_runner_config(EXAMPLE)
    assert cfg.rate_hz == 10.0 and cfg.period_ns == 100_000_000 and cfg.on_exit == "stop"
    cfg = load_runner_config(EXAMPLE, {"steps_per_inference": 3, "task": None})
    assert cfg.steps_per_inference == 3 and cfg.task == ""


@pytest.mark.parametrize("text, what", [
    ("[runner]\nrate_hz = 'fast'\n", "rate_hz"),
    ("[runner]\nrate_hx = 10\n", "rate_hx"),
    ("[runer]\n", "runer"),
    ("[runner]\nrate_hz = 500.0\n", "rate_hz"),
    ("[runner]\non_exit = 'explode'\n", "on_exit"),
    ("[runner\n", "runner.toml"),
])
def test_bad_configs_are_errors_that_name_the_key(tmp_path, text, what):
    p = tmp_path / "runner.toml"
    p.write_text(text)
    with pytest.raises(RunnerConfigError, match=what):
        load_runner_config(p)


def test_head_pose_comes_from_the_ego_camera_calibration(tmp_path):
    from egoguide.cli.main import main

    out = tmp_path / "ego.json"
    assert main(["sim", "ego-calibration", "--out", str(out), "--ego-setting", "2"]) == 0
    T = head_pose_from_calibration(str(out))
    eye, tgt = EGO_SETTINGS[2]
    assert np.allclose(T, look_at(np.array(eye), np.array(tgt)))
    # intrinsics only (no extrinsics), or extrinsics in another frame: refused with the reason
    save_calibration(tmp_path / "intr.json", CameraCalibration(camera=default_head_camera()))
    with pytest.raises(RunnerConfigError, match="extrinsics"):
        head_pose_from_calibration(str(tmp_path / "intr.json"))
    cal = CameraCalibration(camera=default_head_camera(), T_ref_cam=np.eye(4), ref="tool")
    save_calibration(tmp_path / "tool.json", cal)
    with pytest.raises(RunnerConfigError, match="tool"):
        head_pose_from_calibration(str(tmp_path / "tool.json"))
