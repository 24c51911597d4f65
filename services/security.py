"""`evfleet secure-profile`: a router config with user/password auth and access control, and TLS.

What it writes into `--out DIR` (docs/security.md; nothing in DIR is needed by `evfleet up`):

    router/router.json5      the router's zenoh config: listen endpoints, usrpwd with the dictionary
                             below, access_control (default deny, one policy per user), TLS
    router/credentials.txt   `user:password` per line (0600): the only copy the router needs
    router/cert.pem, key.pem the router's certificate and key (--tls), ca.pem (--mtls: verifies clients)
    env/<user>.env           one per user (0600): EVFLEET_SITE, _CONNECT, _USER, _PASSWORD, _TLS_*
    clients/<user>/          ca.pem (--tls); cert.pem, key.pem with CN = user (--mtls)
    ca/ca.pem, ca/ca.key     the profile's CA (--tls); reused when the profile is regenerated, so
                             rotating passwords does not change what clients trust. Keep ca.key offline.

Paths inside the files are under `--mount` (default: DIR itself), where DIR will be seen by the
processes (e.g. /etc/evfleet in containers).

Roles (B = evfleet/<site>; "receive K" is the router forwarding puts on K to the user; "subscribe S"
is declaring subscribers on S, which may be wider than what it receives; "watch" is a liveliness
subscriber):

- aggregator: put B/cmd/**, B/gateway/*/cmd, B/telemetry, B/clock/ack; token B/alive/aggregator;
  receive and subscribe B/ev/*/status, B/gateway/*/status, B/pv/*, B/clock, B/reference; watch
  B/alive/**; query B/ev/*/status, B/gateway/*/status (a restarted aggregator's recovery) and
  B/reference (the curve in force, from a feed's queryable) and get the replies.
- pv_feed: put B/pv/*; token B/alive/pv_feed; receive B/clock (it answers the simulator's ticks).
- monitor: receive B/telemetry; nothing else.
- openadr_ven (only with --openadr; `evfleet openadr-ven`): put B/reference; token B/alive/openadr_ven;
  answer queries on B/reference (the curve in force); receive B/telemetry (its reports of the fleet's
  power), and B/clock with --simulator (`--sim-clock`).
- simulator (only with --simulator; charger-sim in sim mode): put B/ev/*/status, B/gateway/*/status,
  B/clock; tokens B/alive/charger_sim, B/alive/station/*; receive B/cmd/*, B/gateway/*/cmd,
  B/clock/ack; watch B/alive/**; answer queries (queryable, replies) on B/ev/*/status, B/gateway/*/status.
- station <id>: put B/ev/<each of its EVs>/status (and B/gateway/<id>/status if a gateway); token
  B/alive/station/<id>; receive B/cmd/<each of its EVs> (and B/gateway/<id>/cmd); answer the
  aggregator's queries on the keys it may put, and only those.
- everyone but the aggregator may subscribe anywhere under B (B/** included): what arrives is still
  only what it receives (the router checks every put it forwards against the receiver's rules, per
  key). The aggregator subscribes only with the key expressions it receives: its subscriptions are
  what the stations' publishers must hear of (`learns`), and a wider one would show a station the
  subscriptions of the whole site.

zenoh's ACL (1.10.2) filters by message type and flow at the router: `ingress` is what a client sends
to the router, `egress` what the router forwards to it, and a message passes when a rule's key
expression *includes* the message's. A rule carries one list of flows for all its messages, so "in"
and "out" are separate rules (one rule with both flows would let a subscriber publish too). Besides
the data, declarations and queries must be let out to the right users (`learns`, `queried`; docs/security.md):

- a declared publisher (`declare_publisher`) asks the router which subscribers match it and, once
  answered, sends only while it knows of one; the answer is the subscribers' own declarations
  (their key expressions, e.g. `B/ev/*/status`, not the publisher's key), filtered as
  `declare_subscriber` egress. Without that rule it hears of nobody and drops every message silently,
  and so does a plain `put` on the same key from that session. So each sender may hear of the
  subscriptions of the users that receive what it sends, in the shapes those users may declare
  (declarations: key expressions, never a payload);
- a declared querier, likewise, sends only while it knows of a matching queryable: each asker may hear
  of the queryables it may ask (`declare_queryable` egress on its `ask` keys);
- a query reaches a queryable only if the queryable's user may receive the query's key expression
  (`query` egress): the aggregator asks `B/ev/*/status`, so each station is let the queries on
  `B/ev/*/status` out — they reach only the queryables it may declare, on its own keys, and only
  the aggregator may send them (with no payload).

Denied messages are dropped silently at the router.
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
import secrets
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated

import typer
import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from common.wire.bus import DEFAULT_PORT, ROOT, SITE_PATTERN
from common.wire.messages import Id

# A user name becomes a usrpwd name (no ':'), a key chunk (alive/station/<id>), a certificate CN
# and a file name: the site's alphabet satisfies all four.
NAME_PATTERN = SITE_PATTERN  # user names and site names share the key-chunk alphabet
UserId = Annotated[str, Field(pattern=NAME_PATTERN)]
SERVICE_USERS = ("aggregator", "pv_feed", "monitor", "simulator", "openadr_ven")
CA_DAYS = 3650
LEAF_DAYS = 825  # the longest validity browsers accept for a server certificate; rotate before


class StationUser(BaseModel):
    """One station (or gateway): its user name and the EVs it reports for."""

    model_config = ConfigDict(extra="forbid")

    id: UserId = Field(description="The station_id of its statuses, or the gateway_id of its batches; its user name.")
    evs: list[Id] = Field(min_length=1, description="The EV ids it serves.")
    gateway: bool = Field(default=False,
                          description="Also sends batches on gateway/<id>/status and gets gateway/<id>/cmd.")

    @field_validator("evs")
    @classmethod
    def _unique(cls, evs: list[str]) -> list[str]:
        dup = sorted({e for e in evs if evs.count(e) > 1})
        if dup:
            raise ValueError(f"EV listed twice: {', '.join(dup)}")
        return evs


class OcppGatewayEntry(BaseModel):
    """An `evfleet ocpp-gateway` (docs/ocpp.md): its bus user, and the OCPP stations that may connect to it."""

    model_config = ConfigDict(extra="forbid")

    id: UserId = Field(description="The gateway's user name and its gateway_id on the bus.")
    stations: list[Annotated[str, Field(pattern=r"^[A-Za-z0-9_.:@+=-]{1,48}$")]] = Field(
        min_length=1, description="The OCPP station ids (the last segment of their CSMS URL).")
    hostnames: list[str] = Field(default_factory=lambda: ["localhost", "127.0.0.1"],
                                 description="Names of the gateway in its TLS certificate (OCPP security profile 2).")

    @field_validator("stations")
    @classmethod
    def _unique(cls, ids: list[str]) -> list[str]:
        dup = sorted({e for e in ids if ids.count(e) > 1})
        if dup:
            raise ValueError(f"station listed twice: {', '.join(dup)}")
        return ids

    @field_validator("hostnames")
    @classmethod
    def _names(cls, names: list[str]) -> list[str]:
        for name in names:  # written into openssl's extension file: a name must not smuggle in another extension
            if not (_is_ip(name) or re.fullmatch(r"[A-Za-z0-9]([A-Za-z0-9.-]{0,251}[A-Za-z0-9])?", name)):
                raise ValueError(f"{name!r} is neither a DNS name nor an IP address")
        if not names:
            raise ValueError("at least one host name")
        return names


class StationsFile(BaseModel):
    """The `--stations` file: `{"stations": [{"id": ..., "evs": [...], "gateway": false}, ...]}` (JSON or TOML);
    `ocpp_gateways` (optional): `[{"id": "depot-ocpp", "stations": ["CS-1", …]}]`."""

    model_config = ConfigDict(extra="forbid")

    stations: list[StationUser] = Field(default_factory=list)
    ocpp_gateways: list[OcppGatewayEntry] = Field(default_factory=list)

    @model_validator(mode="after")
    def _disjoint(self) -> StationsFile:
        seen_ids: set[str] = set()
        owner: dict[str, str] = {}
        ocpp_owner: dict[str, str] = {}
        for gw in self.ocpp_gateways:
            if gw.id in SERVICE_USERS:
                raise ValueError(f"gateway id {gw.id!r} is a service's user name ({', '.join(SERVICE_USERS)})")
            if gw.id in seen_ids:
                raise ValueError(f"gateway id {gw.id!r} listed twice")
            seen_ids.add(gw.id)
            for sid in gw.stations:
                if sid in ocpp_owner:
                    raise ValueError(f"OCPP station {sid!r} belongs to both {ocpp_owner[sid]!r} and {gw.id!r}")
                ocpp_owner[sid] = gw.id
        for st in self.stations:
            if st.id in SERVICE_USERS:
                raise ValueError(f"station id {st.id!r} is a service's user name ({', '.join(SERVICE_USERS)})")
            if st.id in seen_ids:
                raise ValueError(f"station id {st.id!r} listed twice")
            seen_ids.add(st.id)
            for ev in st.evs:
                if ev in owner:
                    raise ValueError(f"EV {ev!r} belongs to both {owner[ev]!r} and {st.id!r}")
                owner[ev] = st.id
        return self


def load_stations(path: Path) -> StationsFile:
    """The validated stations file; ValueError with one line on any problem."""
    from services.files import read_table, validation_line

    data = read_table(path)
    try:
        return StationsFile.model_validate(data)
    except ValidationError as exc:
        raise ValueError(validation_line(path, exc)) from None


# -- roles and the access-control block -------------------------------------------------------


@dataclass(frozen=True)
class Role:
    """What one user may do on the bus (key expressions, already under evfleet/<site>)."""

    user: str
    kind: str
    site: str = ""  # the site of its keys (set by `roles`)
    put: tuple[str, ...] = ()  # may send puts here (a declared publisher's too)
    tokens: tuple[str, ...] = ()
    receive: tuple[str, ...] = ()  # the router forwards it the puts on these keys, and no others
    subscribe: tuple[str, ...] = ()  # may declare subscribers here (wider than `receive` changes nothing it gets)
    watch: tuple[str, ...] = ()
    ask: tuple[str, ...] = ()  # may query these (and get the replies)
    answer: tuple[str, ...] = ()  # may declare a queryable here and reply on these keys


def roles(site: str, stations: StationsFile, simulator: bool, openadr: bool = False) -> list[Role]:
    """Every user of the profile, least privilege first: a station only for its own EVs."""
    b = f"{ROOT}/{site}"
    # Anyone who hears only from the aggregator (or the simulator, which speaks for every EV anyway)
    # may subscribe with any wildcard of its site: the senders that must hear of such a subscription
    # see the whole site already, and what it receives is still filtered per key on the way out.
    anywhere = (f"{b}/**",)
    # The purchased curve comes from whichever feed the site runs (openadr_ven; others have no user yet).
    agg_in = (f"{b}/ev/*/status", f"{b}/gateway/*/status", f"{b}/pv/*", f"{b}/clock", f"{b}/reference")
    out = [
        # The aggregator's subscriptions are what stations must hear of (`learns`): exactly what it
        # receives, so a station never hears of the site's other subscriptions.
        Role("aggregator", "aggregator",
             put=(f"{b}/cmd/**", f"{b}/gateway/*/cmd", f"{b}/telemetry", f"{b}/clock/ack"),
             tokens=(f"{b}/alive/aggregator",), receive=agg_in, subscribe=agg_in,
             watch=(f"{b}/alive/**",),
             # A restarted aggregator asks the stations' queryables for the statuses it missed, and the
             # reference feed's for the curve in force.
             ask=(f"{b}/ev/*/status", f"{b}/gateway/*/status", f"{b}/reference")),
        # pv_feed answers the simulator's ticks (sim mode), so it receives the clock.
        Role("pv_feed", "pv_feed", put=(f"{b}/pv/*",), tokens=(f"{b}/alive/pv_feed",), receive=(f"{b}/clock",),
             subscribe=anywhere),
        Role("monitor", "monitor", receive=(f"{b}/telemetry",), subscribe=anywhere),
    ]
    if openadr:
        # The VEN decides what the site buys: only in profiles that ask for it. It reports the fleet's
        # power from the aggregator's telemetry and, in a simulated run, follows the simulator's clock.
        out.append(Role("openadr_ven", "openadr_ven", put=(f"{b}/reference",), tokens=(f"{b}/alive/openadr_ven",),
                        receive=(f"{b}/telemetry", *((f"{b}/clock",) if simulator else ())), subscribe=anywhere,
                        answer=(f"{b}/reference",)))
    if simulator:
        # charger_sim in sim mode is every station at once and drives the clock: it can speak for
        # every EV, so it is only in profiles that ask for it (`evfleet up`-like runs, docker sim).
        out.append(Role("simulator", "simulator",
                        put=(f"{b}/ev/*/status", f"{b}/gateway/*/status", f"{b}/clock"),
                        tokens=(f"{b}/alive/charger_sim", f"{b}/alive/station/*"),
                        receive=(f"{b}/cmd/*", f"{b}/gateway/*/cmd", f"{b}/clock/ack"), subscribe=anywhere,
                        watch=(f"{b}/alive/**",),
                        answer=(f"{b}/ev/*/status", f"{b}/gateway/*/status")))
    for gw in stations.ocpp_gateways:
        # Only its own batch key, its command key and the presence of its own stations: an OCPP gateway never
        # speaks for EVs on per-EV keys, and nothing else of the site is its business.
        own = (f"{b}/gateway/{gw.id}/status",)
        out.append(Role(gw.id, "ocpp_gateway", put=own,
                        tokens=(f"{b}/alive/station/{gw.id}", f"{b}/alive/ocpp_gateway",
                                *(f"{b}/alive/station/{sid}" for sid in gw.stations)),
                        receive=(f"{b}/gateway/{gw.id}/cmd",), subscribe=anywhere, answer=own))
    for st in stations.stations:
        own = tuple(f"{b}/ev/{ev}/status" for ev in st.evs) + ((f"{b}/gateway/{st.id}/status",) if st.gateway else ())
        out.append(Role(st.id, "gateway" if st.gateway else "station", put=own,
                        tokens=(f"{b}/alive/station/{st.id}",),
                        receive=tuple(f"{b}/cmd/{ev}" for ev in st.evs)
                        + ((f"{b}/gateway/{st.id}/cmd",) if st.gateway else ()),
                        subscribe=anywhere,
                        # A reply is a status like a put: a station answers for its own EVs only.
                        answer=own))
    return [replace(r, site=site) for r in out]


def profile_roles(sites: list[tuple[str, StationsFile]], simulator: bool, openadr: bool = False) -> list[Role]:
    """Every user of a profile for one site or several. Several sites share one router (or a mesh of routers
    with this same config) and each role keeps to its own site's keys; their users are named `<site>.<role>`
    (one site keeps the plain names)."""
    if len(sites) == 1:
        return roles(sites[0][0], sites[0][1], simulator, openadr)
    return [replace(r, user=f"{site}.{r.user}") for site, table in sites
            for r in roles(site, table, simulator, openadr)]


def _meets(a: str, b: str) -> bool:
    return zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))


def _widest(keys: list[str]) -> tuple[str, ...]:
    """`keys` without those another one includes (the same rights in fewer words)."""
    kes = [zenoh.KeyExpr(k) for k in dict.fromkeys(keys)]

    def covered(i: int) -> bool:  # by another one (of two that include each other, the first stays)
        return any(j != i and kes[j].includes(kes[i]) and (j < i or not kes[i].includes(kes[j]))
                   for j in range(len(kes)))

    return tuple(str(k) for i, k in enumerate(kes) if not covered(i))


def learns(sender: Role, all_roles: list[Role]) -> tuple[str, ...]:
    """The subscriptions `sender`'s declared publishers must hear of (`declare_subscriber` egress).

    zenoh answers a publisher with the matching subscribers' own key expressions, and the ACL lets
    one out only if a rule includes it: so these are the subscription scopes of the users that may
    receive something `sender` may put, where they meet it. Nothing but declarations: no payload.
    """
    found: list[str] = []
    for r in all_roles:
        if r.user == sender.user:
            continue  # its own subscribers are served inside its session
        overlap = [(k, rk) for k in sender.put for rk in r.receive if _meets(k, rk)]
        found += [s for s in r.subscribe if any(_meets(s, k) and _meets(s, rk) for k, rk in overlap)]
    return _widest(found)


def queried(answerer: Role, all_roles: list[Role]) -> tuple[str, ...]:
    """The queries `answerer`'s queryables must get (`query` egress): what others may ask, where it meets its keys.

    zenoh forwards a query to a queryable only if a rule of the queryable's user includes the query's
    key expression (`B/ev/*/status`, wider than any one station's keys); the queryable itself is
    still only on the user's own keys (`declare_queryable` ingress), and so are its replies.
    """
    found = [a for r in all_roles if r.user != answerer.user
             for a in r.ask if any(_meets(a, k) for k in answerer.answer)]
    return _widest(found)


def _rule(rule_id: str, flow: str, messages: list[str], keys: tuple[str, ...]) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": list(keys)}


def access_control(all_roles: list[Role], bind_certificates: bool) -> dict:
    """zenoh 1.x `access_control`: default deny, one subject and one policy per user.

    With `bind_certificates` (mTLS) a subject is the user name AND the certificate CN (zenoh
    matches every attribute of a subject), so a password is worthless without its certificate.
    """
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []
    for r in all_roles:
        mine: list[dict] = []
        if r.put:
            mine.append(_rule(f"{r.user}/put", "ingress", ["put"], r.put))
            if learn := learns(r, all_roles):
                mine.append(_rule(f"{r.user}/learn", "egress", ["declare_subscriber"], learn))
        if r.tokens:
            mine.append(_rule(f"{r.user}/token", "ingress", ["liveliness_token"], r.tokens))
        if r.subscribe:
            mine.append(_rule(f"{r.user}/subscribe", "ingress", ["declare_subscriber"], r.subscribe))
        if r.receive:
            mine.append(_rule(f"{r.user}/receive", "egress", ["put"], r.receive))
        if r.watch:
            # What a watcher sees is filtered by liveliness_token out (denying liveliness_query did
            # not stop a liveliness get in zenoh 1.10.2); it is allowed in case a version enforces it.
            mine.append(_rule(f"{r.user}/watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
                              r.watch))
            mine.append(_rule(f"{r.user}/watch-receive", "egress", ["liveliness_token"], r.watch))
        if r.ask:
            mine.append(_rule(f"{r.user}/ask", "ingress", ["query"], r.ask))
            mine.append(_rule(f"{r.user}/ask-receive", "egress", ["reply"], r.ask))
            # A declared querier (`declare_querier`) sends only while it knows of a queryable: it must hear
            # of the queryables it may ask (their declarations: key expressions, no payload).
            mine.append(_rule(f"{r.user}/ask-learn", "egress", ["declare_queryable"], r.ask))
        if r.answer:
            mine.append(_rule(f"{r.user}/answer", "ingress", ["declare_queryable", "reply"], r.answer))
            if asked := queried(r, all_roles):
                mine.append(_rule(f"{r.user}/answer-receive", "egress", ["query"], asked))
        subject: dict = {"id": f"user:{r.user}", "usernames": [r.user]}
        if bind_certificates:
            subject["cert_common_names"] = [r.user]
        rules += mine
        subjects.append(subject)
        policies.append({"id": r.user, "rules": [m["id"] for m in mine], "subjects": [subject["id"]]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# -- certificates (openssl: the `cryptography` package is not a dependency) -----------------------


def _openssl_path() -> str:
    found = shutil.which("openssl") or ("/usr/bin/openssl" if Path("/usr/bin/openssl").exists() else None)
    if found is None:
        raise ValueError("--tls needs the openssl command (not found on PATH)")
    return found


def _run_openssl(openssl: str, *args: str) -> None:
    # No secret goes on this command line: keys are written by openssl itself, no passphrases.
    proc = subprocess.run([openssl, *args], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["failed"])[-1]
        raise ValueError(f"openssl {args[0]}: {last}")


def _new_key(openssl: str, path: Path) -> None:
    # ECDSA P-256: small, fast, and accepted by rustls (zenoh's TLS). Keys are only ever written
    # into 0700 directories, so the moment before the chmod exposes nothing.
    _run_openssl(openssl, "genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", str(path))
    path.chmod(0o600)


def make_ca(openssl: str, ca_dir: Path, site: str) -> tuple[Path, Path]:
    """The profile's CA, reused if `ca_dir` already holds one (so regenerating keeps client trust)."""
    cert, key = ca_dir / "ca.pem", ca_dir / "ca.key"
    if cert.is_file() and key.is_file():
        return cert, key
    ca_dir.mkdir(parents=True, exist_ok=True)
    ca_dir.chmod(0o700)
    _new_key(openssl, key)
    _run_openssl(openssl, "req", "-x509", "-new", "-key", str(key), "-sha256", "-days", str(CA_DAYS),
                 "-subj", f"/CN=evfleet {site} CA", "-addext", "basicConstraints=critical,CA:TRUE",
                 "-addext", "keyUsage=critical,keyCertSign,cRLSign", "-out", str(cert))
    return cert, key


def issue(openssl: str, ca: tuple[Path, Path], cert: Path, key: Path, common_name: str,
          server_names: list[str] | None = None) -> None:
    """A leaf certificate signed by the CA: a server one with these names (SANs), else a client one."""
    _new_key(openssl, key)
    ext = ["basicConstraints=critical,CA:FALSE", "keyUsage=critical,digitalSignature"]
    if server_names:
        # rustls checks the endpoint's host against the SANs only (never the CN).
        sans = [f"IP:{n}" if _is_ip(n) else f"DNS:{n}" for n in server_names]
        ext += ["extendedKeyUsage=serverAuth", f"subjectAltName={','.join(sans)}"]
    else:
        ext.append("extendedKeyUsage=clientAuth")
    with tempfile.TemporaryDirectory() as tmp:
        csr, extfile = Path(tmp) / "req.csr", Path(tmp) / "ext.cnf"
        extfile.write_text("\n".join(ext) + "\n")
        _run_openssl(openssl, "req", "-new", "-key", str(key), "-subj", f"/CN={common_name}", "-out", str(csr))
        _run_openssl(openssl, "x509", "-req", "-in", str(csr), "-CA", str(ca[0]), "-CAkey", str(ca[1]),
                     "-set_serial", str(secrets.randbits(63) + 1), "-days", str(LEAF_DAYS), "-sha256",
                     "-extfile", str(extfile), "-out", str(cert))


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


# -- the profile ---------------------------------------------------------------------------------


@dataclass
class ProfileOptions:
    site: str
    out: Path
    stations: StationsFile
    tls: bool = False
    mtls: bool = False
    simulator: bool = False
    openadr: bool = False  # the openadr_ven user (`evfleet openadr-ven`)
    listen: list[str] = field(default_factory=list)
    connect: str | None = None
    hostnames: list[str] = field(default_factory=lambda: ["localhost", "127.0.0.1", "router"])
    mount: Path | None = None
    more_sites: list[tuple[str, StationsFile]] = field(default_factory=list)  # further sites on the same router

    @property
    def sites(self) -> list[tuple[str, StationsFile]]:
        return [(self.site, self.stations), *self.more_sites]


@dataclass
class Profile:
    """What was written (no secrets)."""

    router_config: Path
    env_files: dict[str, Path]
    users: dict[str, str]  # user → role kind
    connect: str
    listen: list[str]


def _write_private(path: Path, text: str) -> None:
    """A secret file, 0600 from its creation on (never world-readable, even for an instant)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        os.fchmod(f.fileno(), 0o600)  # an existing file keeps its mode through O_CREAT
        f.write(text)


def _endpoint_parts(ep: str) -> tuple[str, str, int]:
    proto, sep, addr = ep.partition("/")
    host, colon, port = addr.rpartition(":")
    if not sep or not colon or not port.isdigit() or not host:
        raise ValueError(f"not an endpoint of the form proto/host:port: {ep!r}")
    return proto, host.strip("[]"), int(port)


def _check_options(opts: ProfileOptions) -> tuple[list[str], str, Path]:
    """The listen endpoints, the clients' endpoint and the mount point, or a one-line ValueError."""
    proto = "tls" if opts.tls else "tcp"
    listen = opts.listen or [f"{proto}/0.0.0.0:{DEFAULT_PORT}"]
    for ep in listen:
        try:
            got = _endpoint_parts(ep)[0]
        except ValueError as exc:
            raise ValueError(f"--listen: {exc}") from None
        if got != proto:
            raise ValueError(f"--listen: {ep}: this profile listens on {proto}/ only "
                             f"({'--tls' if opts.tls else 'no --tls'}); a second protocol would bypass it")
    for name in opts.hostnames:
        # Written into openssl's extension file: a name must not smuggle in another extension.
        if not (_is_ip(name) or re.fullmatch(r"[A-Za-z0-9]([A-Za-z0-9.-]{0,251}[A-Za-z0-9])?", name)):
            raise ValueError(f"--hostname: {name!r} is neither a DNS name nor an IP address")
    port = _endpoint_parts(listen[0])[2]
    connect = opts.connect or (f"tls/localhost:{port}" if opts.tls else f"tcp/127.0.0.1:{port}")
    try:
        c_proto, c_host, _ = _endpoint_parts(connect)
    except ValueError as exc:
        raise ValueError(f"--connect: {exc}") from None
    if c_proto != proto:
        raise ValueError(f"--connect: {connect}: the router listens on {proto}/")
    if opts.tls and c_host not in opts.hostnames:
        raise ValueError(f"--connect: {c_host} is not a name of the router's certificate "
                         f"({', '.join(opts.hostnames)}); add it with --hostname")
    mount = opts.mount or opts.out.resolve()
    if not mount.is_absolute():
        raise ValueError(f"--mount: {mount} is not an absolute path")
    if any(ch.isspace() or ch in "\"'$#\\`" for ch in str(mount)):
        # env files are read by docker and by `set -a; . file`: no quoting that both agree on.
        raise ValueError(f"--mount: {mount}: no spaces, quotes, $, # or backslashes in the path "
                         "(it defaults to --out)")
    if opts.mtls and not opts.tls:
        raise ValueError("--mtls needs TLS")
    return listen, connect, mount


def write_profile(opts: ProfileOptions) -> Profile:
    """Generate the whole profile into `opts.out` (see the module docstring); ValueError on bad options."""
    listen, connect, mount = _check_options(opts)
    openssl = _openssl_path() if opts.tls else ""
    out = opts.out
    all_roles = profile_roles(opts.sites, opts.simulator, opts.openadr)
    names = ", ".join(repr(site) for site, _ in opts.sites)
    out.mkdir(parents=True, exist_ok=True)
    for sub in ("router", "env", "clients"):
        (out / sub).mkdir(exist_ok=True)
        (out / sub).chmod(0o700)

    passwords = {r.user: secrets.token_urlsafe(24) for r in all_roles}  # 32 chars of [A-Za-z0-9_-]
    _write_private(out / "router" / "credentials.txt", "".join(f"{u}:{p}\n" for u, p in passwords.items()))

    tls_conf: dict = {}
    ca: tuple[Path, Path] | None = None
    if opts.tls:
        ca = make_ca(openssl, out / "ca", opts.site)
        issue(openssl, ca, out / "router" / "cert.pem", out / "router" / "key.pem", "evfleet-router", opts.hostnames)
        tls_conf = {"listen_certificate": str(mount / "router" / "cert.pem"),
                    "listen_private_key": str(mount / "router" / "key.pem")}
        if opts.mtls:
            shutil.copyfile(ca[0], out / "router" / "ca.pem")
            tls_conf |= {"root_ca_certificate": str(mount / "router" / "ca.pem"), "enable_mtls": True}

    router = {
        "mode": "router",
        "listen": {"endpoints": listen},
        # No multicast (explicit endpoints) and no gossip: peers must not learn each other's
        # locators from the router and talk around its access control.
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "auth": {"usrpwd": {"dictionary_file": str(mount / "router" / "credentials.txt")}},
            # Only the profile's protocol: a stray `--listen tcp/...` fails instead of opening a
            # plain-text door next to the TLS one.
            "link": {"protocols": ["tls" if opts.tls else "tcp"], **({"tls": tls_conf} if tls_conf else {})},
        },
        "access_control": access_control(all_roles, bind_certificates=opts.mtls),
    }
    header = (f"// evfleet secure profile for site {names}, generated by `evfleet secure-profile`.\n"
              f"// Run: evfleet router --zenoh-config {mount / 'router' / 'router.json5'}\n"
              "// The access control is read at start-up only: restart the router after editing.\n")
    router_path = out / "router" / "router.json5"
    router_path.write_text(header + json.dumps(router, indent=2) + "\n", encoding="utf-8")
    (out / "router.env").write_text(f"EVFLEET_ZENOH_CONFIG={mount / 'router' / 'router.json5'}\n", encoding="utf-8")

    env_files: dict[str, Path] = {}
    for r in all_roles:
        lines = [f"# evfleet secure profile, site {r.site}: credentials of {r.user} ({r.kind}). Keep private.",
                 f"EVFLEET_SITE={r.site}", f"EVFLEET_CONNECT={connect}", f"EVFLEET_USER={r.user}",
                 f"EVFLEET_PASSWORD={passwords[r.user]}"]
        if ca is not None:
            client_dir = out / "clients" / r.user
            client_dir.mkdir(exist_ok=True)
            client_dir.chmod(0o700)
            shutil.copyfile(ca[0], client_dir / "ca.pem")
            lines.append(f"EVFLEET_TLS_CA={mount / 'clients' / r.user / 'ca.pem'}")
            if opts.mtls:
                issue(openssl, ca, client_dir / "cert.pem", client_dir / "key.pem", r.user)
                lines += [f"EVFLEET_TLS_CERT={mount / 'clients' / r.user / 'cert.pem'}",
                          f"EVFLEET_TLS_KEY={mount / 'clients' / r.user / 'key.pem'}"]
        env_files[r.user] = out / "env" / f"{r.user}.env"
        _write_private(env_files[r.user], "\n".join(lines) + "\n")
    for _, table in opts.sites:
        for gw in table.ocpp_gateways:
            _write_ocpp(gw, out, mount, openssl, ca)
    return Profile(router_path, env_files, {r.user: r.kind for r in all_roles}, connect, listen)


