"""The runner in real time: the robot bridge in its own thread drives the simulated arm and publishes the
world on the sim link; the runner's wrist and egocentric cameras are ``sim://`` devices that receive it
over loopback UDP and render it (the camera path a real rig uses), its robot states and commands travel
LCM with HMAC tags. And ``egoguide deploy run`` as a process against ``egoguide robot-bridge run`` on the
udpm bus (inside the private network namespace)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import threading
import time

import lcm
import numpy as np
import pytest

from egoguide.hw.testing import EGOGUIDE, ServiceProcess, free_udp_port, wait_until
from egoguide.protocol import channels
from egoguide.protocol.auth import generate_key
from egoguide.protocol.transport.lcm import LcmTransport
from egoguide.sim.oracle import OraclePolicy
from egoguide.sim.robot import SimRobot, ego_calibration
from egoguide.workstation.control.bridge import BridgeConfig, RobotBridge
from egoguide.workstation.control.clock import RealClock
from egoguide.workstation.control.runner import PolicyRunner, RunnerConfig
from egoguide.workstation.control.sources import StreamFeed

KEY = bytes(range(32))


def test_runner_in_real_time_with_sim_cameras_over_the_sim_link():
    port = free_udp_port()
    shared = lcm.LCM("memq://")
    bt = LcmTransport("memq://", lc=shared, key=KEY, sender="robot-bridge", clock="bridge",
                      subscribe=re.escape(channels.ROBOT_COMMAND))
    rt = LcmTransport("memq://", lc=shared, key=KEY, sender="policy-runner", clock="bridge",
                      subscribe=re.escape(channels.ROBOT_STATE))
    robot = SimRobot({"control_hz": 100.0, "cameras": [], "seed": 2, "link": f"127.0.0.1:{port}"})
    bridge = RobotBridge(robot, bt, BridgeConfig(hold_after_s=0.5, stop_after_s=0.6),
                         keyed=True)
    bridge.start()
    stop = threading.Event()
    th = threading.Thread(target=bridge.run, kwargs={"should_stop": stop.is_set}, daemon=True)
    th.start()
    base = f"sim://127.0.0.1:{port}?width=32&height=32&fps=20&wait=3"
    wrist = StreamFeed(base + "&camera=wrist", "wrist")
    ego = StreamFeed(base + "&camera=ego", "ego")
    try:
        p0 = np.array(robot.get_state().tcp_pose.position)
        policy = OraclePolicy(lambda: robot.world, lock=robot.lock, max_speed_m_s=0.25)
        runner = PolicyRunner(policy, rt, RealClock(), wrist, ego, np.asarray(ego_calibration().T_ref_cam),
                              # a shared 2-core machine can starve any thread for 100 ms: lenient age
                              # limits here (the stale checks themselves are tested in lockstep)
                              RunnerConfig(task="pick_cube", max_state_age_s=0.5, max_image_age_s=0.5,
                                           deadline_s=0.5))
        assert wait_until(lambda: wrist.latest() is not None, 5.0)  # the cameras' first frames
        runner.run(max_ticks=20)
        runner.finish()
        time.sleep(0.05)
        c = runner.counters
        assert c.ticks + c.skipped_ticks == 20 and c.commands >= 10, runner.status_line()
        assert bridge.counters.accepted == c.commands + 1 and bridge.refused_total() == 0  # + the stop
        assert bridge.mode == "stopped"
        # the frames the policy saw came from the world the bridge drives, stamped by the world's clock
        f = wrist.latest()
        assert f.rgb.shape == (32, 32, 3) and abs(time.monotonic_ns() - f.t_ns) < 1e9
        assert np.linalg.norm(np.array(robot.get_state().tcp_pose.position) - p0) > 0.01
        # absolute deadlines: every tick is scheduled on the 10 Hz grid of the first, whatever each took
        sched = np.array([t.t_sched_ns for t in runner.ticks]) - runner.ticks[0].t_sched_ns
        assert np.all(sched % 100_000_000 == 0) and sched[-1] == 1_900_000_000
    finally:
        wrist.close()
        ego.close()
        stop.set()
        th.join(3)
        bridge.close()
        bt.close()
        rt.close()


@pytest.mark.lcm
def test_deploy_run_process_drives_the_bridge_process_over_udpm(tmp_path):
    port = 20000 + os.getpid() % 20000
    url = f"udpm://239.255.76.67:{port}?ttl=0"
    link = f"127.0.0.1:{free_udp_port()}"
    keyfile = tmp_path / "robot.key"
    generate_key(keyfile)
    env = {**os.environ}
    env.pop("NOTIFY_SOCKET", None)
    bridge = ServiceProcess(EGOGUIDE + ["robot-bridge", "run", "--robot", "sim", "--lcm", url, "--key-file",
                                        str(keyfile), "--sim-link", link], tmp_path, "bridge")
    try:
        bridge.wait_ready()
        cfg = tmp_path / "runner.toml"
        cfg.write_text(f'[runner]\nlcm_url = "{url}"\nkey_file = "{keyfile}"\n'
                       f'store = "{tmp_path / "rollouts"}"\n')
        run = subprocess.run([*EGOGUIDE, "deploy", "run", "--ckpt", "oracle",
                              "--robot", "sim", "--config", str(cfg), "--sim-link", link, "--duration", "3"],
                             env=env, capture_output=True, text=True, timeout=60)
        assert run.returncode == 0, run.stderr[-2000:]
        stats = json.loads(run.stdout.strip().splitlines()[-1])
        assert stats["commands"] >= 20 and stats["ticks"] == 30
        from egoguide.workstation.store import Store

        st = Store(tmp_path / "rollouts", readonly=True)
        rows = st.catalog.episodes()
        assert len(rows) == 1 and rows[0].frames >= 20 and rows[0].task == "pick_cube"  # the bridge's task
        st.close()
        assert bridge.stop() == 0, bridge.tail()
    finally:
        bridge.close()
    err = bridge.output()
    assert "refused" not in err or "0 refused" in err
