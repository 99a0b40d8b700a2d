"""Command line: ``egoguide dataset coverage`` and ``egoguide guidance {encoders,info,rebuild}``."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

FACTORY = "egoguide.workstation.guidance.service:create"


# --- shared options -------------------------------------------------------------------------------
def _encoder_args(q: argparse.ArgumentParser) -> None:
    q.add_argument("--encoder", action="append", default=[], metavar="NAME[=MODEL]",
                   help="encoder to use, repeatable: builtin, dinov2=/models/dinov2-small, clip=HUB_ID "
                        "(default: the config's guidance encoders, else builtin)")
    q.add_argument("--config", "-c", metavar="FILE",
                   help="workstation.toml: guidance settings from its [[consumers]] entry")
    q.add_argument("--device", default="auto", help="encoder device: auto, cpu, cuda")
    q.add_argument("--allow-download", action="store_true",
                   help="let a hub id be downloaded into the local cache (off by default)")


def guidance_config(args: argparse.Namespace) -> Any:
    """The GuidanceConfig from --config (the guidance consumer's options) and --encoder overrides."""
    from egoguide.common.config import read_toml
    from egoguide.workstation.guidance.config import ConfigError, EncoderSpec, GuidanceConfig

    opts: dict[str, Any] = {}
    file = ""
    if getattr(args, "config", None):
        file = str(args.config)
        data = read_toml(file, ConfigError)
        for c in data.get("consumers", []):
            if c.get("factory") == FACTORY:  # the daemon passes [consumers.options]; accept inline keys too
                opts = dict(c.get("options") or {k: v for k, v in c.items() if k != "factory"})
                opts.pop("session", None)
        if "guidance" in data:
            opts.update(data["guidance"])
    cfg = GuidanceConfig.from_dict(opts, file=file)
    if args.encoder:
        specs = []
        for e in args.encoder:
            name, _, model = e.partition("=")
            specs.append(EncoderSpec(name, model=model, device=args.device, allow_download=args.allow_download))
        cfg.encoders = specs
    else:
        for s in cfg.encoders:
            s.allow_download = s.allow_download or args.allow_download
            if args.device != "auto":
                s.device = args.device
    return cfg


def _open_store(path: str):
    from egoguide.workstation.store import Store

    root = Path(path)
    if not (root / "catalog.sqlite").exists():
        raise SystemExit(f"no store at {root} (no catalog.sqlite)")
    return Store(root, readonly=True)


def _episodes(store: Any, args: argparse.Namespace):
    rows = store.catalog.episodes(task=args.task, session=args.session,
                                  accepted=None if getattr(args, "all", False) else True)
    for r in rows:  # lazily, each episode closed once the consumer moved on
        try:
            ep = store.load_episode(r.id)
        except Exception as e:  # noqa: BLE001 - a damaged episode is reported and skipped
            print(f"skipping {r.id}: {e}", file=sys.stderr)
            continue
        try:
            yield ep
        finally:
            ep.close()


class _Counter:
    def __init__(self, it: Any) -> None:
        self.it, self.n = it, 0

    def __iter__(self):
        for x in self.it:
            self.n += 1
            yield x


# --- dataset coverage ------------------------------------------------------------------------------
def add_coverage_parser(dataset_subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Adds ``coverage`` to the ``egoguide dataset`` group."""
    q = dataset_subparsers.add_parser(
        "coverage", help="feature covariance trace per view and encoder, and a 2-D map comparing datasets",
        description="Encode the downsampled frames of a store's accepted episodes with the guidance encoders and "
                    "report the trace of the feature covariance per view and encoder (and the wrist-pose "
                    "spread); with --compare, the same for a second store and the change relative to the "
                    "first, plus a PNG of a shared PCA or t-SNE projection.")
    q.add_argument("--store", required=True, metavar="DIR", help="store folder")
    q.add_argument("--compare", metavar="DIR2", help="a second store to compare with (e.g. guided vs unguided)")
    q.add_argument("--task", help="only this task")
    q.add_argument("--session", help="only this session")
    q.add_argument("--all", action="store_true", help="include rejected episodes")
    q.add_argument("--rate", type=float, default=None, help="frames per second taken from each episode "
                                                              "(default: guidance memory_rate_hz, 2)")
    q.add_argument("--plot", metavar="PNG", help="write the projection here (default with --compare: coverage.png)")
    q.add_argument("--projection", choices=["pca", "tsne"], default="pca")
    q.add_argument("--max-points", type=int, default=1500, help="points per dataset in the projection")
    q.add_argument("--json", action="store_true", help="print the rows as JSON")
    _encoder_args(q)
    q.set_defaults(func=cmd_coverage)
    return q


def cmd_coverage(args: argparse.Namespace) -> int:
    from egoguide.workstation.guidance.coverage import (
        coverage_rows,
        dataset_features,
        format_table,
        plot_projection,
    )
    from egoguide.workstation.guidance.encoders import EncoderError
    from egoguide.workstation.guidance.engine import GuidanceEngine

    try:
        engine = GuidanceEngine(guidance_config(args))
    except EncoderError as e:
        print(f"egoguide dataset coverage: {e}", file=sys.stderr)
        return 2
    feats: dict[str, dict[str, Any]] = {}
    poses: dict[str, Any] = {}
    for d in [args.store, *([args.compare] if args.compare else [])]:
        name = Path(d).resolve().name
        if name in feats:
            name = str(Path(d).resolve())
        store = _open_store(d)
        try:
            t0 = time.perf_counter()
            count = _Counter(_episodes(store, args))
            feats[name], poses[name] = dataset_features(count, engine, args.rate)
            print(f"{name}: {count.n} episodes, {len(poses[name])} frames encoded in "
                  f"{time.perf_counter() - t0:.1f} s", file=sys.stderr)
        finally:
            store.close()
    rows = coverage_rows(feats, poses)
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        print(f"encoders: {engine.describe_encoders()}")
        print(format_table(rows))
    plot = args.plot or ("coverage.png" if args.compare else None)
    if plot:
        plot_projection(feats, plot, args.projection, args.max_points)
        print(f"projection written to {plot}", file=sys.stderr)
    return 0


# --- egoguide guidance ... -------------------------------------------------------------------------
def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("guidance", help="guidance encoders and memories: check encoders, inspect, rebuild",
                       description="Tools for the online coverage guidance (paper §3.2).")
    gsub = p.add_subparsers(dest="g_command", metavar="ACTION")
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])

    q = gsub.add_parser("encoders", help="load the configured encoders, print what runs and its speed")
    _encoder_args(q)
    q.set_defaults(func=cmd_encoders)

    q = gsub.add_parser("info", help="what a memory folder holds")
    q.add_argument("memory_dir")
    q.set_defaults(func=cmd_info)

    q = gsub.add_parser("rebuild", help="rebuild the memories from a store's accepted episodes")
    q.add_argument("--store", required=True, metavar="DIR", help="store folder")
    q.add_argument("--out", "-o", dest="memory_dir", required=True, metavar="DIR",
                   help="memory folder to write (the guidance consumer's memory_dir)")
    q.add_argument("--task", help="only this task")
    q.add_argument("--session", help="only this session")
    _encoder_args(q)
    q.set_defaults(func=cmd_rebuild, all=False)


def cmd_encoders(args: argparse.Namespace) -> int:
    import numpy as np

    from egoguide.workstation.guidance.encoders import EncoderError, create_encoders

    try:
        encs = create_encoders(guidance_config(args).encoders)
    except EncoderError as e:
        print(f"egoguide guidance encoders: {e}", file=sys.stderr)
        return 2
    img = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    for enc in encs:
        enc.encode([img])
        t0 = time.perf_counter()
        n = 8
        enc.encode([img] * n)
        dt = (time.perf_counter() - t0) / n
        print(f"{enc.label}: {enc.describe()}  fingerprint {enc.fingerprint}  {1 / dt:.1f} images/s (640x480)")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    root = Path(args.memory_dir)
    found = False
    for task_json in sorted(root.rglob("task.json")):
        found = True
        meta = json.loads(task_json.read_text())
        label = meta.get("task", "") + (f" @ {meta['session']}" if meta.get("session") else "")
        print(f"{label!r}: {len(meta.get('episodes', {}))} episodes  ({task_json.parent})")
        for enc, desc in meta.get("encoders", {}).items():
            print(f"  encoder {enc}: {desc}")
        for mj in sorted(task_json.parent.glob("*/meta.json")):
            m = json.loads(mj.read_text())
            print(f"  {mj.parent.name:<20} {m['n']:>8} items  k={m['k']} loo={m['loo']} {m['dtype']}×{m['width']}")
        pending = task_json.parent / "pose" / "pending.npz"
        if pending.exists() and not (task_json.parent / "pose" / "meta.json").exists():
            import numpy as np

            with np.load(pending) as z:
                print(f"  {'pose':<20} {len(z['poses']):>8} poses, waiting for enough to estimate distance scales")
    if not found:
        print(f"no guidance memories under {root}", file=sys.stderr)
        return 1
    return 0


def cmd_rebuild(args: argparse.Namespace) -> int:
    from egoguide.workstation.guidance.encoders import EncoderError
    from egoguide.workstation.guidance.engine import GuidanceEngine

    cfg = guidance_config(args)
    cfg.memory_dir = args.memory_dir
    try:
        engine = GuidanceEngine(cfg)
    except EncoderError as e:
        print(f"egoguide guidance rebuild: {e}", file=sys.stderr)
        return 2
    store = _open_store(args.store)
    t0 = time.perf_counter()
    try:
        eps = _episodes(store, args)

        def progress(i: int, rep: Any) -> None:
            if sys.stderr.isatty():
                print(f"\r{i} episodes ({rep.id})", end="", file=sys.stderr)

        n = engine.rebuild(eps, task=args.task, session=args.session, progress=progress)
    finally:
        store.close()
    if sys.stderr.isatty():
        print(file=sys.stderr)
    print(f"rebuilt from {n} episodes in {time.perf_counter() - t0:.1f} s: {engine.status_line()}")
    return 0
