"""``egoguide fuzz``: fuzz every decoder of the protocol (the engine and targets are in ``fuzz.py``)."""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from egoguide.protocol import fuzz
from egoguide.protocol.fuzz import STARTUP_S, _have_atheris, _report, _reproduce, _run_all, _select, targets


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "fuzz", help="fuzz every decoder (coverage-guided with atheris where installed)",
        description=str(fuzz.__doc__).split("\n\n")[0] + " Any exception other than ProtocolError, any hang and any "
                    "allocation beyond the limits is a finding; the exit status is 1 if there was one.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--seconds", type=float, default=60.0, help="total fuzzing time, shared by the targets (60)")
    p.add_argument("--target", action="append", metavar="NAME",
                   help="fuzz only this target (repeatable; prefix match, e.g. 'body')")
    p.add_argument("--list", action="store_true", help="list the targets and exit")
    p.add_argument("--engine", choices=["auto", "atheris", "random"], default="auto",
                   help="auto: atheris if installed, else the mutation fuzzer")
    p.add_argument("--jobs", type=int, default=max(1, min(4, (os.cpu_count() or 2) - 1)),
                   help="targets fuzzed at once (default: CPUs - 1, at most 4)")
    p.add_argument("--timeout", type=float, default=5.0, help="per-input time limit in seconds (5)")
    p.add_argument("--rss-limit-mb", type=int, default=1536, help="memory limit per target process (1536)")
    p.add_argument("--corpus", help="keep the corpus in DIR/TARGET (default: a temporary copy of the seeds)")
    p.add_argument("--artifacts", default="fuzz-findings",
                   help="where inputs of findings are saved (default ./fuzz-findings, made only on a finding)")
    p.add_argument("--seed", type=int, default=0, help="random seed (0: a fresh one)")
    p.add_argument("--reproduce", metavar="FILE", help="run one saved input through --target and report")
    p.set_defaults(func=cmd_fuzz)


def cmd_fuzz(args: argparse.Namespace) -> int:
    ts = targets()
    if args.list:
        for t in ts.values():
            why = t.available()
            print(f"{t.name:24s} {t.help}" + (f"  [unavailable: {why}]" if why else ""))
        return 0
    try:
        chosen = _select(ts, args.target)
    except KeyError as e:
        print(f"egoguide fuzz: no target {e.args[0]!r}; see egoguide fuzz --list", file=sys.stderr)
        return 2
    if args.reproduce:
        return _reproduce(chosen, Path(args.reproduce), args.timeout)
    engine = args.engine
    if engine == "auto":
        engine = "atheris" if _have_atheris() else "random"
    elif engine == "atheris" and not _have_atheris():
        print("egoguide fuzz: atheris is not installed (pip install atheris)", file=sys.stderr)
        return 2
    runnable = []
    for t in chosen:
        why = t.available()
        if why:
            print(f"skip {t.name}: {why}")
        else:
            runnable.append(t)
    if not runnable:
        print("egoguide fuzz: nothing to fuzz", file=sys.stderr)
        return 2
    jobs = max(1, args.jobs)
    rounds = -(-len(runnable) // jobs)
    per = max(1.0, args.seconds / rounds - STARTUP_S)
    seed = args.seed or int.from_bytes(os.urandom(4), "little")
    print(f"fuzzing {len(runnable)} target(s) with {engine} in {args.seconds:.0f} s (about {per:.1f} s each, "
          f"{jobs} at a time), seed {seed}", flush=True)
    work = tempfile.mkdtemp(prefix="egoguide-fuzz-")
    t0 = time.monotonic()
    try:
        results = _run_all(runnable, engine, args.seconds, jobs, Path(work), args, seed)
        wall = time.monotonic() - t0
        note = ""
        if wall > args.seconds * 1.2 + 5:
            note = (f" (over the {args.seconds:.0f} s asked: every target fuzzes at least 1 s and its process "
                    f"takes a while to start on this machine; --jobs or --target shortens it)")
        print(f"wall time {wall:.1f} s{note}")
        return _report(results, Path(args.artifacts))  # before the work folder (and its artifacts) goes
    finally:
        shutil.rmtree(work, ignore_errors=True)
