"""``egoguide edge run`` and ``egoguide emulate rig`` as real processes: sd_notify READY/WATCHDOG/
STATUS/STOPPING on a real notify socket, clean SIGTERM shutdown, config errors, the systemd unit,
and the emulated rig streaming EdgeFrames a listener decodes."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from egoguide.edge.config import ConfigError, load_config
from egoguide.protocol import DeviceStatus, EdgeFrame, Missing
from egoguide.protocol.transport import open_transport

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "deploy" / "systemd" / "egoguide-edge.service"
EXAMPLE = ROOT / "deploy" / "edge.example.toml"
EGO = [sys.executable, "-m", "egoguide.cli.main"]


def free_ports(n):
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def test_example_config_loads_and_documents_every_key():
    cfg = load_config(EXAMPLE)
    text = EXAMPLE.read_text()
    import dataclasses

    for section in ("edge", "camera", "encoder", "headset", "workstation", "merge"):
        assert f"[{section}]" in text
        for f in dataclasses.fields(getattr(cfg, section)):
            assert f"\n{f.name} = " in text, f"{section}.{f.name} is not documented in the example"


@pytest.mark.parametrize("body, msg", [
    ("[camera]\nquality = 80\n", "unknown key"),
    ("[cameras]\n", "unknown section"),
    ("[encoder]\nrate_hz = 'fast'\n", "must be float"),
    ("[encoder]\nrate_hz = 20\n", "100..2000"),
    ("[camera]\nresize = '320by240'\n", "WxH"),
    ("[headset]\nbind = 'nowhere'\n", "HOST:PORT"),
    ("[merge]\npair_window_ms = -1\n", "non-negative"),
    ("[merge]\nmerge_delay_ms = 5000\n", "at most 1000"),
    ("[merge]\nmax_queue = 0\n", "1..1024"),
    ("[merge]\nearly_release = 'yes'\n", "must be bool"),
    ("not toml [", "not valid TOML"),
])
def test_config_errors_are_clear(tmp_path, body, msg):
    p = tmp_path / "edge.toml"
    p.write_text(body)
    with pytest.raises(ConfigError, match=msg):
        load_config(p)


def test_the_obsolete_max_wait_ms_is_read_with_a_warning(tmp_path, caplog):
    p = tmp_path / "edge.toml"
    p.write_text("[merge]\nmax_wait_ms = 0.0\n")  # "never wait": merge at once, as before
    assert load_config(p).merge.merge_delay_ms == 0.0
    assert "max_wait_ms is obsolete" in caplog.text
    p.write_text("[merge]\nmax_wait_ms = 12.0\n")  # the merge delay covers what it waited for
    assert load_config(p).merge.merge_delay_ms == 60.0
    p.write_text("[merge]\nmax_wait_ms = 0.0\nmerge_delay_ms = 30.0\n")
    assert load_config(p).merge.merge_delay_ms == 30.0


def test_edge_run_with_a_bad_config_exits_2(tmp_path):
    p = tmp_path / "edge.toml"
    p.write_text("[camera]\nquality = 80\n")
    r = subprocess.run(EGO + ["edge", "run", "--config", str(p)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "unknown key(s) quality" in r.stderr
    r = subprocess.run(EGO + ["edge", "run", "--config", str(tmp_path / "none.toml")], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "no such config file" in r.stderr


def test_edge_service_under_a_notify_socket(tmp_path):
    """READY=1 once up, WATCHDOG=1 from the loop, readable STATUS=, STOPPING=1 and exit 0 on SIGTERM;
    no headset, no encoder device: it runs anyway and says so."""
    hs, ctrl, ws, ex = free_ports(4)
    cfg = tmp_path / "edge.toml"
    cfg.write_text(f"""
