"""The secure profile (`evfleet secure-profile`, docs/security.md) on the Python router.

ACL denials are silent at the publisher, so every negative check looks at the receiving side: a
subscriber with the right to receive waits while a positive-control message, sent after the
forged one, arrives. The same forgeries are replayed through a router without the profile, where
they must arrive: otherwise a "not delivered" would prove nothing.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from unittest import mock

import pytest
import zenoh

from common.wire.bus import BusConfig, BusTimeoutError, free_port, open_session, router_config
from services.cli import main
from services.security import read_env_file

SITE = "sec"
B = f"evfleet/{SITE}"
STATIONS = {"stations": [
    {"id": "wb-1", "evs": ["ev-1"]},
    {"id": "wb-2", "evs": ["ev-2"]},
    {"id": "gw-1", "evs": ["ev-3", "ev-4"], "gateway": True},
]}
FAST_MS = 600  # connect timeout of the clients meant to be refused: the refusal is a timeout


def generate(tmp: Path, port: int, *flags: str, stations: dict | None = STATIONS) -> Path:
    """`evfleet secure-profile` through the real entry point; the profile's directory."""
    out = tmp / "profile"
    args = ["secure-profile", "--site", SITE, "--out", str(out), "--listen",
            f"{'tls' if {'--tls', '--mtls'} & set(flags) else 'tcp'}/127.0.0.1:{port}", *flags]
    if stations is not None:
        (tmp / "stations.json").write_text(json.dumps(stations))
        args += ["--stations", str(tmp / "stations.json")]
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code == 0
    return out


def client(profile: Path, user: str, drop: tuple[str, ...] = (), timeout_ms: int = 5000, **env: str) -> BusConfig:
    """The BusConfig a service of `user` builds (services.cli.bus._bus) from its env file, `drop`ped or overridden."""
    from services.cli.bus import _bus

    values = read_env_file(profile / "env" / f"{user}.env") | env
    for key in drop:
        values.pop(key)
    clean = {k: v for k, v in os.environ.items() if not k.startswith("EVFLEET_")}
    with mock.patch.dict(os.environ, clean | values, clear=True):
        bus = _bus(values["EVFLEET_SITE"], [values["EVFLEET_CONNECT"]])
    return bus.model_copy(update={"connect_timeout_ms": timeout_ms})


def profile_router(profile: Path) -> BusConfig:
    return BusConfig(mode="router", connect=(), listen=(), zenoh_config_file=profile / "router" / "router.json5")


class Received:
    """Samples of one or more subscriptions: (key, payload) in arrival order."""

    def __init__(self) -> None:
        self.q: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self.seen: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        self.q.put((str(sample.key_expr), sample.payload.to_bytes()))

    def until(self, payload: bytes, timeout: float = 5.0, grace: float = 0.3) -> list[tuple[str, bytes]]:
        """Everything received until `payload` has arrived (then `grace` seconds more); fails on timeout."""
        deadline = time.monotonic() + timeout
        while not any(p == payload for _, p in self.seen):
            left = deadline - time.monotonic()
            assert left > 0, f"positive control {payload!r} never arrived; got {self.seen}"
            with contextlib.suppress(queue.Empty):
                self.seen.append(self.q.get(timeout=left))
        end = time.monotonic() + grace
        while (left := end - time.monotonic()) > 0:
            with contextlib.suppress(queue.Empty):
                self.seen.append(self.q.get(timeout=left))
        return self.seen


def warm_up(sender: zenoh.Session, key: str, got: Received) -> None:
    """Put on `key` until one arrives: the subscriber's declaration has reached the router and us."""
    for i in range(100):
        sender.put(key, f"warm-{i}".encode())
        with contextlib.suppress(AssertionError):
            got.until(f"warm-{i}".encode(), timeout=0.05, grace=0)
            return
    raise AssertionError(f"nothing on {key} arrives at all")


# -- who may say what ---------------------------------------------------------------------------

