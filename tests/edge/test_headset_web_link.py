"""The edge's WebSocket endpoint for the headset page, against the real edge service over real sockets:
pairing (codes, tokens, refusals with reasons, rate limits), HeadsetPackets taking the same path as
UDP ones (ring buffer, clock sync, counters), the same bad-input handling as the UDP endpoint, messages
forwarded to the page, HTTP and TLS. The browser itself is in test_headset_web_browser.py."""

from __future__ import annotations

import json
import math
import ssl
import time
import urllib.error
import urllib.request

import pytest
from headset_web_support import Closed, PageClient, WebRig

from egoguide.edge.config import ConfigError, config_from_dict
from egoguide.edge.pairing import NOT_PAIRED, TOO_MANY, WRONG_CODE, Pairing, PairingConfig, PairingRefused
from egoguide.hw.testing import EGOGUIDE, RigPorts, ServiceProcess, edge_config, wait_until, write_toml
from egoguide.protocol import (
    Guidance,
    HeadsetPacket,
    Heartbeat,
    Missing,
    Pose,
    RecorderEvent,
    TaskList,
    encode,
    generate_key,
)

HEAD = Pose((0.1, 1.6, -0.2), (0.0, 0.3826834323650898, 0.0, 0.9238795325112867))
WRIST = Pose((0.35, 0.95, -0.4), (0.0, 0.0, 0.0, 1.0))


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    r = WebRig(tmp_path_factory.mktemp("web"), merge={"state_hold_s": 0.5})
    yield r
    r.close()


@pytest.fixture(scope="module")
def keyed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("webkey")
    r = WebRig(tmp, key=generate_key(tmp / "key"))
    yield r
    r.close()


def ws_url(rig):
    return f"ws://127.0.0.1:{rig.port}/ws"


def paired(rig, offset_ns=0):
    c = PageClient(ws_url(rig), offset_ns=offset_ns)
    c.pair(rig.web.code)
    return c.start_reader()


def stream(c, n, period_s=1 / 72, **kw):
    for _ in range(n):
        c.send(c.packet(HEAD, WRIST, **kw))
        time.sleep(period_s)


# -- pairing -------------------------------------------------------------------------------------
def test_a_paired_page_streams_into_the_headset_link_and_frames(rig):
    c = PageClient(ws_url(rig), offset_ns=3_000_000_000)  # a headset clock 3 s ahead of the edge's
    code = rig.web.code
    assert code in rig.edge.status_line()  # the code is in STATUS= until a page connects
    w = c.pair(code)
    assert w["sender"].startswith("quest-") and w["token"] and w["key"] is None
    assert w["config"]["camera"]["width"] == 640 and w["limits"]["max_message_bytes"] == 8 * 1024 * 1024
    c.start_reader()
    assert rig.web.code != code  # one code, one pairing
    n0 = rig.link.stats.packets
    t0 = time.monotonic_ns()
    stream(c, 150, recording=True, task="pour")
    assert rig.link.stats.packets >= n0 + 150  # the link's own counter: the same path as UDP
    assert rig.link.headset_addr[0] == "ws:" + w["sender"]
    assert wait_until(lambda: rig.link.clock_synced, 3.0)
    assert c.sync_answered >= 5  # the edge ran clock sync over the socket
    off = rig.link.offset_ns(time.monotonic_ns())
    assert abs(off - 3_000_000_000) < 2_000_000  # the page's stamps land on the edge clock
    frames = rig.frames_after(t0, 5, pred=lambda f: not f.missing & Missing.HEAD_POSE)
    for f in frames:
        assert f.head_pose.position == pytest.approx(HEAD.position) and f.recording and f.task == "pour"
        assert abs(f.clock_offset_ns - 3_000_000_000) < 2_000_000
    assert rig.web.status().startswith("web " + w["sender"])
    c.close()


