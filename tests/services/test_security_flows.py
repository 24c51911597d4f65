"""Every role's traffic under the generated profile: both publishing styles, exact and wildcard subscriptions.

Issue 17: with `declare_publisher` (zenoh's usual API) the profile delivered nothing, because a
declared publisher never heard of its subscribers. Each case here sends on one path with one style
(`put` or a declared publisher) and checks, on the receiving side:

- positive: the legitimate message reaches an exact and a wildcard subscription of its receiver;
- negative: a forgery on the same key (another user, same style) and "strays" (legitimate messages
  on other keys, which the wildcard subscription covers but its user may not read) do not arrive —
  each sent before the positive control, on the same subscriptions. A stray is also watched by its
  own legitimate receiver (the witness), so it is known to have passed the router.

The same cases run on an open router (no profile), where every forgery and stray must arrive:
otherwise a "not delivered" would prove nothing. Variants: open, plain (user/password), tls, mtls.
"""

from __future__ import annotations

import contextlib
import queue
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from common.wire.bus import BusConfig, Stream, free_port, open_session, publisher, router_config
from tests.services.test_security import B, client, generate, profile_router

USERS = ("aggregator", "monitor", "pv_feed", "simulator", "wb-1", "wb-2", "gw-1")


@dataclass
class Bus:
    """One router (with the profile, or open) and one session per user, shared by the cases of a variant."""

    variant: str
    profile: Path
    over: dict = field(default_factory=dict)  # client() overrides: the open router takes no credentials
    sessions: dict[tuple[str, int], zenoh.Session] = field(default_factory=dict)
    stack: contextlib.ExitStack = field(default_factory=contextlib.ExitStack)

    @property
    def open(self) -> bool:
        return self.variant == "open"

    def __getitem__(self, user: str) -> zenoh.Session:
        return self.session(user)

    def session(self, user: str, n: int = 0) -> zenoh.Session:
        """`user`'s n-th session. A wildcard subscription gets a session of its own: one next to an
        exact subscription would be handed what the exact one brought in, inside the session."""
        if (user, n) not in self.sessions:
            self.sessions[user, n] = self.stack.enter_context(open_session(client(self.profile, user, **self.over)))
        return self.sessions[user, n]


@pytest.fixture(scope="module", params=["open", "plain", "tls", "mtls"])
def bus(request, tmp_path_factory) -> Iterator[Bus]:
    variant = request.param
    port = free_port()
    flags = {"open": (), "plain": (), "tls": ("--tls",), "mtls": ("--mtls",)}[variant]
    profile = generate(tmp_path_factory.mktemp(variant), port, "--simulator", *flags)
    if variant == "open":
        ep = f"tcp/127.0.0.1:{port}"
        b = Bus(variant, profile, {"EVFLEET_CONNECT": ep, "drop": ("EVFLEET_USER", "EVFLEET_PASSWORD")})
        router: BusConfig = router_config(ep)
    else:
        b, router = Bus(variant, profile), profile_router(profile)
    with open_session(router), b.stack:
        yield b


class Got:
    """What one subscription received: (key, payload)."""

    def __init__(self) -> None:
        self.q: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self.seen: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        self.q.put((str(sample.key_expr), sample.payload.to_bytes()))

    def poll(self, timeout: float = 0.0) -> None:
        end = time.monotonic() + timeout
        while True:
            try:
                self.seen.append(self.q.get(timeout=max(0.0, end - time.monotonic())))
            except queue.Empty:
                return

    def has(self, payload: bytes, key: str | None = None) -> bool:
        return any(p == payload and (key is None or k == key) for k, p in self.seen)


class Sender:
    """One user sending on one key in one style: `put` (session.put) or a declared publisher."""

    def __init__(self, session: zenoh.Session, key: str, style: str) -> None:
        self.session, self.key = session, key
        self.pub: Stream | None = publisher(session, key) if style == "publisher" else None

    def send(self, payload: bytes) -> None:
        if self.pub is None:
            self.session.put(self.key, payload)
        else:
            self.pub.put(payload)

    def close(self) -> None:
        if self.pub is not None:
            self.pub.undeclare()


