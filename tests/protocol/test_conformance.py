"""The conformance kit (protocol/conformance/) runs our own codec over every vector, and catches a wrong one."""

from __future__ import annotations

import sys
import textwrap

from egoguide.protocol.conformance import run
from egoguide.protocol.conformance.runner import diff, main

ADAPTER = f"{sys.executable} -m egoguide.protocol.conformance.adapter"


def test_the_reference_adapter_passes_every_vector():
    res = run(ADAPTER)
    failed = [(r.name, r.check, r.detail) for r in res if not r.ok]
    assert not failed
    checks = {r.check for r in res}
    assert checks == {"decode", "refuse", "encode"}
    assert all(r.extra["byte_equal"] for r in res if r.check == "encode")


def test_a_wrong_adapter_is_reported_failing(tmp_path, capsys):
    # accepts one bad vector, and decodes one good vector with a wrong value
    wrong = tmp_path / "wrong.py"
    wrong.write_text(textwrap.dedent("""
        import json, sys
        from egoguide.protocol.conformance.adapter import handle
        for line in sys.stdin:
            req = json.loads(line)
            out = handle(req)
            if req["op"] == "decode" and out.get("code") == "truncated":
                out = {"ok": True, "message": {}}
            if out.get("ok") and out["message"].get("type") == "Heartbeat":
                out["message"]["body"]["uptime_s"] = 1
            print(json.dumps(out), flush=True)
    """))
    res = run(f"{sys.executable} {wrong}", only=["bad_truncated", "heartbeat", "bad_empty"])
    by = {(r.name, r.check): r for r in res}
    assert not by[("bad_truncated", "refuse")].ok and "accepted" in by[("bad_truncated", "refuse")].detail
    assert not by[("heartbeat", "decode")].ok and "uptime_s" in by[("heartbeat", "decode")].detail
    assert by[("heartbeat", "encode")].ok  # its encoder is still right
    assert main(["--impl", f"{sys.executable} {wrong}", "--only", "bad_empty"]) == 1
    assert "FAIL refuse bad_empty" in capsys.readouterr().out
    assert main(["--impl", f"{sys.executable} -c pass"]) == 2  # exits at once: cannot be driven


def test_diff_compares_numbers_by_value_and_booleans_apart():
    assert diff({"a": [1, 2.0]}, {"a": [1.0, 2]}) is None
    assert diff({"a": True}, {"a": 1}) == "$.a: want True, got 1"
    assert diff({"a": {"b": "x"}}, {"a": {}}) == "$.a.b: missing"
    assert diff({"a": 1}, {"a": 1, "z": 0}) == "$: unexpected keys ['z']"
