"""Zenoh plumbing shared by every service: sessions, key expressions, QoS, subscriptions.

Known traps of zenoh-python 1.x this module designs around:

- A process that exits without closing a session that has callback subscribers hangs: every
  session here is a context manager (`open_session`), closed in `finally`.
- A child forked after a session exists cannot use zenoh: services are separate processes
  started with `subprocess`, or threads.
- Multicast scouting is off by default (it does not cross Docker networks and makes parallel
  tests find each other): endpoints are explicit, `tcp/127.0.0.1:PORT` locally.
- Statuses and commands go reliable with `CongestionControl.BLOCK`: DROP loses messages under
  load. Telemetry is for humans and uses DROP, so a slow monitor never stalls control.
"""

from __future__ import annotations

import contextlib
import json
import queue
import socket
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field

from common.messages import Message, MessageError, decode, encode

DEFAULT_PORT = 7447
ROOT = "evfleet"


class BusConfig(BaseModel):
    """How a process joins the bus. Not part of the run's `Config` (its digest must not depend on ports)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    site: str = Field(default="demo", pattern=r"^[A-Za-z0-9_.-]{1,64}$", description="Deployment name in every key.")
    mode: Literal["peer", "client", "router"] = "client"
    connect: tuple[str, ...] = Field(default=(f"tcp/127.0.0.1:{DEFAULT_PORT}",))
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    connect_timeout_ms: int = Field(
        default=-1, ge=-1, description="How long to wait for the router at start-up; -1 waits forever."
    )

    def zenoh_config(self) -> zenoh.Config:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        if self.mode != "router":
            conf.insert_json5("connect/timeout_ms", json.dumps(self.connect_timeout_ms))
        return conf


def router_config(listen: str, site: str = "demo") -> BusConfig:
    return BusConfig(site=site, mode="router", connect=(), listen=(listen,))


def free_port() -> int:
    """A TCP port free on loopback now (tests and `evfleet up` pick one so runs never collide)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def open_session(bus: BusConfig) -> Iterator[zenoh.Session]:
    """A zenoh session that is always closed, however the block ends."""
    session = zenoh.open(bus.zenoh_config())
    try:
        yield session
    finally:
        session.close()


# -- key expressions (DESIGN.md §8) ---------------------------------------------------------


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


def ev_id_of(key: str) -> str:
    """The `<ev_id>` chunk of `…/ev/<ev_id>/status` or `…/cmd/<ev_id>`."""
    parts = key.split("/")
    return parts[3]


# -- publishing ----------------------------------------------------------------------------

RELIABLE = dict(congestion_control=zenoh.CongestionControl.BLOCK)
BEST_EFFORT = dict(congestion_control=zenoh.CongestionControl.DROP)


def publisher(session: zenoh.Session, key: str, reliable: bool = True) -> zenoh.Publisher:
    qos = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
    return session.declare_publisher(
        key, congestion_control=qos, reliability=zenoh.Reliability.RELIABLE if reliable else None
    )


def put(session: zenoh.Session, key: str, payload: bytes | Message) -> None:
    """Publish one message reliably (BLOCK): the statuses and commands path."""
    data = encode(payload) if isinstance(payload, Message) else payload
    session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)


class Sequencer:
    """`seq` per publisher: increasing from 0."""

    def __init__(self) -> None:
        self._n = -1

    def __call__(self) -> int:
        self._n += 1
        return self._n


# -- receiving -----------------------------------------------------------------------------


@dataclass
class Inbox:
    """Samples of several subscriptions, decoded, in one unbounded queue (zenoh never blocks on us).

    Undecodable payloads are counted by reason in `rejected`, never raised into zenoh's thread.
    """

    q: queue.Queue = field(default_factory=queue.Queue)
    rejected: dict[str, int] = field(default_factory=dict)

    def handler(self, model: type[Message] | tuple[type[Message], ...], tag: str) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), model)
            except MessageError as exc:
                self.rejected[exc.reason] = self.rejected.get(exc.reason, 0) + 1
                return
            self.q.put((tag, str(sample.key_expr), msg))

        return on_sample

    def get(self, timeout: float | None = None) -> tuple[str, str, Message]:
        """The next (tag, key, message); raises `queue.Empty` after `timeout` seconds."""
        return self.q.get(timeout=timeout)


def subscribe(session: zenoh.Session, key: str, inbox: Inbox, model: type[Message] | tuple[type[Message], ...],
              tag: str) -> zenoh.Subscriber:
    return session.declare_subscriber(key, inbox.handler(model, tag))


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
        import time

        deadline = time.monotonic() + timeout_s
        while missing:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BusTimeoutError(f"services not on the bus after {timeout_s:g} s: {', '.join(sorted(missing))}")
            try:
                missing.discard(seen.get(timeout=left))
            except queue.Empty:
                continue
