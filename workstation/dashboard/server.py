"""The dashboard's web server: a Starlette app run by uvicorn on its own thread and event loop.

    GET /                       the page (static/index.html, app.js, style.css: no CDN, nothing fetched)
    GET /api/state              the live snapshot (JSON)
    GET /api/events             the same snapshot pushed ``update_hz`` times a second (server-sent events)
    GET /api/image/{rig}/{view} the latest wrist or head JPEG of a rig (X-Frame-Index: its frame index)
    GET /api/episodes           the newest episodes with their accept/reject reasons
    GET /api/stats, /stats.png  dataset statistics (workstation.dataset.stats) and the episode-length plot

The socket is bound before the thread starts, so a port in use is an ``OSError`` in ``start()`` (the
service logs it and the daemon runs on without a dashboard), not a crash in a thread.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import socket
import threading
from pathlib import Path
from typing import Any

from egoguide.workstation.dashboard.auth import COOKIE, Access, HostCheck, is_loopback, load_or_make_token

log = logging.getLogger(__name__)

STATIC = Path(__file__).resolve().parent / "static"
SECURITY_HEADERS = [
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),  # the token may be in the URL: never send it on
    (b"x-frame-options", b"DENY"),
    (b"content-security-policy",
     b"default-src 'self'; img-src 'self' data: blob:; style-src 'self'; script-src 'self'; connect-src 'self'; "
     b"frame-ancestors 'none'; base-uri 'none'; form-action 'none'"),
]

DENIED = """<!doctype html><meta charset="utf-8"><meta name="viewport" content="width=device-width">
<title>EgoGuide dashboard: token needed</title>
<body style="font-family:sans-serif;max-width:36em;margin:2em auto;line-height:1.5">
<h1>Access token needed</h1>
<p>This dashboard is open without a login only on the workstation itself (loopback). From another machine,
open it with its token: <code>http://HOST:PORT/?token=TOKEN</code>.</p>
<p>The token is in the workstation's <code>dashboard.token</code> file (see its log for the path), or set as
<code>[dashboard] token</code> in its configuration.</p></body>"""


def _clean(o: Any) -> Any:
    """Non-finite floats become null (JSON has no NaN)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean(v) for v in o]
    return o


def dumps(o: Any) -> str:
    return json.dumps(_clean(o), separators=(",", ":"), default=str, allow_nan=False)


class AuthMiddleware:
    """Pure ASGI: refuses what ``HostCheck`` (wrong Host: 421, foreign Origin: 403, too many
    headers: 431) and then ``Access`` (no token: 401) refuse, sets the cookie, adds security headers."""

    stopping: threading.Event  # make_app's: set when the server stops (ends the event streams)
    server_state: dict[str, int]  # make_app's: {"clients": open event streams}

    def __init__(self, app: Any, access: Access, hosts: HostCheck | None = None) -> None:
        self.app = app
        self.access = access
        self.hosts = hosts
        self.misdirected = 0  # requests refused by the Host / Origin / header checks

    async def _refuse(self, send: Any, status: int, body: bytes, ctype: bytes) -> None:
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", ctype), (b"content-length", str(len(body)).encode()),
                                (b"cache-control", b"no-store"), *SECURITY_HEADERS]})
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            if scope["type"] == "websocket":
                await send({"type": "websocket.close", "code": 1008})
                return
            await self.app(scope, receive, send)
            return
        if self.hosts is not None:
            status, why = self.hosts.check(scope)
            if status:
                self.misdirected += 1
                if self.misdirected in (1, 10, 100) or self.misdirected % 1000 == 0:
                    log.warning("dashboard: refused a request (%d so far): %s", self.misdirected, why)
                await self._refuse(send, status, (why + "\n").encode(), b"text/plain; charset=utf-8")
                return
        ok, set_cookie = self.access.check(scope)
        if not ok:
            await self._refuse(send, 401, DENIED.encode(), b"text/html; charset=utf-8")
            return

        async def send_wrapped(message: dict) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", [])) + SECURITY_HEADERS
                if set_cookie:
                    headers.append((b"set-cookie", f"{COOKIE}={self.access.token}; Path=/; HttpOnly; "
                                                   "SameSite=Strict; Max-Age=2592000".encode()))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_wrapped)


