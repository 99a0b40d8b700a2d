"""The ``egoguide`` command. Subcommands live next to the code they drive and are imported lazily,
so ``egoguide edge run`` on a Pi never imports torch and a missing extra gives a clear message.

One way to add a command: a package's ``cli.py`` defines ``register(subparsers)``, which adds the
command's parser(s) and sets ``func`` on each; ``COMMANDS`` below names the module. A module may add
several top-level commands (``egoguide.workstation.cli`` adds ``workstation``, ``dataset`` and
``replay``); it is imported once.

Flags mean the same everywhere, spelt one way:

- ``--config/-c FILE``: the command's TOML config (read by ``egoguide.common.config``: unknown keys are
  errors); ``train --config`` also takes a checkpoint's JSON ``PolicyConfig``;
- ``--out/-o PATH``: what the command writes (a file or a folder), never a positional argument;
- ``--json``: print machine-readable JSON instead of the table (a switch, never a file name);
- ``--seed N``: the random seed;
- ``--key-file FILE``: the HMAC key of the links;
- ``--store DIR``: the episode store read (or recorded into).

Positional arguments are only what a command reads (``replay SESSION_LOG``, ``protocol FILE``).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# name -> (module that defines ``register(subparsers)``, one-line help). Order here is the order in ``--help``.
COMMANDS: dict[str, tuple[str, str]] = {
    "version": ("egoguide.cli.basic", "print the package and protocol versions"),
    "protocol": ("egoguide.cli.basic", "decode and pretty-print a message; print the spec version"),
    "fuzz": ("egoguide.protocol.cli", "fuzz every decoder (coverage-guided with atheris where installed)"),
    "train": ("egoguide.workstation.policy.cli", "train a policy: base (Wrist-Only), direct (Wrist+Ego) or gerp"),
    "robot-bridge": ("egoguide.workstation.control.cli", "the robot bridge: safety limits, watchdog, auth"),
    "deploy": ("egoguide.workstation.control.cli", "the 10 Hz policy runner: policy -> timed targets -> bridge"),
    "eval": ("egoguide.sim.cli", "evaluate policies in simulation: success rate / task progress"),
    "edge": ("egoguide.edge.cli", "the Raspberry Pi edge service: capture, merge and stream"),
    "emulate": ("egoguide.hw.cli", "emulated headset, encoder, or a whole rig on loopback"),
    "calibrate": ("egoguide.calibration.cli", "calibration: gripper encoder, fisheye intrinsics, hand-eye, egocentric camera, latency"),
    "workstation": ("egoguide.workstation.cli", "the workstation daemon: ingest, record, filter, store"),
    "dataset": ("egoguide.workstation.cli", "dataset tools: list, stats, filter, export (LeRobot), verify"),
    "replay": ("egoguide.workstation.cli", "feed a session log through the real recording pipeline"),
    "guidance": ("egoguide.workstation.guidance.cli", "guidance encoders and memories: check, inspect, rebuild"),
    "sim": ("egoguide.sim.cli", "the simulated world: tasks, snapshots, a simulated person at the headset"),
    "demo": ("egoguide.cli.demo", "the whole system on this machine: simulated person, edge, workstation"),
}


class _LazyGroup:
    """Registers each module once even when it provides several subcommands."""

    def __init__(self, sub: argparse._SubParsersAction) -> None:
        self.sub = sub
        self.done: set[str] = set()
        self.failed: dict[str, str] = {}

    def load(self, name: str, module: str, help_: str) -> None:
        if module in self.done:
            return
        try:
            mod = importlib.import_module(module)
        except ImportError as e:  # an extra is not installed: keep the command visible, explain on use
            self.failed[name] = f"{e}"
            p = self.sub.add_parser(name, help=f"{help_} [unavailable: {e.name or e}]")
            p.set_defaults(func=lambda a, _n=name, _e=e: _unavailable(_n, _e))
            return
        mod.register(self.sub)
        self.done.add(module)


def _unavailable(name: str, e: ImportError) -> int:
    print(f"egoguide {name}: needs a package that is not installed ({e}).\n"
          f"Install the matching extra, e.g. pip install 'egoguide[workstation]' or 'egoguide[edge]'.",
          file=sys.stderr)
    return 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="egoguide",
        description="EgoGuide: robot-free demonstration collection with egocentric guidance, and GERP.",
        epilog="Run 'egoguide COMMAND --help' for the options of one command.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    group = _LazyGroup(sub)
    for name, (module, help_) in COMMANDS.items():
        group.load(name, module, help_)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0 if args.command is None else 2
    from egoguide.cli.logs import setup_logging

    setup_logging(args.verbose)
    try:
        rc = args.func(args)
    except KeyboardInterrupt:
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