def until_received(sender: Sender, gots: list[Got], tag: str, timeout: float = 5.0) -> None:
    """Send `tag-i` until every subscription has one: their declarations reached the router and the sender."""
    deadline = time.monotonic() + timeout
    i = 0
    while time.monotonic() < deadline:
        payload = f"{tag}-{i}".encode()
        sender.send(payload)
        for g in gots:
            g.poll(0.02)
        if all(any(p.startswith(tag.encode()) for _, p in g.seen) for g in gots):
            return
        i += 1
    raise AssertionError(f"{tag}: nothing on {sender.key} arrives at all; got {[g.seen for g in gots]}")


@dataclass(frozen=True)
class Flow:
    """sender → receiver on `key`; `wildcard` is the receiver's wider subscription."""

    name: str
    sender: str
    key: str
    receiver: str
    wildcard: str
    forger: str
    strays: tuple[tuple[str, str, str], ...] = ()  # (sender, key, witness): not for `receiver`, covered by `wildcard`


FLOWS = [
    Flow("telemetry", "aggregator", f"{B}/telemetry", "monitor", f"{B}/**", "wb-1",
         strays=((("wb-1", f"{B}/ev/ev-1/status", "aggregator"), ("aggregator", f"{B}/cmd/ev-1", "wb-1")))),
    Flow("status", "wb-1", f"{B}/ev/ev-1/status", "aggregator", f"{B}/ev/*/status", "wb-2"),
    Flow("gateway-status", "gw-1", f"{B}/gateway/gw-1/status", "aggregator", f"{B}/gateway/*/status", "wb-1"),
    Flow("command", "aggregator", f"{B}/cmd/ev-1", "wb-1", f"{B}/cmd/**", "wb-2",
         strays=(("aggregator", f"{B}/cmd/ev-2", "wb-2"),)),
    Flow("gateway-command", "aggregator", f"{B}/gateway/gw-1/cmd", "gw-1", f"{B}/**", "wb-1",
         strays=(("aggregator", f"{B}/cmd/ev-1", "wb-1"), ("aggregator", f"{B}/telemetry", "monitor"))),
    Flow("pv", "pv_feed", f"{B}/pv/site", "aggregator", f"{B}/pv/*", "wb-1"),
    Flow("tick", "simulator", f"{B}/clock", "pv_feed", f"{B}/**", "wb-1",
         strays=(("simulator", f"{B}/ev/ev-1/status", "aggregator"),)),
    Flow("ack", "aggregator", f"{B}/clock/ack", "simulator", f"{B}/**", "pv_feed",
         strays=(("aggregator", f"{B}/telemetry", "monitor"),)),
]


@pytest.mark.parametrize("style", ["put", "publisher"])
@pytest.mark.parametrize("flow", FLOWS, ids=lambda f: f.name)
def test_flow_delivers_what_it_should_and_nothing_else(bus: Bus, flow: Flow, style: str):
    exact, wild = Got(), Got()
    subs = [bus[flow.receiver].declare_subscriber(flow.key, exact),
            bus.session(flow.receiver, 1).declare_subscriber(flow.wildcard, wild)]
    witnesses = [(Sender(bus[s], k, style), Got()) for s, k, _ in flow.strays]
    subs += [bus[w].declare_subscriber(k, got) for (_, k, w), (_, got) in zip(flow.strays, witnesses, strict=True)]
    sender, forger = Sender(bus[flow.sender], flow.key, style), Sender(bus[flow.forger], flow.key, style)
    try:
        until_received(sender, [exact, wild], "warm")
        for i, (stray, got) in enumerate(witnesses):
            until_received(stray, [got], f"warm-stray{i}")
        forger.send(b"forged")
        for stray, _ in witnesses:
            stray.send(b"stray")
        time.sleep(0.1)  # they are at the router before the control (sent from other sessions, or on other keys)
        sender.send(b"control")
        for g in (exact, wild):
            g.poll(0.0)
            deadline = time.monotonic() + 5
            while not g.has(b"control", flow.key) and time.monotonic() < deadline:
                g.poll(0.02)
        time.sleep(0.1)
        for g in (exact, wild, *(got for _, got in witnesses)):
            g.poll(0.0)
        assert exact.has(b"control", flow.key) and wild.has(b"control", flow.key)  # positive
        assert all(got.has(b"stray") for _, got in witnesses)  # the strays passed the router
        # Negative, on the receiving side: the forgery, and anything on a key the receiver may not read.
        assert exact.has(b"forged") == bus.open and wild.has(b"forged") == bus.open
        other = sorted({k for k, _ in wild.seen if k != flow.key})
        assert other == (sorted({k for _, k, _ in flow.strays}) if bus.open else []), other
    finally:
        for s in subs:
            s.undeclare()
        for x in (sender, forger, *(s for s, _ in witnesses)):
            x.close()