def make_app(service: Any, access: Access, hosts: HostCheck | None = None) -> Any:
    from starlette.applications import Starlette
    from starlette.concurrency import run_in_threadpool
    from starlette.requests import Request
    from starlette.responses import FileResponse, JSONResponse, PlainTextResponse, Response, StreamingResponse
    from starlette.routing import Mount, Route
    from starlette.staticfiles import StaticFiles

    cfg = service.config
    nocache = {"cache-control": "no-store"}
    server_state = {"clients": 0}

    def json_response(obj: Any) -> Response:
        return Response(dumps(obj), media_type="application/json", headers=nocache)

    async def index(request: Request) -> Response:
        return FileResponse(STATIC / "index.html", headers=nocache)

    async def state(request: Request) -> Response:
        return json_response(service.snapshot())

    async def events(request: Request) -> Response:
        if server_state["clients"] >= cfg.max_clients:
            return PlainTextResponse("too many viewers", status_code=503)
        period = 1.0 / cfg.update_hz

        async def stream():
            server_state["clients"] += 1
            try:
                yield "retry: 2000\n\n"
                while not service_stopping.is_set():
                    yield f"data: {dumps(service.snapshot())}\n\n"
                    await asyncio.sleep(period)
            finally:
                server_state["clients"] -= 1

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={**nocache, "x-accel-buffering": "no"})

    async def image(request: Request) -> Response:
        view = request.path_params["view"]
        if view not in ("wrist", "head"):
            return PlainTextResponse("view must be wrist or head", status_code=404)
        got = service.image(request.path_params["rig"], view)
        if got is None:
            return PlainTextResponse("no image", status_code=404)
        data, index = got
        return Response(data, media_type="image/jpeg", headers={**nocache, "x-frame-index": str(index)})

    async def episodes(request: Request) -> Response:
        return json_response({"version": service.episodes_version,
                              "episodes": await run_in_threadpool(service.episodes)})

    async def stats(request: Request) -> Response:
        table, _ = await run_in_threadpool(service.stats, False)
        return json_response({"version": service.episodes_version, **table})

    async def stats_png(request: Request) -> Response:
        _, png = await run_in_threadpool(service.stats, True)
        if png is None:
            return PlainTextResponse("no accepted episodes yet", status_code=404)
        return Response(png, media_type="image/png", headers=nocache)

    async def health(request: Request) -> Response:
        return JSONResponse({"ok": True}, headers=nocache)

    service_stopping = threading.Event()
    app = Starlette(routes=[
        Route("/", index), Route("/api/state", state), Route("/api/events", events),
        Route("/api/image/{rig}/{view}", image), Route("/api/episodes", episodes), Route("/api/stats", stats),
        Route("/api/stats.png", stats_png), Route("/healthz", health),
        Mount("/static", app=StaticFiles(directory=str(STATIC)), name="static"),
    ])
    wrapped = AuthMiddleware(app, access, hosts)
    wrapped.stopping = service_stopping
    wrapped.server_state = server_state
    return wrapped


class DashboardServer:
    def __init__(self, service: Any) -> None:
        cfg = service.config
        self.service = service
        self.cfg = cfg
        token = cfg.token
        self.token_file = None
        if not token:
            self.token_file = Path(cfg.token_file or Path(service.state_dir) / "dashboard.token")
            try:
                token = load_or_make_token(self.token_file)
            except OSError as e:
                if not is_loopback(cfg.host):
                    raise OSError(f"cannot read or create the access token {self.token_file}: "
                                  f"{e.strerror or e}") from None
                # Bound to loopback only: no other machine can connect, so no token is needed.
                log.warning("dashboard: no access token (%s: %s); only this host can open it", self.token_file,
                            e.strerror or e)
                token = ""
        self.access = Access(token, cfg.require_token_on_loopback)
        self.hosts = HostCheck(cfg.host, cfg.allowed_hosts)
        self.app = make_app(service, self.access, self.hosts)
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self.sock: socket.socket | None = None
        self.url = ""

    @property
    def clients(self) -> int:
        return int(self.app.server_state["clients"])

    def start(self) -> DashboardServer:
        import uvicorn

        host, port = self.cfg.host, self.cfg.port
        fam = socket.AF_INET6 if ":" in host else socket.AF_INET
        s = socket.socket(fam, socket.SOCK_STREAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host, port))
            s.listen(64)
        except OSError:
            s.close()
            raise
        s.setblocking(False)
        self.sock = s
        bound = s.getsockname()
        self.port = int(bound[1])
        shown = host if host not in ("0.0.0.0", "::") else socket.gethostname()
        self.url = f"http://{shown}:{self.port}/"
        config = uvicorn.Config(self.app, lifespan="off", log_level="warning", access_log=False,
                                timeout_graceful_shutdown=1, ws="none", server_header=False)
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._run, name="dashboard", daemon=True)
        self._thread.start()
        local = is_loopback(host)
        log.info("dashboard at %s%s", self.url,
                 "" if local and not self.cfg.require_token_on_loopback else
                 f" (clients other than this host need ?token=...; it is in {self.token_file})" if self.token_file
                 else " (clients other than this host need ?token=... from [dashboard] token)")
        return self

    def _run(self) -> None:
        try:
            self._server.run(sockets=[self.sock])
        except Exception:  # noqa: BLE001 - the dashboard dying must not take the daemon with it
            log.exception("the dashboard server stopped")

    def stop(self) -> None:
        self.app.stopping.set()
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self.sock is not None:
            try:
                self.sock.close()
            except OSError:
                pass