def test_a_token_resumes_without_a_code_and_unknown_ones_are_refused(rig):
    c = PageClient(ws_url(rig))
    w = c.pair(rig.web.code)
    c.close()
    again = PageClient(ws_url(rig))
    w2 = again.resume(w["token"])
    assert w2["sender"] == w["sender"]  # the same page, the same sender id (and replay window)
    again.close()
    bogus = PageClient(ws_url(rig))
    with pytest.raises(Closed) as e:
        bogus.resume("not-a-token")
    assert e.value.code == NOT_PAIRED and "not paired" in e.value.reason


def test_a_page_that_forgets_its_pairing_kills_its_token(rig):
    c = paired(rig)
    token = c.welcome["token"]
    c.send_raw('{"op": "forget"}')
    assert wait_until(lambda: c.closed is not None)
    assert c.closed.code == NOT_PAIRED
    with pytest.raises(Closed) as e:
        PageClient(ws_url(rig)).resume(token)
    assert e.value.code == NOT_PAIRED


def test_unpaired_sockets_get_nothing_in(rig):
    n0 = rig.link.stats.packets
    raw = PageClient(ws_url(rig))
    pkt = encode(HeadsetPacket(t_ns=1, head=HEAD, wrist=WRIST), sender="quest-99", seq=1)
    raw.send_raw(pkt)  # no hello: an envelope where the hello should be
    with pytest.raises(Closed) as e:
        raw.hello(op="hello", token="x")
    assert e.value.code == 4400 and "hello" in e.value.reason
    wrong = PageClient(ws_url(rig))
    with pytest.raises(Closed) as e:
        wrong.pair("000000" if rig.web.code != "000000" else "111111")
    assert e.value.code == WRONG_CODE and "wrong or expired pairing code" in e.value.reason
    time.sleep(0.2)
    assert rig.link.stats.packets == n0


def test_before_pairing_only_a_small_hello_is_read(rig):
    c = PageClient(ws_url(rig))
    with pytest.raises(Closed) as e:
        c.hello(op="pair", code="1" * 5000)  # an unpaired socket cannot make the edge hold megabytes
    assert e.value.code == 1009


def test_a_second_connection_of_the_same_page_replaces_the_first(rig):
    a = paired(rig)
    b = PageClient(ws_url(rig))
    b.resume(a.welcome["token"])
    b.start_reader()
    assert wait_until(lambda: a.closed is not None)
    assert a.closed.code == 4409 and "replaced" in a.closed.reason
    n0 = rig.link.stats.packets
    stream(b, 5)
    assert wait_until(lambda: rig.link.stats.packets >= n0 + 5) and b.closed is None
    b.close()


def test_wrong_codes_are_rate_limited_per_address(tmp_path):
    r = WebRig(tmp_path, web={"max_failures": 3, "lockout_s": 30.0})
    try:
        bad = "123456" if r.web.code != "123456" else "654321"
        for _ in range(3):
            with pytest.raises(Closed) as e:
                PageClient(ws_url(r)).pair(bad)
            assert e.value.code == WRONG_CODE
        with pytest.raises(Closed) as e:
            PageClient(ws_url(r)).pair(r.web.code)  # even the right code, while locked out
        assert e.value.code == TOO_MANY and "try again in" in e.value.reason
        assert r.web.pairing.stats.wrong_codes == 3 and r.web.pairing.stats.locked_out == 1
    finally:
        r.close()


