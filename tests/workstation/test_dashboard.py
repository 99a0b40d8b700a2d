"""The dashboard's server against a real daemon over real UDP and HTTP (state, images, episodes, stats,
the live event stream), and its access rules (loopback free, a token everywhere else) at the ASGI level."""

from __future__ import annotations

import asyncio
import json
import socket
import time
import urllib.error
import urllib.request

import pytest
from ws_support import EdgeSender, daemon_thread, ws_config

from egoguide.hw.testing import Scene, SceneConfig, free_udp_port, wait_until
from egoguide.protocol import DeviceInfo, DeviceStatus, Guidance
from egoguide.workstation.config import from_dict
from egoguide.workstation.dashboard import DashboardConfig
from egoguide.workstation.dashboard.auth import COOKIE, Access, is_loopback, load_or_make_token
from egoguide.workstation.dashboard.server import make_app
from egoguide.workstation.dashboard.service import DashboardService

TOKEN = "s3cret-token-for-the-test-0123456789"


def _get(url: str, timeout: float = 5.0):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.status, {k.lower(): v for k, v in r.headers.items()}, r.read()


def _dash(d) -> DashboardService:
    [dash] = [c for c in d.consumers if c.name == "dashboard"]
    return dash


def test_dashboard_serves_live_state_images_episodes_and_stats(tmp_path):
    port = free_udp_port()
    cfg = ws_config(tmp_path, port, session="dash", dashboard={"enabled": True, "bind": "127.0.0.1:0"})
    with daemon_thread(cfg) as d:
        dash = _dash(d)
        base = f"http://127.0.0.1:{dash.server.port}"
        assert _get(base + "/api/state")[2].startswith(b"{") and "dashboard" in dash.status()
        edge = EdgeSender(port)
        edge.t.send(DeviceStatus(devices=[DeviceInfo("camera", rate_hz=20.0),
                                          DeviceInfo("encoder", state="degraded", errors=3, last_error="i2c nack")]))
        scene = Scene(SceneConfig(seed=1))
        frames = list(scene.frames(60))
        edge.send(frames[:30], on=lambda k: k >= 5, period_s=0.003)
        assert wait_until(lambda: d.recorder.state("edge-01")[0] == "recording")
        # A guidance reply to the rig, as the guidance consumer would publish it
        d.publish("edge-01", Guidance(frame_index=29, frame_t_ns=frames[29].t_ns, wrist_novelty=71.5,
                                      head_novelty=12.0, pose_novelty=None, status="ok"))
        assert wait_until(lambda: dash.snapshot()["rigs"][0]["novelty"]["wrist"] == 71.5)
        s = json.loads(_get(base + "/api/state")[2])
        [rig] = s["rigs"]
        assert rig["rig"] == "edge-01" and rig["recorder"]["state"] == "recording"
        assert rig["recorder"]["episode"] == "dash-edge-01-0001" and rig["recorder"]["frames"] >= 20
        assert rig["frame"]["index"] == 29 and rig["frame"]["pairing_error_ms"] == 2.0
        assert rig["frame"]["task"] == "pick cube" and rig["frame"]["missing"] == []
        assert [x["name"] for x in rig["devices"]["devices"]] == ["camera", "encoder"]
        assert rig["devices"]["devices"][1]["last_error"] == "i2c nack"
        assert rig["novelty"]["head"] == 12.0 and rig["novelty"]["pose"] is None and rig["novelty"]["history"]
        assert [e["event"] for e in s["events"]] == ["started"]
        status, headers, jpg = _get(base + "/api/image/edge-01/wrist")
        assert status == 200 and headers["content-type"] == "image/jpeg" and headers["x-frame-index"] == "29"
        assert jpg == bytes(frames[29].wrist_image.data)
        for bad in ("/api/image/edge-01/side", "/api/image/nobody/wrist", "/api/stats.png"):
            with pytest.raises(urllib.error.HTTPError) as e:
                _get(base + bad)
            assert e.value.code == 404
        # The episode ends: it is listed with its decision, and the statistics count it.
        edge.send(frames[30:], on=lambda k: k < 15, period_s=0.003)
        assert wait_until(lambda: d.recorder.stats.accepted == 1)
        assert wait_until(lambda: json.loads(_get(base + "/api/episodes")[2])["episodes"][0]["status"] == "accepted")
        [ep] = json.loads(_get(base + "/api/episodes")[2])["episodes"]
        assert ep["id"] == "dash-edge-01-0001" and ep["frames"] == 40 and ep["reasons"] == []
        st = json.loads(_get(base + "/api/stats")[2])
        assert st["groups"][0]["episodes"] == 1 and st["groups"][0]["frames"] == 40 and "pick cube" in st["table"]
        status, headers, png = _get(base + "/api/stats.png")
        assert status == 200 and png.startswith(b"\x89PNG")
        # The live stream pushes snapshots.
        with socket.create_connection(("127.0.0.1", dash.server.port), timeout=5) as c:
            c.sendall(b"GET /api/events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            buf = b""
            end = time.monotonic() + 5
            while buf.count(b"\ndata: ") < 2 and time.monotonic() < end:
                buf += c.recv(65536)
        assert b"text/event-stream" in buf and buf.count(b"\ndata: ") >= 2
        first = buf.split(b"\ndata: ", 1)[1].split(b"\n\n", 1)[0]
        assert json.loads(first)["rigs"][0]["rig"] == "edge-01"
        page = _get(base + "/")[2].decode()
        assert "static/app.js" in page and "<script src=" in page and "http" not in page.split("<body>")[0].replace(
            "http-equiv", "")  # nothing from another origin
        _, h, _ = _get(base + "/static/app.js")
        assert "default-src 'self'" in h["content-security-policy"] and h["referrer-policy"] == "no-referrer"
        edge.close()


def test_a_taken_port_leaves_the_daemon_running_without_a_dashboard(tmp_path):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    try:
        port = free_udp_port()
        cfg = ws_config(tmp_path, port, dashboard={"enabled": True, "bind": f"127.0.0.1:{s.getsockname()[1]}"})
        with daemon_thread(cfg) as d:
            dash = _dash(d)
            assert dash.server is None and "cannot listen" in dash.status()
            edge = EdgeSender(port)
            edge.send(Scene().frames(30), on=lambda k: 3 <= k < 25)
            assert wait_until(lambda: d.recorder.stats.accepted == 1)  # recording is unaffected
            edge.close()
    finally:
        s.close()


def test_dashboard_config_is_checked():
    assert not from_dict({}).dashboard.enabled
    cfg = from_dict({"dashboard": {"enabled": True, "bind": "0.0.0.0:8090"}}).dashboard
    assert cfg.host == "0.0.0.0" and cfg.port == 8090
    for bad in ({"bind": "8090"}, {"update_hz": 0}, {"token": "short"}, {"colour": "blue"}):
        with pytest.raises(ValueError):
            from_dict({"dashboard": bad})


# -- access rules, straight through the ASGI app -----------------------------------------------------
def _asgi(app, path: str, client: str, server: str = "192.168.1.2", headers: list | None = None,
          query: str = "") -> tuple[int, dict[bytes, bytes], bytes]:
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "GET", "scheme": "http",
             "path": path, "raw_path": path.encode(), "root_path": "", "query_string": query.encode(),
             "headers": [(b"host", server.encode())] + (headers or []), "client": (client, 50000),
             "server": (server, 8090)}
    out: dict = {"status": 0, "headers": {}, "body": b""}
    calls = {"n": 0}

    async def run():
        done = asyncio.Event()

        async def receive():  # the request, then (once the response is complete) the disconnect
            calls["n"] += 1
            if calls["n"] == 1:
                return {"type": "http.request", "body": b"", "more_body": False}
            await done.wait()
            return {"type": "http.disconnect"}

        async def send(m):
            _collect(m)
            if m["type"] == "http.response.body" and not m.get("more_body"):
                done.set()

        await app(scope, receive, send)

    def _collect(m):
        if m["type"] == "http.response.start":
            out["status"] = m["status"]
            for k, v in m["headers"]:
                out["headers"].setdefault(k, v)
                if k == b"set-cookie":
                    out["headers"][b"set-cookie"] = v
        elif m["type"] == "http.response.body":
            out["body"] += m.get("body", b"")

    asyncio.run(run())
    return out["status"], out["headers"], out["body"]