def _write_ocpp(gw: OcppGatewayEntry, out: Path, mount: Path, openssl: str, ca: tuple[Path, Path] | None) -> None:
    """OCPP security profile 1 (basic auth) or 2 (and TLS): one password per station, the gateway's hashes of them.

    ocpp/<gw>/credentials.json     salted SHA-256 of each station's password: the gateway's `credentials`
    ocpp/<gw>/stations/<id>.txt    the station's own settings (BasicAuthPassword, its CSMS URL): 0600
    ocpp/<gw>/gateway.toml         a starting gateway config: security profile, the stations, the paths
    ocpp/<gw>/cert.pem, key.pem    (--tls) the gateway's certificate for wss://, and ca.pem for the stations
    """
    from services.ocpp_gateway.config import StationCredential

    base = out / "ocpp" / gw.id
    (base / "stations").mkdir(parents=True, exist_ok=True)
    for d in (out / "ocpp", base, base / "stations"):
        d.chmod(0o700)
    creds = {}
    scheme = "wss" if ca is not None else "ws"
    for sid in gw.stations:
        # OCPP 2.0.1 BasicAuthPassword: 16–40 characters; 32 random URL-safe ones.
        password = secrets.token_urlsafe(24)
        creds[sid] = StationCredential.make(password, secrets.token_hex(16)).model_dump()
        profile = 2 if ca is not None else 1
        lines = [f"# OCPP 2.0.1 settings of charging station {sid} for gateway {gw.id}. Keep private.",
                 f"SecurityCtrlr.Identity={sid}", f"SecurityCtrlr.BasicAuthPassword={password}",
                 f"SecurityCtrlr.SecurityProfile={profile}",
                 "# OCPP 1.6J (security whitepaper): the same password as AuthorizationKey, the charge point id "
                 f"{sid} as the user", f"AuthorizationKey={password}", f"SecurityProfile={profile}",
                 f"CSMS URL={scheme}://{gw.hostnames[0]}:9000/{sid}"]
        if ca is not None:
            lines.append(f"CSMS root certificate={mount / 'ocpp' / gw.id / 'ca.pem'}")
        _write_private(base / "stations" / f"{sid}.txt", "\n".join(lines) + "\n")
    _write_private(base / "credentials.json", json.dumps({"stations": creds}, indent=2) + "\n")
    conf = [f"# evfleet ocpp-gateway --config for {gw.id} (docs/ocpp.md); add each station's unit and power.",
            f'gateway_id = "{gw.id}"', f"security_profile = {2 if ca is not None else 1}",
            f'credentials = "{mount / "ocpp" / gw.id / "credentials.json"}"']
    if ca is not None:
        issue(openssl, ca, base / "cert.pem", base / "key.pem", gw.id, gw.hostnames)
        shutil.copyfile(ca[0], base / "ca.pem")
        conf += [f'tls_cert = "{mount / "ocpp" / gw.id / "cert.pem"}"',
                 f'tls_key = "{mount / "ocpp" / gw.id / "key.pem"}"']
    conf += [f'\n[[stations]]\nid = "{sid}"' for sid in gw.stations]
    _write_private(base / "gateway.toml", "\n".join(conf) + "\n")


