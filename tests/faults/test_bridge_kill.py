"""Issue 17: kill -9 of the robot bridge mid-trajectory, while ``egoguide deploy run`` (a process, on the
udpm bus in the private network namespace) keeps streaming commands.

The simulated arm runs inside the bridge process (``egoguide robot-bridge run --robot sim``), so the
kill takes the arm with it; systemd's ``Restart=`` starts a new bridge (a new arm, back at its home pose).
What a user relies on:

- the restarted bridge starts in its safe state: ``idle``, no command applied (``last_seq`` 0), and
  the arm does not move while it is so;
- nothing from before the restart moves it: the commands captured on the bus before the kill,
  replayed byte for byte (valid tags) at the new bridge, are refused (their deadlines have passed:
  ``stale``; after a fresh command from the same sender also by the replay window), so every command
  the new bridge applies is a fresh one (a sequence number above every one sent before the kill);
- it then follows the runner again (``tracking`` on the runner's fresh commands, the arm moves);
- the runner never stops: it counts the gap (ticks refused for a stale robot state) and resumes
  sending commands; SIGTERM ends it with status 0 and its stats."""

from __future__ import annotations

import json
import os
import re
import signal
import threading
import time

import lcm
import numpy as np
import pytest

from egoguide.hw.testing import EGOGUIDE, ServiceProcess, free_udp_port, wait_until
from egoguide.protocol import channels
from egoguide.protocol.auth import generate_key, load_key
from egoguide.protocol.messages import RobotState
from egoguide.protocol.transport.lcm import LcmTransport

pytestmark = [pytest.mark.faults, pytest.mark.lcm]