# (forger, forged key, receiver, receiver's subscription, who sends the positive control on that key)
FORGERIES = [
    ("wb-1", f"{B}/ev/ev-2/status", "aggregator", f"{B}/ev/*/status", "wb-2"),       # another station's EV
    ("wb-1", f"{B}/cmd/ev-2", "wb-2", f"{B}/cmd/ev-2", "aggregator"),                # a command
    ("wb-1", f"{B}/gateway/gw-1/status", "aggregator", f"{B}/gateway/*/status", "gw-1"),  # a gateway's batch
    ("monitor", f"{B}/telemetry", "monitor", f"{B}/telemetry", "aggregator"),         # a monitor publishing
]


def deliveries(profile: Path, router_ep: str | None) -> dict[str, bool]:
    """Each forgery of FORGERIES: delivered or not, each checked against a positive control after it.

    `router_ep`: connect there instead, without credentials (a router without the profile: zenoh
    refuses a client that offers a password to a router that expects none).
    """
    users = {u for f in FORGERIES for u in (f[0], f[2], f[4])}
    over: dict = {"EVFLEET_CONNECT": router_ep, "drop": ("EVFLEET_USER", "EVFLEET_PASSWORD")} if router_ep else {}
    result: dict[str, bool] = {}
    with contextlib.ExitStack() as stack:
        # Two sessions for the monitor: a session's own subscriber gets its puts without the router.
        sessions = {u: stack.enter_context(open_session(client(profile, u, **over))) for u in users}
        listener = stack.enter_context(open_session(client(profile, "monitor", **over)))
        for forger, key, receiver, sub_key, control_from in FORGERIES:
            got = Received()
            rx = listener if receiver == forger else sessions[receiver]
            sub = rx.declare_subscriber(sub_key, got)
            try:
                warm_up(sessions[control_from], key, got)
                sessions[forger].put(key, b"forged")
                time.sleep(0.1)  # the forged put reaches the router first (another session sends the control)
                sessions[control_from].put(key, b"control")
                result[f"{forger} -> {key}"] = any(p == b"forged" for _, p in got.until(b"control"))
            finally:
                sub.undeclare()
    return result


@pytest.fixture(scope="module")
def plain(tmp_path_factory) -> Iterator[tuple[Path, int]]:
    """The profile's router, in process, on a free loopback port (no TLS)."""
    port = free_port()
    profile = generate(tmp_path_factory.mktemp("plain"), port)
    with open_session(profile_router(profile)):
        yield profile, port


def test_profile_files_and_modes(plain):
    profile, port = plain
    for user in ("aggregator", "pv_feed", "monitor", "wb-1", "wb-2", "gw-1"):
        env = profile / "env" / f"{user}.env"
        assert env.stat().st_mode & 0o777 == 0o600, user
        values = read_env_file(env)
        assert values["EVFLEET_USER"] == user and len(values["EVFLEET_PASSWORD"]) >= 32
        assert values["EVFLEET_CONNECT"] == f"tcp/127.0.0.1:{port}" and values["EVFLEET_SITE"] == SITE
    assert not (profile / "env" / "simulator.env").exists()  # only with --simulator
    creds = profile / "router" / "credentials.txt"
    assert creds.stat().st_mode & 0o777 == 0o600 and len(creds.read_text().splitlines()) == 6
    conf = zenoh.Config.from_file(str(profile / "router" / "router.json5"))
    assert json.loads(conf.get_json("access_control/default_permission")) == "deny"


def test_station_status_is_delivered_and_commands_come_back(plain):
    # (a) the positive control of everything below: the right user on the right key gets through.
    profile, _ = plain
    with (open_session(client(profile, "aggregator")) as agg, open_session(client(profile, "wb-1")) as wb1,
          open_session(client(profile, "gw-1")) as gw1):
        statuses, cmds, batches = Received(), Received(), Received()
        subs = [agg.declare_subscriber(f"{B}/ev/*/status", statuses), wb1.declare_subscriber(f"{B}/cmd/ev-1", cmds),
                agg.declare_subscriber(f"{B}/gateway/*/status", batches)]
        warm_up(wb1, f"{B}/ev/ev-1/status", statuses)
        warm_up(agg, f"{B}/cmd/ev-1", cmds)
        warm_up(gw1, f"{B}/gateway/gw-1/status", batches)
        warm_up(gw1, f"{B}/ev/ev-4/status", statuses)  # a gateway may also send per-EV statuses of its EVs
        for s in subs:
            s.undeclare()


