"""``egoguide version`` and ``egoguide protocol`` as a user runs them (the installed console script)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from importlib import resources
from pathlib import Path

import pytest

from egoguide.protocol import SPEC_VERSION, Heartbeat, Pose, encode, format_exumi

VECTORS = Path(str(resources.files("egoguide.protocol") / "vectors"))


def _egoguide(*args: str, stdin: bytes | None = None, cwd: Path | None = None) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("egoguide")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "egoguide.cli.main"]
    return subprocess.run(cmd + list(args), input=stdin, capture_output=True, timeout=60, cwd=cwd,
                          env={**os.environ, "NO_COLOR": "1"})


def test_version_prints_package_and_protocol_versions():
    r = _egoguide("version")
    assert r.returncode == 0
    out = r.stdout.decode()
    assert out.startswith("egoguide ") and f"protocol {SPEC_VERSION}" in out


def test_protocol_without_a_file_prints_the_spec_version():
    r = _egoguide("protocol")
    assert r.returncode == 0 and SPEC_VERSION in r.stdout.decode()


def test_protocol_pretty_prints_a_golden_vector():
    r = _egoguide("protocol", str(VECTORS / "edge_frame.bin"))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    want = json.loads((VECTORS / "edge_frame.json").read_text())
    assert out["type"] == "EdgeFrame" and out["seq"] == want["seq"] and out["sender"] == want["sender"]
    assert out["body"]["wrist_pose"] == want["body"]["wrist_pose"]
    assert out["body"]["wrist_image"]["w"] == 32 and "sha256" in out["body"]["wrist_image"]  # summary form
    full = json.loads(_egoguide("protocol", "--images", "base64", str(VECTORS / "edge_frame.bin")).stdout)
    assert full["body"] == want["body"]


def test_protocol_reads_stdin_checks_a_key_and_reads_exumi(tmp_path):
    key = tmp_path / "key"
    key.write_text(bytes(range(32)).hex() + "\n")
    key.chmod(0o600)
    data = (VECTORS / "headset_packet_auth.bin").read_bytes()
    r = _egoguide("protocol", "--key-file", str(key), "-", stdin=data)
    assert r.returncode == 0 and json.loads(r.stdout)["authenticated"] is True
    r = _egoguide("protocol", "-", stdin=format_exumi(Pose((1.0, 2.0, 3.0)), recording=True))
    assert r.returncode == 0 and json.loads(r.stdout)["body"]["recording"] is True


@pytest.mark.parametrize("case", ["bad_major_version", "bad_truncated", "bad_nan"])
def test_a_bad_message_gives_a_clear_error_and_exit_1(case):
    want = json.loads((VECTORS / f"{case}.json").read_text())["error"]
    r = _egoguide("protocol", str(VECTORS / f"{case}.bin"))
    assert r.returncode == 1 and r.stdout == b""
    err = r.stderr.decode()
    assert f"[{want}]" in err and "Traceback" not in err


def test_missing_files_and_bad_keys_are_clear_errors(tmp_path):
    r = _egoguide("protocol", str(tmp_path / "nope.bin"))
    assert r.returncode == 1 and b"cannot read" in r.stderr and b"Traceback" not in r.stderr
    (tmp_path / "m.bin").write_bytes(encode(Heartbeat(role="x")))
    key = tmp_path / "key"
    key.write_text("00" * 32)
    key.chmod(0o644)
    r = _egoguide("protocol", "--key-file", str(key), str(tmp_path / "m.bin"))
    assert r.returncode == 1 and b"world-readable" in r.stderr
    key.chmod(0o600)
    r = _egoguide("protocol", "--key-file", str(key), str(tmp_path / "m.bin"))
    assert r.returncode == 1 and b"[auth]" in r.stderr  # a key is set and the message has no tag
