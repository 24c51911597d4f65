"""Zenoh plumbing shared by every service: sessions, key expressions, QoS, subscriptions.

Known traps of zenoh-python 1.x this module designs around:

- A process that exits without closing a session that has callback subscribers hangs: every
  session here is a context manager (`open_session`), closed in `finally`.
- A child forked after a session exists cannot use zenoh: services are separate processes
  started with `subprocess`, or threads.
- zenoh runs each callback in a Python thread of its own ("pyo3-closure"), a daemon one when the
  subscriber was declared from a daemon thread; it ends a few ms after its session closes. One still
  alive when the interpreter finalises is pthread_exit-ed through Rust frames and the process aborts
  ("FATAL: exception not rethrown"): at exit we wait for them (`wait_for_callback_threads`).
- Multicast scouting is off by default (it does not cross Docker networks and makes parallel
  tests find each other): endpoints are explicit, `tcp/127.0.0.1:PORT` locally.
- Statuses and commands go reliable with `CongestionControl.BLOCK`: DROP loses messages under
  load. Telemetry is for humans and uses DROP, so a slow monitor never stalls control.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import queue
import re
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, TypeVar

import numpy as np
import zenoh
from pydantic import BaseModel, ConfigDict, Field, SecretStr, field_validator, model_validator

from common.wire.fast import ROW_DECODERS, decode
from common.wire.guard import RateLimitedLog, Rejections, SourceGuard
from common.wire.messages import Message, MessageError, encode
from common.wire.rows import Rows

DEFAULT_PORT = 7447
ROOT = "evfleet"
T = TypeVar("T")  # what a queue holds (`sliced_get`)


# A site name: one key chunk of evfleet/<site>/… (also a user-name part in the secure profile).
SITE_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"

class BusConfig(BaseModel):
    """How a process joins the bus. Not part of the run's `Config` (its digest must not depend on ports).

    Security (docs/security.md): `username`/`password` authenticate to the router (zenoh usrpwd);
    `tls_root_ca` verifies the router's certificate on `tls/` endpoints; `tls_cert` + `tls_key` are
    this process's own certificate (a client's mTLS identity, a router's listening certificate).
    `zenoh_config_file` is a zenoh JSON5/JSON/YAML file used as the base (the router's ACL, its
    credentials dictionary, its TLS listener); the fields here are inserted on top of it, and an
    empty `connect`/`listen` then keeps the file's endpoints.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    site: str = Field(default="demo", pattern=SITE_PATTERN, description="Deployment name in every key.")
    mode: Literal["peer", "client", "router"] = "client"
    connect: tuple[str, ...] = Field(default=(f"tcp/127.0.0.1:{DEFAULT_PORT}",))
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    connect_timeout_ms: int = Field(
        default=-1, ge=-1, description="How long to wait for the router at start-up; -1 waits forever."
    )
    # ':' separates user and password in the router's dictionary file, so it cannot be in a name.
    username: str | None = Field(default=None, pattern=r"^[^:\s]{1,128}$", description="usrpwd user name.")
    password: SecretStr | None = Field(default=None, description="usrpwd password (never printed).")
    tls_root_ca: Path | None = Field(default=None, description="CA certificate (PEM) that signed the router's.")
    tls_cert: Path | None = Field(default=None, description="This process's certificate (PEM); with tls_key.")
    tls_key: Path | None = Field(default=None, description="The private key (PEM) of tls_cert.")
    zenoh_config_file: Path | None = Field(default=None, description="A zenoh config file to start from.")

    @field_validator("tls_root_ca", "tls_cert", "tls_key", "zenoh_config_file")
    @classmethod
    def _file_exists(cls, path: Path | None) -> Path | None:
        # Checked here, not left to zenoh: a client that cannot read its CA would retry the router
        # forever (connect_timeout_ms -1) without saying why.
        if path is not None and not path.is_file():
            raise ValueError(f"no such file {path}")
        return path

    @model_validator(mode="after")
    def _pairs(self) -> BusConfig:
        if (self.username is None) != (self.password is None):
            raise ValueError("a user name needs a password and a password needs a user name")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("a TLS certificate needs its private key and a key needs its certificate")
        return self

    @staticmethod
    def one_line(exc: BaseException) -> str:
        """A zenoh error as one line, without its Rust source locations."""
        text = re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(exc))
        return " ".join(text.split()) or type(exc).__name__

    def zenoh_config(self) -> zenoh.Config:
        """The zenoh configuration; a base file or value zenoh refuses raises a one-line ValueError."""
        base = self.zenoh_config_file
        try:
            conf = zenoh.Config.from_file(str(base)) if base is not None else zenoh.Config()
        except zenoh.ZError as exc:
            raise ValueError(f"{base}: {self.one_line(exc)}") from None

        def put(key: str, value: object) -> None:
            try:
                conf.insert_json5(key, json.dumps(value))
            except zenoh.ZError as exc:
                raise ValueError(f"{key}: {self.one_line(exc)}") from None

        put("mode", self.mode)
        if self.connect or base is None:
            put("connect/endpoints", list(self.connect))
        if self.listen or base is None:
            put("listen/endpoints", list(self.listen))
        put("scouting/multicast/enabled", self.multicast_scouting)
        if self.mode != "router":
            put("connect/timeout_ms", self.connect_timeout_ms)
        if self.username is not None and self.password is not None:
            put("transport/auth/usrpwd/user", self.username)
            put("transport/auth/usrpwd/password", self.password.get_secret_value())
        tls = "transport/link/tls/"
        if self.tls_root_ca is not None:
            put(tls + "root_ca_certificate", str(self.tls_root_ca))
        if self.tls_cert is not None and self.tls_key is not None:
            if self.mode != "router":
                # A client presents its certificate only with enable_mtls (verified with zenoh 1.10).
                put(tls + "connect_certificate", str(self.tls_cert))
                put(tls + "connect_private_key", str(self.tls_key))
                put(tls + "enable_mtls", True)
            if self.mode != "client":
                put(tls + "listen_certificate", str(self.tls_cert))
                put(tls + "listen_private_key", str(self.tls_key))
        return conf


