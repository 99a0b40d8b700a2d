"""``egoguide edge run`` and ``egoguide emulate rig`` as real processes: sd_notify READY/WATCHDOG/
STATUS/STOPPING on a real notify socket, clean SIGTERM shutdown, config errors, the systemd unit,
and the emulated rig streaming EdgeFrames a listener decodes."""

from __future__ import annotations

import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

from egoguide.edge.config import ConfigError, load_config
from egoguide.hw.testing import (
    EGOGUIDE,
    RigPorts,
    ServiceProcess,
    edge_config,
    free_udp_port,
    verify_unit,
    write_toml,
)
from egoguide.protocol import DeviceStatus, EdgeFrame, Missing
from egoguide.protocol.transport import open_transport

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "deploy" / "systemd" / "egoguide-edge.service"
EXAMPLE = ROOT / "deploy" / "edge.example.toml"


def test_example_config_loads_and_documents_every_key():
    cfg = load_config(EXAMPLE)
    text = EXAMPLE.read_text()
    import dataclasses

    for section in ("edge", "camera", "encoder", "headset", "workstation", "merge"):
        assert f"[{section}]" in text
        for f in dataclasses.fields(getattr(cfg, section)):
            assert f"\n{f.name} = " in text, f"{section}.{f.name} is not documented in the example"


@pytest.mark.parametrize("body, msg", [
    ("[camera]\nquality = 80\n", r"edge\.toml: \[camera\] unknown key 'quality'"),
    ("[cameras]\n", r"unknown table \[cameras\]"),
    ("[encoder]\nrate_hz = 'fast'\n", "rate_hz must be a number"),
    ("[encoder]\nrate_hz = 20\n", "100..2000"),
    ("[camera]\nresize = '320by240'\n", "WxH"),
    ("[headset]\nbind = 'nowhere'\n", "HOST:PORT"),
    ("[merge]\npair_window_ms = -1\n", "non-negative"),
    ("[merge]\nmerge_delay_ms = 5000\n", "at most 1000"),
    ("[merge]\nmax_queue = 0\n", "1..1024"),
    ("[merge]\nearly_release = 'yes'\n", "early_release must be true or false"),
    ("not toml [", "not valid TOML"),
])
def test_config_errors_are_clear(tmp_path, body, msg):
    p = tmp_path / "edge.toml"
    p.write_text(body)
    with pytest.raises(ConfigError, match=msg):
        load_config(p)


def test_the_removed_max_wait_ms_is_an_unknown_key(tmp_path):
    p = tmp_path / "edge.toml"
    p.write_text("[merge]\nmax_wait_ms = 0.0\n")
    with pytest.raises(ConfigError, match=r"\[merge\] unknown key 'max_wait_ms'") as e:
        load_config(p)
    assert e.value.file == str(p) and e.value.key == "merge.max_wait_ms"


