"""Issue 17, defect 4: the dashboard against DNS rebinding and oversized requests, over real HTTP to a
running dashboard (raw sockets, so the Host and Origin headers are exactly what a rebound browser or
an attacker sends).

Before the fix ``Host: attacker.example`` to a loopback address answered 200 with the whole state
(loopback skips the token), and 10,000 request headers were answered too."""

from __future__ import annotations

import socket

import pytest

from egoguide.workstation.dashboard import DashboardService
from egoguide.workstation.dashboard.auth import HostCheck
from egoguide.workstation.dashboard.config import DashboardConfig

pytestmark = pytest.mark.faults
TOKEN = "t0ken-for-the-rebinding-tests-0123456789"


def request(port: int, path: str = "/api/state", headers: list[tuple[str, str]] | None = None,
            method: str = "GET", addr: str = "127.0.0.1", host: str | None = "default") -> tuple[int, bytes]:
    """One HTTP/1.1 request on a fresh connection; (status, body)."""
    hs = list(headers or [])
    if host == "default":
        hs.insert(0, ("Host", f"{addr}:{port}"))
    elif host is not None:
        hs.insert(0, ("Host", host))
    raw = f"{method} {path} HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in hs)
    raw += "Connection: close\r\nContent-Length: 0\r\n\r\n"
    with socket.create_connection((addr, port), timeout=30) as s:
        s.sendall(raw.encode("latin-1"))
        data = b""
        while True:
            try:
                chunk = s.recv(65536)
            except ConnectionResetError:
                break
            if not chunk:
                break
            data += chunk
    assert data.startswith(b"HTTP/1."), data[:200]
    head, _, body = data.partition(b"\r\n\r\n")
    return int(head.split()[1]), body


@pytest.fixture
def dashboard(tmp_path, request):
    bind, allowed = request.param
    svc = DashboardService(DashboardConfig(enabled=True, bind=bind, token=TOKEN, allowed_hosts=allowed),
                           state_dir=tmp_path)
    svc.start()
    assert svc.server is not None, svc.status()
    try:
        yield svc.server.port
    finally:
        svc.stop()


@pytest.mark.parametrize("dashboard", [("127.0.0.1:0", ())], indirect=True)
def test_a_rebound_name_on_loopback_is_refused(dashboard):
    port = dashboard
    assert request(port)[0] == 200  # the workstation's own browser, by address
    assert request(port, host=f"localhost:{port}")[0] == 200
    assert request(port, host=f"[::1]:{port}")[0] == 200  # a loopback address literal cannot be rebound
    status, body = request(port, host=f"attacker.example:{port}")
    assert status == 421 and b"attacker.example" in body and b"mode" not in body
    assert request(port, "/api/image/edge-01/wrist", host="attacker.example")[0] == 421
    assert request(port, "/api/episodes", host="ATTACKER.example.")[0] == 421
    assert request(port, "/healthz", host="127.0.0.1.nip.io")[0] == 421
    # a page of another site calling in with the right Host is refused by its Origin
    assert request(port, headers=[("Origin", "http://attacker.example")])[0] == 403
    assert request(port, method="POST", headers=[("Origin", "null")])[0] == 403
    assert request(port, headers=[("Origin", f"http://127.0.0.1:{port}")])[0] == 200  # itself
    # two Host headers: ambiguous, refused
    assert request(port, headers=[("Host", "attacker.example")])[0] == 400
    # the token does not make a rebound name acceptable
    assert request(port, f"/api/state?token={TOKEN}", host="attacker.example")[0] == 421


@pytest.mark.parametrize("dashboard", [("127.0.0.1:0", ())], indirect=True)
def test_ten_thousand_headers_are_refused(dashboard):
    port = dashboard
    many = [(f"X-H{i}", "a") for i in range(10_000)]
    status, _ = request(port, headers=many)
    assert status == 431
    assert request(port, headers=[(f"X-H{i}", "a") for i in range(40)])[0] == 200  # a normal browser's count
    assert request(port)[0] == 200  # and it keeps serving


@pytest.mark.parametrize("dashboard", [("0.0.0.0:0", ("ws.lab.example",))], indirect=True)
def test_every_interface_answers_to_addresses_its_names_and_configured_ones(dashboard):
    port = dashboard
    me = socket.gethostname()
    assert request(port)[0] == 200  # loopback, no token
    assert request(port, host=f"{me}:{port}")[0] == 200
    assert request(port, host="ws.lab.example")[0] == 200
    assert request(port, host="10.1.2.3")[0] == 200  # any address literal (the LAN address)
    assert request(port, host="evil.example")[0] == 421


def test_host_check_rules():
    one = HostCheck("192.168.1.2")
    assert one.allows("192.168.1.2") and not one.allows("127.0.0.1") and not one.allows("localhost")
    lo = HostCheck("127.0.0.1")
    assert lo.allows("127.0.0.2") and lo.allows("localhost") and lo.allows("app.localhost")
    assert not lo.allows("10.0.0.1") and not lo.allows("") and not lo.allows("localhost.attacker.example")
    v6 = HostCheck("::1")
    assert v6.allows("::1") and v6.allows("localhost") and not v6.allows("evil.example")
