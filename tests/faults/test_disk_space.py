"""Issue 17, defects 2 and 3, on a real small filesystem: a tmpfs mounted in a private mount
namespace (``unshare -rm``: no root needed outside, gone with the process). The scenarios and their
checks run inside it: tests/faults/fs_scenarios.py.

2. "Disk full" must clear: a new episode refused by the free-space check (the reserve still in
   place) used to leave ``disk_full`` set for good, and every later press was refused until restart.
3. The session log must respect the store's free-space floor: stop writing below it (counted, in its
   status), take none of the space the store needs to start or finalise an episode, resume when
   space is back."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.faults

SCRIPT = Path(__file__).resolve().with_name("fs_scenarios.py")


def run_in_tmpfs(tmp_path: Path, scenario: str, size: str) -> dict:
    if shutil.which("unshare") is None:
        pytest.skip("needs unshare(1) to mount a size-limited tmpfs in a private mount namespace")
    mnt = tmp_path / "small"
    mnt.mkdir()
    inner = f"mount -t tmpfs -o size={size} tmpfs '{mnt}' && exec '{sys.executable}' '{SCRIPT}' {scenario} '{mnt}'"
    r = subprocess.run(["unshare", "-rm", "sh", "-c", inner], capture_output=True, text=True, timeout=300)
    if r.returncode != 0 and "mount" in r.stderr and "fs_scenarios" not in r.stderr:
        pytest.skip(f"cannot mount a tmpfs in a private namespace here: {r.stderr.strip()[:200]}")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-4000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_disk_full_clears_once_space_is_freed(tmp_path):
    res = run_in_tmpfs(tmp_path, "store_refusal_clears", "4m")
    assert res["refused_then_started"] and res["episodes"] == 3


def test_session_log_stops_at_the_floor_and_resumes(tmp_path):
    res = run_in_tmpfs(tmp_path, "sessionlog_floor", "8m")
    assert res["resumed"] and res["paused_at_mb"] >= 2.0 and res["skipped"] > 1
