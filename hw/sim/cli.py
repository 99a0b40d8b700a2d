"""``egoguide sim``: the simulated world from the command line.

    egoguide sim tasks                                   # the tasks, their subgoals and ranges
    egoguide sim snapshot --task sort --seed 3 --out shots/   # wrist, head and ego images as PNG
    egoguide sim headset --task pick_cube --mode guided --edge 127.0.0.1:7710 --offset-ms 250

``sim headset`` is the person at the rig: the simulated world stepping in real time, a scripted
demonstrator that sets up each episode's start (guided: trying candidate starts and reading the live
Guidance that comes back), presses record and demonstrates; and the headset emulator (same options as
``egoguide emulate headset``) streaming the head pose, controller pose, head image and recording state.
The world's state is published on ``--state-port`` for the edge's ``sim://`` camera and encoder:

    [camera]  device = "sim://127.0.0.1:7790?camera=wrist&width=640&height=480&fps=20&scale=0.5"
    [encoder] device = "sim://127.0.0.1:7790"   (calibration: closed 3900, span 1000, open 0.088 m)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="the simulated world: tasks, snapshots, a simulated person at the headset",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ss = p.add_subparsers(dest="sim_command", metavar="WHAT")

    t = ss.add_parser("tasks", help="list the tasks with their subgoals and placement ranges")
    t.add_argument("--json", action="store_true")
    t.set_defaults(func=cmd_tasks)

    s = ss.add_parser("snapshot", help="render the three cameras of one layout to PNG files")
    s.add_argument("--task", default="pick_cube")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--mode", choices=["hand", "robot"], default="hand")
    s.add_argument("--size", type=int, default=224, help="image side in pixels (default 224)")
    s.add_argument("--stage", type=int, default=0, help="start this many subgoals into the task")
    s.add_argument("--out", required=True, help="folder for wrist.png, head.png, ego.png")
    s.set_defaults(func=cmd_snapshot)

    h = ss.add_parser("headset", help="a simulated person at the rig: world + demonstrator + headset emulator")
    from egoguide.hw.emulate_cli import add_headset_args

    add_headset_args(h)  # --edge, --bind, --offset-ms, --jitter-ms, --loss, --task, --seed, ...
    h.add_argument("--mode", choices=["unguided", "guided"], default="guided")
    h.add_argument("--partial", type=float, default=0.0, help="probability an episode starts mid-task")
    h.add_argument("--episodes", type=int, default=0, help="stop after this many episodes (0: keep going)")
    h.add_argument("--state-port", type=int, default=7790, help="where the world state is published")
    h.add_argument("--world-hz", type=float, default=120.0)
    h.add_argument("--dwell", type=float, default=1.0, help="seconds spent on each candidate start (guided)")
    h.add_argument("--budget", type=float, default=4.3, help="seconds of trying per episode (guided)")
    h.add_argument("--idle", type=float, default=1.0, help="pause between episodes, s")
    h.add_argument("--duration", type=float, default=0.0, help="seconds to run (0: until done or stopped)")
    h.add_argument("--start-delay", type=float, default=0.0, help="stand still this long before the first episode")
    h.add_argument("--max-episode-s", type=float, default=40.0, help="cut a demonstration after this long")
    h.add_argument("--quiet", action="store_true", help="do not print received guidance")
    h.set_defaults(func=cmd_headset)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def cmd_tasks(args: argparse.Namespace) -> int:
    from .tasks import TASKS

    rows = []
    for name, t in TASKS.items():
        x0, x1, y0, y1 = t.region
        rows.append({"task": name, "description": t.description,
                     "subgoals": [f"{sg.label()} ({100 * lv:.0f} %)" for sg, lv in zip(t.subgoals, t.progress_levels(),
                                                                                        strict=True)],
                     "region_m": [round(x0, 3), round(x1, 3), round(y0, 3), round(y1, 3)],
                     "objects": {o.name: {"yaw_deg": [round(v * 57.29578, 1) for v in o.yaw_range]} for o in t.objects}})
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    for r in rows:
        print(f"{r['task']}: {r['description']}")
        print(f"  region x {r['region_m'][0]}..{r['region_m'][1]} m, y {r['region_m'][2]}..{r['region_m'][3]} m")
        for sg in r["subgoals"]:
            print(f"  - {sg}")
    return 0


def cmd_snapshot(args: argparse.Namespace) -> int:
    import cv2

    from .world import World

    try:
        w = World(args.task, seed=args.seed, mode=args.mode)
        if args.stage:
            w.reset(args.seed, start_stage=args.stage)
    except ValueError as e:
        print(f"egoguide sim snapshot: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for cam in World.CAMERAS:
        path = out / f"{cam}.png"
        if not cv2.imwrite(str(path), w.render(cam, args.size)[..., ::-1]):
            print(f"egoguide sim snapshot: cannot write {path}", file=sys.stderr)
            return 1
        print(path)
    return 0


def cmd_headset(args: argparse.Namespace) -> int:
    from egoguide.hw.emulate_cli import _loopback_only, headset_config
    from egoguide.hw.service import Service

    from .devices import SimHeadsetEmulator, SimRig
    from .live import LiveSession
    from .tasks import TASKS

    task = args.task or "pick_cube"
    if task not in TASKS:
        print(f"egoguide sim headset: unknown task {task!r}; tasks: {', '.join(TASKS)}", file=sys.stderr)
        return 2
    args.task = task
    cfg = headset_config(args)
    _loopback_only(cfg.edge, "--edge")
    session = LiveSession(task, args.mode, seed=args.seed, partial=args.partial, episodes=args.episodes,
                          dwell_s=args.dwell, settle_s=min(0.6, 0.6 * args.dwell), budget_s=args.budget,
                          idle_s=args.idle, start_delay_s=args.start_delay, max_episode_s=args.max_episode_s)
    try:
        rig = SimRig(session, publish=("127.0.0.1", args.state_port), rate_hz=args.world_hz)
    except OSError as e:
        print(f"egoguide sim headset: cannot publish the world state on 127.0.0.1:{args.state_port}: {e}",
              file=sys.stderr)
        return 1
    svc = Service("sim-headset")
    svc.install_signal_handlers()
    emu = SimHeadsetEmulator(cfg, rig)
    emu.start()
    print(f"sim headset: {task} ({args.mode}{f', partial {args.partial:g}' if args.partial else ''}); "
          f"HeadsetPackets at {cfg.rate_hz:g} Hz to {cfg.edge[0]}:{cfg.edge[1]}; world state on "
          f"127.0.0.1:{rig.publisher.addr[1] if rig.publisher else '-'}", flush=True)
    svc.ready("demonstrating")
    end = time.monotonic() + args.duration if args.duration else None
    reported = 0
    try:
        while not svc.stopping and (end is None or time.monotonic() < end) and not session.done:
            svc.wait(0.2)
            while reported < len(session.summaries):
                s = session.summaries[reported]
                reported += 1
                print(f"episode {s.index}: {'success' if s.success else 'failed'} progress={100 * s.progress:.0f}% "
                      f"{s.duration_s:.1f}s start_stage={s.start_stage}"
                      + (f" tried={len(s.scores)} chose={s.choice} ({','.join(s.adjusted) or 'habit'})"
                         if s.scores else ""), flush=True)
    finally:
        emu.stop()
        svc.stop()
    print("sim headset stats: " + json.dumps({**emu.stats.__dict__, "world_steps": rig.steps,
                                              "episodes": len(session.summaries),
                                              "successes": sum(s.success for s in session.summaries)}),
          file=sys.stderr, flush=True)
    return 0
