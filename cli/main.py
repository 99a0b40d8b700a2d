"""The ``egoguide`` command. Subcommands live next to the code they drive and are imported lazily,
so ``egoguide edge run`` on a Pi never imports torch and a missing extra gives a clear message.

``COMMANDS`` maps a name to ``(module, help)`` or ``(module, help, extensions)``. ``module`` defines
``register(subparsers)`` and adds the command's parser (with ``func`` set). ``extensions`` is a tuple of
further modules that add subcommands to that command's group without the group's module importing
them -- so a group in ``hw`` can gain a subcommand that needs ``edge`` and ``workstation`` (which ``hw``
must not import), e.g. ``egoguide sim collect`` from ``egoguide.cli.collect``. Each extension defines
``extend(group_subparsers)``, called with the subparsers action of the command's parser after its
module registered it; an extension that cannot be imported (a missing extra) is left out and the group
works without it.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# name -> (module that defines ``register(subparsers)``, one-line help[, extension modules]). Each module
# adds its own parser(s) and sets ``func`` on them (extensions: see the module docstring). Order here is
# the order in ``--help``.
COMMANDS: dict[str, tuple[str, str] | tuple[str, str, tuple[str, ...]]] = {
    "version": ("egoguide.cli.basic", "print the package and protocol versions"),
    "protocol": ("egoguide.cli.basic", "decode and pretty-print a message; print the spec version"),
    "fuzz": ("egoguide.protocol.fuzz", "fuzz every decoder (coverage-guided with atheris where installed)"),
    "train": ("egoguide.workstation.policy.cli", "train a policy: base (Wrist-Only), direct (Wrist+Ego) or gerp"),
    "robot-bridge": ("egoguide.workstation.deploy.bridge", "the robot bridge: safety limits, watchdog, auth"),
    "deploy": ("egoguide.workstation.deploy.runner", "the 10 Hz policy runner: policy -> timed targets -> bridge"),
    "eval": ("egoguide.workstation.deploy.eval", "evaluate policies in simulation: success rate / task progress"),
    "edge": ("egoguide.edge.cli", "the Raspberry Pi edge service: capture, merge and stream"),
    "emulate": ("egoguide.hw.emulate_cli", "emulated headset, encoder, or a whole rig on loopback"),
    "calibrate": ("egoguide.hw.calibrate_cli", "calibration: gripper encoder, fisheye intrinsics, hand-eye, egocentric camera, latency"),
    "workstation": ("egoguide.workstation.cli", "the workstation daemon: ingest, record, filter, store"),
    "dataset": ("egoguide.workstation.cli", "dataset tools: list, stats, filter, export (LeRobot), verify"),
    "replay": ("egoguide.workstation.cli", "feed a session log through the real recording pipeline"),
    "guidance": ("egoguide.workstation.guidance.cli", "guidance encoders and memories: check, inspect, rebuild"),
    "sim": ("egoguide.hw.sim.cli", "the simulated world: tasks, snapshots, a simulated person at the headset",
            ("egoguide.cli.collect",)),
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

    def extend(self, name: str, modules: tuple[str, ...]) -> None:
        """Let each of ``modules`` add subcommands to the group ``name`` (its ``extend(subparsers)``)."""
        parser = self.sub.choices.get(name)
        if parser is None or name in self.failed:
            return
        group = next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None)
        if group is None:
            raise RuntimeError(f"egoguide {name} has no subcommands to extend")
        for module in modules:
            try:
                mod = importlib.import_module(module)
            except ImportError as e:  # a missing extra: the group works without this subcommand
                self.failed[f"{name} ({module})"] = f"{e}"
                continue
            mod.extend(group)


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
    for name, (module, help_, *more) in COMMANDS.items():
        group.load(name, module, help_)
        if more:
            group.extend(name, more[0])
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
