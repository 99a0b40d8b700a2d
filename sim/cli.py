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
import logging
import sys
import time
from pathlib import Path
from typing import Any

from egoguide.sim.collect import DROPOUT_S, CollectConfig, CollectResult, EpisodeTruth, _prob, _size, collect
from egoguide.sim.eval import EvalConfig, TrialResult, evaluate_spec, same_layouts, table


def _doc(module: str) -> str:
    import importlib

    return str(importlib.import_module(module).__doc__)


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
    s.add_argument("--out", "-o", required=True, metavar="DIR", help="folder for wrist.png, head.png, ego.png")
    s.set_defaults(func=cmd_snapshot)

    h = ss.add_parser("headset", help="a simulated person at the rig: world + demonstrator + headset emulator")
    from egoguide.hw.emulate import add_headset_args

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
    h.add_argument("--controller-mount", metavar="FILE",
                   help="a transform file (T_controller_tool, as handeye.json): the controller sits on this mount, "
                        "so the headset streams the tool pose through its inverse (default: the controller is "
                        "the tool point)")
    h.set_defaults(func=cmd_headset)
    add_collect(ss)
    add_pretrain_encoder(ss)

    e = ss.add_parser("ego-calibration", help="write the simulated ego camera's calibration file (T^H)")
    e.add_argument("--out", "-o", required=True, metavar="FILE", help="the calibration file to write (JSON)")
    e.add_argument("--ego-setting", type=int, default=1)
    e.set_defaults(func=cmd_ego_calibration)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])
    register_eval(sub)


def cmd_tasks(args: argparse.Namespace) -> int:
    from egoguide.sim.tasks import TASKS

    rows: list[dict[str, Any]] = []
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

    from egoguide.sim.world import World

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
    from egoguide.common.service import Service
    from egoguide.hw.emulate import _loopback_only, headset_config
    from egoguide.sim.devices import SimHeadsetEmulator, SimRig
    from egoguide.sim.live import LiveSession
    from egoguide.sim.tasks import TASKS

    task = args.task or "pick_cube"
    if task not in TASKS:
        print(f"egoguide sim headset: unknown task {task!r}; tasks: {', '.join(TASKS)}", file=sys.stderr)
        return 2
    args.task = task
    cfg = headset_config(args)
    _loopback_only(cfg.edge, "--edge")
    mount = None
    if args.controller_mount:
        from egoguide.common.transform_file import load_transform

        try:
            mount = load_transform(args.controller_mount, "controller", "tool").T
        except ValueError as e:
            print(f"egoguide sim headset: {e}", file=sys.stderr)
            return 2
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
    emu = SimHeadsetEmulator(cfg, rig, controller_mount=mount)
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


# --- CLI ------------------------------------------------------------------------------------------
def register_eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluate policies in simulation: success rate and task progress (SR / TPS)",
                       description=_doc('egoguide.sim.eval'), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", action="append", required=True,
                   help="policy run/checkpoint folder or 'oracle'; repeat to compare methods on the same layouts")
    p.add_argument("--name", action="append", help="a name per --ckpt for the table (default: the folder name)")
    p.add_argument("--task", default="pick_cube", help="pick_cube, sort or occluded")
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--seed", type=int, default=0, help="layout seed (the same for every method)")
    p.add_argument("--time-limit", type=float, default=0.0, help="seconds per trial (default: per task)")
    p.add_argument("--camera-size", type=int, default=0, help="rendered image side (default: the policy's input)")
    p.add_argument("--ego-setting", type=int, default=1, help="fixed egocentric camera placement (1, 2, 3)")
    p.add_argument("--steps-per-inference", type=int, default=0, help="ticks per policy call (0: half the chunk)")
    p.add_argument("--inference-latency", type=float, default=0.03, help="simulated seconds per policy call")
    p.add_argument("--store", help="record every rollout into this store")
    p.add_argument("--out", "-o", metavar="FILE", help="write the results here (JSON)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (default 1: batch-1 inference on a shared CPU is fastest so)")
    p.set_defaults(func=cmd_eval)


def cmd_eval(args: argparse.Namespace) -> int:
    from egoguide.sim import TASKS

    if args.task not in TASKS:
        print(f"eval: unknown task {args.task!r}; tasks: {', '.join(TASKS)}", file=sys.stderr)
        return 2
    if args.trials < 1:
        print("eval: --trials must be >= 1", file=sys.stderr)
        return 2
    names = args.name or []
    if names and len(names) != len(args.ckpt):
        print("eval: give one --name per --ckpt", file=sys.stderr)
        return 2
    if args.threads > 0:
        import torch

        torch.set_num_threads(args.threads)
    results = []
    for j, spec in enumerate(args.ckpt):
        cfg = EvalConfig(task=args.task, trials=args.trials, seed=args.seed, time_limit_s=args.time_limit,
                         camera_size=args.camera_size, ego_setting=args.ego_setting,
                         steps_per_inference=args.steps_per_inference, inference_latency_s=args.inference_latency,
                         store=args.store or "")
        name = names[j] if names else ("oracle" if spec == "oracle" else Path(spec).name)
        def progress(t: TrialResult, n: str = name) -> None:
            print(f"[{n}] trial {t.index}: {t.termination}, progress {t.progress:.2f}", file=sys.stderr)

        try:
            r = evaluate_spec(spec, cfg, name, args.device, progress=progress)
        except (ValueError, FileNotFoundError, RuntimeError) as e:
            print(f"eval: {spec}: {e}", file=sys.stderr)
            return 2
        results.append(r)
    print(table(results))
    if args.out:
        doc = {"task": args.task, "seed": args.seed, "trials": args.trials, "same_layouts": same_layouts(results),
               "results": [r.to_dict() for r in results]}
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(doc, indent=1))
        print(f"wrote {args.out}", file=sys.stderr)
    return 0