def test_forgeries_are_not_delivered_but_would_be_without_the_profile(plain):
    # (b), (c): a station's command, another station's status or batch, a monitor's telemetry.
    profile, _ = plain
    assert deliveries(profile, None) == {f"{f[0]} -> {f[1]}": False for f in FORGERIES}
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(router_config(ep)):  # no auth, no ACL: the same test sees every forgery
        assert deliveries(profile, ep) == {f"{f[0]} -> {f[1]}": True for f in FORGERIES}


def test_presence_tokens_only_for_oneself(plain):
    # A station that could declare another's liveliness token would keep a dead station "available".
    profile, _ = plain
    with open_session(client(profile, "aggregator")) as agg, open_session(client(profile, "wb-1")) as wb1:
        seen: queue.Queue[str] = queue.Queue()
        watch = agg.liveliness().declare_subscriber(
            f"{B}/alive/**", lambda s: seen.put(str(s.key_expr)) if s.kind == zenoh.SampleKind.PUT else None)
        forged = [wb1.liveliness().declare_token(f"{B}/alive/station/wb-2"),
                  wb1.liveliness().declare_token(f"{B}/alive/aggregator")]
        time.sleep(0.2)
        own = wb1.liveliness().declare_token(f"{B}/alive/station/wb-1")
        keys = [seen.get(timeout=5)]
        time.sleep(0.3)
        while not seen.empty():
            keys.append(seen.get())
        assert keys == [f"{B}/alive/station/wb-1"]
        for t in [*forged, own]:
            t.undeclare()
        watch.undeclare()


def test_wrong_or_missing_password_cannot_connect(plain):
    # (d) zenoh refuses during the handshake and the client retries until its connect timeout.
    profile, _ = plain
    for bad in (client(profile, "wb-1", timeout_ms=FAST_MS, EVFLEET_PASSWORD="not-the-password"),
                client(profile, "wb-1", timeout_ms=FAST_MS, EVFLEET_USER="nobody"),
                client(profile, "wb-1", drop=("EVFLEET_USER", "EVFLEET_PASSWORD"), timeout_ms=FAST_MS)):
        with pytest.raises(BusTimeoutError, match="cannot open the zenoh session"), open_session(bad):
            pass


def test_tls_exchange_and_no_ca_no_connection(tmp_path):
    # (e) TLS: the generated CA verifies the router's certificate (tls/localhost, a SAN of it).
    port = free_port()
    profile = generate(tmp_path, port, "--tls")
    assert read_env_file(profile / "env" / "wb-1.env")["EVFLEET_CONNECT"] == f"tls/localhost:{port}"
    with open_session(profile_router(profile)):
        with open_session(client(profile, "aggregator")) as agg, open_session(client(profile, "wb-1")) as wb1:
            got = Received()
            sub = agg.declare_subscriber(f"{B}/ev/*/status", got)
            warm_up(wb1, f"{B}/ev/ev-1/status", got)
            sub.undeclare()
        with pytest.raises(BusTimeoutError), open_session(client(profile, "wb-1", drop=("EVFLEET_TLS_CA",),
                                                                 timeout_ms=FAST_MS)):
            pass
        # A plain-TCP client does not get in either (the router speaks TLS only).
        with pytest.raises(BusTimeoutError), open_session(client(
                profile, "wb-1", timeout_ms=FAST_MS, EVFLEET_CONNECT=f"tcp/127.0.0.1:{port}")):
            pass


