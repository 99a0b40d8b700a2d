"""protocol/SPEC.md agrees with the code: message tables, limits, ports, channels, error codes, the
worked example. A field added to messages.py without its SPEC row fails here."""

from __future__ import annotations

import re
from importlib import resources

import pytest

from egoguide.protocol import DEFAULT_LIMITS, MESSAGE_TYPES, channels, errors
from egoguide.protocol import messages as M
from egoguide.protocol.schema import default_text, fields_of, wire_type_name

SPEC = (resources.files("egoguide.protocol") / "SPEC.md").read_text()


def _tables() -> list[list[list[str]]]:
    """Every markdown table in SPEC.md as rows of cells (header and rule lines dropped)."""
    out, cur = [], None
    for line in SPEC.splitlines():
        if line.startswith("|"):
            cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]
            if cur is None:
                cur = []
                out.append(cur)
                continue  # header
            if set(line) <= set("|- "):
                continue
            cur.append(cells)
        else:
            cur = None
    return out


def _field_tables() -> list[list[list[str]]]:
    return [t for t in _tables() if t and t[0][0].startswith("`") and len(t[0]) == 5]


STRUCTS = [*MESSAGE_TYPES.values(), M.DeviceInfo, M.RobotTarget]


@pytest.mark.parametrize("cls", STRUCTS, ids=lambda c: c.__name__)
def test_every_message_has_a_table_that_matches_its_fields(cls):
    infos = [i for i in fields_of(cls) if i.wire]
    names = [f"`{i.name}`" for i in infos]
    tables = [t for t in _field_tables() if [r[0] for r in t] == names]
    assert len(tables) == 1, f"SPEC.md has no (or several) tables with exactly the fields of {cls.__name__}"
    for info, (name, type_, default, values, meaning) in zip(infos, tables[0], strict=True):
        assert type_ == wire_type_name(info.type), name
        assert default == default_text(info), name
        if info.choices:
            assert [v.strip() for v in values.split(",")] == list(info.choices), name
        if info.range:
            lo, hi = (float(x) for x in values.split("…"))
            assert (lo, hi) == info.range, name
        assert meaning or info.choices or info.name in ("task", "status", "partial", "detail", "episode_id", "rig"), name


def test_the_limits_table_gives_the_defaults():
    units = {"MiB": 1024 * 1024, "bytes": 1, "items": 1, "entries": 1, "px": 1, "": 1}
    rows = {r[0].strip("`"): r[1] for t in _tables() for r in t if r and r[0].startswith("`max_") or
            r and r[0] == "`quaternion_tolerance`"}
    for name in ("max_message_bytes", "max_string", "max_sender_id", "max_list", "max_map", "max_array_bytes",
                 "max_array_dims", "max_image_bytes", "max_image_side", "quaternion_tolerance"):
        num, _, unit = rows[name].partition(" ")
        assert float(num) * units[unit] == getattr(DEFAULT_LIMITS, name), name


def test_ports_channels_and_error_codes_are_the_codes():
    for port in (channels.HEADSET_PORT, channels.HEADSET_GUIDANCE_PORT, channels.EDGE_FRAME_PORT,
                 channels.EDGE_CONTROL_PORT, channels.EXUMI_PORT):
        assert re.search(rf"^\| {port} \|", SPEC, re.M), port
    lcm = {r[0].strip("`"): {m.strip() for m in r[1].split(",")} for t in _tables() for r in t
           if r and r[0].startswith("`EGOGUIDE_")}
    for type_name, channel in channels.BY_TYPE.items():
        assert type_name in lcm[channel]
    assert channels.DEFAULT_LCM_URL in SPEC
    codes = {r[0].strip("`"): r[1] for t in _tables() for r in t if len(r) == 3 and r[0].strip("`") in errors.CODES}
    assert set(codes) == set(errors.CODES)
    for code, sub in codes.items():
        cls = getattr(errors, sub.split()[0])
        assert cls.code == code