def test_pairing_codes_expire_sessions_persist_and_guessing_everywhere_pauses_pairing(tmp_path):
    now = [1000.0]
    cfg = PairingConfig(code_ttl_s=60, max_failures=100, max_failures_total=4, lockout_s=10,
                        state_file=str(tmp_path / "s.json"), max_sessions=2)
    key = b"k" * 32
    p = Pairing(cfg, key, clock=lambda: now[0])
    first = p.code
    now[0] += 61
    assert p.code != first  # expired: a new one
    with pytest.raises(PairingRefused):
        p.pair(first, "10.0.0.9")
    token, s = p.pair(p.code, "10.0.0.9")
    assert s.key is not None and s.key != key  # a per-session key, derived from the edge key
    # a restarted edge knows the page (only token hashes are stored) and derives the same key
    assert token not in (tmp_path / "s.json").read_text()
    assert (tmp_path / "s.json").stat().st_mode & 0o777 == 0o600
    p2 = Pairing(cfg, key, clock=lambda: now[0])
    assert p2.resume(token).key == s.key
    # wrong codes from many addresses: pairing pauses for everyone and the code changes
    code = p2.code
    for i in range(4):
        with pytest.raises(PairingRefused):
            p2.pair("x", f"10.0.1.{i}")
    assert p2.code != code
    with pytest.raises(PairingRefused) as e:
        p2.pair(p2.code, "10.0.2.1")
    assert e.value.code == TOO_MANY
    now[0] += 11
    p2.pair(p2.code, "10.0.2.1")
    p2.pair(p2.code, "10.0.2.2")  # a third session: the least recently seen is forgotten
    assert len(p2.sessions) == 2
    with pytest.raises(PairingRefused):
        p2.resume(token)


# -- bad input (the UDP endpoint's contract, over the socket) ----------------------------------------
def test_bad_frames_are_counted_the_connection_survives_and_the_edge_goes_on(rig):
    c = paired(rig)
    stream(c, 5)
    st0 = rig.link.transport.stats  # the link's transport: UDP and WebSocket counted together
    good = c.encoder.encode(c.packet(HEAD, WRIST))
    wrong_major = good.replace(b"\xa1v\x92\x01", b"\xa1v\x92\x07")
    assert wrong_major != good
    bad = [b"\x00garbage", good[:-3], good + b"x", wrong_major, b"\xc1" * 50, b"\x81\xa1v\x92\x01\x00",
           encode(Heartbeat(role="x"), sender="someone-else", seq=1)]
    for b in bad:
        c.send_raw(b)
    c.send_raw("a text frame")
    n0 = rig.link.stats.packets
    stream(c, 10)
    assert wait_until(lambda: rig.link.stats.packets >= n0 + 10)  # the same connection carries on
    st = rig.link.transport.stats
    assert st.malformed - st0.malformed == 7  # garbage, truncated, trailing, version, 0xc1, envelope, text
    assert st.unauthenticated - st0.unauthenticated == 1  # another sender id than the paired one
    assert st.errors_by_code["version"] - st0.errors_by_code.get("version", 0) == 1
    assert "text frame" in st.last_error or st.last_error
    assert c.closed is None
    assert rig.link.info().errors >= 8
    c.close()


def test_an_oversized_frame_closes_with_1009_and_the_page_comes_back(rig):
    c = paired(rig)
    token = c.welcome["token"]
    before = rig.link.transport.stats.errors_by_code.get("oversize", 0)
    c.send_raw(b"\x00" * (8 * 1024 * 1024 + 10))
    assert wait_until(lambda: c.closed is not None, 5.0)
    assert c.closed.code == 1009
    assert wait_until(lambda: rig.link.transport.stats.errors_by_code.get("oversize", 0) == before + 1)
    again = PageClient(ws_url(rig))
    again.resume(token)
    again.start_reader()
    n0 = rig.link.stats.packets
    stream(again, 5)
    assert wait_until(lambda: rig.link.stats.packets >= n0 + 5)
    n = len(rig.frames)
    assert wait_until(lambda: len(rig.frames) > n + 3)  # the edge never stopped
    again.close()


def test_a_run_of_invalid_messages_is_cut_off_with_a_reason(rig):
    c = paired(rig)
    for _ in range(64):
        c.send_raw(b"\x00garbage")
    assert wait_until(lambda: c.closed is not None, 5.0)
    assert c.closed.code == 1008 and "invalid messages in a row" in c.closed.reason
    assert rig.web.transport.ws_stats.closed_bad >= 1


