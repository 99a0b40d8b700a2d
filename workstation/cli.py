"""``egoguide workstation``, ``egoguide dataset`` and ``egoguide replay``."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

ENV_STORE = "EGOGUIDE_STORE"


def register(sub: argparse._SubParsersAction) -> None:
    # -- workstation ----------------------------------------------------------------------------
    p = sub.add_parser("workstation", help="the workstation daemon: ingest, record, filter, store",
                       description="Run or check the workstation daemon.")
    wsub = p.add_subparsers(dest="ws_command", metavar="ACTION")
    r = wsub.add_parser("run", help="receive frames from the edges and record episodes (what systemd runs)",
                        description="Receive EdgeFrames/DeviceStatus, log the session in LCM format, record "
                                    "episodes per rig, finalise and filter them, answer the edges with "
                                    "RecorderEvents. Stops cleanly on SIGTERM/Ctrl-C.")
    r.add_argument("--config", "-c", metavar="FILE", help="workstation.toml (see deploy/workstation.example.toml)")
    r.add_argument("--state-dir", help="where the store and session logs live (default /var/lib/egoguide, "
                                       "or $STATE_DIRECTORY under systemd)")
    r.add_argument("--store", help="store folder (default <state-dir>/store)")
    r.add_argument("--listen", action="append", metavar="URL",
                   help="ingest transport URL, repeatable (default udp://?bind=0.0.0.0:7720)")
    r.add_argument("--lcm", metavar="URL", help="republish on this LCM bus, e.g. udpm://239.255.76.67:7667?ttl=0")
    r.add_argument("--session", help="session name (default: session-<date>-<time>)")
    r.add_argument("--no-session-log", action="store_true", help="do not write the LCM session log")
    r.set_defaults(func=cmd_run)
    c = wsub.add_parser("check-config", help="load a config, report errors, print the resolved settings")
    c.add_argument("--config", "-c", required=True, metavar="FILE", help="workstation.toml to check")
    c.set_defaults(func=cmd_check_config)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])

    # -- dataset --------------------------------------------------------------------------------
    p = sub.add_parser("dataset", help="dataset tools: list, stats, filter, export (LeRobot), verify",
                       description="Work on the episodes of a store.")
    dsub = p.add_subparsers(dest="ds_command", metavar="ACTION")
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])

    def store_args(q: argparse.ArgumentParser) -> None:
        q.add_argument("--store", help=f"store folder (default: ${ENV_STORE}, the config's, or "
                                       "/var/lib/egoguide/store)")
        q.add_argument("--config", "-c", metavar="FILE", help="workstation.toml (for its store and filter thresholds)")
        q.add_argument("--task", help="only this task")
        q.add_argument("--session", help="only this session")

    q = dsub.add_parser("list", help="one line per episode")
    store_args(q)
    q.add_argument("--status", choices=["pending", "accepted", "rejected"])
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=cmd_list)

    q = dsub.add_parser("stats", help="the paper's dataset table per task and guided/unguided, and a PNG of "
                                      "the episode-length distribution")
    store_args(q)
    q.add_argument("--by", default="task,guided",
                   help="group by these, comma-separated: task, guided, session, scene, rig, partial, operator")
    q.add_argument("--plot", metavar="PNG", help="write the episode-length distribution here")
    q.add_argument("--json", action="store_true", help="print JSON instead of the table")
    q.set_defaults(func=cmd_stats)

    q = dsub.add_parser("filter", help="re-evaluate the static filters with new thresholds",
                        description="Decide every finalised episode again with the config's [filters] and "
                                    "any --set overrides; rejected episodes stay on disk either way.")
    store_args(q)
    q.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a threshold, e.g. --set blur_min_laplacian_var=30 (repeatable)")
    q.add_argument("--dry-run", action="store_true", help="report what would change, change nothing")
    q.set_defaults(func=cmd_filter)

    q = dsub.add_parser("export", help="write a LeRobotDataset v3.0 folder",
                        description="Export accepted episodes (by default) as a LeRobotDataset v3.0: parquet "
                                    "data, mp4 videos of the wrist and head views, meta/ as LeRobot writes it.")
    store_args(q)
    q.add_argument("--out", "-o", required=True, metavar="DIR", help="the LeRobotDataset folder to write")
    q.add_argument("--format", default="lerobot", choices=["lerobot"])
    q.add_argument("--include-rejected", action="store_true", help="export rejected episodes too")
    q.add_argument("--include-fragments", action="store_true",
                   help="export fragments too (episodes whose start was not recorded; marked egoguide/fragment)")
    q.add_argument("--vcodec", default="auto", help="libsvtav1 (AV1, LeRobot's default), libx264, or auto")
    q.add_argument("--crf", type=int, default=30)
    q.add_argument("--fps", type=int, default=20)
    q.add_argument("--robot-type", default="egoguide_umi")
    q.add_argument("--overwrite", action="store_true")
    q.set_defaults(func=cmd_export)

    q = dsub.add_parser("verify", help="check every episode file against its catalog checksum and record CRCs")
    store_args(q)
    q.set_defaults(func=cmd_verify)

    try:  # the guidance package adds "dataset coverage" when it is installed
        from egoguide.workstation.guidance.cli import add_coverage_parser
    except ImportError:
        pass
    else:
        add_coverage_parser(dsub)

    # -- replay ---------------------------------------------------------------------------------
    p = sub.add_parser("replay", help="feed a session log through the real ingest, recorder, store and filters",
                       description="Replay an LCM session log (any part of a rotated session) through the same "
                                   "pipeline as the live daemon, into a store.")
    p.add_argument("session_log")
    p.add_argument("--config", "-c", metavar="FILE", help="workstation.toml (store, recorder and filter settings)")
    p.add_argument("--store", help="store to record into (default: the config's)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--speed", type=float, default=1.0, help="playback speed factor (default 1 = as recorded)")
    g.add_argument("--fast", action="store_true", help="as fast as possible")
    p.add_argument("--session", help="session name for the episodes (default: the log's own, else its file name)")
    p.add_argument("--ignore-log-settings", action="store_true",
                   help="use the config's recorder settings, filters and tool calibration, not the ones the log "
                        "records (default: the session as it was: scene, operator, guided per episode, filters "
                        "unless --config is given, the tool calibration unless the config names one)")
    p.set_defaults(func=cmd_replay)


# ---- helpers ------------------------------------------------------------------------------------

def _config(path: str | None):
    from egoguide.workstation.config import WorkstationConfig, load

    return load(path) if path else WorkstationConfig()


def _store_root(args: argparse.Namespace) -> Path:
    if getattr(args, "store", None):
        return Path(args.store)
    if getattr(args, "config", None):
        return _config(args.config).store_path
    if os.environ.get(ENV_STORE):
        return Path(os.environ[ENV_STORE])
    return _config(None).store_path


def _open_store(args: argparse.Namespace, readonly: bool = True):
    from egoguide.workstation.store import Store

    root = _store_root(args)
    if not (root / "catalog.sqlite").exists():
        raise SystemExit(f"no store at {root} (give --store DIR or --config FILE)")
    return Store(root, readonly=readonly) if readonly else Store(root, recover=False)


def _rows(store, args: argparse.Namespace, **kw: Any):
    return store.catalog.episodes(task=args.task, session=args.session, **kw)


def _progress(total: int, desc: str):
    if not sys.stderr.isatty():
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    bar = tqdm(total=total, desc=desc, unit="ep")

    def cb(done: int, _total: int) -> None:
        bar.n = done
        bar.refresh()
        if done >= _total:
            bar.close()

    return cb


def _parse_value(text: str) -> Any:
    import tomllib

    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


# ---- commands -----------------------------------------------------------------------------------

def cmd_run(args: argparse.Namespace) -> int:
    from egoguide.workstation.config import load
    from egoguide.workstation.daemon import WorkstationDaemon

    try:
        cfg = load(args.config) if args.config else _config(None)
    except (OSError, ValueError) as e:
        print(f"egoguide workstation: bad config: {e}", file=sys.stderr)
        return 2
    state = args.state_dir or (None if args.config else os.environ.get("STATE_DIRECTORY", "").split(":")[0] or None)
    if state:
        cfg = replace(cfg, state_dir=state)
    if args.store:
        cfg = replace(cfg, store_dir=args.store)
    if args.listen:
        cfg = replace(cfg, ingest=replace(cfg.ingest, urls=list(args.listen)))
    if args.lcm:
        cfg = replace(cfg, ingest=replace(cfg.ingest, lcm_url=args.lcm))
    if args.session:
        cfg = replace(cfg, recorder=replace(cfg.recorder, session=args.session))
    if args.no_session_log:
        cfg = replace(cfg, session_log=replace(cfg.session_log, enabled=False))
    return WorkstationDaemon(cfg).run()


def cmd_check_config(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from egoguide.workstation.config import load

    try:
        cfg = load(args.config)
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    d = asdict(cfg)
    d["resolved"] = {"store": str(cfg.store_path), "session_logs": str(cfg.session_dir)}
    print(json.dumps(d, indent=2, default=str))
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    store = _open_store(args)
    rows = _rows(store, args, status=args.status)
    if args.json:
        from dataclasses import asdict

        print(json.dumps([asdict(r) for r in rows], indent=2, default=str))
        return 0
    for r in rows:
        flags = "".join(c for c, on in (("P", r.partial), ("G", r.guided), ("I", r.interrupted),
                                        ("R", r.recovered), ("F", r.fragment)) if on) or "-"
        why = ",".join(r.reason_codes)
        print(f"{r.id:40s} {r.status:9s} {flags:4s} {r.frames:6d} fr {r.duration_s:7.2f} s  {r.task!r:24s} {why}")
    print(f"{len(rows)} episode(s)  (flags: P partial, G guided, I interrupted, R recovered, "
          "F fragment: its start was not recorded)")
    return 0


def cmd_stats(args: argparse.Namespace) -> int:
    from egoguide.workstation.dataset import stats as S

    store = _open_store(args)
    by = [b.strip() for b in args.by.split(",") if b.strip()]
    try:
        groups = S.compute(_rows(store, args), by)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(S.to_json(groups) if args.json else S.table(groups, by))
    if args.plot:
        path = S.length_plot(groups, args.plot, by)
        print(f"episode-length distribution: {path}", file=sys.stderr)
    return 0


def cmd_filter(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from egoguide.workstation.filters import FilterConfig, evaluate

    cfg = _config(args.config)
    fd = asdict(cfg.filters)
    for item in args.set:
        name, sep, value = item.partition("=")
        if not sep:
            print(f"error: --set wants NAME=VALUE, got {item!r}", file=sys.stderr)
            return 2
        fd[name.strip()] = _parse_value(value.strip())
    try:
        fc = FilterConfig.from_dict(fd)
    except (ValueError, TypeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    store = _open_store(args, readonly=args.dry_run)
    rows = _rows(store, args)
    changed = 0
    counts = {"accepted": 0, "rejected": 0}
    cb = _progress(len(rows), "filtering")
    for k, row in enumerate(rows):
        with store.load_episode(row.id) as ep:
            d = evaluate(ep, fc, cache_dir=store.metrics_dir if not args.dry_run else None)
            mem = len(ep.downsample(fc.memory_rate_hz)) if d.accepted else 0
        new = "accepted" if d.accepted else "rejected"
        counts[new] += 1
        if new != row.status:
            changed += 1
            why = "; ".join(f"{r.code}: {r.detail}" for r in d.reasons) or "passes every check"
            print(f"{row.id}: {row.status} -> {new}  ({why})")
        if not args.dry_run:
            store.catalog.set_decision(row.id, d.accepted, d.reason_dicts, d.config, mem)
        if cb:
            cb(k + 1, len(rows))
    verb = "would change" if args.dry_run else "changed"
    print(f"{len(rows)} episode(s): {counts['accepted']} accepted, {counts['rejected']} rejected; {changed} {verb}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from egoguide.workstation.dataset.lerobot import ExportConfig, export_lerobot

    store = _open_store(args)
    rows = _rows(store, args) if args.include_rejected else _rows(store, args, accepted=True)
    if not rows:
        print("nothing to export (no accepted episodes match)", file=sys.stderr)
        return 1
    cfg = ExportConfig(fps=args.fps, vcodec=args.vcodec, crf=args.crf, robot_type=args.robot_type,
                       include_fragments=args.include_fragments)
    try:
        res = export_lerobot(store, args.out, rows, cfg, overwrite=args.overwrite,
                             progress=_progress(len(rows), "exporting"))
    except (FileExistsError, ValueError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"wrote {res.root}: LeRobotDataset v3.0, {res.episodes} episodes, {res.frames} frames, "
          f"{len(res.tasks)} task(s), video {res.vcodec}, in {res.seconds:.1f} s")
    if res.fragments_left_out:
        print(f"left out {len(res.fragments_left_out)} fragment(s) (start not recorded; --include-fragments "
              "takes them)", file=sys.stderr)
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    store = _open_store(args)
    bad = 0
    rows = _rows(store, args)
    for r in rows:
        ok, why = store.verify(r.id)
        if not ok:
            bad += 1
            print(f"{r.id}: BAD: {why}")
    print(f"{len(rows) - bad} of {len(rows)} episode(s) verified")
    return 1 if bad else 0


def cmd_replay(args: argparse.Namespace) -> int:
    from egoguide.workstation.replay import replay

    try:
        cfg = _config(args.config)
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.store:
        cfg = replace(cfg, store_dir=args.store)
    try:
        res = replay(args.session_log, cfg, speed=args.speed, fast=args.fast, session=args.session,
                     use_log_settings=not args.ignore_log_settings, filters_from_log=not args.config)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"replayed {res.events} events ({res.bad} bad) from {len(res.files)} file(s), "
          f"{res.log_span_s:.1f} s of log in {res.wall_s:.1f} s, into {cfg.store_path} "
          f"({'the session as the log records it' if res.settings == 'log' else 'the config settings'})")
    from egoguide.workstation.store import Store

    store = Store(cfg.store_path, readonly=True)
    for eid in res.episodes:
        r = store.catalog.get(eid)
        if r is not None:
            print(f"  {r.id}: {r.status}, {r.frames} frames, {r.duration_s:.2f} s"
                  + (f"  ({', '.join(r.reason_codes)})" if r.reason_codes else ""))
    return 0