def test_the_worked_example_is_the_vector():
    data = (resources.files("egoguide.protocol") / "vectors" / "heartbeat.bin").read_bytes()
    block = SPEC.split("### 2.1 Worked example")[1].split("```")[1]
    hexes = []
    for line in block.strip().splitlines():
        for tok in line.split()[1:]:
            if not re.fullmatch(r"[0-9a-f]{2}", tok):
                break
            hexes.append(tok)
    got = bytes.fromhex("".join(hexes))
    assert got == data
    auth = (resources.files("egoguide.protocol") / "vectors" / "headset_packet_auth.bin").read_bytes()
    assert auth[-32:].hex()[:32] in SPEC.replace(" ", "")


def _section(title: str) -> str:
    return SPEC.split(title, 1)[1].split("\n## ", 1)[0]


def test_the_websocket_section_gives_the_codes_constants():
    import inspect

    from egoguide.edge import pairing, webconfig, weblink, webserver

    ws = _section("## 13. The WebSocket link")
    assert f"default **{webconfig.WEB_PORT}**" in ws
    for path in ("`GET /`", "`GET /healthz`", "`GET /ws`"):
        assert path in ws
    assert '"/healthz"' in inspect.getsource(webserver) and '"/ws"' in inspect.getsource(webserver)
    assert f"within **{webserver.HELLO_TIMEOUT_S:g} s**" in ws
    assert f"at most **{webserver.MAX_HELLO}\nbytes**" in ws or f"at most **{webserver.MAX_HELLO} bytes**" in ws
    assert f"at most {webserver.MAX_CONNECTIONS} sockets" in ws
    assert webserver.FORGET.replace(" ", "") in ws.replace(" ", "")
    for name in ("BAD_HELLO", "NOT_PAIRED", "WRONG_CODE", "TOO_MANY", "REPLACED"):
        assert f"**{getattr(pairing, name)}**" in ws, name
    assert f"with {weblink.POLICY_VIOLATION}" in ws and "with 1009" in ws
    assert f"{inspect.signature(weblink.WebSocketTransport).parameters['max_bad_streak'].default} in a row" in ws
    cfg = pairing.PairingConfig()
    assert f"{cfg.code_digits}-digit code" in ws and f"every {cfg.code_ttl_s:g} s" in ws
    assert f"({cfg.max_failures} from one address in {cfg.failure_window_s:g} s lock it out for " \
           f"{cfg.lockout_s:g} s; {cfg.max_failures_total} from everyone" in ws
    assert f"last {cfg.session_ttl_s / 86400:g} days" in ws and f"{cfg.max_sessions} at most" in ws
    key, token = bytes(range(32)), "t0ken"
    import hashlib
    import hmac
    label = ws.split("HMAC-SHA256(edge key, \"", 1)[1].split("\"", 1)[0]
    th = hashlib.sha256(token.encode()).hexdigest()
    assert pairing.session_key(key, th) == hmac.new(key, label.encode() + bytes.fromhex(th), hashlib.sha256).digest()
    welcome = inspect.getsource(webserver.HeadsetWebServer._session) if hasattr(webserver, "HeadsetWebServer") else \
        inspect.getsource(webserver)
    for k in ("welcome", "token", "sender", "session", "key", "config", "limits"):
        assert f'"{k}"' in welcome and f'"{k}"' in ws, k


def test_the_precedence_section_names_only_existing_vectors():
    names = set(re.findall(r"`(bad_[a-z0-9_]+)`", _section("### 10.1 Which code wins")))
    have = {p.stem for p in (resources.files("egoguide.protocol") / "vectors").iterdir() if p.suffix == ".json"}
    assert names and names <= have, names - have
    for n in re.findall(r"`((?:headset_packet|task_list|device_status|edge_frame)_[a-z0-9_]+)`", SPEC):
        assert n in have or n.endswith("_"), n
