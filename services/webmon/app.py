"""`evfleet monitor --web`: the live page, served by uvicorn, fed from the bus, pushed to every open page.

Threads: zenoh's callbacks queue what arrives (`services.monitor.MonitorFeed`); one feed thread folds it
into the `MonitorState` (or `PortfolioState`, `--site '*'`) under a lock and, at most every `FLUSH_S`,
takes a delta and hands it to the event loop (`Hub`), which queues it for every connected page. A page
that connects gets a full snapshot first, then only the deltas taken after it (each carries a version),
so a second page that opens later shows the same figures as the first. A page too slow to keep up is
dropped and its browser reconnects for a fresh snapshot. Every second without a delta a page gets the
status alone (the quiet state needs no data to be shown).

Read-only: the app has no route that changes anything, and the monitor never publishes on the bus.

Access (docs/security.md): bound to loopback, the app answers only requests whose Host is a loopback
name (a web page elsewhere cannot read it through DNS rebinding); with a token (`EVFLEET_MONITOR_TOKEN`,
required off loopback) every request needs it — `Authorization: Bearer …`, or `?token=…` once, which
sets an HttpOnly cookie and redirects to the same page without it (what a browser's EventSource can
send). The comparison is constant-time.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import ipaddress
import json
import queue
import signal
import socket
import sys
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass
from urllib.parse import parse_qsl, urlencode

from starlette.applications import Starlette
from starlette.datastructures import Headers
from starlette.requests import Request
from starlette.responses import HTMLResponse, PlainTextResponse, RedirectResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from common.wire.bus import BusConfig, BusTimeoutError
from services.monitor import ALL_SITES, Watch, open_feed, where
from services.webmon.page import STATIC, live_page
from services.webmon.portfolio import PortfolioState
from services.webmon.state import MonitorState

TOKEN_ENV = "EVFLEET_MONITOR_TOKEN"
COOKIE = "evfleet_monitor_token"
TOKEN_PATTERN = r"^[A-Za-z0-9._~-]{16,256}$"  # what a cookie and a query string carry unescaped
FLUSH_S = 0.25  # deltas at most 4 a second: a lockstep day at speed 0 still animates, a page is not flooded
FLUSH_BIG_S = 2.0  # the EV rows of a site with more than BIG_FLEET EVs: at most every 2 s
BIG_FLEET = 1000
HEARTBEAT_S = 1.0
CLIENT_QUEUE = 64  # deltas queued for one page; beyond, the page is dropped and reconnects
ROUTER_ATTEMPT_MS = 2000  # the feed thread waits for a router in attempts this long, so it can stop between them
LOOPBACK_NAMES = {"localhost", "127.0.0.1", "::1", "[::1]"}

SECURITY_HEADERS = [
    # Everything the page uses comes from here: a CDN script or style would be refused by the browser.
    (b"content-security-policy", b"default-src 'self'; img-src 'self' data:; base-uri 'none'; "
                                 b"frame-ancestors 'none'; form-action 'none'"),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"cache-control", b"no-store"),
]


def is_loopback(host: str) -> bool:
    """Whether `host` (an address or name, IPv6 with or without brackets) is this machine only."""
    h = host.strip("[]").lower()
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class Listen:
    host: str
    port: int

    @property
    def loopback(self) -> bool:
        return is_loopback(self.host)

    def url(self, port: int | None = None) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port if port is None else port}/"


def parse_listen(text: str) -> Listen:
    """`HOST:PORT` (IPv6 in brackets: `[::1]:8080`); a ValueError says what is wrong."""
    value = text.strip()
    host, sep, port = value.rpartition(":")
    if not sep or not host:
        raise ValueError(f"{text!r} is not HOST:PORT (e.g. 127.0.0.1:8080)")
    if host.startswith("["):
        if not host.endswith("]"):
            raise ValueError(f"{text!r}: an IPv6 address goes in brackets, [::1]:8080")
        host = host[1:-1]
    elif ":" in host:
        raise ValueError(f"{text!r}: an IPv6 address goes in brackets, [::1]:8080")
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{text!r}: the port must be a number from 0 to 65535")
    if not host:
        raise ValueError(f"{text!r}: no host (0.0.0.0 for every interface)")
    return Listen(host, int(port))


def bind(listen: Listen) -> socket.socket:
    """The listening socket, bound now so that a port in use is a one-line error before anything starts."""
    try:
        infos = socket.getaddrinfo(listen.host, listen.port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise OSError(f"cannot resolve {listen.host}: {exc.strerror}") from None
    family, kind, proto, _, addr = infos[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(addr)
        sock.listen(128)
    except OSError:
        sock.close()
        raise
    sock.set_inheritable(True)
    return sock


class Hub:
    """The pages connected now, each with its queue of deltas; `publish` may be called from any thread."""

    def __init__(self) -> None:
        self.loop: asyncio.AbstractEventLoop | None = None
        self.pages: set[asyncio.Queue] = set()

    def join(self) -> asyncio.Queue:
        q: asyncio.Queue = asyncio.Queue(maxsize=CLIENT_QUEUE)
        self.pages.add(q)
        return q

    def leave(self, q: asyncio.Queue) -> None:
        self.pages.discard(q)

    def publish(self, item: tuple[int, str]) -> None:
        loop = self.loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop closed between the check and the call
                loop.call_soon_threadsafe(self._fan_out, item)

    def close(self) -> None:
        """End every page's stream (the server is stopping: open streams would hold its shutdown)."""
        loop = self.loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._end_all)

    def _end_all(self) -> None:
        for q in list(self.pages):
            self.pages.discard(q)
            while not q.empty():
                q.get_nowait()
            q.put_nowait(None)

    def _fan_out(self, item: tuple[int, str]) -> None:
        for q in list(self.pages):
            try:
                q.put_nowait(item)
            except asyncio.QueueFull:  # a page that does not keep up: drop it, its browser reconnects
                self.pages.discard(q)
                while not q.empty():
                    q.get_nowait()
                q.put_nowait(None)