def test_mtls_router_command_requires_the_users_own_certificate(tmp_path):
    # (e) mTLS, with the router as `evfleet router --zenoh-config` (a process, as deployed).
    port = free_port()
    profile = generate(tmp_path, port, "--mtls")
    proc = subprocess.Popen([sys.executable, "-m", "services", "router", "--zenoh-config",
                             str(profile / "router" / "router.json5")], stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()
        assert f"listening on tls/127.0.0.1:{port} " in line and "access control on" in line, line
        with open_session(client(profile, "aggregator")) as agg, open_session(client(profile, "wb-1")) as wb1:
            got = Received()
            sub = agg.declare_subscriber(f"{B}/ev/*/status", got)
            warm_up(wb1, f"{B}/ev/ev-1/status", got)
            # wb-1's password with wb-2's certificate: connects (the CA signed it) but is nobody
            # to the ACL, which wants user name and certificate CN to match.
            swapped = client(profile, "wb-1", EVFLEET_TLS_CERT=str(profile / "clients" / "wb-2" / "cert.pem"),
                             EVFLEET_TLS_KEY=str(profile / "clients" / "wb-2" / "key.pem"))
            with open_session(swapped) as impostor:
                impostor.put(f"{B}/ev/ev-1/status", b"forged")
                time.sleep(0.1)
                wb1.put(f"{B}/ev/ev-1/status", b"control")
                assert b"forged" not in [p for _, p in got.until(b"control")]
            sub.undeclare()
        with pytest.raises(BusTimeoutError), open_session(client(
                profile, "wb-1", drop=("EVFLEET_TLS_CERT", "EVFLEET_TLS_KEY"), timeout_ms=FAST_MS)):
            pass
    finally:
        proc.terminate()
        proc.wait(10)
        proc.stderr.close()


def test_recovery_queries_only_from_the_aggregator(tmp_path):
    # A restarted aggregator asks for the statuses it missed (services.aggregator.service.recover_statuses);
    # a reply is a status, so the simulator answers for every EV, a station for its own only, and only
    # the aggregator may ask (tests/services/test_security_flows.py: stations alone, every variant).
    profile = generate(tmp_path, free_port(), "--simulator")
    with (open_session(profile_router(profile)), open_session(client(profile, "aggregator")) as agg,
          open_session(client(profile, "simulator")) as sim, open_session(client(profile, "wb-1")) as wb1,
          open_session(client(profile, "monitor")) as mon):
        def answer(who: str, key: str):
            return lambda query: query.reply(key, who.encode())

        queryables = [sim.declare_queryable(f"{B}/ev/*/status", answer("simulator", f"{B}/ev/ev-1/status")),
                      wb1.declare_queryable(f"{B}/ev/ev-1/status", answer("wb-1", f"{B}/ev/ev-1/status")),
                      wb1.declare_queryable(f"{B}/ev/ev-2/status", answer("wb-1 as wb-2", f"{B}/ev/ev-2/status"))]

        def ask(session: zenoh.Session, timeout: float = 2.0) -> list[bytes]:
            replies = session.get(f"{B}/ev/*/status", timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE)
            return sorted(r.ok.payload.to_bytes() for r in replies if r.ok)

        deadline = time.monotonic() + 5
        while len(got := ask(agg)) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)  # until the queryables have reached the router
        assert got == [b"simulator", b"wb-1"]
        assert ask(mon, 0.5) == []
        for q in queryables:
            q.undeclare()