def test_presence_tokens_only_for_oneself(bus: Bus):
    # A station that could declare another's token would keep a dead station "available"; one that
    # declared the aggregator's would keep the stations off their fail-safe.
    seen: dict[str, queue.Queue[str]] = {"exact": queue.Queue(), "wild": queue.Queue()}

    def into(name: str):
        return lambda s: seen[name].put(str(s.key_expr)) if s.kind == zenoh.SampleKind.PUT else None

    wb1, wb2 = bus["wb-1"], bus["wb-2"]
    watches = [bus["aggregator"].liveliness().declare_subscriber(f"{B}/alive/station/wb-1", into("exact"),
                                                                 history=True),
               bus.session("aggregator", 1).liveliness().declare_subscriber(f"{B}/alive/**", into("wild"),
                                                                            history=True)]
    forged = [wb2.liveliness().declare_token(f"{B}/alive/station/wb-1"),
              wb1.liveliness().declare_token(f"{B}/alive/aggregator")]
    try:
        time.sleep(0.3)
        early = {name: sorted(_drain(q)) for name, q in seen.items()}
        want = {"exact": [f"{B}/alive/station/wb-1"], "wild": sorted([f"{B}/alive/aggregator",
                                                                      f"{B}/alive/station/wb-1"])}
        assert early == (want if bus.open else {"exact": [], "wild": []})  # negative
        own = wb1.liveliness().declare_token(f"{B}/alive/station/wb-1")
        try:
            if not bus.open:  # positive control, on the same watches
                assert seen["exact"].get(timeout=5) == f"{B}/alive/station/wb-1"
                assert seen["wild"].get(timeout=5) == f"{B}/alive/station/wb-1"
                time.sleep(0.1)
                assert _drain(seen["wild"]) == []
        finally:
            own.undeclare()
    finally:
        for t in forged:
            t.undeclare()
        for w in watches:
            w.undeclare()


def _drain(q: queue.Queue) -> list:
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out


QUERIER_HEARS_S = 0.2  # more than the router takes to answer a new querier's interest (0.05 s sufficed, 40 of 40)


def until_matching(querier: zenoh.Querier, timeout: float) -> None:
    """Give a declared querier the time to hear of its queryables: once the router has answered it, it sends only
    while it knows of one (the `ask-learn` rule); sent at once, it would go out before that answer and prove less.
    Its matching status counts only queryables complete for its key (never true for a wildcard): so at most
    `QUERIER_HEARS_S`."""
    deadline = time.monotonic() + min(timeout, QUERIER_HEARS_S)
    while not querier.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.01)


