"""The headset page's server on the edge: static files over HTTP(S) and the ``/ws`` WebSocket.

One port serves both, so the page and its socket share an origin (and one certificate exception):

    GET /            the page (edge/web/, shipped in the package; nothing is fetched from anywhere else)
    GET /healthz     {"ok": true, "paired": N, "connected": N}
    GET /ws          WebSocket: first a JSON hello (pair with the code, or resume with a token), then the
                     protocol's binary envelopes both ways (edge/weblink.py turns them into Received)

Pairing (edge/pairing.py) happens after the WebSocket handshake; a page that cannot show a valid
token or code is closed with a close code and a reason the page displays: 4400 bad hello, 4401 not
paired, 4403 wrong or expired code, 4429 too many attempts, 4409 replaced by a newer connection of the
same page. 1009 (too big) and 1008 (a run of invalid messages) end connections that send bad frames.

The server runs its own asyncio loop in a thread; ``start`` returns once it listens (or raises the
reason it cannot, e.g. the port is taken).
"""

from __future__ import annotations

import asyncio
import importlib.resources
import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from egoguide.edge.config import parse_hostport
from egoguide.edge.pairing import BAD_HELLO, NOT_PAIRED, REPLACED, Pairing, PairingConfig, PairingRefused
from egoguide.edge.tls import ensure_self_signed, page_addresses, server_context
from egoguide.edge.webconfig import WebSection
from egoguide.edge.weblink import HeadsetMux, WebSocketTransport
from egoguide.protocol import DEFAULT_LIMITS, DeviceInfo, Limits, OversizeError, ProtocolError

log = logging.getLogger(__name__)
# websockets logs every HTTP response and connection at INFO; our own lines say what matters.
_ws_log = logging.getLogger(__name__ + ".ws")
if _ws_log.level == logging.NOTSET:
    _ws_log.setLevel(logging.WARNING)

CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml", ".png": "image/png",
                 ".json": "application/json", ".ico": "image/x-icon", ".webmanifest": "application/manifest+json"}
HELLO_TIMEOUT_S = 10.0
MAX_HELLO = 2048
FORGET = '{"op": "forget"}'  # the one text message allowed after the hello
MAX_CONNECTIONS = 32  # sockets open at once, paired or not: a flood of connections cannot pile up
MAX_STATIC_BYTES = 4 * 1024 * 1024
SECURITY_HEADERS = [
    # Everything the page needs comes from this origin; the socket too.
    ("Content-Security-Policy", "default-src 'self'; connect-src 'self' ws: wss:; img-src 'self' blob: data:; "
                                "media-src 'self' blob: mediastream:; style-src 'self'; object-src 'none'; "
                                "base-uri 'none'; frame-ancestors 'none'"),
    ("Permissions-Policy", "xr-spatial-tracking=(self), camera=(self), microphone=()"),
    ("X-Content-Type-Options", "nosniff"),
    ("Referrer-Policy", "no-referrer"),
    ("Cache-Control", "no-cache"),
]


def load_static(folder: Path | None = None) -> dict[str, bytes]:
    """The page's files by URL path ("index.html", "app.js", ...), read once at start: requests are
    answered from this table only, so no path a client sends ever reaches the file system."""
    out: dict[str, bytes] = {}
    root: Any = folder if folder is not None else importlib.resources.files("egoguide.edge") / "web"

    def walk(d: Any, prefix: str) -> None:
        for entry in d.iterdir():
            name = prefix + entry.name
            if entry.is_dir():
                walk(entry, name + "/")
            elif entry.name.rsplit(".", 1)[-1] in {k[1:] for k in CONTENT_TYPES}:
                data = entry.read_bytes()
                if len(data) <= MAX_STATIC_BYTES:
                    out[name] = data
    walk(root, "")
    if "index.html" not in out:
        raise FileNotFoundError(f"the headset page is missing from the package ({root}/index.html)")
    return out


@dataclass
class WebStats:
    http_requests: int = 0
    http_not_found: int = 0
    ws_refused: int = 0
    ws_closed_oversize: int = 0
    hello_timeouts: int = 0