class Bus:
    """What a sniffer on the bus sees: RobotState (verified with the key), RobotCommand as raw bytes."""

    def __init__(self, url: str, key: bytes) -> None:
        self.states: list[tuple[float, int, RobotState]] = []  # (seen at, the bridge's epoch, state)
        self.commands: list[tuple[float, bytes]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.t = LcmTransport(url, key=key, sender="fault-sniffer", clock="bridge",
                              subscribe=re.escape(channels.ROBOT_STATE))
        self.raw = lcm.LCM(url)
        self.raw.subscribe(re.escape(channels.ROBOT_COMMAND), self._cmd)
        self._threads = [threading.Thread(target=self._states, daemon=True),
                         threading.Thread(target=self._raw, daemon=True)]
        for th in self._threads:
            th.start()

    def _cmd(self, channel: str, data: bytes) -> None:
        with self._lock:
            self.commands.append((time.monotonic(), bytes(data)))

    def _raw(self) -> None:
        while not self._stop.is_set():
            self.raw.handle_timeout(50)

    def _states(self) -> None:
        while not self._stop.is_set():
            for r in self.t.drain(0.05):
                if isinstance(r.msg, RobotState):
                    with self._lock:
                        self.states.append((time.monotonic(), r.env.epoch, r.msg))

    def states_since(self, t0: float) -> list[RobotState]:
        with self._lock:
            return [s for t, _, s in self.states if t >= t0]

    def epochs(self) -> set[int]:
        with self._lock:
            return {e for _, e, _ in self.states}

    def states_not_of(self, epochs: set[int]) -> list[RobotState]:
        """What the restarted bridge published (a new process: a new envelope epoch)."""
        with self._lock:
            return [s for _, e, s in self.states if e not in epochs]

    def commands_between(self, t0: float, t1: float) -> list[bytes]:
        with self._lock:
            return [d for t, d in self.commands if t0 <= t < t1]

    def replay(self, data: list[bytes]) -> None:
        for d in data:
            self.raw.publish(channels.ROBOT_COMMAND, d)

    def close(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(3)
        self.t.close()


def drain_notify(procs: list[ServiceProcess], stop: threading.Event) -> None:
    """Read the notify sockets all the time, as systemd does (a full one blocks sd_notify)."""
    while not stop.is_set():
        for p in procs:
            try:
                p.notify.receive()
            except OSError:
                pass
            del p.notify.lines[:-50]
        stop.wait(0.05)


def read_json(path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def test_kill_9_of_the_bridge_mid_trajectory_while_the_runner_streams(tmp_path):
    port = 20000 + (os.getpid() * 13) % 20000
    url = f"udpm://239.255.76.69:{port}?ttl=0"
    link = f"127.0.0.1:{free_udp_port()}"
    keyfile = tmp_path / "robot.key"
    generate_key(keyfile)
    key = load_key(keyfile)
    bridge_argv = EGOGUIDE + ["robot-bridge", "run", "--robot", "sim", "--lcm", url, "--key-file", str(keyfile),
                              "--sim-link", link, "--state-dir", str(tmp_path / "state")]
    cfg = tmp_path / "runner.toml"
    # a shared 2-core machine can starve a thread for 100 ms: lenient age limits (as the e2e test)
    cfg.write_text(f'[runner]\nlcm_url = "{url}"\nkey_file = "{keyfile}"\nmax_state_age_s = 0.5\n'
                   f'max_image_age_s = 0.5\ndeadline_s = 0.5\n')
    procs: list[ServiceProcess] = []
    stop = threading.Event()
    drainer = threading.Thread(target=drain_notify, args=(procs, stop), daemon=True)
    bus = Bus(url, key)
    try:
        first = ServiceProcess(bridge_argv, tmp_path, "bridge1")
        first.wait_ready(60)
        procs.append(first)
        runner = ServiceProcess([*EGOGUIDE, "deploy", "run", "--ckpt", "oracle", "--robot", "sim", "--config",
                                 str(cfg), "--sim-link", link], tmp_path, "runner", pipe_stdout=True)
        runner.wait_ready(60)
        procs.append(runner)
        drainer.start()
        t_start = time.monotonic()
        # the runner drives the first bridge: mid-trajectory
        assert wait_until(lambda: sum(s.mode == "tracking" for s in bus.states_since(t_start)) >= 10, 60), \
            runner.tail()
        time.sleep(1.5)  # mid-trajectory: the runner sends a chunk every other tick
        first.send_signal(signal.SIGKILL)
        first.proc.wait(30)
        t_kill = time.monotonic()
        time.sleep(0.3)  # what the sniffer had queued from the killed bridge
        old = bus.epochs()
        before = bus.commands_between(t_start, t_kill)
        seq_before = max(s.last_seq for s in bus.states_since(t_start))
        assert len(before) >= 3 and seq_before > 0, (len(before), seq_before)
        time.sleep(1.0)  # the gap: the runner streams into nothing
        assert runner.returncode is None, runner.tail()

        second = ServiceProcess(bridge_argv, tmp_path, "bridge2")  # systemd's Restart=
        second.wait_ready(60)
        procs.append(second)
        bus.replay(before[-20:])  # a replay of what was on the bus before the restart, valid tags and all
        assert wait_until(lambda: any(s.mode == "tracking" for s in bus.states_not_of(old)), 60), \
            (runner.tail(), second.tail())
        time.sleep(1.0)
        bus.replay(before[-20:])  # again, now that the runner's fresh commands are being applied
        # the new bridge's own count: every replayed command refused, whether by its deadline or seq
        status = tmp_path / "state" / "bridge-status.json"

        n = len(before[-20:])

        def refused_all() -> bool:
            d = read_json(status)
            if d is None:
                return False
            r = d["counters"]["refused"]
            return r.get("stale", 0) + r.get("out_of_order", 0) >= n and d["transport"]["replayed"] >= n

        # the first replay gets past the replay windows (a new process: nothing seen from that sender
        # yet, or sequence numbers within the reordering window) and is refused by the deadline check
        # (``stale``), or, if the runner's first fresh command came first, as ``out_of_order``; the
        # second is refused by the transport's replay window (duplicates)
        assert wait_until(refused_all, 30), read_json(status)
        d = read_json(status)
        print("restarted bridge refused:", d["counters"]["refused"], "transport replayed:", d["transport"]["replayed"])
        assert set(d["counters"]["refused"]) <= {"stale", "replayed", "out_of_order", "targets_in_past"}, d
        assert d["faults"] == [] and d["mode"] in ("tracking", "holding"), d

        after = bus.states_not_of(old)
        assert after, "no RobotState from the restarted bridge"
        # safe start: idle, nothing applied, the arm still
        assert after[0].mode == "idle" and after[0].last_seq == 0, after[0]
        idle = [s for s in after if s.last_seq == 0]
        assert all(s.mode == "idle" for s in idle), [s.mode for s in idle]
        p_idle = np.array([s.tcp_pose.position for s in idle])
        assert np.abs(p_idle - p_idle[0]).max() < 1e-6, "the arm moved before a command"
        # only fresh commands applied: none of the sequence numbers from before the kill
        applied = [s.last_seq for s in after if s.last_seq]
        assert applied and min(applied) > seq_before, (min(applied), seq_before)
        # and it follows the runner again: it tracks and the arm moves
        assert wait_until(lambda: np.linalg.norm(np.array(bus.states_not_of(old)[-1].tcp_pose.position)
                                                 - p_idle[0]) > 0.005, 30), "the arm did not follow the runner"

        # the runner kept running through it, counted the gap, and resumed
        assert runner.returncode is None, runner.tail()
        stop.set()
        drainer.join(5)
        assert runner.stop(timeout=30) == 0, runner.tail()
        stats = json.loads(runner.proc.stdout.read().strip().splitlines()[-1])
        print("runner:", stats)
        assert sum(stats["refused"].values()) > 0, stats  # the gap, counted
        assert stats["commands"] > len(before), stats  # and it resumed sending
        assert second.stop() == 0, second.tail()
    finally:
        stop.set()
        bus.close()
        for p in procs:
            p.close()