class WebMonitor:
    """The state behind the page, its versioned delta stream, and the ASGI app that serves both."""

    def __init__(self, state: MonitorState | PortfolioState, token: str | None = None,
                 loopback_only: bool = True) -> None:
        self.state = state
        self.token = token
        self.loopback_only = loopback_only
        self.lock = threading.Lock()
        self.version = 0
        self.hub = Hub()
        self.fatal: str | None = None  # a bus error that ends the monitor
        self._evs_flushed = 0.0

    # -- the feed side (one thread) -----------------------------------------------------------------

    def apply(self, ev) -> None:
        with self.lock:
            self.state.apply(ev)

    def set_bus(self, text: str) -> None:
        with self.lock:
            self.state.bus = text

    def flush(self, monitor_rejected: dict[str, int] | None = None, force: bool = False,
              by_site: dict[str, dict[str, int]] | None = None) -> bool:
        """Take a delta if anything changed and push it to every page; whether one went out. `monitor_rejected`
        (and `by_site`): what the feed refused so far (`MonitorFeed.rejected`, `.rejected_by_site`)."""
        now = time.monotonic()
        with self.lock:
            st = self.state
            if monitor_rejected is not None:
                st.take_rejected(monitor_rejected, by_site)
            if not (st.dirty or force):
                return False
            evs = len(st.evs) <= BIG_FLEET or now - self._evs_flushed >= FLUSH_BIG_S
            delta = st.take_delta(evs=evs)
            if evs:
                self._evs_flushed = now
            self.version += 1
            item = (self.version, json.dumps(delta, allow_nan=False, separators=(",", ":")))
        self.hub.publish(item)
        return True

    # -- the page side (the event loop) -------------------------------------------------------------

    def snapshot(self) -> tuple[int, str]:
        with self.lock:
            return self.version, json.dumps(self.state.snapshot(), allow_nan=False, separators=(",", ":"))

    def status_json(self) -> str:
        with self.lock:
            return json.dumps(self.state.status(), allow_nan=False)

    async def _events(self, request: Request) -> Response:
        q = self.hub.join()  # before the snapshot: a delta taken after it is queued, one before it skipped
        v0, snap = self.snapshot()

        async def stream() -> AsyncIterator[str]:
            try:
                yield f"retry: 1000\nid: {v0}\nevent: snapshot\ndata: {snap}\n\n"
                while True:
                    try:
                        item = await asyncio.wait_for(q.get(), HEARTBEAT_S)
                    except TimeoutError:
                        yield f"event: status\ndata: {self.status_json()}\n\n"
                        continue
                    if item is None:
                        return  # dropped for being slow: the browser reconnects and gets a snapshot
                    v, data = item
                    if v > v0:
                        yield f"id: {v}\nevent: delta\ndata: {data}\n\n"
            finally:
                self.hub.leave(q)

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"X-Accel-Buffering": "no"})

    async def _page(self, request: Request) -> Response:
        return HTMLResponse(live_page(portfolio=isinstance(self.state, PortfolioState)))

    async def _snapshot(self, request: Request) -> Response:
        _, snap = self.snapshot()
        return Response(snap, media_type="application/json")

    def app(self) -> ASGIApp:
        @contextlib.asynccontextmanager
        async def lifespan(app: Starlette) -> AsyncIterator[None]:
            self.hub.loop = asyncio.get_running_loop()
            yield
            self.hub.loop = None

        routes = [
            Route("/", self._page),
            Route("/events", self._events),
            Route("/api/snapshot", self._snapshot),
            Mount("/static", StaticFiles(directory=STATIC), name="static"),
        ]
        inner = Starlette(routes=routes, lifespan=lifespan)
        return Guard(inner, self.token, self.loopback_only and self.token is None)


