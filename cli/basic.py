"""``egoguide version`` and ``egoguide protocol``."""

from __future__ import annotations

import argparse
import json
import sys
from importlib import metadata
from typing import Any

from egoguide.protocol import SPEC_VERSION, ProtocolError, decode_envelope, load_key
from egoguide.protocol.pretty import to_jsonable


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("version", help="print the package and protocol versions")
    p.set_defaults(func=cmd_version)

    p = sub.add_parser(
        "protocol", help="decode and pretty-print a message; print the spec version",
        description="Decode one encoded message (a file, or stdin with '-') and print it as JSON.",
    )
    p.add_argument("file", nargs="?", help="encoded message ('-' for stdin); omit to print the spec version")
    p.add_argument("--key-file", help="verify the HMAC tag with this key")
    p.add_argument("--images", choices=["summary", "base64"], default="summary",
                   help="how to print image and byte fields (default: size and a hash)")
    p.set_defaults(func=cmd_protocol)


def cmd_version(args: argparse.Namespace) -> int:
    try:
        v = metadata.version("egoguide")
    except metadata.PackageNotFoundError:
        v = "unknown (not installed)"
    print(f"egoguide {v}\nprotocol {SPEC_VERSION}")
    return 0


def cmd_protocol(args: argparse.Namespace) -> int:
    if not args.file:
        print(f"EgoGuide protocol {SPEC_VERSION} (see protocol/SPEC.md)")
        return 0
    data = sys.stdin.buffer.read() if args.file == "-" else open(args.file, "rb").read()
    key = load_key(args.key_file) if args.key_file else None
    try:
        env = decode_envelope(data, key=key)
    except ProtocolError as e:
        print(f"error [{e.code}]: {e}", file=sys.stderr)
        return 1
    out: dict[str, Any] = {
        "version": list(env.version), "type": env.type, "sender": env.sender, "epoch": env.epoch,
        "seq": env.seq, "t_ns": env.t_ns, "clock": env.clock, "authenticated": env.authenticated,
        "bytes": env.size, "body": to_jsonable(env.msg, images=args.images),
    }
    json.dump(out, sys.stdout, indent=2)
    print()
    return 0
