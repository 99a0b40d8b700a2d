"""The dataset / replay / workstation command lines, run as a user would (in-process ``main``)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
from ws_support import EdgeSender, daemon_thread, ws_config

from egoguide.cli.main import main
from egoguide.hw.testing import FRAME_NS, Scene, SceneConfig, free_udp_port, verify_unit
from egoguide.workstation.dataset.stats import compute
from egoguide.workstation.filters import FilterConfig
from egoguide.workstation.recorder import Recorder, RecorderConfig, RigInfo
from egoguide.workstation.store import Store, StoreConfig

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "deploy" / "systemd" / "egoguide-workstation.service"
EXAMPLE = ROOT / "deploy" / "workstation.example.toml"


def _collect(store, rig, task, lengths, guided, scene, t0, partial=False, blur=False):
    rec = Recorder(store, RecorderConfig(session="s1", guided=guided, rigs={rig: RigInfo(scene=scene)}),
                   FilterConfig(), background=False)
    for j, n in enumerate(lengths):
        sc = Scene(SceneConfig(task=task, seed=j, partial=partial, blur_frames=set(range(n // 2)) if blur else set()))
        base = t0 + j * 10**10
        for k, f in enumerate(sc.frames(n + 1, start_index=j * 1000, t0_ns=base)):
            rec.feed(rig, replace(f, recording=k < n), recv_t_ns=base + k * FRAME_NS)
    rec.close()


@pytest.fixture
def store_dir(tmp_path):
    root = tmp_path / "store"
    s = Store(root, StoreConfig(reserve_mb=0, min_free_mb=1))
    _collect(s, "a", "pick cube", [40, 60], False, "table-1", 10**12)
    _collect(s, "b", "pick cube", [30, 50, 70], True, "table-2", 2 * 10**12, partial=True)
    _collect(s, "b", "pick cube", [40], True, "table-2", 3 * 10**12, blur=True)  # rejected: blurred
    _collect(s, "a", "sort peppers", [10], False, "table-1", 4 * 10**12)  # rejected: too short
    s.close()
    return root


def test_stats_table_matches_the_paper_layout(store_dir, capsys, tmp_path):
    assert main(["dataset", "stats", "--store", str(store_dir), "--plot", str(tmp_path / "len.png")]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0].split() [:4] == ["Task", "EgoGuide", "#", "Episodes"]
    rows = {tuple(ln.split()[:3]): ln.split() for ln in lines[2:] if ln and not ln.startswith("-")}
    # task, guided: episodes, frames, frames/ep, duration/ep, rejected, scenes, partial, pending
    pick_no = rows[("pick", "cube", "no")]
    assert pick_no[3:] == ["2", "100", "50.00", "2.50", "--", "1", "0", "0"]
    pick_yes = rows[("pick", "cube", "yes")]
    assert pick_yes[3:] == ["3", "150", "50.00", "2.50", "1", "1", "3", "0"]
    assert rows[("sort", "peppers", "no")][3:5] == ["0", "0"] and rows[("sort", "peppers", "no")][7] == "1"
    png = (tmp_path / "len.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    assert main(["dataset", "stats", "--store", str(store_dir), "--by", "session", "--json"]) == 0
    [g] = json.loads(capsys.readouterr().out)
    assert g["key"] == {"session": "s1"} and g["episodes"] == 5 and g["rejected"] == 2
    assert sorted(g["lengths"]) == [30, 40, 50, 60, 70]


def test_stats_groups_by_scene_and_rejects_unknown_keys(store_dir):
    groups = compute(Store(store_dir, readonly=True).catalog.episodes(), ["scene"])
    assert {g.key["scene"]: g.scenes for g in groups} == {"table-1": 1, "table-2": 1}
    with pytest.raises(ValueError, match="cannot group by"):
        compute([], ["colour"])


def test_filter_re_evaluates_with_new_thresholds(store_dir, capsys):
    assert main(["dataset", "filter", "--store", str(store_dir), "--set", "min_frames=35", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "1 would change" in out and "s1-b-0001: accepted -> rejected  (too_short" in out
    assert Store(store_dir, readonly=True).catalog.get("s1-b-0001").status == "accepted"  # dry run
    assert main(["dataset", "filter", "--store", str(store_dir), "--set", "min_frames=35",
                 "--set", "max_blurred_fraction=0.6"]) == 0
    assert "2 changed" in capsys.readouterr().out
    st = {r.id: r for r in Store(store_dir, readonly=True).catalog.episodes()}
    assert st["s1-b-0001"].status == "rejected" and st["s1-b-0001"].reason_codes == ["too_short"]
    assert st["s1-b-0004"].status == "accepted"  # the blurred one passes the looser blur limit
    assert st["s1-b-0001"].filter_config["min_frames"] == 35
    assert main(["dataset", "filter", "--store", str(store_dir), "--set", "blur=3"]) == 2
    assert "unknown filter settings: blur" in capsys.readouterr().err


def test_list_export_verify(store_dir, capsys, tmp_path):
    assert main(["dataset", "list", "--store", str(store_dir), "--status", "rejected"]) == 0
    out = capsys.readouterr().out
    assert "s1-b-0004" in out and "blurred_wrist" in out and "2 episode(s)" in out
    assert main(["dataset", "export", "--out", str(tmp_path / "lr"), "--store", str(store_dir), "--task", "pick cube"]) == 0
    assert "LeRobotDataset v3.0, 5 episodes, 250 frames" in capsys.readouterr().out
    assert main(["dataset", "verify", "--store", str(store_dir)]) == 0
    assert "7 of 7 episode(s) verified" in capsys.readouterr().out
    victim = next((store_dir / "episodes").glob("s1-a-0002*"))
    data = bytearray(victim.read_bytes())
    data[2000] ^= 0xFF  # a bit flips on disk
    victim.write_bytes(bytes(data))
    assert main(["dataset", "verify", "--store", str(store_dir)]) == 1
    assert "s1-a-0002: BAD: sha256" in capsys.readouterr().out


def test_replay_command(tmp_path, capsys):
    port = free_udp_port()
    with daemon_thread(ws_config(tmp_path, port, session="cli")):
        edge = EdgeSender(port)
        edge.send(Scene().frames(40), on=lambda k: 5 <= k < 35)
        assert edge.events(timeout=10, until="accepted")
        edge.close()
    log = tmp_path / "state" / "sessions" / "cli.000.lcmlog"
    assert main(["replay", str(log), "--fast", "--store", str(tmp_path / "again")]) == 0
    out = capsys.readouterr().out
    assert "cli-edge-01-0001: accepted, 30 frames" in out
    assert main(["replay", str(tmp_path / "nope.lcmlog"), "--fast", "--store", str(tmp_path / "x")]) == 1


def test_example_config_loads():
    r = subprocess.run([sys.executable, "-m", "egoguide.cli.main", "workstation", "check-config", "--config", str(EXAMPLE)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["ingest"]["urls"] == ["udp://?bind=0.0.0.0:7720"] and d["filters"]["blur_min_laplacian_var"] == 20.0


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_unit_verifies(tmp_path):
    text = UNIT.read_text()
    for want in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "StateDirectory=egoguide",
                 "NoNewPrivileges=yes", "ProtectSystem=strict", "workstation run --config"):
        assert want in text
    assert not verify_unit(UNIT, tmp_path)
