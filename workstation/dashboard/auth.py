"""Who may see the dashboard: anyone on loopback; anyone else only with the access token.

A request counts as local when both ends of its connection are loopback addresses (127.0.0.0/8, ::1):
a browser on the workstation itself. Reaching the same server through the LAN address, even from the
workstation, needs the token. Behind a reverse proxy on the same host every request looks local, so
``require_token_on_loopback`` turns the exemption off.

The token arrives as ``?token=…`` (the link a person opens on a phone), an ``Authorization: Bearer``
header, an ``X-EgoGuide-Token`` header, or the cookie the server sets after a valid ``?token=``, so the
page's own requests (images, the event stream) need not carry it. Comparison is constant-time.
"""

from __future__ import annotations

import hmac
import ipaddress
import logging
import os
import secrets
from http.cookies import SimpleCookie
from pathlib import Path
from urllib.parse import parse_qs

log = logging.getLogger(__name__)

COOKIE = "egoguide_dashboard"
MAX_TOKEN_LEN = 256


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