def router_config(listen: str, site: str = "demo", zenoh_config_file: Path | None = None) -> BusConfig:
    return BusConfig(site=site, mode="router", connect=(), listen=(listen,), zenoh_config_file=zenoh_config_file)


def free_port() -> int:
    """A TCP port free on loopback now (tests and `evfleet up` pick one so runs never collide)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# No wait here blocks longer than WAKE_S at a time: the kernel may hand SIGTERM to one of zenoh's threads, and
# Python runs its handler in the main thread only once that wakes (an untimed wait sleeps through the signal).
WAKE_S = 0.2


def sliced_get(q: queue.Queue[T], timeout: float | None = None) -> T:
    """`q.get(timeout=timeout)` (None: no limit), woken every WAKE_S so that a signal's handler can run."""
    deadline = None if timeout is None else time.monotonic() + timeout
    while True:
        left = WAKE_S if deadline is None else min(WAKE_S, deadline - time.monotonic())
        try:
            return q.get(timeout=max(0.0, left))
        except queue.Empty:
            if deadline is not None and time.monotonic() >= deadline:
                raise


CALLBACK_THREAD = "(pyo3-closure)"  # in the name of the thread zenoh-python runs a callback in
_exit_hook: list[bool] = []


def callback_threads() -> list[threading.Thread]:
    """zenoh's callback threads alive now (one per callback subscriber, ending once its session is closed)."""
    return [t for t in threading.enumerate() if CALLBACK_THREAD in t.name and t is not threading.current_thread()]


def wait_for_callback_threads(timeout_s: float = 2.0) -> int:
    """Join zenoh's callback threads for at most `timeout_s` in all; returns how many are still alive.

    Registered at exit by `open_session`: after the last session closes, its callback threads still
    take a few ms to end, and a daemon one the interpreter finalises under aborts the process."""
    deadline = time.monotonic() + timeout_s
    for t in callback_threads():
        t.join(max(0.0, deadline - time.monotonic()))
    return len(callback_threads())


