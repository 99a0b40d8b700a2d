"""The runner and the bridge on different hosts, as two processes whose clocks differ by a known offset.

``egoguide robot-bridge run`` stamps robot states and reads target times on its host's monotonic clock;
``egoguide deploy run`` pretends its host's clock reads 250 ms ahead (``clock_offset_ms``, the runner
side: the sim robot stamps states with the bridge host's clock). The runner's wrist camera is a
``synthetic://`` device stamped on the runner's (shifted) clock, so its frame times must be converted
too; the egocentric camera is a ``sim://`` view of the bridge's world, on the bridge's clock already.

- ``bridge_clock = "sync"`` (the default): the runner syncs to the bridge's clock over the bus, every
  command is accepted and the targets' due times are where they should be (measured: the runner's
  offset estimate at each tick against the injected truth, which is exactly the error of the wrist
  frame's converted time and so of every target anchored to it).
- ``bridge_clock = "local"``, same offset: every robot state looks 250 ms old, the runner refuses every
  tick and nothing moves (and with the offset the other way the bridge refuses the commands as stale:
  tests/workstation/control/test_bridge_clock.py).
"""

from __future__ import annotations

import json
import os
import subprocess
import time

import numpy as np
import pytest

from egoguide.hw.testing import EGOGUIDE, ServiceProcess, free_udp_port, wait_until

INJECT_MS = 250.0


def _deploy(tmp_path, name: str, url: str, keyfile, link: str, extra: str, env) -> subprocess.CompletedProcess:
    cfg = tmp_path / f"{name}.toml"
    cfg.write_text(f'[runner]\nlcm_url = "{url}"\nkey_file = "{keyfile}"\nclock_offset_ms = {INJECT_MS}\n'
                   f'wrist_camera = "synthetic://?width=48&height=48&fps=20"\n'
                   f'store = "{tmp_path / name}"\n{extra}')
    return subprocess.run([*EGOGUIDE, "deploy", "run", "--ckpt", "oracle", "--robot", "sim", "--config", str(cfg),
                           "--sim-link", link, "--duration", "3"], env=env, capture_output=True, text=True,
                          timeout=90)


@pytest.mark.lcm
def test_a_runner_with_another_clock_drives_the_bridge_through_clock_sync(tmp_path):
    from egoguide.protocol.auth import generate_key
    from egoguide.workstation.control.rollout import load_rollout
    from egoguide.workstation.store import Store

    port = 20000 + (os.getpid() + 7) % 20000
    url = f"udpm://239.255.76.67:{port}?ttl=0"
    link = f"127.0.0.1:{free_udp_port()}"
    keyfile = tmp_path / "robot.key"
    generate_key(keyfile)
    env = {**os.environ}
    env.pop("NOTIFY_SOCKET", None)
    state = tmp_path / "bridge-state"
    bridge = ServiceProcess(EGOGUIDE + ["robot-bridge", "run", "--robot", "sim", "--lcm", url, "--key-file",
                                        str(keyfile), "--sim-link", link, "--state-dir", str(state)],
                            tmp_path, "bridge")

    def bridge_counters() -> dict:
        return json.loads((state / "bridge-status.json").read_text())["counters"]

    try:
        bridge.wait_ready()
        assert wait_until(lambda: (state / "bridge-status.json").exists(), 10.0)

        # 1. Through clock sync (the default): accepted, on time.
        run = _deploy(tmp_path, "sync", url, keyfile, link, "", env)
        assert run.returncode == 0, run.stderr[-3000:]
        stats = json.loads(run.stdout.strip().splitlines()[-1])
        assert stats["ticks"] == 30 and stats["commands"] >= 20, stats
        assert not stats["refused"], stats  # no stale state, no stale frame: both clocks converted
        clock = stats["clock"]
        assert clock["mode"] == "sync" and clock["synced"] and clock["injected_offset_ns"] == 250_000_000
        assert clock["replies"] >= 5 and clock["foreign_replies"] == 0
        time.sleep(1.5)  # the bridge writes its status every second
        c = bridge_counters()
        assert c["accepted"] == stats["commands"] + 1 and not c["refused"], c  # + the stop on exit
        assert c["time_sync"] >= clock["replies"]
        # The targets' due times: each tick's wrist frame was converted with the estimate then, so a
        # target's error on the bridge clock is that estimate minus the truth (bridge - runner = -250 ms).
        st = Store(tmp_path / "sync", readonly=True)
        (row,) = st.catalog.episodes()
        ro = load_rollout(st, row.id)
        offs = np.array([t["clock_offset_ns"] for t in ro.ticks if t["seq"]], dtype=np.float64)
        ro.episode.close()
        st.close()
        assert offs.size >= 20
        err_ms = np.abs(offs + INJECT_MS * 1e6) / 1e6
        p50, p99 = np.percentile(err_ms, [50, 99])
        print(f"cross-host target timing error: p50 {p50 * 1e3:.1f} us, p99 {p99 * 1e3:.1f} us, "
              f"max {err_ms.max() * 1e3:.1f} us over {offs.size} commands; uncertainty "
              f"{clock['uncertainty_ns'] / 1e3:.1f} us, min rtt {clock['min_rtt_ns'] / 1e3:.1f} us")
        # what a user needs: targets land within a couple of ms of where they should (loopback udpm on
        # a loaded 2-core box: the estimate is typically tens of microseconds off)
        assert err_ms.max() < 2.0, err_ms

        # 2. The same run on the runner's own clock: every robot state looks 250 ms old; nothing is sent.
        before = bridge_counters()["accepted"]
        run = _deploy(tmp_path, "local", url, keyfile, link, 'bridge_clock = "local"\n', env)
        assert run.returncode == 0, run.stderr[-3000:]
        stats = json.loads(run.stdout.strip().splitlines()[-1])
        assert stats["commands"] == 0 and stats["refused"].get("state", 0) >= 25, stats
        assert stats["clock"]["mode"] == "local"
        time.sleep(1.5)
        assert bridge_counters()["accepted"] == before + 1  # only its stop on exit
        assert bridge.stop() == 0, bridge.tail()
    finally:
        bridge.close()