class Guard:
    """Host and token checks, and the security headers, in front of every response (pure ASGI: streams pass)."""

    def __init__(self, app: ASGIApp, token: str | None, loopback_hosts_only: bool) -> None:
        self.app, self.token, self.loopback_hosts_only = app, token, loopback_hosts_only

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        if self.loopback_hosts_only:
            host = headers.get("host", "")
            name = host.rsplit(":", 1)[0] if not host.startswith("[") else host.split("]")[0] + "]"
            if name.lower() not in LOOPBACK_NAMES:
                await _deny(scope, receive, send, "403: this monitor answers loopback names only "
                                                  "(open it as http://127.0.0.1:PORT/)")
                return
        if self.token is not None:
            query = dict(parse_qsl(scope.get("query_string", b"").decode("latin-1")))
            given = _bearer(headers) or _cookie(headers) or query.get("token")
            if given is None or not hmac.compare_digest(given.encode(), self.token.encode()):
                await _deny(scope, receive, send, f"403: this monitor needs its token ({TOKEN_ENV}): "
                                                  "open /?token=… once, or send Authorization: Bearer …")
                return
            if "token" in query:  # the token leaves the address bar and the history: a cookie carries it on
                rest = urlencode([(k, v) for k, v in query.items() if k != "token"])
                target = scope["path"] + (f"?{rest}" if rest else "")
                response = RedirectResponse(target, status_code=303)
                response.set_cookie(COOKIE, self.token, httponly=True, samesite="strict", path="/")
                await response(scope, receive, _with_headers(send))
                return
        await self.app(scope, receive, _with_headers(send))


def _bearer(headers: Headers) -> str | None:
    auth = headers.get("authorization", "")
    return auth[7:].strip() if auth.lower().startswith("bearer ") else None


def _cookie(headers: Headers) -> str | None:
    for part in headers.get("cookie", "").split(";"):
        name, _, value = part.strip().partition("=")
        if name == COOKIE:
            return value
    return None


def _with_headers(send: Send) -> Send:
    async def wrapped(message: Message) -> None:
        if message["type"] == "http.response.start":
            message = {**message, "headers": [*message.get("headers", []), *SECURITY_HEADERS]}
        await send(message)

    return wrapped


async def _deny(scope: Scope, receive: Receive, send: Send, text: str) -> None:
    await PlainTextResponse(text, status_code=403)(scope, receive, _with_headers(send))


# -- running it ----------------------------------------------------------------------------------------