@pytest.mark.slow
@pytest.mark.parametrize("batch", [False, True], ids=["per-ev", "batch"])
def test_sim_mode_runs_under_the_profile(tmp_path, batch):
    # `--simulator`: charger-sim, pv-feed and the aggregator in lockstep, each with its own user —
    # the whole protocol (ticks, acks, PV and the batches on declared publishers, per-EV statuses and
    # commands by put, liveliness) passes the ACL and the trajectory is exact.
    import numpy as np

    from common.control.registry import make_policy
    from common.model.config import Case, Config
    from common.sim.simulator import simulate, simulated_daily_kwh
    from services.aggregator.service import AggregatorOptions, run_aggregator
    from services.charger_sim.service import SimOptions, run_charger_sim
    from services.pv_feed.service import PVOptions, run_pv_feed

    profile = generate(tmp_path, free_port(), "--simulator", stations=None)
    config = Config(seed=3, case=Case.pv).with_fleet_size(20)
    res: dict = {}
    errors: list[BaseException] = []

    def thread(name, fn):
        def body():
            try:
                res[name] = fn()
            except BaseException as exc:  # surfaced in the test thread
                errors.append(exc)
        return threading.Thread(target=body, daemon=True)

    # Built here, not in the threads: client() patches os.environ, which threads would race on.
    agg_bus, pv_bus, sim_bus = (client(profile, u) for u in ("aggregator", "pv_feed", "simulator"))
    with open_session(profile_router(profile)):
        threads = [
            thread("agg", lambda: run_aggregator(config, agg_bus, Case.pv, make_policy("greedy"),
                                                 AggregatorOptions(start_timeout_s=30, step_timeout_s=30,
                                                                   expected_daily_kwh=simulated_daily_kwh(config)))),
            thread("pv", lambda: run_pv_feed(config, pv_bus, PVOptions(start_timeout_s=30, step_timeout_s=30))),
        ]
        for t in threads:
            t.start()
        stats = run_charger_sim(config, sim_bus,
                                SimOptions(days=1, batch=batch, ack_timeout_s=30, start_timeout_s=30,
                                           wait_for=("aggregator", "pv_feed")))
        for t in threads:
            t.join(30)
    assert not errors, errors
    ref = simulate(config, make_policy("greedy"), 1, Case.pv)
    for col, values in ref.trace.items():
        np.testing.assert_array_equal(res["agg"].trace[col], values, err_msg=col)
    assert stats["rejected"] == {}


# -- the command line -----------------------------------------------------------------------------


@pytest.mark.parametrize(("content", "expect"), [
    (None, "cannot read"),
    ("{not json", "not valid JSON"),
    ('{"stations": [{"id": "a", "evs": ["ev-1"]}, {"id": "b", "evs": ["ev-1"]}]}', "belongs to both"),
    ('{"stations": [{"id": "a", "evs": ["ev-1"], "colour": "red"}]}', "Extra inputs"),
    ('{"stations": [{"id": "aggregator", "evs": ["ev-1"]}]}', "service's user name"),
    ('{"stations": [{"id": "a", "evs": ["ev/1"]}]}', "stations.0.evs.0"),
    ('{"stations": [{"id": "a:b", "evs": ["ev-1"]}]}', "stations.0.id"),
    ('{"stations": [{"id": "a", "evs": []}]}', "at least 1"),
])
def test_bad_stations_file_is_one_line(tmp_path, capsys, content, expect):
    path = tmp_path / "stations.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(SystemExit) as exc:
        main(["secure-profile", "--site", SITE, "--stations", str(path), "--out", str(tmp_path / "p")])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and err[0].startswith("evfleet: error: --stations:"), err
    assert expect in err[0]
    assert not (tmp_path / "p").exists()


@pytest.mark.parametrize(("args", "expect"), [
    (["--listen", "tcp/0.0.0.0:7447", "--tls"], "listens on tls/ only"),
    (["--tls", "--connect", "tls/elsewhere:7447"], "not a name of the router's certificate"),
    (["--mount", "relative/dir"], "not an absolute path"),
    (["--tls", "--hostname", "router\nbasicConstraints=CA:TRUE"], "neither a DNS name"),
    (["--site", "a/b"], "--site"),
])
def test_bad_profile_options_are_one_line(tmp_path, capsys, args, expect):
    (tmp_path / "s.json").write_text(json.dumps(STATIONS))
    base = ["secure-profile", "--site", SITE, "--stations", str(tmp_path / "s.json"), "--out", str(tmp_path / "p")]
    with pytest.raises(SystemExit) as exc:
        main(base + args)
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and expect in err[0], err


def test_existing_profile_needs_force_and_keeps_the_ca(tmp_path, capsys):
    port = free_port()
    profile = generate(tmp_path, port, "--tls")
    ca = (profile / "ca" / "ca.pem").read_bytes()
    old = read_env_file(profile / "env" / "wb-1.env")["EVFLEET_PASSWORD"]
    with pytest.raises(SystemExit) as exc:
        main(["secure-profile", "--site", SITE, "--stations", str(tmp_path / "stations.json"), "--out", str(profile)])
    assert exc.value.code == 2 and "--force" in capsys.readouterr().err
    generate(tmp_path, port, "--tls", "--force")
    assert (profile / "ca" / "ca.pem").read_bytes() == ca  # clients keep trusting the router
    assert read_env_file(profile / "env" / "wb-1.env")["EVFLEET_PASSWORD"] != old


