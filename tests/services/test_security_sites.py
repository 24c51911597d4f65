"""`evfleet secure-profile` for several sites on one router (issue 16 part 5): one site's aggregator cannot
command another site's EVs, and one site's stations cannot publish into another site's key space. Checked on
the receiving side, each forgery sent before a legitimate control message on the same key (which must arrive),
and the same forgeries sent through an open router, where they must arrive (else "not delivered" proves
nothing)."""

from __future__ import annotations

import json
import queue
import time

import pytest

from common.wire.bus import BusConfig, free_port, open_session, publisher, router_config
from services.cli import main
from tests.services.test_security import Received, client, profile_router

SITES = ("north", "south")
# The same station and EV ids at both sites: only the key space tells them apart.
STATIONS = {"stations": [{"id": "wb-1", "evs": ["ev-1"]}, {"id": "gw-1", "evs": ["ev-2"], "gateway": True}]}


@pytest.fixture(scope="module")
def profile(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sites")
    port = free_port()
    args = ["secure-profile", "--out", str(tmp / "profile"), "--listen", f"tcp/127.0.0.1:{port}"]
    for site in SITES:
        (tmp / f"{site}.json").write_text(json.dumps(STATIONS))
        args += ["--site", site, "--stations", str(tmp / f"{site}.json")]
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code == 0
    return tmp / "profile", port


def test_each_sites_users_are_their_own(profile):
    path, _ = profile
    envs = sorted(p.name for p in (path / "env").iterdir())
    assert envs == sorted(f"{s}.{u}.env" for s in SITES for u in ("aggregator", "monitor", "pv_feed", "wb-1", "gw-1"))
    assert "EVFLEET_SITE=south\n" in (path / "env" / "south.wb-1.env").read_text()
    assert "EVFLEET_USER=south.wb-1\n" in (path / "env" / "south.wb-1.env").read_text()


def _poll(got: Received, seconds: float) -> None:
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        try:
            got.seen.append(got.q.get(timeout=left))
        except queue.Empty:
            return


# (sender, key, receiver, legitimate sender): the receiver subscribes on a wildcard covering the key.
FORGERIES = [
    ("north.aggregator", "evfleet/south/cmd/ev-1", "south.wb-1", "south.aggregator", "evfleet/south/cmd/*"),
    ("north.aggregator", "evfleet/south/gateway/gw-1/cmd", "south.gw-1", "south.aggregator", "evfleet/south/**"),
    ("north.wb-1", "evfleet/south/ev/ev-1/status", "south.aggregator", "south.wb-1", "evfleet/south/ev/*/status"),
    ("north.gw-1", "evfleet/south/gateway/gw-1/status", "south.aggregator", "south.gw-1",
     "evfleet/south/gateway/*/status"),
    ("north.pv_feed", "evfleet/south/pv/site", "south.aggregator", "south.pv_feed", "evfleet/south/pv/*"),
]


@pytest.mark.parametrize("style", ["put", "publisher"])
@pytest.mark.parametrize("variant", ["profile", "open"])
@pytest.mark.parametrize(("forger", "key", "receiver", "sender", "wildcard"), FORGERIES,
                         ids=[f"{f[0]}->{f[1].split('/', 2)[2]}" for f in FORGERIES])
def test_nobody_speaks_into_another_sites_key_space(profile, variant, style, forger, key, receiver, sender, wildcard):
    path, port = profile
    if variant == "open":
        port = free_port()
        ep = f"tcp/127.0.0.1:{port}"
        router: BusConfig = router_config(ep)
        over = {"EVFLEET_CONNECT": ep, "drop": ("EVFLEET_USER", "EVFLEET_PASSWORD")}
    else:
        router, over = profile_router(path), {}
    got = Received()
    with open_session(router), open_session(client(path, receiver, **over)) as rx, \
            open_session(client(path, forger, **over)) as bad, open_session(client(path, sender, **over)) as good:
        sub = rx.declare_subscriber(wildcard, got)
        pubs = [publisher(s, key) if style == "publisher" else None for s in (bad, good)]

        def send(i: int, payload: bytes) -> None:
            pub = pubs[i]
            if pub is None:
                (bad, good)[i].put(key, payload)
            else:
                pub.put(payload)

        deadline = time.monotonic() + 5  # the legitimate path works at all (declarations have spread)
        while not any(p == b"warm" for _, p in got.seen) and time.monotonic() < deadline:
            send(1, b"warm")
            _poll(got, 0.05)
        for _ in range(3):
            send(0, b"forged")
        time.sleep(0.2)
        send(1, b"control")
        seen = got.until(b"control")
        for p in pubs:
            if p is not None:
                p.undeclare()
        sub.undeclare()
    assert (key, b"control") in seen
    assert any(p == b"forged" for _, p in seen) == (variant == "open"), seen
