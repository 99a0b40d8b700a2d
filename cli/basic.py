"""``egoguide version`` and ``egoguide protocol``."""

from __future__ import annotations

import argparse
import json
import sys
from importlib import metadata
from typing import Any

from egoguide.protocol import SPEC_VERSION, ProtocolError, decode_envelope, is_exumi, load_key, parse_exumi
from egoguide.protocol.limits import DEFAULT_LIMITS
from egoguide.protocol.pretty import envelope_to_jsonable, to_jsonable


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("version", help="print the package and protocol versions")
    p.set_defaults(func=cmd_version)

    p = sub.add_parser(
        "protocol", help="decode and pretty-print a message; print the spec version",
        description="Decode one encoded message (a file, or stdin with '-') and print it as JSON: the "
                    "envelope fields and the body. An exUMI text datagram (EE,Y|N,...) is accepted too. "
                    "Without FILE, print the protocol version. Exit status 1 if the message is refused.",
    )
    p.add_argument("file", nargs="?", help="encoded message ('-' for stdin); omit to print the spec version")
    p.add_argument("--key-file", help="verify the HMAC tag with this key (hex or raw, chmod 600)")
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


def _fail(text: str) -> int:
    print(f"egoguide protocol: {text}", file=sys.stderr)
    return 1


def cmd_protocol(args: argparse.Namespace) -> int:
    if not args.file:
        print(f"EgoGuide protocol {SPEC_VERSION} (see protocol/SPEC.md)")
        return 0
    limit = DEFAULT_LIMITS.max_message_bytes
    try:
        if args.file == "-":
            data = sys.stdin.buffer.read(limit + 1)
        else:
            with open(args.file, "rb") as f:
                data = f.read(limit + 1)  # never read more than a message may be
    except OSError as e:
        return _fail(f"cannot read {args.file}: {e.strerror or e}")
    try:
        key = load_key(args.key_file) if args.key_file else None
    except (OSError, ValueError) as e:
        return _fail(f"cannot use key file {args.key_file}: {e}")
    out: dict[str, Any]
    try:
        if is_exumi(data):
            out = {"exumi": True, "body": to_jsonable(parse_exumi(data, 0), images=args.images)}
        else:
            out = envelope_to_jsonable(decode_envelope(data, key=key), images=args.images)
            out["bytes"] = len(data)
    except ProtocolError as e:
        return _fail(f"{args.file}: refused [{e.code}]: {e}")
    json.dump(out, sys.stdout, indent=2)
    print()
    return 0