def test_router_command_bad_zenoh_config_is_one_line(tmp_path, capsys):
    bad = tmp_path / "router.json5"
    bad.write_text("{ mode: ")
    for path in (tmp_path / "missing.json5", bad):
        with pytest.raises(SystemExit) as exc:
            main(["router", "--zenoh-config", str(path)])
        err = capsys.readouterr().err.strip().splitlines()
        assert exc.value.code == 2 and len(err) == 1 and err[0].startswith("evfleet: error: --zenoh-config:"), err


def test_toml_stations_and_least_privilege(tmp_path):
    from services.security import access_control, load_stations, roles

    path = tmp_path / "stations.toml"
    path.write_text('[[stations]]\nid = "wb-1"\nevs = ["ev-1"]\n\n[[stations]]\nid = "gw"\nevs = ["ev-2"]\n'
                    'gateway = true\n')
    by_user = {r.user: r for r in roles(SITE, load_stations(path), simulator=False)}
    assert by_user["wb-1"].put == (f"{B}/ev/ev-1/status",) and by_user["wb-1"].receive == (f"{B}/cmd/ev-1",)
    assert f"{B}/gateway/gw/status" in by_user["gw"].put and "simulator" not in by_user
    acl = access_control(list(by_user.values()), bind_certificates=True)
    # One flow per rule: "subscribe" (in) and "receive" (out) apart, or a subscriber could publish.
    assert all(len(r["flows"]) == 1 for r in acl["rules"])
    assert {"id": "user:wb-1", "usernames": ["wb-1"], "cert_common_names": ["wb-1"]} in acl["subjects"]
    rules = {r["id"]: (r["flows"][0], r["messages"], r["key_exprs"]) for r in acl["rules"]}
    wb1 = {k.removeprefix("wb-1/"): v for k, v in rules.items() if k.startswith("wb-1/")}
    # Data and replies in and out only on its own keys; the wildcards are declarations and queries:
    # it may subscribe anywhere in the site, hears of the aggregator's status subscriptions only,
    # and gets only the aggregator's queries (at its own queryables).
    assert wb1 == {
        "put": ("ingress", ["put"], [f"{B}/ev/ev-1/status"]),
        "learn": ("egress", ["declare_subscriber"], [f"{B}/ev/*/status"]),
        "token": ("ingress", ["liveliness_token"], [f"{B}/alive/station/wb-1"]),
        "subscribe": ("ingress", ["declare_subscriber"], [f"{B}/**"]),
        "receive": ("egress", ["put"], [f"{B}/cmd/ev-1"]),
        "answer": ("ingress", ["declare_queryable", "reply"], [f"{B}/ev/ev-1/status"]),
        "answer-receive": ("egress", ["query"], [f"{B}/ev/*/status"]),
    }
    assert rules["gw/learn"][2] == [f"{B}/ev/*/status", f"{B}/gateway/*/status"]
    # The aggregator subscribes only with what it receives (a wider subscription of its own would
    # be a wider `learn` for every station) and hears of every subscription of the site.
    assert rules["aggregator/subscribe"][2] == rules["aggregator/receive"][2]
    assert rules["aggregator/learn"] == ("egress", ["declare_subscriber"], [f"{B}/**"])
    assert rules["monitor/subscribe"][2] == [f"{B}/**"] and "monitor/learn" not in rules


def test_credentials_from_environment_never_in_repr(tmp_path):
    from services.cli.bus import _bus

    secret = tmp_path / "pw"
    secret.write_text("s3cret-from-file\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith("EVFLEET_")}
    env |= {"EVFLEET_USER": "wb-1", "EVFLEET_PASSWORD_FILE": str(secret)}
    with mock.patch.dict(os.environ, env, clear=True):
        bus = _bus(SITE, None)
    assert bus.password is not None and bus.password.get_secret_value() == "s3cret-from-file"
    assert "s3cret" not in repr(bus) and "s3cret" not in str(bus.model_dump())
    conf = bus.zenoh_config()
    assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == "wb-1"
