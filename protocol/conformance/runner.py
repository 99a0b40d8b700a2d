"""Drive an implementation over the golden vectors through the JSON-lines contract of README.md.

For each vector, in name order:

- a good vector (``NAME.json`` has no ``error``): ``decode`` its bytes; the answer must be ``ok`` and its
  ``message`` equal the JSON (numbers compared by value, so 1 and 1.0 agree; booleans are not numbers).
  With ``reencode: true`` it also asks ``encode`` for that message and decodes the returned bytes with
  the reference decoder: they must give the same JSON again (equal bytes are reported, not required).
- a bad vector: ``decode`` must answer ``ok: false`` with the vector's ``code``.

Exit status 0 if every check passed, 1 if any failed, 2 if the implementation could not be run.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

META = ("key_hex", "reencode", "note")


@dataclass
class Result:
    name: str
    check: str  # "decode", "refuse" or "encode"
    ok: bool
    detail: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


def vectors_dir() -> Path:
    return Path(str(resources.files("egoguide.protocol") / "vectors"))


def diff(want: Any, got: Any, path: str = "$") -> str | None:
    """Where ``got`` first differs from ``want`` (JSON values), or None."""
    if isinstance(want, bool) or isinstance(got, bool):
        return None if type(want) is type(got) and want == got else f"{path}: want {want!r}, got {got!r}"
    if isinstance(want, int | float) and isinstance(got, int | float):
        return None if want == got else f"{path}: want {want!r}, got {got!r}"
    if isinstance(want, dict) and isinstance(got, dict):
        for k in want:
            if k not in got:
                return f"{path}.{k}: missing"
            d = diff(want[k], got[k], f"{path}.{k}")
            if d:
                return d
        extra = sorted(set(got) - set(want))
        return f"{path}: unexpected keys {extra}" if extra else None
    if isinstance(want, list) and isinstance(got, list):
        if len(want) != len(got):
            return f"{path}: want {len(want)} items, got {len(got)}"
        for i, (a, b) in enumerate(zip(want, got, strict=True)):
            d = diff(a, b, f"{path}[{i}]")
            if d:
                return d
        return None
    return None if type(want) is type(got) and want == got else f"{path}: want {want!r}, got {got!r}"


class Impl:
    """The implementation under test: one process, one JSON line per request and per answer."""

    def __init__(self, cmd: str, timeout: float = 10.0) -> None:
        self.cmd = cmd
        self.timeout = timeout
        self.p = subprocess.Popen(shlex.split(cmd), stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                  bufsize=1)

    def ask(self, req: dict[str, Any]) -> dict[str, Any]:
        assert self.p.stdin is not None and self.p.stdout is not None
        try:
            self.p.stdin.write(json.dumps(req) + "\n")
            self.p.stdin.flush()
        except BrokenPipeError:
            raise RuntimeError(f"the implementation exited (status {self.p.poll()})") from None
        line = self.p.stdout.readline()
        if not line:
            raise RuntimeError(f"the implementation closed its output (status {self.p.poll()})")
        try:
            out = json.loads(line)
        except json.JSONDecodeError:
            raise RuntimeError(f"not a JSON line: {line[:200]!r}") from None
        if not isinstance(out, dict):
            raise RuntimeError(f"not a JSON object: {line[:200]!r}")
        return out

    def close(self) -> None:
        if self.p.stdin:
            self.p.stdin.close()
        try:
            self.p.wait(self.timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()


def _key_fields(key_hex: str | None, key_dir: Path) -> dict[str, Any]:
    """``key_hex``, and ``key_file``: the same key in a file of 64 hex digits, mode 600 (SPEC.md §3.2)."""
    if not key_hex:
        return {"key_hex": None, "key_file": None}
    path = key_dir / f"{key_hex[:16]}.key"
    if not path.exists():
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(key_hex + "\n")
    return {"key_hex": key_hex, "key_file": str(path)}


def run(cmd: str, vectors: Path | None = None, *, encode: bool = True, only: list[str] | None = None) -> list[Result]:
    """Every check of every vector against the implementation ``cmd``; raises RuntimeError if it cannot
    be driven at all (it exits, or answers something that is not a JSON object)."""
    from egoguide.protocol import ProtocolError, decode_envelope
    from egoguide.protocol.pretty import envelope_to_jsonable

    vdir = vectors or vectors_dir()
    names = sorted(p.stem for p in vdir.glob("*.json"))
    if only:
        names = [n for n in names if any(n.startswith(o) for o in only)]
    results: list[Result] = []
    impl = Impl(cmd)
    try:
        with tempfile.TemporaryDirectory(prefix="egoguide-conformance-") as kd:
            for name in names:
                data = (vdir / f"{name}.bin").read_bytes()
                meta = json.loads((vdir / f"{name}.json").read_text())
                keys = _key_fields(meta.get("key_hex"), Path(kd))
                got = impl.ask({"op": "decode", "hex": data.hex(), **keys})
                if "error" in meta:
                    if got.get("ok") is False and got.get("code") == meta["error"]:
                        results.append(Result(name, "refuse", True))
                    elif got.get("ok") is False:
                        results.append(Result(name, "refuse", False,
                                              f"refused with {got.get('code')!r}, want {meta['error']!r}"))
                    else:
                        results.append(Result(name, "refuse", False, f"accepted, want {meta['error']!r}"))
                    continue
                want = {k: v for k, v in meta.items() if k not in META}
                if got.get("ok") is not True:
                    results.append(Result(name, "decode", False, f"refused ({got.get('code') or got.get('error')})"))
                else:
                    d = diff(want, got.get("message"))
                    results.append(Result(name, "decode", d is None, d or ""))
                if not (encode and meta.get("reencode")):
                    continue
                enc = impl.ask({"op": "encode", "message": want, **keys})
                if "hex" not in enc:
                    results.append(Result(name, "encode", False, f"no bytes: {enc.get('error', enc)}"))
                    continue
                try:
                    out = bytes.fromhex(enc["hex"])
                    key = bytes.fromhex(meta["key_hex"]) if meta.get("key_hex") else None
                    back = envelope_to_jsonable(decode_envelope(out, key))
                except (ValueError, ProtocolError) as e:
                    code = getattr(e, "code", "hex")
                    results.append(Result(name, "encode", False, f"the reference decoder refuses it ({code}): {e}"))
                    continue
                d = diff(want, back)
                results.append(Result(name, "encode", d is None, d or "", {"byte_equal": out == data}))
    finally:
        impl.close()
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m egoguide.protocol.conformance",
                                 description="Run an implementation of the EgoGuide protocol over the golden "
                                             "vectors (contract: protocol/conformance/README.md).")
    ap.add_argument("--impl", required=True, metavar="CMD",
                    help="command line of the implementation's adapter (split like a shell would)")
    ap.add_argument("--vectors", metavar="DIR", help="vector folder (default: the packaged ones)")
    ap.add_argument("--decode-only", action="store_true", help="skip the encode checks")
    ap.add_argument("--only", action="append", metavar="PREFIX", help="only vectors whose name starts so")
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    a = ap.parse_args(argv)
    try:
        res = run(a.impl, Path(a.vectors) if a.vectors else None, encode=not a.decode_only, only=a.only)
    except (RuntimeError, OSError) as e:
        print(f"conformance: cannot drive {a.impl!r}: {e}", file=sys.stderr)
        return 2
    failed = [r for r in res if not r.ok]
    if a.json:
        print(json.dumps([r.__dict__ for r in res], indent=2))
    else:
        for r in res:
            tail = f": {r.detail}" if r.detail else ""
            be = r.extra.get("byte_equal")
            note = "" if be is None else (" (bytes equal)" if be else " (decodes equal, bytes differ)")
            print(f"{'PASS' if r.ok else 'FAIL'} {r.check:6s} {r.name}{tail}{note if r.ok else ''}")
        print(f"{len(res) - len(failed)} of {len(res)} checks passed" + (f", {len(failed)} FAILED" if failed else ""))
    return 1 if failed else 0
