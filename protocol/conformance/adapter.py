"""The reference implementation behind the conformance contract (README.md): ``egoguide.protocol`` itself.

``python -m egoguide.protocol.conformance.adapter`` reads one JSON request per line on stdin and writes
one JSON answer per line on stdout, until end of input.
"""

from __future__ import annotations

import json
import sys
from typing import Any

from egoguide.protocol import MESSAGE_TYPES, ProtocolError, decode_envelope, encode, load_key
from egoguide.protocol.pretty import envelope_to_jsonable, from_jsonable


def _key(req: dict[str, Any]) -> bytes | None:
    if req.get("key_file"):
        return load_key(req["key_file"])
    kh = req.get("key_hex")
    return bytes.fromhex(kh) if kh else None


def handle(req: dict[str, Any]) -> dict[str, Any]:
    """One request -> its answer."""
    op = req.get("op")
    if op == "decode":
        try:
            env = decode_envelope(bytes.fromhex(req["hex"]), _key(req))
        except ProtocolError as e:
            return {"ok": False, "code": e.code, "detail": str(e)}
        return {"ok": True, "message": envelope_to_jsonable(env)}
    if op == "encode":
        m = req["message"]
        msg = from_jsonable(MESSAGE_TYPES[m["type"]], m["body"])
        data = encode(msg, _key(req), sender=m["sender"], seq=m["seq"], t_ns=m["t_ns"], clock=m["clock"],
                      epoch=m["epoch"], minor=m["version"][1])
        return {"hex": data.hex()}
    if op == "hello":
        return {"name": "egoguide.protocol (Python reference)", "ops": ["decode", "encode"]}
    return {"error": f"unknown op {op!r}"}


def main() -> int:
    for line in sys.stdin:
        if not line.strip():
            continue
        try:
            out = handle(json.loads(line))
        except Exception as e:  # the contract: a failed request is an answer, never a dead process
            out = {"error": f"{type(e).__name__}: {e}"}
        sys.stdout.write(json.dumps(out) + "\n")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