def run_feed(web: WebMonitor, bus: BusConfig, stop: threading.Event,
             on_ready: Callable[[str], None] | None = None, wait_forever: bool = True,
             site: str | None = None) -> None:
    """Fold the bus into `web` until `stop`; a bus error (or no router, when not `wait_forever`) sets `web.fatal`.

    `site` (default `bus.site`) '*': every site's telemetry only (the portfolio page); otherwise all of the site's
    keys."""
    attempt = bus.model_copy(update={"connect_timeout_ms": ROUTER_ATTEMPT_MS}) if wait_forever else bus
    watch = Watch() if site == ALL_SITES else Watch.everything()
    said_waiting = False
    while not stop.is_set():
        web.set_bus(f"waiting for the router at {where(bus)}")
        try:
            with open_feed(attempt, watch, name="monitor", site=site) as feed:
                web.set_bus(f"connected via {where(bus)}")
                if on_ready is not None:
                    what = feed.keys.telemetry if site == ALL_SITES else f"{feed.keys.base}/**"
                    on_ready(f"subscribed to {what} via {where(bus)}")
                _pump(web, feed, stop)
                return
        except BusTimeoutError as exc:
            if wait_forever and "no router answered" in str(exc):
                if not said_waiting:
                    said_waiting = True
                    print(f"monitor: waiting for the router at {where(bus)} (a refused user name, password or "
                          "client certificate also looks like this)", file=sys.stderr, flush=True)
                continue
            web.fatal = str(exc)
            return
        except Exception as exc:  # the page must say why it stopped, and the command must exit, not hang
            web.fatal = f"monitor: {type(exc).__name__}: {exc}"
            return


def _pump(web: WebMonitor, feed, stop: threading.Event) -> None:
    last = 0.0
    while not stop.is_set():
        try:
            ev = feed.get(timeout=FLUSH_S)
            web.apply(ev)
            while True:  # everything already queued, then one delta for all of it
                web.apply(feed.get(timeout=0))
        except queue.Empty:
            pass
        now = time.monotonic()
        if now - last >= FLUSH_S:
            last = now
            web.flush(feed.rejected, by_site=feed.rejected_by_site)


def serve(web: WebMonitor, sock: socket.socket, bus: BusConfig, log: Callable[[str], None],
          wait_forever: bool = True, site: str | None = None) -> None:
    """Serve the page on `sock` and feed it from `bus` (`site`: see `run_feed`) until Ctrl-C / SIGTERM; a fatal
    bus error raises `BusTimeoutError` (one line) once the server has stopped."""
    import uvicorn

    class Server(uvicorn.Server):
        def handle_exit(self, sig: int, frame: object) -> None:  # Ctrl-C, SIGTERM, SIGHUP: the streams end first
            web.hub.close()
            super().handle_exit(sig, frame)  # type: ignore[arg-type]

        @contextlib.contextmanager
        def capture_signals(self) -> Iterator[None]:
            # uvicorn captures SIGINT and SIGTERM only, and raises them again once stopped, under the handlers
            # it found (ours: exit 130); SIGHUP (a closed terminal) takes the same way out.
            with super().capture_signals():
                if threading.current_thread() is not threading.main_thread():
                    yield
                    return
                old = signal.signal(signal.SIGHUP, self.handle_exit)  # type: ignore[arg-type]
                try:
                    yield
                finally:
                    signal.signal(signal.SIGHUP, old)

    stop = threading.Event()
    server = Server(uvicorn.Config(web.app(), log_level="warning", access_log=False, timeout_graceful_shutdown=3,
                                   lifespan="on"))

    def feed() -> None:
        try:
            run_feed(web, bus, stop, on_ready=log, wait_forever=wait_forever, site=site)
        finally:
            if web.fatal is not None:
                web.hub.close()
                server.should_exit = True

    thread = threading.Thread(target=feed, name="monitor-feed", daemon=True)
    thread.start()
    try:
        server.run(sockets=[sock])
    finally:
        stop.set()
        thread.join(ROUTER_ATTEMPT_MS / 1000 + 3)
        sock.close()
    if web.fatal is not None:
        raise BusTimeoutError(web.fatal)


def token_from_env(environ: dict[str, str]) -> str | None:
    token = environ.get(TOKEN_ENV, "").strip()
    return token or None

