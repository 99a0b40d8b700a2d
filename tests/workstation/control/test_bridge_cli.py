"""``egoguide robot-bridge`` as a user meets it: check, keygen, the refusals at start, and the
systemd unit (checked with systemd-analyze where it exists)."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

from egoguide.cli.main import main
from egoguide.hw.testing import verify_unit

ROOT = Path(__file__).resolve().parents[3]
EXAMPLE = ROOT / "deploy" / "robot-bridge.example.toml"
UNIT = ROOT / "deploy" / "systemd" / "egoguide-robot-bridge.service"


@dataclass
class Result:
    returncode: int
    stdout: str
    stderr: str


def egoguide(*args: str) -> Result:
    """The CLI in-process (the same ``main`` the entry point calls), output captured."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(args))
    return Result(rc, out.getvalue(), err.getvalue())


def test_check_prints_the_effective_config():
    r = egoguide("robot-bridge", "check", "--config", str(EXAMPLE))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["bridge"]["robot"] == "sim" and out["bridge"]["stop_after_s"] == 0.2
    assert out["safety"]["workspace_min"] == [0.15, -0.45, 0.0]
    assert out["robot"]["task"] == "pick_cube" and out["key"] == "none"


@pytest.mark.parametrize("robot", ["flexiv", "ur"])
def test_check_and_run_refuse_a_real_robot_without_a_key(robot):
    r = egoguide("robot-bridge", "check", "--config", str(EXAMPLE), "--robot", robot)
    assert r.returncode == 1 and "needs key_file" in r.stderr
    r = egoguide("robot-bridge", "run", "--config", str(EXAMPLE), "--robot", robot, "--lcm", "memq://")
    assert r.returncode == 2 and "without a key" in r.stderr


def test_bad_config_names_the_key(tmp_path):
    cfg = tmp_path / "bridge.toml"
    cfg.write_text('[safety]\nmax_speed_ms = 0.3\n')
    r = egoguide("robot-bridge", "check", "--config", str(cfg))
    assert r.returncode == 2 and "[safety] unknown key 'max_speed_ms'" in r.stderr
    cfg.write_text('[bridge]\nhold_after_s = 0.5\nstop_after_s = 0.2\n')
    r = egoguide("robot-bridge", "check", "--config", str(cfg))
    assert r.returncode == 2 and "hold_after_s <= stop_after_s" in r.stderr
    cfg.write_text('[robot.ur]\nhost = "10.0.0.2"\ngain = 5000\n')
    r = egoguide("robot-bridge", "check", "--config", str(cfg), "--robot", "ur")
    assert r.returncode == 2 and "gain" in r.stderr


def test_keygen_writes_a_private_key_the_bridge_accepts(tmp_path):
    key = tmp_path / "robot.key"
    r = egoguide("robot-bridge", "keygen", "--out", str(key))
    assert r.returncode == 0, r.stderr
    assert key.stat().st_mode & 0o077 == 0
    assert egoguide("robot-bridge", "keygen", "--out", str(key)).returncode == 1  # never overwritten by accident
    r = egoguide("robot-bridge", "check", "--config", str(EXAMPLE), "--robot", "ur", "--key-file", str(key))
    assert r.returncode == 0 and json.loads(r.stdout)["key"] == "set"
    key.chmod(0o644)
    r = egoguide("robot-bridge", "check", "--config", str(EXAMPLE), "--key-file", str(key))
    assert r.returncode == 2 and "world-readable" in r.stderr


def test_missing_vendor_sdk_is_a_clear_start_error(tmp_path):
    try:
        import flexivrdk  # noqa: F401
        pytest.skip("flexivrdk is installed here")
    except ImportError:
        pass
    key = tmp_path / "robot.key"
    egoguide("robot-bridge", "keygen", "--out", str(key))
    r = egoguide("robot-bridge", "run", "--config", str(EXAMPLE), "--robot", "flexiv", "--key-file", str(key),
                 "--lcm", "memq://")
    assert r.returncode == 1 and "pip install flexivrdk" in r.stderr


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_unit_verifies(tmp_path):
    text = UNIT.read_text()
    for want in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "StateDirectory=", "NoNewPrivileges=yes",
                 "ProtectSystem=strict", "robot-bridge run --config"):
        assert want in text
    assert not verify_unit(UNIT, tmp_path)