def test_edge_run_with_a_bad_config_exits_2(tmp_path):
    p = tmp_path / "edge.toml"
    p.write_text("[camera]\nquality = 80\n")
    r = subprocess.run(EGOGUIDE + ["edge", "run", "--config", str(p)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "unknown key 'quality'" in r.stderr
    r = subprocess.run(EGOGUIDE + ["edge", "run", "--config", str(tmp_path / "none.toml")], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "no such config file" in r.stderr


def test_edge_service_under_a_notify_socket(tmp_path):
    """READY=1 once up, WATCHDOG=1 from the loop, readable STATUS=, STOPPING=1 and exit 0 on SIGTERM;
    no headset, no encoder device: it runs anyway and says so."""
    ports = RigPorts.free()
    cfg = write_toml(tmp_path / "edge.toml", edge_config(
        ports, encoder={"device": f"serial://{tmp_path}/no-such-tty", "calibration": ""},
        edge={"ready_timeout_s": 2.0}))
    listener = open_transport(f"udp://?bind=127.0.0.1:{ports.workstation}")
    edge = ServiceProcess(EGOGUIDE + ["edge", "run", "--config", str(cfg)], tmp_path, "edge",
                          watchdog_usec=1_000_000)
    try:
        edge.wait_ready(15)
        edge.wait_for("STATUS=", 5)
        edge.wait_for("WATCHDOG=1", 5)
        statuses = [ln for ln in edge.notify.lines if ln.startswith("STATUS=")]
        assert "encoder down" in " ".join(statuses) or "encoder starting" in " ".join(statuses)
        frames = [r.msg for r in listener.drain(1.0) if isinstance(r.msg, EdgeFrame)]
        assert len(frames) >= 10
        assert all(f.missing & Missing.GRIPPER and f.missing & Missing.HEADSET_UNSYNCED for f in frames)
        assert all(f.wrist_image is not None for f in frames)
        assert edge.stop() == 0, edge.tail()
        edge.wait_for("STOPPING=1", 1)
        assert "received SIGTERM" in edge.output()
    finally:
        edge.close()
        listener.close()


def test_emulated_rig_streams_frames_a_listener_decodes(tmp_path):
    ws = free_udp_port()
    listener = open_transport(f"udp://?bind=127.0.0.1:{ws}")
    # Head images at 36 Hz (every other packet): a frame's nearest image is often the one after it, which
    # the default merge delay waits for (merged at once, about a fifth of the frames had none).
    rig = ServiceProcess(EGOGUIDE + ["emulate", "rig", "--ports", "auto", "--dir", str(tmp_path / "rig"),
                                     "--workstation", f"127.0.0.1:{ws}", "--camera",
                                     "synthetic://?width=320&height=240&fps=20", "--recording", "on",
                                     "--headset-args", "--head-image-hz 36"], tmp_path, "rig")
    try:
        rig.wait_ready(15)
        frames: list[EdgeFrame] = []
        status: list[DeviceStatus] = []
        # 60 good frames (3 s), not 20: the share of frames with a head image is a rate, and on a loaded
        # machine a second of starved emulator threads must not decide it
        end = time.monotonic() + 40
        while time.monotonic() < end and (len([f for f in frames if f.missing == 0]) < 60 or not status):
            r = listener.recv(timeout=0.5)
            if r is None:
                continue
            if isinstance(r.msg, EdgeFrame):
                frames.append(r.msg)
            elif isinstance(r.msg, DeviceStatus):
                status.append(r.msg)
        good = [f for f in frames if f.missing == 0]
        assert len(good) >= 20, [Missing(f.missing).names() for f in frames[-5:]]
        synced = [f for f in frames if not f.missing & Missing.CLOCK_UNSYNCED]
        with_img = [f for f in synced if f.head_image is not None]
        assert len(with_img) >= 0.9 * len(synced), [Missing(f.missing).names() for f in synced]
        assert all(abs(f.head_image_t_ns - f.t_ns) <= 20e6 for f in with_img)
        assert [f.index for f in frames] == sorted(f.index for f in frames)
        f = good[-1]
        assert f.wrist_image.width == 320 and f.head_image is not None and f.recording
        assert 0.0 <= f.gripper_width_m <= 0.09 and f.task == "pick and place"
        assert abs(f.clock_offset_ns - 250e6) < 3e6  # the rig's default headset offset, estimated
        assert {d.name for d in status[-1].devices} >= {"camera", "encoder", "headset"}
        assert rig.stop(signal.SIGINT, 30) == 0, rig.tail() + (tmp_path / "rig" / "edge.log").read_text()
        assert f"EdgeFrames + DeviceStatus -> udp 127.0.0.1:{ws}" in rig.output()
    finally:
        rig.close()
        listener.close()


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_unit_verifies(tmp_path):
    text = UNIT.read_text()
    for want in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "StateDirectory=",
                 "SupplementaryGroups=dialout i2c video", "DeviceAllow=char-ttyACM rw", "DeviceAllow=char-i2c rw",
                 "DeviceAllow=char-video4linux rw", "edge run --config"):
        assert want in text
    # PrivateDevices= would hide the serial, I²C and video devices
    assert not any(line.startswith("PrivateDevices=") for line in text.splitlines())
    assert not verify_unit(UNIT, tmp_path)