def test_with_a_key_untagged_forged_tampered_and_replayed_frames_are_dropped(keyed):
    c = PageClient(f"ws://127.0.0.1:{keyed.port}/ws")
    w = c.pair(keyed.web.code)
    assert w["key"] and len(bytes.fromhex(w["key"])) == 32
    c.start_reader()
    stream(c, 5)
    st0 = keyed.link.transport.stats
    pkt = c.packet(HEAD, Pose((9.0, 9.0, 9.0)))
    real = c.encoder.encode(pkt)
    no_tag = encode(pkt, sender=w["sender"], seq=10_000, t_ns=0)
    wrong_key = encode(pkt, b"\x01" * 32, sender=w["sender"], seq=10_001, t_ns=0)
    edge_key = encode(pkt, keyed.key, sender=w["sender"], seq=10_002, t_ns=0)  # the session key, not the edge's
    tampered = bytearray(real)
    tampered[-40] ^= 1
    for b in (real, no_tag, wrong_key, edge_key, bytes(tampered), real):
        c.send_raw(b)
    stream(c, 5)
    st = keyed.link.transport.stats
    assert wait_until(lambda: keyed.link.transport.stats.replayed - st0.replayed == 1)
    st = keyed.link.transport.stats
    assert st.unauthenticated - st0.unauthenticated == 4
    assert st.malformed == st0.malformed
    # Guidance to the page is tagged with the session key; the client verified it on decode.
    keyed.to_workstation(Guidance(frame_index=1, frame_t_ns=1, wrist_novelty=12.0))
    assert wait_until(lambda: any(isinstance(e.msg, Guidance) for e in c.received))
    g = next(e for e in c.received if isinstance(e.msg, Guidance))
    assert g.authenticated and g.sender == "edge-web"
    c.close()


# -- back to the page -----------------------------------------------------------------------------
def test_guidance_recorder_events_and_tasks_reach_the_page(rig):
    c = paired(rig)
    stream(c, 5)  # the link learns where the page is from its packets, as with UDP
    tl = TaskList(tasks=["pour", "wipe"], current="wipe")
    rig.to_workstation(tl)
    rig.to_workstation(Guidance(frame_index=3, frame_t_ns=5, wrist_novelty=42.5, head_novelty=7.0,
                                pose_novelty=99.0, recorder_state="recording"))
    rig.to_workstation(RecorderEvent(event="rejected", episode_id="ep-7", reasons=["too short: 12 frames"]))
    assert wait_until(lambda: {type(e.msg).__name__ for e in c.received} >= {"TaskList", "Guidance", "RecorderEvent"})
    msgs = {type(e.msg).__name__: e.msg for e in c.received}
    assert msgs["Guidance"].wrist_novelty == 42.5 and msgs["RecorderEvent"].reasons == ["too short: 12 frames"]
    assert msgs["TaskList"] == tl
    c.close()
    # a page that connects later gets the task list at once, not at the workstation's next broadcast
    late = paired(rig)
    assert wait_until(lambda: any(isinstance(e.msg, TaskList) for e in late.received), 2.0)
    late.close()


# -- HTTP, TLS, config -----------------------------------------------------------------------------
def get(url, ctx=None):
    try:
        with urllib.request.urlopen(url, timeout=5, context=ctx) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def test_the_page_is_served_from_the_package_and_nothing_else(rig):
    status, headers, body = get(rig.url())
    assert status == 200 and b'<script type="module" src="app.js">' in body
    assert "default-src 'self'" in headers["Content-Security-Policy"] and headers["Content-Type"].startswith("text/html")
    status, headers, body = get(rig.url("msgpack.js"))
    assert status == 200 and headers["Content-Type"].startswith("text/javascript") and b"export function encode" in body
    for bad in ("../edge/service.py", "%2e%2e/config.py", "nope.js", "web/../../etc/passwd"):
        assert get(rig.url(bad))[0] == 404
    status, _, body = get(rig.url("healthz"))
    assert status == 200 and json.loads(body)["ok"] is True


