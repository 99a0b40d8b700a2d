"""sd_notify plumbing against a real AF_UNIX datagram socket (what systemd listens on), for both
the systemd-python backend and our own fallback, with path and abstract sockets."""

from __future__ import annotations

import logging
import os
import socket
import sys
import textwrap

import pytest

from egoguide.common.service import ErrorCounter, Notifier, Service, watchdog_interval_s
from egoguide.hw.testing import ServiceProcess

try:
    import systemd.daemon  # noqa: F401

    HAVE_SYSTEMD_PY = True
except ImportError:
    HAVE_SYSTEMD_PY = False

BACKENDS = ["socket", pytest.param("systemd", marks=pytest.mark.skipif(
    not HAVE_SYSTEMD_PY, reason="systemd-python is not installed"))]


@pytest.fixture(params=["path", "abstract"])
def notify_socket(request, tmp_path, monkeypatch):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if request.param == "path":
        addr = str(tmp_path / "notify.sock")
        s.bind(addr)
        env = addr
    else:
        name = f"egoguide-test-{os.getpid()}-{id(s)}"
        s.bind("\0" + name)
        env = "@" + name
    s.settimeout(2.0)
    monkeypatch.setenv("NOTIFY_SOCKET", env)
    yield s
    s.close()


def _recv(s: socket.socket) -> list[str]:
    return s.recv(4096).decode().split("\n")


@pytest.mark.parametrize("backend", BACKENDS)
def test_notifier_sends_state_lines(notify_socket, backend):
    n = Notifier(backend=backend)
    assert n.enabled and n.backend == backend
    assert n.ready("devices up")
    assert _recv(notify_socket) == ["READY=1", "STATUS=devices up"]
    n.watchdog()
    assert _recv(notify_socket) == ["WATCHDOG=1"]
    n.status("a\nmultiline   status")  # STATUS is one line
    assert _recv(notify_socket) == ["STATUS=a multiline status"]
    n.stopping()
    assert _recv(notify_socket) == ["STOPPING=1"]
    assert n.sent == 4
    n.close()


def test_notifier_without_socket_is_a_noop(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier()
    assert not n.enabled
    assert n.ready("x") is False and n.watchdog() is False


def test_notifier_survives_a_vanished_socket(tmp_path, monkeypatch):
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "gone.sock"))
    n = Notifier(backend="socket")
    assert n.watchdog() is False  # counted, never raised
    assert n.failed == 1


def test_watchdog_interval_from_environment():
    assert watchdog_interval_s({"WATCHDOG_USEC": "10000000"}) == 5.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": str(os.getpid())}) == 5.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_interval_s({}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "junk"}) is None


def test_service_tick_paces_watchdog_and_status(notify_socket):
    svc = Service("t", Notifier(backend="socket"), status_interval_s=1.0, environ={"WATCHDOG_USEC": "2000000"})
    svc.ready("up")
    assert _recv(notify_socket)[0] == "READY=1"
    t0 = svc._last_ping
    svc.tick("up", now=t0 + 0.5)  # watchdog not due, status unchanged: nothing sent
    svc.tick("busy", now=t0 + 1.1)  # watchdog due (1 s) and status changed
    assert _recv(notify_socket) == ["WATCHDOG=1"]
    assert _recv(notify_socket) == ["STATUS=busy"]
    svc.tick("busier", now=t0 + 1.2)  # status rate-limited, watchdog not due
    notify_socket.settimeout(0.1)
    with pytest.raises(TimeoutError):
        notify_socket.recv(100)


def test_sigterm_stops_a_service_process_cleanly(tmp_path):
    code = textwrap.dedent("""
        from egoguide.common.service import Service
        svc = Service("child")
        svc.install_signal_handlers()
        svc.ready("looping")
        while not svc.stopping:
            svc.tick("looping")
            svc.wait(0.05)
        svc.stop()
        print("clean:", svc.stop_reason)
    """)
    with ServiceProcess([sys.executable, "-c", code], tmp_path, "child", watchdog_usec=100_000) as p:
        p.wait_ready(10)
        p.wait_for("WATCHDOG=1", 2)  # pinged from the loop every 50 ms
        assert p.stop(timeout=10) == 0, p.tail()
        p.wait_for("STOPPING=1", 1)
        assert "clean: SIGTERM" in p.output()


def test_error_counter_counts_everything_and_limits_log_lines(caplog):
    lg = logging.getLogger("egoguide.test.errors")
    ec = ErrorCounter("rx", interval_s=10.0, burst=2, logger=lg)
    with caplog.at_level(logging.WARNING, logger="egoguide.test.errors"):
        for i in range(50):
            ec.add("malformed", f"packet {i}", now=100.0 + i * 0.01)
        ec.add("auth", "bad tag", now=101.0)
        ec.add("malformed", "later", now=111.0)  # a new window: summary of the suppressed ones
    assert ec.get("malformed") == 51 and ec.get("auth") == 1 and ec.total == 52
    text = caplog.text
    assert text.count("malformed: packet") == 2
    assert "48 more suppressed" in text
    assert "auth: bad tag" in text
    assert ec.last_error == "malformed: later"