@contextlib.contextmanager
def open_session(bus: BusConfig) -> Iterator[zenoh.Session]:
    """A zenoh session that is always closed, however the block ends.

    When zenoh cannot open it — no router within `connect_timeout_ms` (a refused password or
    client certificate looks the same: zenoh retries, then times out), a TLS file it cannot use,
    a port in use — raises `BusTimeoutError` with one line, which the services print and exit 1.

    Waiting forever (`connect_timeout_ms` -1) is done in bounded attempts: a signal handler
    cannot run while zenoh.open blocks in Rust, so one unbounded open ignored SIGTERM (docker
    stop) and said nothing while a wrong password kept it out. Between attempts SIGTERM is
    handled and, once, a line says what we wait for.
    """
    if not _exit_hook:  # atexit runs after the non-daemon threads are joined, before finalisation
        _exit_hook.append(True)
        atexit.register(wait_for_callback_threads)
    forever = bus.mode != "router" and bus.connect_timeout_ms == -1
    attempt = bus.model_copy(update={"connect_timeout_ms": 2000}) if forever else bus
    warned = False
    while True:
        try:
            session = zenoh.open(attempt.zenoh_config())
            break
        except zenoh.ZError as exc:
            reason = BusConfig.one_line(exc)
            if not (forever and "Timeout" in reason):
                raise BusTimeoutError(f"cannot open the zenoh session: {reason}") from None
            if not warned:
                warned = True
                print(f"evfleet: waiting for the router at {', '.join(bus.connect)} (a refused user name, "
                      "password or client certificate also looks like this)", file=sys.stderr, flush=True)
    try:
        yield session
    finally:
        session.close()


def undeclare_all(*entities: object) -> None:
    """Undeclare what a service declared, at its end: each entity, None or a list of them (tokens, subscribers)."""
    for e in entities:
        if e is None:
            continue
        if isinstance(e, list | tuple):
            undeclare_all(*e)
        else:
            e.undeclare()  # type: ignore[attr-defined]


def settle_heap() -> None:
    """For a service about to enter its loop: what it has built so far (imports, models, configuration) is kept
    out of the garbage collector's walks from now on (`gc.freeze`). A step of 10,000 per-EV messages makes enough
    short-lived objects to start a full collection every few steps, which otherwise walks the whole heap again."""
    import gc

    gc.collect()
    gc.freeze()


# -- key expressions (docs/design.md §8) ---------------------------------------------------------


@dataclass(frozen=True)
class Keys:
    """Every key expression of a site, in one place."""

    site: str = "demo"

    @property
    def base(self) -> str:
        return f"{ROOT}/{self.site}"

    def status(self, ev_id: str) -> str:
        return f"{self.base}/ev/{ev_id}/status"

    @property
    def all_status(self) -> str:
        return f"{self.base}/ev/*/status"

    def pv(self, feed_id: str) -> str:
        return f"{self.base}/pv/{feed_id}"

    @property
    def all_pv(self) -> str:
        return f"{self.base}/pv/*"

    def cmd(self, ev_id: str) -> str:
        return f"{self.base}/cmd/{ev_id}"

    @property
    def all_cmd(self) -> str:
        return f"{self.base}/cmd/*"

    def gateway_status(self, gateway_id: str) -> str:
        """Batched statuses of a gateway (`EVStatusBatch`)."""
        return f"{self.base}/gateway/{gateway_id}/status"

    @property
    def all_gateway_status(self) -> str:
        return f"{self.base}/gateway/*/status"

    def gateway_cmd(self, gateway_id: str) -> str:
        """Batched commands to a gateway (`ChargeCommandBatch`)."""
        return f"{self.base}/gateway/{gateway_id}/cmd"

    @property
    def telemetry(self) -> str:
        return f"{self.base}/telemetry"

    @property
    def reference(self) -> str:
        """The purchased curve (`ReferenceSchedule`), from the operator or a reference feed; also its queryable."""
        return f"{self.base}/reference"

    @property
    def clock(self) -> str:
        return f"{self.base}/clock"

    @property
    def ack(self) -> str:
        """Aggregator → simulator (sim mode): the commands of a tick are out."""
        return f"{self.base}/clock/ack"

    def alive(self, service: str) -> str:
        """Liveliness token of a running service (lockstep start waits for them)."""
        return f"{self.base}/alive/{service}"

    def station_alive(self, source_id: str) -> str:
        """Liveliness token of a station or gateway: `source_id` is the `station_id` of its per-EV
        statuses, or the `gateway_id` of its batches. Its EVs count as unavailable once it is gone."""
        return f"{self.base}/alive/station/{source_id}"

    @property
    def all_station_alive(self) -> str:
        return f"{self.base}/alive/station/*"


