"""Deployment benchmarks (issue 8): what the robot bridge adds between the policy runner and the arm.

    .venv/bin/python benchmarks/deploy.py                 # memq (in-process LCM)
    scripts/netns .venv/bin/python benchmarks/deploy.py   # also LCM udpm inside the private namespace
    .venv/bin/python benchmarks/deploy.py --quick         # fewer trials
    .venv/bin/python benchmarks/deploy.py --only watchdog

Figures, one function each (``FIGURES``), each returning a dict stored under its name in
benchmarks/results/deploy.json (figures not run keep their previous entry, so other parts of the
deployment add theirs the same way):

- ``watchdog``: when the runner stops sending (10 Hz commands), how long until the bridge holds and
  until it stops the simulated arm, measured from the last command's send time; the requirement is
  two command periods + 50 ms (250 ms). Also checks the arm really stops (drift after the stop).
- ``latency``: runner ``send`` of a RobotCommand -> the bridge's first ``send_target`` to the robot
  carrying that command's trajectory; split into the bus (send -> receive, the baseline measured side
  by side on the same messages) and the bridge (receive -> setpoint: validation, clipping and the
  wait for the next control cycle), with the per-command processing time in the bridge.
- ``bridge_loop``: the bridge's own control-loop period at 100 Hz (jitter p99).
- ``runner_loop`` / ``runner_loop_policy``: the policy runner's 10 Hz loop (absolute deadlines) with
  ``sim://`` cameras, driven by the scripted oracle / by a learned Wrist-Only policy (the quick
  paper-tables size, or ``EGOGUIDE_BENCH_CKPT=run/folder``): period, its error (goal: p99 <= 5 ms),
  lateness against the deadline, the work per tick, the policy's inference time.
- ``policy_to_robot``: policy output -> the bridge's first setpoint to the arm for that command, split
  into runner (schedule, encode, send), bus and bridge (checks, clipping, waiting for its cycle).

The bridge runs in a thread of this process driving the simulated world's arm, as in the tests; the
bus is real LCM (memq in-process, or udpm multicast on loopback inside the namespace).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import lcm
import numpy as np

from egoguide.hw.testing import free_udp_port, wait_until
from egoguide.protocol import channels
from egoguide.protocol.messages import RobotCommand, RobotTarget
from egoguide.protocol.transport.lcm import LcmTransport
from egoguide.protocol.types import Pose
from egoguide.sim.robot import SimRobot
from egoguide.workstation.control.bridge import BridgeConfig, RobotBridge

RESULTS = Path(__file__).resolve().parent / "results" / "deploy.json"
KEY = bytes(range(32))
PERIOD_S = 0.1  # the policy runner's 10 Hz
MS = 1e6


def pct(xs: list[float] | np.ndarray, q: float) -> float:
    return float(np.percentile(np.asarray(xs, dtype=float), q)) if len(xs) else float("nan")


def summary(xs: list[float]) -> dict[str, float]:
    return {"n": len(xs), "p50": pct(xs, 50), "p99": pct(xs, 99), "max": float(max(xs)) if xs else float("nan"),
            "mean": float(np.mean(xs)) if xs else float("nan")}


class Harness:
    """A keyed bridge (sim robot, 100 Hz) in a thread, and a runner transport, on one LCM URL."""

    def __init__(self, url: str, config: BridgeConfig | None = None) -> None:
        shared = lcm.LCM(url) if url.startswith("memq") else None
        self.bt = LcmTransport(url, lc=shared, key=KEY, sender="robot-bridge", clock="bridge",
                               subscribe=re.escape(channels.ROBOT_COMMAND))
        self.rt = LcmTransport(url, lc=shared, key=KEY, sender="policy-runner", clock="bridge",
                               subscribe=None)
        self.robot = SimRobot({"control_hz": 100.0, "cameras": []})
        self.bridge = RobotBridge(self.robot, self.bt, config or BridgeConfig(), keyed=True)
        self.bridge.start()
        self.q = self.robot.get_state().tcp_pose.orientation
        self.seq = 0
        self._stop = False
        self.thread = threading.Thread(target=self.bridge.run, kwargs={"should_stop": lambda: self._stop},
                                       daemon=True)

    def __enter__(self) -> Harness:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop = True
        self.thread.join(5)
        self.bridge.close()
        self.bt.close()
        self.rt.close()

    def send_chunk(self, start: np.ndarray, step: np.ndarray, k0: int, horizon: int = 4) -> int:
        """One runner step: ``horizon`` targets PERIOD_S apart along ``step``. Returns the send time."""
        now = time.monotonic_ns()
        self.seq += 1
        tg = [RobotTarget(now + int((i + 1) * PERIOD_S * 1e9), Pose(tuple(start + step * (k0 + i + 1)), self.q), 0.04)
              for i in range(horizon)]
        self.rt.send(RobotCommand(self.seq, tg, now + int(3 * PERIOD_S * 1e9)))
        return now

    def pos(self) -> np.ndarray:
        return np.array(self.robot.get_state().tcp_pose.position)


# -- figures ---------------------------------------------------------------------------------------------
def fig_watchdog(url: str, trials: int) -> dict[str, Any]:
    hold_ms, stop_ms, drift_mm, stop_after_recv_ms = [], [], [], []
    with Harness(url) as h:
        b = h.bridge
        for trial in range(trials):
            start = h.pos()
            step = np.array([0.002, 0.001 * (1 if trial % 2 else -1), 0.0])
            last = 0
            for k in range(5):
                last = h.send_chunk(start, step, k)
                time.sleep(PERIOD_S)
            if not wait_until(lambda b=b: b.mode == "stopped", 2.0, step=0.001):
                raise RuntimeError(f"trial {trial}: the watchdog did not stop the arm: {b.status_line()}")
            hold_ms.append((b.held_at_ns - last) / MS)
            stop_ms.append((b.stopped_at_ns - last) / MS)
            stop_after_recv_ms.append((b.stopped_at_ns - b.last_cmd_ns) / MS)
            a = h.pos()
            time.sleep(0.05)
            drift_mm.append(float(np.linalg.norm(h.pos() - a)) * 1e3)
    bound = 2 * PERIOD_S * 1e3 + 50
    return {
        "trials": trials, "command_period_ms": PERIOD_S * 1e3, "bound_ms": bound,
        "hold_after_ms": BridgeConfig().hold_after_s * 1e3, "stop_after_ms": BridgeConfig().stop_after_s * 1e3,
        "hold_from_last_send_ms": summary(hold_ms), "stop_from_last_send_ms": summary(stop_ms),
        "stop_from_last_receive_ms": summary(stop_after_recv_ms),
        "within_bound": sum(x <= bound for x in stop_ms), "drift_after_stop_mm_max": max(drift_mm),
    }


def fig_latency(url: str, commands: int) -> dict[str, Any]:
    bus_ms, total_ms, handle_us = [], [], []
    with Harness(url, BridgeConfig(hold_after_s=1.0, stop_after_s=1.2)) as h:
        b = h.bridge
        sent: dict[int, int] = {}
        first_setpoint: dict[int, int] = {}
        received: dict[int, int] = {}

        def on_setpoint(now: int, sp: Any) -> None:  # runs in the bridge thread, per send_target
            first_setpoint.setdefault(b.last_seq, now)

        b.on_setpoint = on_setpoint
        inner = b.handle

        def timed_handle(r: Any, now_ns: int | None = None) -> bool:
            t0 = time.perf_counter_ns()
            ok = inner(r, now_ns)
            handle_us.append((time.perf_counter_ns() - t0) / 1e3)
            if ok:
                received[r.msg.seq] = r.recv_t_ns
            return ok

        b.handle = timed_handle  # type: ignore[method-assign]
        start = h.pos()
        for k in range(commands):
            step = np.array([0.001 * (1 if (k // 20) % 2 == 0 else -1), 0.0, 0.0])
            t = h.send_chunk(start, step, k % 20)
            sent[h.seq] = t
            time.sleep(PERIOD_S)
        time.sleep(0.05)
        for seq, t in sent.items():
            if seq in received and seq in first_setpoint:
                bus_ms.append((received[seq] - t) / MS)
                total_ms.append((first_setpoint[seq] - t) / MS)
        refused = b.refused_total()
    bridge_ms = [a - c for a, c in zip(total_ms, bus_ms, strict=True)]
    return {
        "commands": commands, "matched": len(total_ms), "refused": refused, "control_hz": 100.0,
        "bus_send_to_receive_ms": summary(bus_ms), "bridge_receive_to_setpoint_ms": summary(bridge_ms),
        "send_to_setpoint_ms": summary(total_ms), "handle_us": summary(handle_us),
        "ratio_total_to_bus_p50": (pct(total_ms, 50) / pct(bus_ms, 50)) if bus_ms else float("nan"),
    }


def fig_bridge_loop(url: str, seconds: float) -> dict[str, Any]:
    with Harness(url, BridgeConfig(hold_after_s=1.0, stop_after_s=1.2)) as h:
        b = h.bridge
        starts: list[int] = []
        inner = b.step

        def timed_step(now_ns: int | None = None) -> None:
            starts.append(time.monotonic_ns() if now_ns is None else now_ns)
            inner(now_ns)

        b.step = timed_step  # type: ignore[method-assign]
        start = h.pos()
        t_end = time.monotonic() + seconds
        k = 0
        while time.monotonic() < t_end:  # keep it tracking, as in deployment
            h.send_chunk(start, np.array([0.0005 * (1 if (k // 20) % 2 == 0 else -1), 0.0, 0.0]), k % 20)
            k += 1
            time.sleep(PERIOD_S)
    periods = np.diff(np.array(starts)) / MS
    periods = periods[5:]  # skip the start-up
    err = np.abs(periods - 10.0)
    return {"control_hz": 100.0, "cycles": int(len(periods)), "period_ms": summary(list(periods)),
            "abs_error_ms": summary(list(err)), "overruns": b.counters.overruns}


# -- runner figures (the policy runner's own loop against the bridge) -----------------------------------
class RunnerHarness:
    """The bridge (sim arm, 100 Hz, keyed) in a thread publishing the world on the sim link, and the
    policy runner in this thread: ``sim://`` wrist and ego cameras over loopback UDP, the scripted oracle
    (or ``ckpt``) as the policy, robot states and commands on ``url``. Everything a deployment has except
    a physical arm and camera."""

    def __init__(self, url: str, ckpt: str = "oracle", size: int = 64) -> None:
        from egoguide.sim.robot import ego_calibration
        from egoguide.workstation.control.clock import RealClock
        from egoguide.workstation.control.runner import PolicyRunner, RunnerConfig
        from egoguide.workstation.control.sources import StreamFeed

        port = free_udp_port()
        shared = lcm.LCM(url) if url.startswith("memq") else None
        self.bt = LcmTransport(url, lc=shared, key=KEY, sender="robot-bridge", clock="bridge",
                               subscribe=re.escape(channels.ROBOT_COMMAND))
        self.rt = LcmTransport(url, lc=shared, key=KEY, sender="policy-runner", clock="bridge",
                               subscribe=re.escape(channels.ROBOT_STATE))
        self.robot = SimRobot({"control_hz": 100.0, "cameras": [], "seed": 3, "link": f"127.0.0.1:{port}"})
        self.bridge = RobotBridge(self.robot, self.bt, BridgeConfig(), keyed=True)
        self.bridge.start()
        self._stop = False
        self.thread = threading.Thread(target=self.bridge.run, kwargs={"should_stop": lambda: self._stop},
                                       daemon=True)
        base = f"sim://127.0.0.1:{port}?width={size}&height={size}&fps=20&wait=5"
        self.thread.start()
        self.wrist = StreamFeed(base + "&camera=wrist", "wrist")
        self.ego = StreamFeed(base + "&camera=ego", "ego")
        if ckpt == "oracle":
            from egoguide.sim.oracle import OraclePolicy

            policy: Any = OraclePolicy(lambda: self.robot.world, lock=self.robot.lock, max_speed_m_s=0.25)
        else:
            import torch

            from egoguide.workstation.policy import load_policy

            torch.set_num_threads(1)
            policy = load_policy(ckpt)
        self.runner = PolicyRunner(policy, self.rt, RealClock(), self.wrist, self.ego,
                                   np.asarray(ego_calibration().T_ref_cam), RunnerConfig(task="pick_cube"))
        wait_until(lambda: self.wrist.latest() is not None and self.ego.latest() is not None, 5)

    def __enter__(self) -> RunnerHarness:
        return self

    def __exit__(self, *exc: object) -> None:
        self.runner.finish()
        self.wrist.close()
        self.ego.close()
        self._stop = True
        self.thread.join(5)
        self.bridge.close()
        self.bt.close()
        self.rt.close()


def _bench_policy() -> str:
    """A learned policy for the loop figure: the checkpoint in EGOGUIDE_BENCH_CKPT, else a Wrist-Only
    policy of the paper-tables quick size (64 px, conv 16-32-64, 2 blocks of 128) trained for a few
    steps on synthetic episodes (its weights do not matter for timing; its size does)."""
    ckpt = os.environ.get("EGOGUIDE_BENCH_CKPT", "")
    if ckpt:
        return ckpt
    import tempfile

    import torch

    from egoguide.workstation.policy import DataConfig, ModelConfig, PolicyConfig, TrainConfig
    from egoguide.workstation.policy.train import train

    torch.set_num_threads(1)
    out = Path(tempfile.mkdtemp(prefix="egoguide-bench-policy-"))
    cfg = PolicyConfig(kind="base", data=DataConfig(image_size=64, num_workers=0),
                       model=ModelConfig(conv_channels=(16, 32, 64), hidden=128, blocks=2),
                       train=TrainConfig(steps=4, batch_size=8, save_every=4, val_every=4, val_batches=1))
    train("base", "synthetic:gate?episodes=4&length=24&size=64&task=pick_cube", out, cfg, progress=False)
    return str(out)


def fig_runner_loop(url: str, seconds: float, ckpt: str = "oracle") -> dict[str, Any]:
    """The runner's 10 Hz loop: period (wake to wake) and its error, wake lateness against the absolute
    deadline, and what a tick spends (observation + policy + command)."""
    with RunnerHarness(url, ckpt) as h:
        r = h.runner
        r.run(max_ticks=int(seconds * 10))
        ticks = list(r.ticks)
    wake = np.array([t.wake_ns for t in ticks], dtype=np.int64)
    sched = np.array([t.t_sched_ns for t in ticks], dtype=np.int64)
    periods = (np.diff(wake) / MS)[2:]  # skip the start-up
    late = ((wake - sched) / MS)[2:]
    work = [(t.sent_ns - t.wake_ns) / MS for t in ticks[2:] if t.sent_ns]
    err = np.abs(periods - PERIOD_S * 1e3)
    c = r.counters
    return {"rate_hz": 10.0, "ticks": int(len(ticks)), "policy": "oracle" if ckpt == "oracle" else "learned (base)",
            "period_ms": summary(list(periods)), "period_error_ms": summary(list(err)),
            "wake_late_ms": summary(list(late)), "tick_work_ms": summary(work),
            "predict_ms": summary([t.predict_ms for t in ticks if t.inferred]),
            "goal_p99_error_ms": 5.0, "p99_error_within_goal": bool(pct(err, 99) <= 5.0),
            "refused": dict(c.refused), "late_ticks": c.late_ticks, "skipped_ticks": c.skipped_ticks}


def fig_policy_to_robot(url: str, seconds: float) -> dict[str, Any]:
    """Policy output -> the bridge's first setpoint to the arm that follows the command carrying it:
    runner (schedule, encode, HMAC, send), bus (send -> bridge receive) and bridge (checks, clipping, the
    wait for its next 100 Hz cycle)."""
    with RunnerHarness(url) as h:
        b, r = h.bridge, h.runner
        out: dict[int, int] = {}
        sent: dict[int, int] = {}
        received: dict[int, int] = {}
        first: dict[int, int] = {}
        r.on_command = lambda cmd, info: (out.__setitem__(cmd.seq, info.out_ns), sent.__setitem__(cmd.seq, info.sent_ns))
        inner = b.handle

        def handle(rx: Any, now_ns: int | None = None) -> bool:
            ok = inner(rx, now_ns)
            if ok:
                received[rx.msg.seq] = rx.recv_t_ns
            return ok

        b.handle = handle  # type: ignore[method-assign]
        b.on_setpoint = lambda now, sp: first.setdefault(b.last_seq, now)
        r.run(max_ticks=int(seconds * 10))
        time.sleep(0.05)
    seqs = [q for q in out if q in first and q in received]
    runner_ms = [(sent[q] - out[q]) / MS for q in seqs]
    bus_ms = [(received[q] - sent[q]) / MS for q in seqs]
    bridge_ms = [(first[q] - received[q]) / MS for q in seqs]
    total_ms = [(first[q] - out[q]) / MS for q in seqs]
    return {"commands": len(out), "matched": len(seqs), "control_hz": 100.0,
            "runner_output_to_send_ms": summary(runner_ms), "bus_send_to_receive_ms": summary(bus_ms),
            "bridge_receive_to_setpoint_ms": summary(bridge_ms), "policy_output_to_setpoint_ms": summary(total_ms)}


# name -> (function(url, n), trials (full, quick), what it reports)
FIGURES: dict[str, tuple[Callable[[str, Any], dict[str, Any]], tuple[Any, Any]]] = {
    "watchdog": (fig_watchdog, (20, 5)),
    "latency": (fig_latency, (150, 40)),
    "bridge_loop": (fig_bridge_loop, (10.0, 3.0)),
    "runner_loop": (fig_runner_loop, (60.0, 10.0)),
    "runner_loop_policy": (lambda url, sec: fig_runner_loop(url, sec, _bench_policy()), (60.0, 10.0)),
    "policy_to_robot": (fig_policy_to_robot, (30.0, 8.0)),
}


def transports() -> list[str]:
    urls = ["memq://"]
    if os.environ.get("EGOGUIDE_IN_NETNS") == "1":
        urls.append(f"udpm://239.255.76.67:{7700 + os.getpid() % 200}?ttl=0")
    return urls


def table(results: dict[str, Any]) -> str:
    rows = [("figure", "transport", "metric", "p50", "p99", "max")]
    for fig, per in results.items():
        if not isinstance(per, dict):
            continue
        for tname, r in per.items():
            if not isinstance(r, dict):
                continue
            for metric, v in r.items():
                if isinstance(v, dict) and "p50" in v:
                    unit = "us" if metric.endswith("_us") else "ms"
                    rows.append((fig, tname, metric, f"{v['p50']:.2f} {unit}", f"{v['p99']:.2f} {unit}",
                                 f"{v['max']:.2f} {unit}"))
    w = [max(len(r[i]) for r in rows) for i in range(6)]
    return "\n".join("  ".join(c.ljust(w[i]) for i, c in enumerate(r)) for r in rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer trials")
    ap.add_argument("--only", choices=sorted(FIGURES), action="append", help="run only these figures")
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args(argv)
    out = Path(args.out)
    previous: dict[str, Any] = json.loads(out.read_text()) if out.exists() else {}
    results: dict[str, Any] = {}
    for name in args.only or list(FIGURES):
        fn, (full, quick) = FIGURES[name]
        results[name] = {}
        for url in transports():
            tname = url.split("://")[0]
            print(f"[deploy] {name} over {tname} ...", file=sys.stderr, flush=True)
            results[name][tname] = fn(url, quick if args.quick else full)
    print(table(results))
    for tname, r in [(f"{f}/{t}", x) for f in ("runner_loop", "runner_loop_policy") for t, x in results.get(f, {}).items()]:
        print(f"{tname}: period error p99 {r['period_error_ms']['p99']:.2f} ms "
              f"(goal <= {r['goal_p99_error_ms']:.0f} ms: {'met' if r['p99_error_within_goal'] else 'NOT met'})")
    w = results.get("watchdog", {})
    for tname, r in w.items():
        print(f"watchdog/{tname}: stopped within {r['bound_ms']:.0f} ms of the last command in "
              f"{r['within_bound']}/{r['trials']} trials; drift after stop {r['drift_after_stop_mm_max']:.3f} mm")
    merged = {**previous.get("figures", {}), **results}
    doc = {"benchmark": "deploy", "quick": args.quick, "host": platform.node(), "python": platform.python_version(),
           "cpu_count": os.cpu_count(), "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "figures": merged}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1))
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
