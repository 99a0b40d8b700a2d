"""Who may see the dashboard: anyone on loopback; anyone else only with the access token.

A request counts as local when both ends of its connection are loopback addresses (127.0.0.0/8, ::1):
a browser on the workstation itself. Reaching the same server through the LAN address, even from the
workstation, needs the token. Behind a reverse proxy on the same host every request looks local, so
``require_token_on_loopback`` turns the exemption off.

The token arrives as ``?token=…`` (the link a person opens on a phone), an ``Authorization: Bearer``
header, an ``X-EgoGuide-Token`` header, or the cookie the server sets after a valid ``?token=``, so the
page's own requests (images, the event stream) need not carry it. Comparison is constant-time.

Before any of that, ``HostCheck`` refuses requests not addressed to this dashboard (DNS rebinding: a
web page the workstation's browser visits rebinds its own name to 127.0.0.1 and, without a Host
check, reads everything through the loopback exemption) and requests from a foreign ``Origin``;
``MAX_HEADERS`` caps the header count.
"""

from __future__ import annotations

import hmac
import ipaddress
import logging
import os
import secrets
import socket
from collections.abc import Iterable
from http.cookies import SimpleCookie
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

log = logging.getLogger(__name__)

COOKIE = "egoguide_dashboard"
MAX_TOKEN_LEN = 256
MAX_HEADERS = 100  # a browser sends ~20; more is refused with 431
WILDCARD = ("0.0.0.0", "::", "")


def is_loopback(host: str | None) -> bool:
    if not host:
        return False
    try:
        return ipaddress.ip_address(host.split("%", 1)[0]).is_loopback
    except ValueError:
        return host == "localhost"


def load_or_make_token(path: str | Path) -> str:
    """The token stored in ``path``, or a new random one written there (mode 0600)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8").strip()
        if len(text) >= 16:
            return text[:MAX_TOKEN_LEN]
        log.warning("%s holds a token shorter than 16 characters: making a new one", p)
    except FileNotFoundError:
        pass
    tok = secrets.token_urlsafe(24)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(tok + "\n")
    os.replace(tmp, p)
    return tok


def _same(a: str, b: str) -> bool:
    return hmac.compare_digest(a.encode("utf-8", "replace"), b.encode("utf-8", "replace"))


class Access:
    def __init__(self, token: str, require_on_loopback: bool = False) -> None:
        self.token = token
        self.require_on_loopback = require_on_loopback
        self.refused = 0

    def local(self, scope: dict) -> bool:
        client = scope.get("client") or (None, None)
        server = scope.get("server") or (None, None)
        return is_loopback(client[0]) and is_loopback(server[0])

    def presented(self, scope: dict) -> tuple[str | None, bool]:
        """(the token the request carries, whether it came in the query string)."""
        qs = parse_qs(scope.get("query_string", b"").decode("latin-1"), max_num_fields=20)
        if qs.get("token"):
            return qs["token"][0][:MAX_TOKEN_LEN], True
        for k, v in scope.get("headers", []):
            if k == b"authorization":
                val = v.decode("latin-1")
                if val[:7].lower() == "bearer ":
                    return val[7:].strip()[:MAX_TOKEN_LEN], False
            elif k == b"x-egoguide-token":
                return v.decode("latin-1").strip()[:MAX_TOKEN_LEN], False
            elif k == b"cookie":
                c: SimpleCookie = SimpleCookie()
                try:
                    c.load(v.decode("latin-1"))
                except Exception:  # noqa: BLE001 - a malformed cookie header is simply no token
                    continue
                if COOKIE in c:
                    return c[COOKIE].value[:MAX_TOKEN_LEN], False
        return None, False

    def check(self, scope: dict) -> tuple[bool, bool]:
        """(allowed, set the cookie)."""
        if not self.require_on_loopback and self.local(scope):
            return True, False
        tok, in_query = self.presented(scope)
        if tok is not None and self.token and _same(tok, self.token):
            return True, in_query
        self.refused += 1
        return False, False


def _ip(text: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        return ipaddress.ip_address(text.split("%", 1)[0])
    except ValueError:
        return None


def host_of(value: str) -> str:
    """The host part of a Host header value (``name:port``, ``[v6]:port``), lower case, no final dot."""
    v = value.strip().lower()
    if v.startswith("["):
        return v[1:v.find("]")] if "]" in v else ""
    if v.count(":") == 1:
        v = v.split(":", 1)[0]
    return v.rstrip(".")


class HostCheck:
    """Which ``Host`` (and ``Origin``) names this dashboard answers to, from what it was bound to.

    - bound to one address: that address; bound to a loopback address: any loopback address, and
      ``localhost`` / ``*.localhost`` (which browsers resolve to loopback themselves);
    - bound to every interface (0.0.0.0, ::): any IP address (an address literal cannot be rebound),
      the localhost names, this machine's host name (and ``NAME.local``);
    - plus ``[dashboard] allowed_hosts`` (a DNS name for the workstation, a reverse proxy's name).

    Any other name is what DNS rebinding looks like: 421. A request without Host (HTTP/1.0) passes,
    since browsers always send one."""

    def __init__(self, bind_host: str, allowed: Iterable[str] = ()) -> None:
        self.bind = bind_host.strip("[]")
        self.wildcard = self.bind in WILDCARD
        bound = _ip(self.bind)
        self.loopback = self.wildcard or (bound.is_loopback if bound is not None else self.bind == "localhost")
        self.ips = {bound} if bound is not None else set()
        self.names = {host_of(n) for n in allowed if n.strip()}
        if bound is None and not self.wildcard:
            self.names.add(host_of(self.bind))  # bound by name
        if self.loopback:
            self.names.add("localhost")
        if self.wildcard:
            me = socket.gethostname().lower()
            self.names |= {me, f"{me}.local"}

    def allows(self, host: str) -> bool:
        if not host:
            return False
        ip = _ip(host)
        if ip is not None:
            return self.wildcard or ip in self.ips or (self.loopback and ip.is_loopback)
        return host in self.names or (self.loopback and host.endswith(".localhost"))

    def check(self, scope: dict) -> tuple[int, str]:
        """(0, "") when the request may go on, else (HTTP status, why)."""
        headers = scope.get("headers", [])
        if len(headers) > MAX_HEADERS:
            return 431, f"{len(headers)} request headers (at most {MAX_HEADERS})"
        host = origin = None
        for k, v in headers:
            if k == b"host":
                if host is not None:
                    return 400, "more than one Host header"
                host = v.decode("latin-1")
            elif k == b"origin":
                origin = v.decode("latin-1")
        if host is not None and not self.allows(host_of(host)):
            return 421, f"this dashboard does not answer to the name {host_of(host)[:80]!r}"
        if origin is not None:
            # A page of another site (or a sandboxed one: "null") calling in. Browsers send Origin on
            # every state-changing request and on cross-origin reads; the page itself is same-origin.
            try:
                o = urlsplit(origin.strip())
                ohost = (o.hostname or "").rstrip(".") if o.scheme in ("http", "https") else ""
            except ValueError:
                ohost = ""
            if not self.allows(ohost):
                return 403, f"requests from origin {origin[:80]!r} are not allowed"
        return 0, ""