def rows_on_own_keys(rows: Rows, rejected: Rejections, what: str) -> Rows:
    """The rows published under their own EV's key (`ev_id_of`); the others counted as `key_mismatch`
    (`what`: "a status of", "a command for")."""
    mismatch = [ev_id_of(k) != e for k, e in zip(rows.keys, rows.ev_id, strict=True)]  # type: ignore[attr-defined]
    if not any(mismatch):
        return rows
    for k, e, bad in zip(rows.keys, rows.ev_id, mismatch, strict=True):  # type: ignore[attr-defined]
        if bad:
            rejected.add("key_mismatch", source=k, detail=f"{what} {e}")
    return rows.take(~np.array(mismatch))


def ev_id_of(key: str) -> str:
    """The `<ev_id>` chunk of `…/ev/<ev_id>/status` or `…/cmd/<ev_id>`."""
    parts = key.split("/")
    return parts[3]


# -- publishing ----------------------------------------------------------------------------
#
# Two styles, both used (docs/security.md): `put` (session.put) hands every message to the router,
# which knows every subscriber; a declared publisher (`publisher`, zenoh's advice for a key published
# again and again) first asks the router which subscribers match it and, once answered, sends only
# while it knows of one. Until the answer it sends everything (measured, zenoh 1.10.2), and it hears
# of later subscribers through the router, ahead of anything the router forwards it afterwards
# (declarations travel at a priority no lower than data, in order). So a message that is causally
# after a subscription — the lockstep's ticks, acks and PV samples all are: every service subscribes
# before it declares its liveliness token, and nobody talks to it before seeing that token — is
# never dropped for want of matching, and `evfleet up` stays exact. What a declared publisher does
# lose is a message sent while a subscriber is still joining, concurrent with it; `wait_matching`
# is for a caller that must know someone listens (tests).
#
# Per-EV statuses and commands stay on `put`: one key per EV (10,000 in the benchmarks) would mean
# one declared publisher each, and one more subscriber declaration per EV for the router to send.

RELIABLE = dict(congestion_control=zenoh.CongestionControl.BLOCK)
BEST_EFFORT = dict(congestion_control=zenoh.CongestionControl.DROP)


class Stream:
    """A declared publisher on one key (`publisher`): telemetry, ticks, acks, PV samples, gateway batches."""

    def __init__(self, session: zenoh.Session, key: str, reliable: bool = True) -> None:
        # BLOCK: the protocol's messages are never dropped under load. DROP for telemetry: a slow
        # monitor never stalls control.
        qos = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
        self.key = key
        self._pub = session.declare_publisher(
            key, congestion_control=qos, reliability=zenoh.Reliability.RELIABLE if reliable else None)

    def put(self, payload: bytes | Message) -> None:
        self._pub.put(encode(payload) if isinstance(payload, Message) else payload)

    @property
    def matching(self) -> bool:
        """Whether this publisher knows of a matching subscriber now (zenoh's matching status)."""
        return bool(self._pub.matching_status.matching)

    def wait_matching(self, timeout_s: float) -> bool:
        """Block until a matching subscriber is known, at most `timeout_s`; whether one is."""
        deadline = time.monotonic() + timeout_s
        while not self.matching:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)
        return True

    def undeclare(self) -> None:
        self._pub.undeclare()