def add_collect(sim_sub: argparse._SubParsersAction) -> None:
    c = sim_sub.add_parser("collect", help="build a dataset fast: scripted demonstrations through the real "
                                           "recorder, filters and store (guided: scored by the guidance engine)",
                           description=_doc('egoguide.sim.collect'), formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("--task", default="pick_cube", help="pick_cube, sort or occluded (egoguide sim tasks)")
    c.add_argument("--mode", choices=["guided", "unguided"], required=True)
    c.add_argument("--episodes", type=int, required=True)
    c.add_argument("--out", "-o", required=True, metavar="DIR", help="store folder (created; another run adds a session)")
    c.add_argument("--seed", type=int, default=0, help="the demonstrator's habit and every layout follow it")
    c.add_argument("--partial", type=_prob, nargs="?", const=0.3, default=0.0, metavar="P",
                   help="start this share of episodes mid-task (--partial alone: 0.3)")
    c.add_argument("--size", type=_size, default=(96, 96), help="image size of both views, e.g. 96 or 160x120")
    c.add_argument("--jpeg-quality", type=int, default=80)
    c.add_argument("--rate", type=float, default=20.0, help="frames per second (the edge's 20 Hz)")
    c.add_argument("--session", default="", help="session name in the catalog (default sim-MODE-DATE-TIME)")
    c.add_argument("--camera-dropouts", type=_prob, default=0.0, metavar="P",
                   help=f"share of episodes whose wrist camera drops out for {DROPOUT_S:g} s (filters reject them)")
    c.add_argument("--budget", type=float, default=4.3, help="guided: seconds of trying per episode")
    c.add_argument("--per-candidate", type=float, default=1.0, help="guided: seconds per candidate start")
    c.add_argument("--encoder", default="builtin", help="guided: guidance encoder (builtin, dinov2, clip)")
    c.add_argument("--encoder-model", default="", help="guided: local model folder for dinov2/clip")
    c.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a filter threshold, e.g. --set min_frames=40 (repeatable)")
    c.add_argument("--layouts", choices=["habit", "trials"], default="habit",
                   help="trials: episode i demonstrates `egoguide eval --seed SEED` trial i's layout from the "
                        "trial's start, for label replay (egoguide eval --policy replay:OUT)")
    c.add_argument("--json", action="store_true", help="print the summary as JSON")
    c.set_defaults(func=cmd_collect)


def cmd_collect(args: argparse.Namespace) -> int:
    filt: dict[str, Any] = {}
    for item in args.set:
        name, sep, value = item.partition("=")
        if not sep:
            print(f"egoguide sim collect: --set wants NAME=VALUE, got {item!r}", file=sys.stderr)
            return 2
        import tomllib

        try:
            filt[name.strip()] = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            filt[name.strip()] = value.strip()
    cfg = CollectConfig(task=args.task, mode=args.mode, episodes=args.episodes, out=args.out, seed=args.seed,
                        partial=args.partial, image_size=args.size, jpeg_quality=args.jpeg_quality,
                        rate_hz=args.rate, session=args.session, camera_dropouts=args.camera_dropouts,
                        budget_s=args.budget, seconds_per_candidate=args.per_candidate, encoder=args.encoder,
                        encoder_model=args.encoder_model, filters=filt, layouts=args.layouts)
    if not getattr(args, "verbose", 0):  # one line per episode from us instead of the recorder's log
        logging.getLogger("egoguide.workstation").setLevel(logging.WARNING)

    def show(t: EpisodeTruth, r: CollectResult) -> None:
        if args.json:
            return
        nov = ""
        if t.scores:
            best = t.scores[t.choice]
            nov = " novelty " + "/".join("-" if v is None else f"{v:.0f}" for v in best) + \
                  f" (start {t.choice + 1} of {len(t.scores)}: {','.join(t.adjusted) or 'habit'})"
        why = f" [{', '.join(t.reasons)}]" if t.reasons else ""
        print(f"[{len(r.episodes):>4}/{cfg.episodes}] {t.episode_id}: {t.status}{why} {t.frames} frames, "
              f"{'success' if t.success else 'failed'} {100 * t.progress:.0f}%"
              f"{', partial' if t.partial else ''}{nov}  ({r.episodes_per_min:.0f} episodes/min)", flush=True)

    try:
        res = collect(cfg, show)
    except ValueError as e:
        print(f"egoguide sim collect: {e}", file=sys.stderr)
        return 2
    except ImportError as e:
        print(f"egoguide sim collect: needs the workstation extra ({e}); pip install 'egoguide[workstation]'",
              file=sys.stderr)
        return 2
    summary = {"out": str(res.out), "session": res.session, "episodes": len(res.episodes),
               "accepted": res.accepted, "rejected": res.rejected, "frames": res.stored_frames,
               "frames_accepted": sum(e.frames for e in res.episodes if e.status == "accepted"),
               "frames_streamed": res.frames, "frames_not_recording": res.frames - res.recorded_frames,
               "frames_dropped": res.recorded_frames - res.stored_frames,
               "seconds": round(res.seconds, 2), "episodes_per_min": round(res.episodes_per_min, 1),
               "success": sum(e.success for e in res.episodes), "partial": sum(e.partial for e in res.episodes)}
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print(f"{summary['episodes']} episodes ({summary['accepted']} accepted, {summary['rejected']} rejected, "
              f"{summary['partial']} partial) in {summary['seconds']:.1f} s, {summary['episodes_per_min']:.0f} "
              f"episodes/min, into {res.out}\n"
              f"  {summary['frames']} frames stored ({summary['frames_accepted']} in accepted episodes) of "
              f"{summary['frames_streamed']} made: {summary['frames_not_recording']} while not recording (candidate "
              f"starts scored for guidance, the moments between episodes: never stored)"
              + (f", {summary['frames_dropped']} recorded but not stored (duplicates, or episodes the store kept "
                 f"nothing of)" if summary['frames_dropped'] else "")
              + f"\n  see: egoguide dataset stats --store {res.out}")
    return 0 if res.accepted else 1


def cmd_ego_calibration(args: argparse.Namespace) -> int:
    from egoguide.common.camera_model import save_calibration
    from egoguide.sim.robot import ego_calibration
    from egoguide.sim.world import EGO_SETTINGS

    if args.ego_setting not in EGO_SETTINGS:
        print(f"sim: --ego-setting must be one of {sorted(EGO_SETTINGS)}", file=sys.stderr)
        return 2
    save_calibration(args.out, ego_calibration(args.ego_setting))
    print(f"wrote {args.out}")
    return 0


def add_pretrain_encoder(sim_sub: argparse._SubParsersAction) -> None:
    c = sim_sub.add_parser("pretrain-encoder", help="pretrain the policy's frozen vision encoder on labelled random "
                                                    "scenes that belong to no collection (encoder = \"pretrained\")",
                           description=_doc("egoguide.sim.pretrain"), formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("--out", "-o", required=True, metavar="DIR", help="the encoder folder (train --encoder-path DIR)")
    c.add_argument("--images", type=int, default=12000, help="scenes to render (default 12000)")
    c.add_argument("--image-size", type=int, default=64, help="encoder input side; use the same --image-size in train")
    c.add_argument("--render-size", type=int, default=96, help="render side before crop/resize (collection's --size)")
    c.add_argument("--tasks", default="pick_cube,sort,occluded")
    c.add_argument("--steps", type=int, default=3000)
    c.add_argument("--batch-size", type=int, default=64)
    c.add_argument("--lr", type=float, default=2e-3)
    c.add_argument("--channels", default="32,64,128", help="conv stages, one stride-2 stage each")
    c.add_argument("--keypoints", type=int, default=32)
    c.add_argument("--seed", type=int, default=0, help="poses, lighting and crops (world seeds are fixed: 2**33 + i)")
    c.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    c.set_defaults(func=cmd_pretrain_encoder)


def cmd_pretrain_encoder(args: argparse.Namespace) -> int:
    from egoguide.sim.pretrain import PretrainDataConfig, pretrain_encoder

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    try:
        cfg = PretrainDataConfig(images=args.images, image_size=args.image_size, render_size=args.render_size,
                                 tasks=tuple(t for t in args.tasks.split(",") if t), seed=args.seed)
        info = pretrain_encoder(args.out, cfg, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                                channels=tuple(int(x) for x in args.channels.split(",")), keypoints=args.keypoints,
                                log=lambda m: print(m, file=sys.stderr, flush=True))
    except (ValueError, KeyError) as e:
        print(f"egoguide sim pretrain-encoder: {e}", file=sys.stderr)
        return 2
    r = info["report"]
    mae = r.get("val_mae", {})
    show = {k: mae[k] for k in ("cube.x", "cube.y", "cube.z", "cube.u", "width", "held") if k in mae}
    print(f"encoder {args.out}: {r['train_images']} scenes, render {r['render_cpu_s']} CPU s, training "
          f"{r['cpu_s']} CPU s, val loss {r.get('val_loss', float('nan')):.3f}; val MAE "
          + ", ".join(f"{k} {v:.4f}" for k, v in show.items()))
    return 0
