"""``egoguide robot-bridge`` and ``egoguide deploy``: the robot-control commands.

    egoguide robot-bridge run --robot sim --config deploy/robot-bridge.example.toml
    egoguide deploy run --ckpt runs/gerp --robot sim --config deploy/runner.example.toml
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

from egoguide.common.service import Service
from egoguide.hw.robot import RobotConfigError, RobotError, make_robot, robot_class
from egoguide.protocol import channels
from egoguide.protocol.auth import generate_key
from egoguide.protocol.transport.common import TransportError
from egoguide.workstation.control.bridge import BridgeConfigError, RobotBridge, load_config, log
from egoguide.workstation.control.clock import BridgeClock, RealClock
from egoguide.workstation.control.runner import (
    PolicyRunner,
    RunnerConfigError,
    head_pose_from_calibration,
    load_policy_spec,
    load_runner_config,
    policy_info,
)


# --- CLI ----------------------------------------------------------------------------------------
def register_bridge(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "robot-bridge", help="the robot bridge: RobotCommand in, RobotState out, safety limits and watchdog",
        description="The only process that talks to the robot. See docs/robot-bringup.md.")
    s2 = p.add_subparsers(dest="action", metavar="ACTION")
    for name, help_ in (("run", "connect to the robot and serve commands from the LCM bus"),
                        ("check", "validate the configuration and print the effective limits (no robot)")):
        q = s2.add_parser(name, help=help_)
        q.add_argument("--config", "-c", metavar="FILE",
                       help="robot-bridge TOML file (see deploy/robot-bridge.example.toml)")
        q.add_argument("--robot", help="backend: sim, flexiv or ur (overrides [bridge] robot)")
        q.add_argument("--lcm", dest="lcm_url", help="LCM URL (default from the config, else udpm TTL 0)")
        q.add_argument("--key-file", dest="key_file", help="HMAC key file (required for a real robot)")
        q.add_argument("--state-dir", dest="state_dir", help="write bridge-status.json here")
        q.add_argument("--sim-link", dest="sim_link",
                       help="sim robot: publish its world on HOST:PORT for sim:// cameras ([robot.sim] link)")
        q.set_defaults(func=cmd_bridge_run if name == "run" else cmd_bridge_check)
    q = s2.add_parser("keygen", help="write a new random key file (mode 600) for the bridge and the runner")
    q.add_argument("--out", "-o", required=True, metavar="FILE", help="where to write it, e.g. /etc/egoguide/robot.key")
    q.add_argument("--force", action="store_true", help="overwrite an existing file")
    q.set_defaults(func=cmd_keygen)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _channels(prefix: str, *names: str) -> str:
    """An LCM subscription regex for exactly these channels (LCM anchors it as ``^...$``)."""
    return "(" + "|".join(re.escape(prefix + n) for n in names) + ")"


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    return {"lcm_url": args.lcm_url, "key_file": args.key_file,
            "state_dir": args.state_dir or os.environ.get("STATE_DIRECTORY", "").split(":")[0] or None}


def _robot_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """``--sim-link`` is the sim robot's ``link`` option ([robot.sim] link in the config file)."""
    return {"link": args.sim_link} if getattr(args, "sim_link", None) else {}


def cmd_keygen(args: argparse.Namespace) -> int:
    p = Path(args.out)
    if p.exists() and not args.force:
        print(f"robot-bridge: {p} exists; pass --force to replace it (the runner needs the same key)",
              file=sys.stderr)
        return 1
    generate_key(p)
    print(f"wrote a 32-byte key to {p} (mode 600); set key_file = \"{p}\" for the bridge and the runner")
    return 0


def cmd_bridge_check(args: argparse.Namespace) -> int:
    try:
        cfg = load_config(args.config, args.robot, _overrides(args), _robot_overrides(args))
    except BridgeConfigError as e:
        print(f"robot-bridge: {e}", file=sys.stderr)
        return 2
    real = robot_class(cfg.robot_name).is_real
    out = {"bridge": asdict(cfg.bridge), "safety": asdict(cfg.limits), "robot": asdict(cfg.robot_config),
           "key": "set" if cfg.key else "none"}
    print(json.dumps(out, indent=2))
    if real and cfg.key is None:
        print(f"robot-bridge: a real robot ({cfg.robot_name}) needs key_file; `run` will refuse to start",
              file=sys.stderr)
        return 1
    return 0