def publisher(session: zenoh.Session, key: str, reliable: bool = True) -> Stream:
    """A declared publisher for a steady stream on `key` (declare it at start-up, before the liveliness token)."""
    return Stream(session, key, reliable)


class Streams:
    """Declared publishers by key, each declared on its key's first message and kept (one per gateway)."""

    def __init__(self, session: zenoh.Session, reliable: bool = True) -> None:
        self.session, self.reliable = session, reliable
        self.by_key: dict[str, Stream] = {}

    def put(self, key: str, payload: bytes | Message) -> None:
        stream = self.by_key.get(key)
        if stream is None:
            stream = self.by_key[key] = publisher(self.session, key, self.reliable)
        stream.put(payload)

    def undeclare(self) -> None:
        for stream in self.by_key.values():
            stream.undeclare()
        self.by_key.clear()


def put(session: zenoh.Session, key: str, payload: bytes | Message) -> None:
    """Publish one message reliably (BLOCK) through the router: the per-EV statuses and commands."""
    # Not a declared publisher per EV key: cheaper per put, but zenoh's declaration cost grows with the publishers
    # already declared (benchmarks/bench_put.py: 10,000 take 8-10 s, the last thousand 16-25x the first).
    data = encode(payload) if isinstance(payload, Message) else payload
    session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)


# -- receiving -----------------------------------------------------------------------------


# Per-EV streams (a status or a command per EV and step) are not handed to Python one sample at a time on
# zenoh's callback thread: each sample would take the GIL from the loop and wake it. Measured on 10,000 statuses
# (benchmarks/bench_inbox.py, 2 cores): 32–41 µs of CPU a status that way, 19–20 drained from a channel by the
# loop, 15–17 with a drain's statuses checked as columns (`StatusRows`), 0.42–0.47x; under a busy loop the gap is wider.
# With the typed msgspec decoders (common/wire/fast.py) the rows path took 3.6–4.1 µs against 5.6–7.2 before, in
# paired runs of 2026-12-24, of which ~2.1–2.5 µs is zenoh's receiving (a drain that decodes nothing).
# They wait in a zenoh FIFO channel, outside Python, until the loop drains it. The channel is bounded so that a
# flood cannot take the memory; when it is full zenoh holds the sender back (reliable, BLOCK), nothing is lost.
BULK_CAPACITY = 1 << 20  # samples: 100 steps of a 10,000-EV site's statuses
# How long the loop's wait on the other subscriptions lasts before it looks at the channels: 2 ms while they
# carry traffic, 50 ms once they have been quiet for a second, so that idle channels (a site of columnar gateways)
# do not wake every service 500 times a second: an idle inbox's loop used 2.4–2.9 % of a core, 0.4 % so, and
# bench_mesh --batch (10 sites, 20 such loops) went from portfolio p50 0.35–0.46 s to 0.28–0.30 s in paired runs.
BULK_POLL_S = 0.002
BULK_POLL_IDLE_S = 0.05
BULK_QUIET_S = 1.0
ROWS = "_rows"  # the tag suffix of a `StatusRows` item: `status` → `status_rows`


