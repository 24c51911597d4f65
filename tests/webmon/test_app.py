"""The web monitor's server (uvicorn in a thread, real HTTP): the host and token checks, the security headers,
and the event stream — a snapshot on connect, then the deltas, the same for every page."""

from __future__ import annotations

import contextlib
import json
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator

import pytest
import uvicorn

from common.model.config import Config
from services.webmon.app import COOKIE, Listen, WebMonitor, bind, parse_listen
from services.webmon.state import MonitorState
from tests.webmon.conftest import event, telemetry

TOKEN = "s3cret-token-for-tests_0123"


@contextlib.contextmanager
def serving(web: WebMonitor) -> Iterator[str]:
    sock = bind(Listen("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(web.app(), log_level="warning", access_log=False,
                                           timeout_graceful_shutdown=1, lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not server.started:
        assert time.monotonic() < deadline, "the server did not start"
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    finally:
        server.should_exit = True
        thread.join(10)
        sock.close()


class NoRedirect(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *args, **kwargs):  # the 303 itself is what we look at
        return None


def get(url: str, headers: dict[str, str] | None = None) -> tuple[int, dict[str, str], str]:
    opener = urllib.request.build_opener(NoRedirect)
    req = urllib.request.Request(url, headers=headers or {})
    try:
        with opener.open(req, timeout=10) as r:
            return r.status, dict(r.headers), r.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read().decode()


def web_monitor(token: str | None = None, loopback_only: bool = True) -> WebMonitor:
    return WebMonitor(MonitorState(Config(), "t"), token=token, loopback_only=loopback_only)


def test_with_a_token_every_route_needs_it_and_the_query_token_becomes_a_cookie() -> None:
    with serving(web_monitor(TOKEN, loopback_only=False)) as url:
        for path in ("/", "/events", "/api/snapshot", "/static/monitor.js"):
            code, _, body = get(url + path)
            assert code == 403 and "EVFLEET_MONITOR_TOKEN" in body, (path, code)
        assert get(url + "/", {"Authorization": "Bearer wrong-token-0123456789"})[0] == 403
        assert get(url + "/?token=wrong-token-0123456789")[0] == 403
        code, headers, body = get(url + "/", {"Authorization": f"Bearer {TOKEN}"})
        assert code == 200 and "<title>evfleet monitor</title>" in body
        code, headers, _ = get(url + "/?token=" + TOKEN)
        assert code == 303 and headers["location"] == "/"  # the token leaves the address bar
        cookie = headers["set-cookie"]
        assert cookie.startswith(f"{COOKIE}={TOKEN};") and "HttpOnly" in cookie and "SameSite=strict" in cookie
        code, _, js = get(url + "/static/monitor.js", {"Cookie": f"{COOKIE}={TOKEN}"})
        assert code == 200 and "EventSource" in js


def test_without_a_token_on_loopback_only_loopback_host_names_are_answered() -> None:
    with serving(web_monitor()) as url:
        port = url.rsplit(":", 1)[1]
        code, headers, body = get(url + "/")
        assert code == 200 and 'src="static/monitor.js"' in body
        assert "default-src 'self'" in headers["content-security-policy"]  # no CDN could load
        assert headers["x-content-type-options"] == "nosniff" and headers["referrer-policy"] == "no-referrer"
        assert get(url + "/", {"Host": f"localhost:{port}"})[0] == 200
        # A page elsewhere that rebinds its own name to 127.0.0.1 sends its name as Host.
        code, _, body = get(url + "/", {"Host": f"evil.example:{port}"})
        assert code == 403 and "loopback" in body


def read_events(url: str, n: int, headers: dict[str, str] | None = None, timeout_s: float = 10.0) -> list[tuple]:
    """The first `n` (event, data) of the page's stream."""
    req = urllib.request.Request(url + "/events", headers=headers or {})
    out: list[tuple] = []
    with urllib.request.urlopen(req, timeout=timeout_s) as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        kind, data = None, None
        for raw in r:
            line = raw.decode().rstrip("\n")
            if line.startswith("event: "):
                kind = line[7:]
            elif line.startswith("data: "):
                data = json.loads(line[6:])
            elif line == "" and kind is not None:
                out.append((kind, data))
                kind = None
                if len(out) == n:
                    return out
    return out


def test_a_page_gets_a_snapshot_then_deltas_and_a_later_page_the_same_figures() -> None:
    web = web_monitor()
    for k in range(3):
        web.apply(event("telemetry", telemetry(k, 10.0 + k, 20.0)))
    web.flush()
    with serving(web) as url:
        got: list = []
        reader = threading.Thread(target=lambda: got.extend(read_events(url, 3)))
        reader.start()
        time.sleep(0.5)  # connected: its snapshot is out
        web.apply(event("telemetry", telemetry(3, 13.0, 20.0)))
        web.flush()
        reader.join(15)
        (k0, snap), (k1, d1), (k2, _) = got
        assert k0 == "snapshot" and [p["fleet_kw"] for p in snap["chart"]["points"]] == [10.0, 11.0, 12.0]
        assert k1 == "delta" and d1["chart"]["from"] == 3 and [p["fleet_kw"] for p in d1["chart"]["points"]] == [13.0]
        assert k2 == "status" and set(got[2][1]) >= {"quiet", "last_telemetry_at", "quiet_after_s"}
        ((k, later),) = read_events(url, 1)  # a second page, opened afterwards
        assert k == "snapshot"
        assert later["chart"] == {"day": 0, "points": snap["chart"]["points"] + d1["chart"]["points"]}
        assert later["today"]["reward"] == pytest.approx(10 + 11 + 12 + 13)


@pytest.mark.parametrize(("text", "ok"), [
    ("127.0.0.1:8080", ("127.0.0.1", 8080, True)), ("[::1]:0", ("::1", 0, True)),
    ("localhost:9", ("localhost", 9, True)),
    ("0.0.0.0:8080", ("0.0.0.0", 8080, False)), ("10.1.2.3:80", ("10.1.2.3", 80, False)),
    ("8080", None), (":8080", None), ("127.0.0.1:http", None), ("127.0.0.1:70000", None), ("::1:8080", None),
])
def test_listen_values(text: str, ok: tuple | None) -> None:
    if ok is None:
        with pytest.raises(ValueError):
            parse_listen(text)
        return
    where = parse_listen(text)
    assert (where.host, where.port, where.loopback) == ok


def test_a_port_in_use_is_refused_when_binding() -> None:
    taken = bind(Listen("127.0.0.1", 0))
    try:
        with pytest.raises(OSError):
            # SO_REUSEADDR does not let a second listener on a port someone listens on
            bind(Listen("127.0.0.1", taken.getsockname()[1])).close()
    finally:
        taken.close()