def cmd_bridge_run(args: argparse.Namespace) -> int:
    from egoguide.protocol.transport import open_transport

    try:
        cfg = load_config(args.config, args.robot, _overrides(args), _robot_overrides(args))
    except BridgeConfigError as e:
        print(f"robot-bridge: {e}", file=sys.stderr)
        return 2
    if robot_class(cfg.robot_name).is_real and cfg.key is None:
        print(f"robot-bridge: refusing to drive a real robot ({cfg.robot_name}) without a key: set key_file",
              file=sys.stderr)
        return 2
    if cfg.key is None:
        log.warning("robot-bridge: no key configured: commands are not authenticated (allowed for sim only)")
    svc = Service("robot-bridge")
    b = cfg.bridge
    try:
        # Commands, and time-sync requests: a runner on another host syncs to our clock.
        transport = open_transport(b.lcm_url, key=cfg.key, sender=b.sender, clock="bridge",
                                   subscribe=_channels(b.channel_prefix, channels.ROBOT_COMMAND, channels.TIME_SYNC),
                                   channel_prefix=b.channel_prefix)
    except TransportError as e:
        print(f"robot-bridge: {e}", file=sys.stderr)
        return 1
    robot = make_robot(cfg.robot_name, cfg.robot_config)
    try:
        bridge = RobotBridge(robot, transport, b, cfg.limits, keyed=cfg.key is not None, service=svc)
        bridge.start()
    except (RobotError, BridgeConfigError) as e:
        print(f"robot-bridge: {e}", file=sys.stderr)
        transport.close()
        return 1
    svc.install_signal_handlers()
    svc.ready(f"{cfg.robot_name} connected, {bridge.control_hz:g} Hz, listening on {b.lcm_url}")
    try:
        bridge.run()
    finally:
        bridge.close()
        transport.close()
        svc.stop(f"robot-bridge stopped ({svc.stop_reason or 'done'}): {bridge.status_line()}")
    return 0