class Inbox:
    """Samples of several subscriptions, admitted and decoded, handed out in one order (`get`).

    Every sample passes `common.wire.guard` (flood cap per source, decode, per-source `seq` order);
    a rejected one is counted by reason in `rejected` and logged at a bounded rate, never raised
    into zenoh's thread. Low-rate subscriptions (ticks, PV, references, batches) are admitted in
    zenoh's thread into an unbounded queue (zenoh never blocks on us); the per-EV streams
    (`subscribe(..., bulk=True)`) are drained from zenoh channels by the loop itself, in `get`.
    `rejected` may be shared with the loop's own checks (the aggregator's telemetry carries one
    count for all): the inbox gives it its log, so what the loop rejects is logged the same way.
    """

    def __init__(self, name: str = "evfleet", rejected: Rejections | None = None,
                 guard: SourceGuard | None = None, log: RateLimitedLog | None = None,
                 step_s: float | None = None, skew_s: float | None = None, rows: bool = True) -> None:
        """`skew_s`: the tolerated clock skew (`Config.clock_skew_s`); `step_s` (sim mode): messages are
        stamped a step ahead of the last tick served; `rows`: per-EV messages drained together come as `Rows`
        (False: one by one, as a benchmark's baseline)."""
        # SimpleQueue (C): a site of per-EV gateways puts ~25,000 samples through here per control step, and
        # queue.Queue's lock and condition cost more than the decode itself (profiled: 3.5 µs a put and get).
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.rejected = rejected if rejected is not None else Rejections()
        self.guard = guard or SourceGuard()
        if skew_s is not None:
            self.guard.horizon_s = skew_s
        if step_s is not None:  # sim mode: a message may be stamped a step or two ahead of the last tick
            self.guard.horizon_s = max(self.guard.horizon_s, 2 * step_s)
            self.guard.lead_s = step_s
        # One log for every rejection the counts see: ours here, and the loop's own checks counted
        # into the same `rejected` (a status under another EV's key is the loop's to find).
        self.log = log or self.rejected.log or RateLimitedLog(name)
        self.rejected.log = self.log
        self.accepted = 0
        self.name = name
        # Per source, the seq of a message applied from a recovery query's reply: its copy on the subscription,
        # when it comes after, is the same message once more, not a rejection (`recovered`).
        self._echo: dict[str, int] = {}
        self._sim_gone = False  # sim mode: the simulator's token went away (`on_simulator`)
        self._bulk: list[tuple[zenoh.Subscriber, type[Message] | tuple[type[Message], ...], str]] = []
        self._ready: deque[tuple[str, str, Message]] = deque()  # drained from the channels, admitted
        self._traffic_at = -BULK_QUIET_S  # monotonic time the channels last had something
        self.rows = rows

    def reject(self, reason: str, source: str, detail: str) -> None:
        """Count and log one rejected sample (a reply of a recovery query too)."""
        self.rejected.add(reason, 1, source, detail)

    def recovered(self, source: str, seq: int) -> None:
        """A message of `source` was applied from a recovery query's reply: its copy on the subscription, should
        it still come, is dropped without counting it as a duplicate (a loaded machine delivers it late)."""
        self._echo[source] = seq

    def _echoed(self, source: str, seq: int, reason: str) -> bool:
        if reason == "duplicate" and self._echo.get(source) == seq:
            del self._echo[source]
            return True
        return False

    def admit(self, key: str, data: bytes, model: type[Message] | tuple[type[Message], ...]) -> Message | None:
        """The decoded message, or None when rejected (counted and logged)."""
        if not self.guard.count(key):
            self._reject_raw_flood(key)
            return None
        return self._admit_counted(key, data, model)

    def _reject_raw_flood(self, key: str) -> None:
        # Counted and logged without decoding: a flood must stay cheap.
        self.reject("flood", key, f"more than {self.guard.raw_limit} samples in one step")

    def _admit_counted(self, key: str, data: bytes, model: type[Message] | tuple[type[Message], ...]) -> Message | None:
        try:
            msg = decode(data, model)
        except MessageError as exc:
            self.reject(exc.reason, key, str(exc))
            return None
        if not self._in_order(key, msg.seq, msg.time):
            return None
        self.accepted += 1
        return msg

    def _in_order(self, key: str, seq: int, t: float) -> bool:
        """The order check and the flood cap of one decoded message; a rejection is counted and logged."""
        reason = self.guard.order(key, seq, t)
        if reason is not None:
            if not self._echoed(key, seq, reason):
                self.reject(reason, key, self._order_detail(seq, t))
            return False
        if not self.guard.count_valid(key):
            self.reject("flood", key, self._flood_detail())
            return False
        return True

    @staticmethod
    def _order_detail(seq: int, t: float) -> str:
        return f"seq {seq} at time {t:.0f}"

    def _flood_detail(self) -> str:
        return f"more than {self.guard.flood_limit} messages in one step"

    def admit_rows(self, keys: list[str], datas: list[bytes], tag: str, model: type[Message]) -> None:
        """Per-EV messages received together, admitted as `Rows` (one item `<tag>_rows` in `_ready`) when all of
        them pass `ROW_DECODERS[model]`; otherwise one by one, as `admit` does (the same counts either way)."""
        counted = self.guard.count_many(keys)
        rows = ROW_DECODERS[model](keys, datas) if all(counted) else None
        if rows is None:
            for key, data, ok in zip(keys, datas, counted, strict=True):
                if not ok:
                    self._reject_raw_flood(key)
                elif (msg := self._admit_counted(key, data, model)) is not None:
                    self._ready.append((tag, key, msg))
            return
        times = rows.time.tolist()
        reasons = self.guard.admit_many(keys, rows.seq, times)
        bad = [i for i, r in enumerate(reasons) if r is not None]
        for i in bad:
            r = reasons[i]
            if not self._echoed(keys[i], int(rows.seq[i]), r):
                self.reject(r, keys[i], self._flood_detail() if r == "flood" else
                            self._order_detail(rows.seq[i], times[i]))
        n = len(keys) - len(bad)
        self.accepted += n
        if n:
            self._ready.append((tag + ROWS, "", rows if not bad else rows.take(np.array([r is None for r in reasons]))))

    def handler(self, model: type[Message] | tuple[type[Message], ...], tag: str) -> Callable[[zenoh.Sample], None]:
        admit, put = self.admit, self.q.put

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            msg = admit(key, sample.payload.to_bytes(), model)
            if msg is not None:
                put((tag, key, msg))

        return on_sample

    def add_channel(self, sub: zenoh.Subscriber, model: type[Message] | tuple[type[Message], ...], tag: str) -> None:
        """A subscription declared with a zenoh channel handler, drained in `get` (`subscribe(..., bulk=True)`)."""
        self._bulk.append((sub, model, tag))

    def _drain(self) -> bool:
        """Admit everything waiting in the channels into `_ready`; whether anything was there.

        Per-EV statuses come out as `StatusRows` (tag `<tag>_rows`, key "") when there are several and all
        are valid; anything else as one item per message."""
        admit, ready, got = self.admit, self._ready.append, False
        for sub, model, tag in self._bulk:
            recv = sub.try_recv
            samples = []
            while (sample := recv()) is not None:
                samples.append(sample)
            if not samples:
                continue
            got = True
            self._traffic_at = time.monotonic()
            if self.rows and len(samples) > 1 and model in ROW_DECODERS:
                self.admit_rows([str(x.key_expr) for x in samples], [x.payload.to_bytes() for x in samples], tag,
                                model)  # type: ignore[arg-type]
                continue
            for sample in samples:
                key = str(sample.key_expr)
                msg = admit(key, sample.payload.to_bytes(), model)
                if msg is not None:
                    ready((tag, key, msg))
        return got

    def get(self, timeout: float | None = None) -> tuple[str, str, Message]:
        """The next (tag, key, message); raises `queue.Empty` after `timeout` seconds.

        What the channels hold goes first (the per-EV messages of a step come before its tick or
        ack, as they were sent)."""
        if not self._bulk:
            return sliced_get(self.q, timeout)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._ready or self._drain():
                if self._ready:
                    return self._ready.popleft()
                continue  # drained, all rejected
            now = time.monotonic()
            wait = BULK_POLL_S if now - self._traffic_at < BULK_QUIET_S else BULK_POLL_IDLE_S
            if deadline is not None:
                wait = min(wait, deadline - now)
            try:
                return self.q.get(timeout=max(0.0, wait))
            except queue.Empty:
                if deadline is not None and time.monotonic() >= deadline and not self._drain() and not self._ready:
                    raise

    def get_nowait(self) -> tuple[str, str, Message]:
        """The next (tag, key, message) already received; raises `queue.Empty` when there is none."""
        if self._bulk and (self._ready or self._drain()) and self._ready:
            return self._ready.popleft()
        return self.q.get_nowait()

    def on_simulator(self, name: str, up: bool, at: float) -> None:
        """A `LivelinessWatch` callback (sim mode): when the simulator's token comes back after it was gone, its
        clock is taken as it now is (`SourceGuard.resync`), as a service started then would."""
        if name != "charger_sim":
            return
        if not up:
            self._sim_gone = True
        elif self._sim_gone:
            self._sim_gone = False
            self.guard.resync()
            print(f"{self.name}: the simulator is back; following its clock from here", file=sys.stderr, flush=True)

    def new_window(self, now: float | None = None) -> None:
        """The loop's step: flood quotas start again; `now` (epoch s, simulated in sim mode) bounds how
        far ahead a message may be stamped."""
        self.guard.new_window()
        if now is not None:
            self.guard.now = now