def test_https_with_a_generated_self_signed_certificate(tmp_path):
    r = WebRig(tmp_path, web={"tls": "auto"})
    try:
        cert = tmp_path / "web" / "edge-cert.pem"
        assert cert.is_file() and (tmp_path / "web" / "edge-key.pem").stat().st_mode & 0o777 == 0o600
        ctx = ssl.create_default_context(cafile=str(cert))  # trust it, as the Quest does after "proceed"
        assert r.url().startswith("https://")
        status, _, body = get(r.url(), ctx)
        assert status == 200 and b"EgoGuide" in body
        c = PageClient(f"wss://127.0.0.1:{r.port}/ws", ssl=ctx)
        c.pair(r.web.code)
        c.start_reader()
        n0 = r.link.stats.packets
        stream(c, 5)
        assert wait_until(lambda: r.link.stats.packets >= n0 + 5)
        c.close()
        assert len(r.web.cert_fingerprint.split(":")) == 32
    finally:
        r.close()
    # a restart keeps the certificate (the headset's "proceed anyway" stays valid)
    before = cert.read_bytes()
    r2 = WebRig(tmp_path, web={"tls": "auto"})
    r2.close()
    assert cert.read_bytes() == before


@pytest.mark.parametrize("web, match", [
    ({"tls": "maybe"}, "web.tls"), ({"hand": "both"}, "web.hand"), ({"record_button": "x"}, "record_button"),
    ({"camera_hz": 100.0}, "camera_hz"), ({"cert_file": "/x.pem"}, "go together"), ({"bogus": 1}, "unknown key"),
])
def test_bad_web_config_is_a_clear_error(web, match):
    with pytest.raises(ConfigError, match=match):
        config_from_dict({"web": web})


def test_poses_keep_their_values_through_the_socket(rig):
    c = paired(rig)
    q = (0.1, -0.2, 0.3, math.sqrt(1 - 0.14))
    wrist = Pose((-0.5, 1.25, 0.125), q)
    t = c.clock()
    c.send(HeadsetPacket(t_ns=t, head=HEAD, wrist=wrist, buttons=5, trigger=0.25, partial=True))
    assert wait_until(lambda: rig.link.samples.latest() and rig.link.samples.latest()[0] == t)
    p = rig.link.samples.latest()[1]
    assert p.wrist == wrist and p.buttons == 5 and p.trigger == 0.25 and p.partial
    c.close()


def test_the_example_config_documents_every_web_key():
    import dataclasses
    from pathlib import Path

    from egoguide.edge.config import load_config
    from egoguide.edge.webconfig import WebSection

    example = Path(__file__).resolve().parents[2] / "deploy" / "edge.example.toml"
    cfg = load_config(example)
    text = example.read_text().split("\n[web]\n", 1)[1]
    for f in dataclasses.fields(WebSection):
        assert f"\n{f.name} = " in "\n" + text, f"web.{f.name} is not documented in the example"
    assert cfg.web == WebSection()  # ... with the defaults


def test_edge_run_prints_the_page_address_and_code_and_shows_it_in_status(tmp_path):
    """`egoguide edge run` as a process under a notify socket: the log line names the page's address
    and the code, STATUS= carries them until a page connects, and that code pairs."""
    import re

    ports = RigPorts.free()
    cfg = write_toml(tmp_path / "edge.toml", edge_config(
        ports, exumi=False, edge={"ready_timeout_s": 2.0},
        web={"enabled": True, "bind": "127.0.0.1:0", "tls": "off", "state_dir": str(tmp_path / "web")}))
    with ServiceProcess(EGOGUIDE + ["edge", "run", "--config", str(cfg)], tmp_path, "edge") as edge:
        edge.wait_ready(15)
        status = edge.wait_for("STATUS=", 5)
        m = re.search(r"headset page (http://127\.0\.0\.1:(\d+)/) code (\d{6})", status)
        assert m, status
        url, port, code = m.group(1), int(m.group(2)), m.group(3)
        c = PageClient(f"ws://127.0.0.1:{port}/ws")
        c.pair(code)
        c.start_reader()
        stream(c, 20)
        assert "web quest-1" in edge.wait_for("STATUS=.*web quest-", 5)  # connected: the code is no longer shown
        c.close()
        assert edge.stop() == 0, edge.tail()
        err = edge.output()
        assert f"headset page: {url} (pairing code {code}" in err
        assert "headset page quest-1 connected" in err