class HeadsetWebServer:
    def __init__(self, cfg: WebSection, transport: WebSocketTransport, pairing: Pairing, *,
                 limits: Limits = DEFAULT_LIMITS, static: dict[str, bytes] | None = None) -> None:
        self.cfg = cfg
        self.transport = transport
        self.pairing = pairing
        self.limits = limits
        self.static = static if static is not None else load_static()
        self.stats = WebStats()
        self.host, self.port = parse_hostport(cfg.bind, "web.bind")
        self.scheme = "http"
        self.ssl: Any = None
        self.cert_fingerprint = ""
        self._lock = threading.Lock()  # pairing is used from the loop and from status()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping: asyncio.Future[None] | None = None
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._active = 0  # WebSocket connections open now (event loop thread only)

    # -- lifecycle ---------------------------------------------------------------------------------
    def _tls(self) -> None:
        if self.cfg.tls == "off":
            return
        from egoguide.edge.tls import fingerprint

        if self.cfg.cert_file:
            cert, key = Path(self.cfg.cert_file), Path(self.cfg.key_file)
        else:
            if not self.cfg.state_dir:
                raise ValueError("web.tls = \"auto\" needs web.state_dir (to keep the generated certificate) "
                                 "or web.cert_file/web.key_file")
            extra = [h for h in self.cfg.hostnames.split(",") if h.strip()]
            cert, key = ensure_self_signed(self.cfg.state_dir, extra + page_addresses(self.host))
        self.ssl = server_context(cert, key)
        self.cert_fingerprint = fingerprint(cert)
        self.scheme = "https"

    def start(self) -> HeadsetWebServer:
        self._tls()
        self._thread = threading.Thread(target=self._run, name="headset-web", daemon=True)
        self._thread.start()
        self._started.wait(10.0)
        if self._error is not None:
            raise self._error
        if not self._started.is_set():
            raise OSError("the headset web server did not start within 10 s")
        for url in self.urls():
            log.info("headset page: %s (pairing code %s; it changes every %.0f s and after each use, "
                     "`systemctl status egoguide-edge` shows the current one)", url, self.code, self.cfg.code_ttl_s)
        if self.cert_fingerprint:
            log.info("headset page certificate SHA-256 %s", self.cert_fingerprint)
        return self

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as e:  # noqa: BLE001 - reported to start() or logged
            if not self._started.is_set():
                self._error = e if isinstance(e, OSError | ValueError) else OSError(f"headset web server: {e}")
                self._started.set()
            else:
                log.exception("headset web server stopped unexpectedly")

    async def _main(self) -> None:
        from websockets.asyncio.server import serve

        loop = asyncio.get_running_loop()
        self._loop = loop
        self.transport.loop = loop
        self._stopping = loop.create_future()
        try:
            server = await serve(
                self._handler, self.host, self.port, ssl=self.ssl, process_request=self._http,
                # Until a page is paired it may send only its hello; the full limit comes with the welcome.
                max_size=MAX_HELLO, max_queue=4, compression=None,
                ping_interval=self.cfg.ping_interval_s, ping_timeout=self.cfg.ping_interval_s * 2,
                close_timeout=2.0, open_timeout=HELLO_TIMEOUT_S, server_header="EgoGuide-edge",
                logger=_ws_log)
        except OSError as e:
            raise OSError(f"cannot serve the headset page on {self.host}:{self.port}: {e.strerror or e}") from None
        async with server:
            sock = next(iter(server.sockets))
            self.port = int(sock.getsockname()[1])
            self._started.set()
            await self._stopping
            server.close()
            for p in self.transport.connected():
                if p.conn is not None:
                    await p.conn.close(1001, "edge shutting down")
        self.transport.loop = None

    def stop(self) -> None:
        loop, fut = self._loop, self._stopping
        if loop is not None and fut is not None:
            def finish() -> None:
                if not fut.done():
                    fut.set_result(None)

            try:
                loop.call_soon_threadsafe(finish)
            except RuntimeError:
                pass
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    # -- what people see ---------------------------------------------------------------------------
    @property
    def code(self) -> str:
        with self._lock:
            return self.pairing.code

    def urls(self) -> list[str]:
        return [f"{self.scheme}://{h}:{self.port}/" for h in page_addresses(self.host)]

    def status(self) -> str:
        """The part of the edge's STATUS= line about the page: its address and code until one is connected."""
        live = self.transport.connected()
        if live:
            return "web " + ", ".join(p.sid for p in live)
        urls = self.urls()
        return f"headset page {urls[0] if urls else '?'} code {self.code}"

    def info(self) -> DeviceInfo:
        live = self.transport.connected()
        ws = self.transport.stats
        return DeviceInfo(name="headset-web", state="ok" if live else "starting", rate_hz=0.0,
                          drops=ws.dropped, errors=ws.malformed + ws.unauthenticated + ws.replayed,
                          last_error=ws.last_error[:200], backend=f"{self.scheme} :{self.port}")

    # -- HTTP --------------------------------------------------------------------------------------
    def _http(self, conn: Any, request: Any) -> Any:
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        path = request.path.split("?", 1)[0]
        if path == "/ws":
            if self._active >= MAX_CONNECTIONS:
                self.stats.ws_refused += 1
                return Response(503, "Service Unavailable", Headers([("Content-Length", "0"), ("Connection", "close")]))
            return None  # go on with the WebSocket handshake
        self.stats.http_requests += 1
        if path == "/healthz":
            body = json.dumps({"ok": True, "paired": len(self.pairing.sessions),
                               "connected": len(self.transport.connected())}).encode()
            ctype = "application/json"
            status, reason = 200, "OK"
        else:
            name = "index.html" if path in ("/", "") else path.lstrip("/")
            data = self.static.get(name)
            if data is None:
                self.stats.http_not_found += 1
                body, ctype, status, reason = b"not found\n", "text/plain; charset=utf-8", 404, "Not Found"
            else:
                body, status, reason = data, 200, "OK"
                ctype = CONTENT_TYPES.get("." + name.rsplit(".", 1)[-1], "application/octet-stream")
        headers = Headers([("Content-Type", ctype), ("Content-Length", str(len(body))), ("Connection", "close"),
                           *SECURITY_HEADERS])
        return Response(status, reason, headers, body)

    # -- WebSocket ---------------------------------------------------------------------------------
    async def _refuse(self, conn: Any, code: int, reason: str) -> None:
        self.stats.ws_refused += 1
        await conn.close(code, reason[:120])

    def _origin_ok(self, conn: Any) -> bool:
        """A browser says where the page came from; only our own page may use the socket (other
        sites' pages could not read the token anyway, but they could try codes)."""
        origin = conn.request.headers.get("Origin")
        if origin is None:
            return True  # not a browser (a tool, a test)
        host = conn.request.headers.get("Host", "")
        return origin.split("://", 1)[-1] == host

    async def _handler(self, conn: Any) -> None:
        self._active += 1
        try:
            await self._session(conn)
        finally:
            self._active -= 1

    async def _session(self, conn: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        if not self._origin_ok(conn):
            await self._refuse(conn, BAD_HELLO, "this socket serves only the edge's own page")
            return
        remote = conn.remote_address
        ip = str(remote[0]) if remote else ""
        try:
            first = await asyncio.wait_for(conn.recv(), HELLO_TIMEOUT_S)
        except TimeoutError:
            self.stats.hello_timeouts += 1
            await self._refuse(conn, BAD_HELLO, "expected a hello (pair or resume) first")
            return
        except ConnectionClosed:
            return
        try:
            hello = json.loads(first) if isinstance(first, str) and len(first) <= MAX_HELLO else None
        except ValueError:
            hello = None
        if not isinstance(hello, dict) or hello.get("op") not in ("pair", "hello"):
            await self._refuse(conn, BAD_HELLO, "the first message must be a JSON hello: "
                                                '{"op": "pair", "code": ...} or {"op": "hello", "token": ...}')
            return
        token: Any  # a resumed page's is whatever it sent (pairing checks it), echoed in the welcome
        try:
            with self._lock:
                if hello["op"] == "pair":
                    token, session = self.pairing.pair(hello.get("code"), ip, str(hello.get("name", "")))
                else:
                    token = hello.get("token")
                    session = self.pairing.resume(token)
        except PairingRefused as e:
            await self._refuse(conn, e.code, e.reason)
            return
        lim = self.limits
        _set_max_size(conn, lim.max_message_bytes)  # paired: the protocol's own limit from now on
        try:
            # The welcome goes before the link can send anything (clock sync) to this connection.
            await conn.send(json.dumps({
                "op": "welcome", "token": token, "sender": session.sender, "session": session.sid,
                "key": session.key.hex() if session.key else None, "config": self.cfg.page_config(),
                "limits": {"max_message_bytes": lim.max_message_bytes, "max_string": lim.max_string,
                           "max_list": lim.max_list},
            }))
        except ConnectionClosed:
            return
        out: asyncio.Queue[bytes] = asyncio.Queue()
        peer, old = self.transport.attach(session, conn, out, f"{ip}:{remote[1] if remote else 0}")
        if old is not None:
            asyncio.ensure_future(old.close(REPLACED, "replaced by a newer connection of the same page"))
        writer = asyncio.ensure_future(self._writer(conn, out))
        try:
            if self.transport.last_task_list is not None:
                self.transport.send_to(peer, self.transport.last_task_list)
            log.info("headset page %s connected from %s", session.sid, ip)
            async for message in conn:
                recv_t = time.monotonic_ns()
                if peer.conn is not conn:
                    break  # replaced by a newer connection: what is still buffered here is older than it
                if isinstance(message, str):
                    if message == FORGET:  # the page's "Forget pairing": its token dies here too
                        with self._lock:
                            self.pairing.revoke(session.sid)
                        self.transport.forget(session.sid)
                        log.info("headset page %s unpaired itself", session.sid)
                        await conn.close(NOT_PAIRED, "unpaired at the page's request")
                        break
                    self.transport.feed_error(peer, ProtocolError("text frame: after the hello every message is a "
                                                                  "binary protocol envelope"), recv_t)
                    continue
                while not self.transport.room():  # the link is behind: stop reading, TCP pushes back
                    self.transport.ws_stats.backpressure_waits += 1
                    await asyncio.sleep(0.002)
                self.transport.feed(peer, message, recv_t)
        except ConnectionClosed as e:
            sent = e.sent
            if sent is not None and sent.code == 1009:
                self.stats.ws_closed_oversize += 1
                self.transport.feed_error(peer, OversizeError(f"WebSocket message larger than "
                                                              f"{lim.max_message_bytes} bytes; connection closed"))
        finally:
            writer.cancel()
            self.transport.detach(peer, conn)
            log.info("headset page %s disconnected (%s %s)", session.sid, conn.close_code, conn.close_reason or "")

    async def _writer(self, conn: Any, out: asyncio.Queue[bytes]) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            while True:
                data = await out.get()
                await conn.send(data)
        except ConnectionClosed:
            pass


def _set_max_size(conn: Any, n: int) -> None:
    """Change a connection's incoming message limit (read by websockets for every frame it parses)."""
    p = conn.protocol
    if hasattr(p, "max_message_size"):  # websockets >= 14
        p.max_message_size = n
    else:
        p.max_size = n


def pairing_for(cfg: WebSection, key: bytes | None) -> Pairing:
    state = str(Path(cfg.state_dir) / "sessions.json") if cfg.state_dir else ""
    return Pairing(PairingConfig(code_ttl_s=cfg.code_ttl_s, session_ttl_s=cfg.session_ttl_s,
                                 max_sessions=cfg.max_sessions, max_failures=cfg.max_failures,
                                 max_failures_total=cfg.max_failures_total, failure_window_s=cfg.failure_window_s,
                                 lockout_s=cfg.lockout_s, state_file=state), key)


def start_headset_web(cfg: WebSection, key: bytes | None, hcfg: Any) -> tuple[HeadsetWebServer, HeadsetMux]:
    """Start the page's server; returns it and the transport for the headset link,
    ``HeadsetLink(hcfg, key, transport=mux)``: the link's UDP socket (opened here exactly as the link
    would open it) and the WebSocket endpoint as one."""
    from egoguide.protocol.transport import open_transport

    limits = hcfg.limits
    ws = WebSocketTransport(sender=hcfg.sender, clock="edge", limits=limits)
    server = HeadsetWebServer(cfg, ws, pairing_for(cfg, key), limits=limits)
    try:
        server.start()
        udp = open_transport(f"udp://?bind={hcfg.bind[0]}:{hcfg.bind[1]}", key=key, sender=hcfg.sender,
                             clock="edge", limits=limits)
    except BaseException:
        server.stop()
        ws.close()
        raise
    if hcfg.address:
        log.warning("headset.address is set (%s): guidance and clock sync go there, not to the headset page; "
                    "leave it empty to use the page", hcfg.address)
    return server, HeadsetMux(udp, ws)