def subscribe(session: zenoh.Session, key: str, inbox: Inbox, model: type[Message] | tuple[type[Message], ...],
              tag: str, bulk: bool = False) -> zenoh.Subscriber:
    """Deliver `key`'s samples, admitted as `model`, to `inbox` under `tag`. `bulk`: a per-EV stream (thousands
    of samples a step), kept in a zenoh channel until the inbox's loop drains it (see `BULK_CAPACITY`)."""
    if not bulk:
        return session.declare_subscriber(key, inbox.handler(model, tag))
    sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(BULK_CAPACITY))
    inbox.add_channel(sub, model, tag)
    return sub


class BusTimeoutError(TimeoutError):
    """A lockstep peer did not answer in time."""


def wait_alive(session: zenoh.Session, keys: Keys, services: list[str], timeout_s: float) -> None:
    """Block until every named service holds its liveliness token (they subscribe before declaring it)."""
    seen: queue.Queue[str] = queue.Queue()

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            seen.put(str(sample.key_expr).rsplit("/", 1)[-1])

    missing = set(services)
    with session.liveliness().declare_subscriber(f"{keys.base}/alive/*", on_token, history=True):
        deadline = time.monotonic() + timeout_s
        while missing:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BusTimeoutError(f"services not on the bus after {timeout_s:g} s: {', '.join(sorted(missing))}")
            try:
                missing.discard(seen.get(timeout=left))
            except queue.Empty:
                continue