# --- CLI ------------------------------------------------------------------------------------------
def register_deploy(sub: argparse._SubParsersAction) -> None:
    from egoguide.workstation.control import runner

    p = sub.add_parser("deploy", help="run a policy on a robot through the robot bridge (10 Hz loop)",
                       description=runner.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    s2 = p.add_subparsers(dest="action", metavar="ACTION")
    q = s2.add_parser("run", help="the policy runner: observations -> policy -> timed targets to the bridge")
    q.add_argument("--ckpt", required=True, help="policy run/checkpoint folder, or 'oracle' (the sim robot's)")
    q.add_argument("--robot", default="sim", help="robot backend: sim, flexiv or ur (its camera defaults)")
    q.add_argument("--config", "-c", metavar="FILE", help="runner TOML ([runner] table; see deploy/runner.example.toml)")
    q.add_argument("--lcm", dest="lcm_url", help="LCM URL of the bridge's bus")
    q.add_argument("--key-file", dest="key_file", help="the bridge's HMAC key file")
    q.add_argument("--task", help="task name (default: the policy's only task)")
    q.add_argument("--wrist-camera", dest="wrist_camera", help="wrist camera device URL")
    q.add_argument("--ego-camera", dest="ego_camera", help="fixed egocentric camera device URL")
    q.add_argument("--ego-calibration", dest="ego_calibration", help="ego camera calibration with T_ref_cam")
    q.add_argument("--store", help="record each rollout into this store")
    q.add_argument("--duration", dest="duration_s", type=float, help="seconds to run (default: until stopped)")
    q.add_argument("--steps-per-inference", dest="steps_per_inference", type=int)
    q.add_argument("--sim-link", default="127.0.0.1:7790",
                   help="sim: where the bridge's sim robot publishes its world (robot-bridge --sim-link)")
    q.set_defaults(func=cmd_deploy_run)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def cmd_deploy_run(args: argparse.Namespace) -> int:
    from egoguide.common.service import Service
    from egoguide.protocol.auth import load_key
    from egoguide.protocol.transport import open_transport

    ov = {k: getattr(args, k) for k in ("lcm_url", "key_file", "task", "wrist_camera", "ego_camera",
                                         "ego_calibration", "store", "duration_s", "steps_per_inference")}
    try:
        cfg = load_runner_config(args.config, ov)
        key = load_key(cfg.key_file) if cfg.key_file else None
    except (RunnerConfigError, OSError, ValueError) as e:
        print(f"deploy: {e}", file=sys.stderr)
        return 2
    robot = args.robot
    try:
        kind = robot_class(robot)
    except RobotConfigError as e:
        print(f"deploy: {e}", file=sys.stderr)
        return 2
    if kind.is_real and key is None:
        print(f"deploy: a real robot ({robot}) needs the bridge's key (key_file)", file=sys.stderr)
        return 2
    if cfg.threads > 0:
        import torch

        torch.set_num_threads(cfg.threads)
    try:
        policy, task = load_policy_spec(args.ckpt, cfg.device, cfg.seed, link=args.sim_link, task=cfg.task)
    except (RunnerConfigError, FileNotFoundError, ValueError) as e:
        print(f"deploy: {e}", file=sys.stderr)
        return 2
    cfg.task = cfg.task or task
    size = cfg.camera_size or int(getattr(policy, "image_size", 96))
    defaults = kind.runner_defaults(args.sim_link, size, max(cfg.rate_hz * 2, 20))
    wrist_url = cfg.wrist_camera or defaults.get("wrist_camera", "")
    ego_url = cfg.ego_camera or defaults.get("ego_camera", "")
    if not wrist_url:
        print("deploy: set wrist_camera (a camera device URL)", file=sys.stderr)
        return 2
    try:
        T_head = head_pose_from_calibration(cfg.ego_calibration) if cfg.ego_calibration else defaults.get("T_head")
    except (RunnerConfigError, ValueError) as e:
        print(f"deploy: {e}", file=sys.stderr)
        return 2
    from egoguide.workstation.control.sources import StreamFeed

    svc = Service("policy-runner")
    try:
        sync = cfg.bridge_clock == "sync"
        names = (channels.ROBOT_STATE, channels.TIME_SYNC) if sync else (channels.ROBOT_STATE,)
        transport = open_transport(cfg.lcm_url, key=key, sender=cfg.sender, clock="bridge",
                                   subscribe=_channels(cfg.channel_prefix, *names), channel_prefix=cfg.channel_prefix)
    except TransportError as e:
        print(f"deploy: {e}", file=sys.stderr)
        return 1
    # The bridge's clock: robot states and target times are stamped in it (docs/deployment.md).
    clock = (BridgeClock(transport, cfg.bridge_sender, clock_offset_ms=cfg.clock_offset_ms) if sync
             else RealClock(cfg.clock_offset_ms))
    feeds: list[Any] = []
    recorder = None
    runner = None
    try:
        wrist = StreamFeed(wrist_url, "wrist", clock=clock)
        feeds.append(wrist)
        ego = StreamFeed(ego_url, "ego", clock=clock) if ego_url else None
        if ego is not None:
            feeds.append(ego)
        if cfg.store:
            from egoguide.workstation.control.rollout import RolloutRecorder

            recorder = RolloutRecorder(cfg.store, rig=cfg.rig)
        runner = PolicyRunner(policy, transport, clock, wrist, ego, T_head, cfg, recorder)
        if recorder is not None:
            recorder.start(runner.task, {"policy": policy_info(policy, args.ckpt)})
        svc.install_signal_handlers()
        svc.ready(f"policy {getattr(policy, 'kind', '?')} on {robot}, {cfg.rate_hz:g} Hz, bus {cfg.lcm_url}, "
                  + (f"clock synced to {cfg.bridge_sender!r}" if sync else "local clock"))
        runner.run(should_stop=lambda: svc.stopping, service=svc)
    except (RunnerConfigError, OSError) as e:
        print(f"deploy: {e}", file=sys.stderr)
        return 1
    finally:
        if runner is not None:
            runner.finish()
            if recorder is not None:
                recorder.finish({"termination": svc.stop_reason or "stopped", **runner.stats()},
                                policy_info(policy, args.ckpt), dataclasses.asdict(cfg))
        if recorder is not None:
            recorder.close()
        for f in feeds:
            f.close()
        transport.close()
        svc.stop(f"policy runner stopped: {runner.status_line() if runner else ''}")
    if runner is not None:
        print(json.dumps(runner.stats()))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    register_bridge(sub)
    register_deploy(sub)
    register_deploy_replay(sub)


def register_deploy_replay(sub: argparse._SubParsersAction) -> None:
    """``egoguide deploy replay``: a recorded episode's action labels through the runner, bridge and
    safety layer, on any robot backend (``workstation/control/replay.py``) — the first bring-up step on
    a real arm: calibration, latency and the action convention, without any learning."""
    from egoguide.workstation.control import replay

    deploy = sub.choices["deploy"]
    actions = next(a for a in deploy._actions if isinstance(a, argparse._SubParsersAction))
    q = actions.add_parser("replay", help="replay a recorded episode's action chunks through the runner and bridge",
                           description=replay.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    q.add_argument("--from", dest="replay_store", required=True, metavar="STORE", help="the store holding the episode")
    q.add_argument("--episode", default="", help="episode id (egoguide dataset list); needed if the store holds several")
    q.add_argument("--robot", default="sim", help="robot backend: sim, flexiv or ur (its camera defaults)")
    q.add_argument("--config", "-c", metavar="FILE", help="runner TOML ([runner] table; see deploy/runner.example.toml)")
    q.add_argument("--lcm", dest="lcm_url", help="LCM URL of the bridge's bus")
    q.add_argument("--key-file", dest="key_file", help="the bridge's HMAC key file")
    q.add_argument("--wrist-camera", dest="wrist_camera", help="wrist camera device URL (observation times)")
    q.add_argument("--ego-camera", dest="ego_camera", help="fixed egocentric camera device URL")
    q.add_argument("--ego-calibration", dest="ego_calibration", help="ego camera calibration with T_ref_cam")
    q.add_argument("--record", dest="store", help="record the replay as a rollout into this store")
    q.add_argument("--duration", dest="duration_s", type=float, help="seconds to run (default: until stopped)")
    q.add_argument("--steps-per-inference", dest="steps_per_inference", type=int)
    q.add_argument("--sim-link", default="127.0.0.1:7790",
                   help="sim: where the bridge's sim robot publishes its world (robot-bridge --sim-link)")
    q.set_defaults(func=cmd_deploy_replay, task=None)


def cmd_deploy_replay(args: argparse.Namespace) -> int:
    from urllib.parse import quote

    args.ckpt = f"episode:{args.replay_store}" + (f"?id={quote(args.episode)}" if args.episode else "")
    return cmd_deploy_run(args)