@pytest.mark.parametrize("style", ["get", "querier"])
def test_station_queryables_answer_the_aggregator_for_their_own_evs_only(bus: Bus, style: str):
    # A restarted aggregator asks the stations for the statuses it missed
    # (services.aggregator.service.recover_statuses). A reply is a status: a station answers for its
    # own EVs only, and only the aggregator may ask.
    def answer(*replies: tuple[str, bytes]):
        def on_query(query: zenoh.Query) -> None:
            for key, payload in replies:
                with contextlib.suppress(zenoh.ZError):  # zenoh refuses a reply outside the query's key
                    query.reply(key, payload)
        return on_query

    st1, st2 = f"{B}/ev/ev-1/status", f"{B}/ev/ev-2/status"
    queryables = [
        bus["wb-1"].declare_queryable(st1, answer((st1, b"wb-1"), (st2, b"wb-1 for ev-2"))),
        bus["wb-2"].declare_queryable(st2, answer((st2, b"wb-2"))),
        bus["wb-2"].declare_queryable(st1, answer((st1, b"wb-2 for ev-1"))),  # not its EV
    ]

    def ask(user: str, selector: str, timeout: float = 1.0) -> list[tuple[str, bytes]]:
        s = bus[user]
        every = zenoh.ConsolidationMode.NONE  # one key may have two answers (a forged one, on the open router)
        if style == "get":
            replies = list(s.get(selector, timeout=timeout, consolidation=every))
        else:
            querier = s.declare_querier(selector, timeout=timeout, consolidation=every)
            try:
                until_matching(querier, timeout)
                replies = list(querier.get())
            finally:
                querier.undeclare()
        return sorted((str(r.ok.key_expr), r.ok.payload.to_bytes()) for r in replies if r.ok is not None)

    try:
        deadline = time.monotonic() + 5
        while (st2, b"wb-2") not in ask("aggregator", f"{B}/ev/*/status") and time.monotonic() < deadline:
            time.sleep(0.05)  # until the queryables have reached the router
        forged = [(st2, b"wb-1 for ev-2"), (st1, b"wb-2 for ev-1")]
        # Negative first: nobody else may ask (no reply within the timeout), no station answers for another's EV.
        assert ask("monitor", f"{B}/ev/*/status", 0.5) == (
            sorted([(st1, b"wb-1"), (st2, b"wb-2"), *forged]) if bus.open else [])
        # (gw-1, not wb-2: a session's own queryable answers it without the router)
        assert ask("gw-1", st1, 0.5) == (sorted([(st1, b"wb-1"), (st1, b"wb-2 for ev-1")]) if bus.open else [])
        wild = ask("aggregator", f"{B}/ev/*/status")
        exact = ask("aggregator", st1)
        assert wild == sorted([(st1, b"wb-1"), (st2, b"wb-2"), *(forged if bus.open else [])])  # positive
        assert exact == sorted([(st1, b"wb-1"), *([(st1, b"wb-2 for ev-1")] if bus.open else [])])
    finally:
        for q in queryables:
            q.undeclare()


def test_a_station_hears_of_no_subscription_but_the_aggregators(bus: Bus):
    # What `declare_subscriber` egress lets out is metadata — which key expressions someone subscribes
    # to — and a station hears only of the subscriptions in the shapes the aggregator receives
    # statuses with: not of another station's commands, nor of a monitor's telemetry.
    subs = [bus["wb-2"].declare_subscriber(f"{B}/cmd/ev-2", lambda s: None),
            bus["monitor"].declare_subscriber(f"{B}/telemetry", lambda s: None),
            bus["aggregator"].declare_subscriber(f"{B}/ev/*/status", lambda s: None)]
    pubs = {name: publisher(bus[user], key) for name, (user, key) in {
        "wb-1 on wb-2's commands": ("wb-1", f"{B}/cmd/ev-2"), "wb-1 on telemetry": ("wb-1", f"{B}/telemetry"),
        "wb-1 on its status": ("wb-1", f"{B}/ev/ev-1/status"), "aggregator on wb-2's commands": (
            "aggregator", f"{B}/cmd/ev-2"), "aggregator on telemetry": ("aggregator", f"{B}/telemetry")}.items()}
    try:
        # Positive controls: the publishers that may hear of these subscriptions do, on the same router.
        for name in ("wb-1 on its status", "aggregator on wb-2's commands", "aggregator on telemetry"):
            assert pubs[name].wait_matching(5), name
        heard = {name: pubs[name].matching for name in ("wb-1 on wb-2's commands", "wb-1 on telemetry")}
        assert heard == {name: bus.open for name in heard}
    finally:
        for p in pubs.values():
            p.undeclare()
        for s in subs:
            s.undeclare()