class LivelinessWatch:
    """Which liveliness tokens under a key expression are up now, and since when each went down.

    Callbacks run on zenoh's threads; reads are lock-free snapshots. `history=True` so tokens
    declared before we subscribed are seen.
    """

    def __init__(self, session: zenoh.Session, key_expr: str, clock: Callable[[], float] | None = None,
                 on_change: Callable[[str, bool, float], None] | None = None) -> None:
        import threading
        self._clock = clock or time.monotonic
        self._on_change = on_change  # (name, up, when): for a tracker of its own (presence's grace)
        self._lock = threading.Lock()
        self.up: set[str] = set()
        self.down_since: dict[str, float] = {}  # last chunk of the token key → when it dropped
        self.changes = 0
        self._sub = session.liveliness().declare_subscriber(key_expr, self._on_token, history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        up = sample.kind == zenoh.SampleKind.PUT
        at = self._clock()
        with self._lock:
            self.changes += 1
            if up:
                self.up = self.up | {name}
                self.down_since.pop(name, None)
            else:
                self.up = self.up - {name}
                self.down_since[name] = at
        if self._on_change is not None:
            self._on_change(name, up, at)

    def alive(self, name: str) -> bool:
        return name in self.up

    def undeclare(self) -> None:
        self._sub.undeclare()