[edge]
ready_timeout_s = 2.0
[camera]
device = "synthetic://?width=160&height=120&fps=20"
[encoder]
device = "serial://{tmp_path}/no-such-tty"
calibration = ""
[headset]
bind = "127.0.0.1:{hs}"
exumi_bind = "127.0.0.1:{ex}"
[workstation]
url = "udp://127.0.0.1:{ws}?bind=127.0.0.1:{ctrl}"
""")
    sock_path = str(tmp_path / "notify.sock")
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ns.bind(sock_path)
    ns.settimeout(10)
    listener = open_transport(f"udp://?bind=127.0.0.1:{ws}")
    env = dict(os.environ, NOTIFY_SOCKET=sock_path, WATCHDOG_USEC="1000000")
    for k in ("WATCHDOG_PID", "INVOCATION_ID", "JOURNAL_STREAM"):  # log to stderr, where we read it
        env.pop(k, None)
    p = subprocess.Popen(EGO + ["edge", "run", "--config", str(cfg)], env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        msgs = []
        end = time.monotonic() + 15
        while time.monotonic() < end and not any(m.startswith("READY=1") for m in msgs):
            msgs.append(ns.recv(4096).decode())
        ready = next(m for m in msgs if m.startswith("READY=1"))
        assert "STATUS=" in ready
        got_wd = False
        statuses = []
        end = time.monotonic() + 5
        while time.monotonic() < end and not (got_wd and statuses):
            m = ns.recv(4096).decode()
            got_wd |= m == "WATCHDOG=1"
            if m.startswith("STATUS="):
                statuses.append(m)
        assert got_wd and statuses
        assert "encoder down" in " ".join(statuses) or "encoder starting" in " ".join(statuses)
        frames = [r.msg for r in listener.drain(1.0) if isinstance(r.msg, EdgeFrame)]
        assert len(frames) >= 10
        assert all(f.missing & Missing.GRIPPER and f.missing & Missing.HEADSET_UNSYNCED for f in frames)
        assert all(f.wrist_image is not None for f in frames)
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=15)
        assert p.returncode == 0, err
        ns.settimeout(1)
        rest = []
        try:
            while True:
                rest.append(ns.recv(4096).decode())
        except TimeoutError:
            pass
        assert any(m.startswith("STOPPING=1") for m in rest)
        assert "received SIGTERM" in err
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
        ns.close()
        listener.close()


def test_emulated_rig_streams_frames_a_listener_decodes(tmp_path):
    (ws,) = free_ports(1)
    listener = open_transport(f"udp://?bind=127.0.0.1:{ws}")
    # Head images at 36 Hz (every other packet): a frame's nearest image is often the one after it, which
    # the default merge delay waits for (merged at once, about a fifth of the frames had none).
    rig = subprocess.Popen(EGO + ["emulate", "rig", "--ports", "auto", "--dir", str(tmp_path / "rig"),
                                  "--workstation", f"127.0.0.1:{ws}", "--camera",
                                  "synthetic://?width=320&height=240&fps=20", "--recording", "on",
                                  "--headset-args", "--head-image-hz 36"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        frames: list[EdgeFrame] = []
        status: list[DeviceStatus] = []
        end = time.monotonic() + 25
        while time.monotonic() < end and (len([f for f in frames if f.missing == 0]) < 20 or not status):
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
        rig.send_signal(signal.SIGINT)
        out, err = rig.communicate(timeout=30)
        assert rig.returncode == 0, err + (tmp_path / "rig" / "edge.log").read_text()
        assert f"EdgeFrames + DeviceStatus -> udp 127.0.0.1:{ws}" in out
    finally:
        if rig.poll() is None:
            rig.kill()
            rig.communicate()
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
    exe = Path(sys.executable).with_name("egoguide")  # verify insists that ExecStart exists
    unit = tmp_path / UNIT.name
    unit.write_text(text.replace("/opt/egoguide/.venv/bin/egoguide", str(exe)))
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60,
                       cwd=tmp_path)
    problems = [x for x in r.stderr.splitlines() if UNIT.name in x or "Unknown" in x]
    assert r.returncode == 0 and not problems, r.stderr