def read_env_file(path: Path) -> dict[str, str]:
    """KEY=VALUE lines of an env file written here (comments and blank lines skipped). Test-only: the services
    read their environment, which docker (`env_file`) or the shell sets from these files."""
    env: dict[str, str] = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            key, _, value = line.partition("=")
            env[key.strip()] = value
    return env


# -- the command ---------------------------------------------------------------------------------


def register(app: typer.Typer) -> None:
    """Add `evfleet secure-profile` to `app`."""

    @app.command("secure-profile")
    def secure_profile(
        site: Annotated[list[str], typer.Option(help="Deployment name in every key; repeat it for several sites "
                                                "on one router (or mesh), each kept to its own keys, users named "
                                                "<site>.<role>.")],
        out_dir: Annotated[Path, typer.Option("--out", help="Directory to write the profile into.")],
        stations: Annotated[list[Path] | None, typer.Option(
            help='JSON or TOML: {"stations": [{"id": "wallbox-1", "evs": ["ev-1"], "gateway": false}]}; '
                 "each id is a user that may speak for its EVs only. Several sites: one per --site, in order.")]
        = None,
        tls: Annotated[bool, typer.Option("--tls/--no-tls", help="TLS on every link: a CA and a router "
                                          "certificate (made with openssl).")] = False,
        mtls: Annotated[bool, typer.Option("--mtls", help="Also a client certificate per user, required by the "
                                           "router and bound to the user name (implies --tls).")] = False,
        simulator: Annotated[bool, typer.Option("--simulator", help="Add the `simulator` user for charger-sim in "
                                                "sim mode (it may speak for every EV and drives the clock).")]
        = False,
        openadr: Annotated[bool, typer.Option("--openadr", help="Add the `openadr_ven` user for `evfleet openadr-ven` "
                                              "(it publishes the site's purchased curve; docs/openadr.md).")] = False,
        listen: Annotated[list[str] | None, typer.Option(help="Router endpoint (repeatable); default "
                                                         "tcp/0.0.0.0:7447, tls/0.0.0.0:7447 with --tls.")] = None,
        connect: Annotated[str | None, typer.Option(help="Endpoint the services connect to, written into the env "
                                                    "files (default tcp/127.0.0.1:PORT or tls/localhost:PORT).")]
        = None,
        hostname: Annotated[list[str] | None, typer.Option(help="Name or IP of the router in its certificate "
                                                           "(repeatable; default localhost, 127.0.0.1, router).")]
        = None,
        mount: Annotated[Path | None, typer.Option(help="Absolute path where the services and the router will see "
                                                   "--out (e.g. /etc/evfleet in containers); default --out.")]
        = None,
        force: Annotated[bool, typer.Option("--force", help="Regenerate an existing profile: new passwords and "
                                            "certificates, the same CA.")] = False,
    ) -> None:
        """Write a router config with user/password auth, access control per role and optional TLS/mTLS."""
        from services.cli.helpers import UserError

        for name in site:
            if not re.fullmatch(NAME_PATTERN, name):
                raise UserError(f"--site: {name!r}: letters, digits, '_', '.', '-' only (one key chunk)")
        if len(set(site)) != len(site):
            raise UserError("--site: a site is given twice")
        if not stations and not simulator:
            raise UserError("give --stations FILE (the stations and their EVs), --simulator, or both")
        if stations and len(stations) != len(site):
            raise UserError(f"--stations: one file per --site, in order ({len(site)} sites, {len(stations)} files)")
        try:
            tables = [load_stations(path) for path in stations] if stations else [StationsFile() for _ in site]
        except ValueError as exc:
            raise UserError(f"--stations: {exc}") from None
        if (out_dir / "router" / "router.json5").exists() and not force:
            raise UserError(f"--out: {out_dir} already holds a profile; --force regenerates every password "
                            "(and certificate; the CA in ca/ is kept)")
        opts = ProfileOptions(site=site[0], out=out_dir, stations=tables[0], tls=tls or mtls, mtls=mtls,
                              simulator=simulator, openadr=openadr, listen=list(listen or []), connect=connect,
                              hostnames=list(hostname or ["localhost", "127.0.0.1", "router"]), mount=mount,
                              more_sites=list(zip(site[1:], tables[1:], strict=True)))
        try:
            prof = write_profile(opts)
        except ValueError as exc:
            raise UserError(str(exc)) from None
        except OSError as exc:
            raise UserError(f"--out: {exc.filename or out_dir}: {exc.strerror or exc}") from None
        typer.echo(f"wrote {prof.router_config} (router; listens on {', '.join(prof.listen)})")
        for user, path in prof.env_files.items():
            typer.echo(f"wrote {path} ({prof.users[user]})")
        typer.echo(f"run: evfleet router --zenoh-config {prof.router_config}; then each service with its env "
                   f"file loaded (docs/security.md); clients connect to {prof.connect}")