@pytest.fixture
def app(tmp_path):
    svc = DashboardService(DashboardConfig(enabled=True, bind="0.0.0.0:0", token=TOKEN), state_dir=tmp_path)
    return make_app(svc, Access(TOKEN))


def test_loopback_needs_no_token_other_interfaces_do(app):
    assert _asgi(app, "/api/state", "127.0.0.1", "127.0.0.1")[0] == 200
    assert _asgi(app, "/api/state", "::1", "::1")[0] == 200
    status, _, body = _asgi(app, "/api/state", "192.168.1.20")
    assert status == 401 and b"token" in body
    # The workstation's own browser through the LAN address is not loopback either.
    assert _asgi(app, "/api/state", "192.168.1.2", "192.168.1.2")[0] == 401
    assert _asgi(app, "/api/state", "192.168.1.20", query="token=wrong" + TOKEN[5:])[0] == 401
    assert _asgi(app, "/api/state", "192.168.1.20", headers=[(b"authorization", b"Bearer nope")])[0] == 401


def test_the_token_opens_the_page_and_a_cookie_keeps_it_open(app):
    status, headers, _ = _asgi(app, "/", "10.0.0.7", query=f"token={TOKEN}")
    assert status == 200 and headers[b"set-cookie"].startswith(f"{COOKIE}={TOKEN};".encode())
    assert b"HttpOnly" in headers[b"set-cookie"] and b"SameSite=Strict" in headers[b"set-cookie"]
    assert _asgi(app, "/api/state", "10.0.0.7", headers=[(b"cookie", f"a=b; {COOKIE}={TOKEN}".encode())])[0] == 200
    assert _asgi(app, "/api/state", "10.0.0.7", headers=[(b"authorization", f"Bearer {TOKEN}".encode())])[0] == 200
    assert _asgi(app, "/api/state", "10.0.0.7", headers=[(b"x-egoguide-token", TOKEN.encode())])[0] == 200
    assert _asgi(app, "/api/state", "10.0.0.7", headers=[(b"cookie", b"\x00garbage;;=")])[0] == 401


def test_behind_a_proxy_loopback_can_be_made_to_need_the_token(tmp_path):
    svc = DashboardService(DashboardConfig(enabled=True, token=TOKEN, require_token_on_loopback=True),
                           state_dir=tmp_path)
    app = make_app(svc, Access(TOKEN, require_on_loopback=True))
    assert _asgi(app, "/api/state", "127.0.0.1", "127.0.0.1")[0] == 401
    assert _asgi(app, "/api/state", "127.0.0.1", "127.0.0.1", query=f"token={TOKEN}")[0] == 200


def test_token_file_is_made_private_and_reused(tmp_path):
    p = tmp_path / "state" / "dashboard.token"
    t1 = load_or_make_token(p)
    assert len(t1) >= 30 and (p.stat().st_mode & 0o777) == 0o600
    assert load_or_make_token(p) == t1
    assert is_loopback("127.0.0.5") and is_loopback("::1") and not is_loopback("10.1.2.3") and not is_loopback(None)


def test_an_unusable_token_file_stops_only_a_dashboard_open_to_other_machines(tmp_path):
    (tmp_path / "afile").write_text("x")
    bad = str(tmp_path / "afile" / "dashboard.token")  # under a file: cannot be created, even by root
    local = DashboardService(DashboardConfig(enabled=True, bind="127.0.0.1:0", token_file=bad), state_dir=tmp_path)
    local.start()
    try:
        assert local.server is not None and not local.error  # loopback only: no token needed
        assert _get(f"http://127.0.0.1:{local.server.port}/healthz")[0] == 200
    finally:
        local.stop()
    public = DashboardService(DashboardConfig(enabled=True, bind="0.0.0.0:0", token_file=bad), state_dir=tmp_path)
    public.start()
    assert public.server is None and "access token" in public.status()
