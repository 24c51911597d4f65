"""The OCPP gateway: a CSMS (WebSocket server, the `ocpp` package) for 2.0.1 and 1.6J stations, bridged to the bus.

Stations connect at `ws://HOST:PORT/<station_id>` with subprotocol `ocpp2.0.1` or `ocpp1.6` (both offered:
2.0.1). What they tell becomes one `EVStatusColumns` per batch on `gateway/<gateway_id>/status`; the
aggregator's `ChargeCommandColumns` on `gateway/<gateway_id>/cmd` become TxProfiles (site.py and v16.py have
the mapping; docs/ocpp.md the contract). One `StationLink` per WebSocket: its framing checks, rate limit and
refusal counting are shared, `Link201` and `Link16` hold each version's handlers and requests; everything
else (the site, the batches, presence, the lockstep, the profiles' send-only-changes) is the same code.

Two ways to run:

- live (default): a batch when something changed, at most every `batch_s`, and every EV at least every
  `full_batch_s`; commands are sent as they come.
- lockstep (`--lockstep`, `evfleet up --stations ocpp`): the simulator's tick is the batch's instant. On
  `Tick k` (the simulated stations have sent, and had answered, every OCPP message of step k) the gateway
  publishes its one batch stamped with the tick's time — the tick counts 1 status message. The
  aggregator's ack of step k counts its commands; once they have all arrived the gateway sends the
  SetChargingProfiles, waits for every answer, and only then acks step k itself on
  `clock/ack/<gateway_id>` with the same count, which is what the simulator waits for before it charges.

Each connected station holds a liveliness token `alive/station/<station_id>` and the gateway one of its own
(`alive/station/<gateway_id>`: its batches' source). A station whose WebSocket stays gone past
`presence_grace_s` has its EVs reported unplugged; one back within its transaction resumes. The gateway
answers the aggregator's recovery query on its status key with the batch it last published.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import logging
import ssl
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from http import HTTPStatus
from typing import ClassVar
from urllib.parse import urlsplit

import websockets
import zenoh
from ocpp import v16, v201
from ocpp.charge_point import ChargePoint
from ocpp.exceptions import OCPPError
from ocpp.routing import after, on
from ocpp.v16 import call as call16
from ocpp.v16 import call_result as result16
from ocpp.v16.enums import Action as Action16
from ocpp.v201 import call, call_result
from ocpp.v201.enums import Action
from websockets.asyncio.server import ServerConnection, serve

from common.wire.bus import BusConfig, Inbox, Keys, open_session, publisher, put
from common.wire.columns import ChargeCommandColumns
from common.wire.guard import RateLimitedLog, Rejections
from common.wire.messages import ChargeCommandBatch, Tick, pack
from services.ocpp_gateway import v16 as ocpp16
from services.ocpp_gateway.config import CredentialsFile, GatewayConfig
from services.ocpp_gateway.site import Evse, RefusedError, Site, Station, format_time, tx_payload

SUBPROTOCOL = "ocpp2.0.1"
SUBPROTOCOL_16 = "ocpp1.6"
SUBPROTOCOLS = (SUBPROTOCOL, SUBPROTOCOL_16)  # the server's order: a station offering both speaks 2.0.1
SERVICE = "ocpp_gateway"
log = logging.getLogger("evfleet.ocpp")


def relay_ack_key(keys: Keys, gateway_id: str) -> str:
    """Lockstep: the gateway's own ack of a step, once every SetChargingProfile of it has been answered."""
    return f"{keys.ack}/{gateway_id}"


@dataclass
class GatewayOptions:
    listen: str = "ws://127.0.0.1:9000"
    lockstep: bool = False
    quiet: bool = False
    # For tests and the benchmark: called with (what, detail) at the gateway's notable moments.
    on_event: Callable[[str, object], None] | None = None


@dataclass
class Counters:
    """What the gateway did; printed at the end, `--stats` writes them."""

    ocpp_in: int = 0
    batches: int = 0
    commands: int = 0
    profiles_sent: int = 0
    profiles_unchanged: int = 0
    profiles_failed: dict[str, int] = field(default_factory=dict)
    connections: int = 0
    refused_connections: dict[str, int] = field(default_factory=dict)
    # What stations answered no to (a refused profile, a CALLERROR, a timeout …): station → reason → count.
    station_refusals: dict[str, dict[str, int]] = field(default_factory=dict)

    def bump(self, table: dict[str, int], key: str, n: int = 1) -> None:
        table[key] = table.get(key, 0) + n


class _CallError(OCPPError):
    def __init__(self, code: str, description: str) -> None:
        super().__init__(description, {})
        self.code = code


def parse_listen(url: str) -> tuple[str, int, bool]:
    """`ws://HOST:PORT` (or wss://) → host, port, TLS; ValueError with one line otherwise."""
    parts = urlsplit(url)
    if parts.scheme not in ("ws", "wss") or not parts.hostname or parts.port is None:
        raise ValueError(f"{url!r} is not ws://HOST:PORT or wss://HOST:PORT")
    if parts.path not in ("", "/"):
        raise ValueError(f"{url!r}: no path (stations connect at …/<station_id>)")
    return parts.hostname, parts.port, parts.scheme == "wss"


class Bucket:
    """A token bucket: `rate` per second sustained, `burst` at once (a station's OCPP messages)."""

    def __init__(self, rate: float, burst: int) -> None:
        self.rate, self.burst = rate, float(burst)
        self.tokens, self.at = float(burst), time.monotonic()

    def take(self) -> bool:
        now = time.monotonic()
        self.tokens = min(self.burst, self.tokens + (now - self.at) * self.rate)
        self.at = now
        if self.tokens < 1:
            return False
        self.tokens -= 1
        return True


class StationLink(ChargePoint):
    """One station's WebSocket, as the `ocpp` package's ChargePoint: what both versions share (framing, rate
    limit, refusals counted); `Link201` and `Link16` add each version's handlers and requests."""

    version = "?"
    codes: ClassVar[dict[str, str]] = {}  # CALLERROR codes as this version spells them

    def __init__(self, gw: Gateway, st: Station, ws: ServerConnection) -> None:
        super().__init__(st.id, ws, response_timeout=gw.config.response_timeout_s)
        self.gw, self.st = gw, st
        # In lockstep the simulator's acks pace the (simulated) stations, and a gateway stalled by a loaded machine
        # gets their backlog at once: no rate limit there (the burst of 200 refused one, a flaky test under load).
        self.bucket = None if gw.opts.lockstep else Bucket(gw.config.rate_per_s, gw.config.burst)
        self._reason: str | None = None  # the reason of the CALLERROR about to go out (ours), else its code
        self.setup: asyncio.Task | None = None  # what is sent after boot (defaults, configuration)
        self.clearing: dict[int, asyncio.Task] = {}  # 1.6: a ClearChargingProfile in flight, per connector

    async def ready(self) -> None:
        """Before a TxProfile: the boot's set-up has been answered (the station's unit is known)."""
        if self.setup is not None:
            await asyncio.shield(self.setup)

    def tx_request(self, e: Evse, power_kw: float, valid_until: float) -> object:
        raise NotImplementedError

    async def configure(self) -> None:
        """After BootNotification (1.6: also on the first command of a station that never booted here)."""

    async def route_message(self, raw: str | bytes) -> None:
        """Rate limit, then answer what is not OCPP-J at all (the package would drop it silently)."""
        gw = self.gw
        gw.counters.ocpp_in += 1
        try:
            msg = json.loads(raw)
        except (ValueError, UnicodeDecodeError):
            msg = None
        unique = msg[1] if isinstance(msg, list) and len(msg) > 1 and isinstance(msg[1], str) else "-1"
        if self.bucket is not None and not self.bucket.take():
            if isinstance(msg, list) and msg and msg[0] == 2:
                self._reason = "flood"
                await self._send(json.dumps([4, unique, "GenericError", "rate limited: too many messages", {}]))
            else:
                gw.reject("flood", self.st.id, "over the message rate")
            return
        if not isinstance(msg, list) or len(msg) < 3 or msg[0] not in (2, 3, 4) or unique == "-1" \
                or (msg[0] == 2 and (len(msg) != 4 or not isinstance(msg[2], str) or not isinstance(msg[3], dict))):
            code = "MessageTypeNotSupported" if isinstance(msg, list) and msg and msg[0] not in (2, 3, 4) \
                and isinstance(msg[0], int) else "RpcFrameworkError"
            self._reason = "not_ocpp_j" if code == "RpcFrameworkError" else "message_type"
            text = raw if isinstance(raw, str) else repr(raw)
            await self._send(json.dumps([4, unique, code, f"not an OCPP-J message: {text[:60]!r}", {}]))
            return
        await super().route_message(raw)

    async def _send(self, message: str) -> None:
        if message.startswith("[4"):  # every CALLERROR we answer is counted by reason and logged
            with contextlib.suppress(ValueError, IndexError):
                frame = json.loads(message)
                if frame[2] in self.codes:  # the package and we speak 2.0.1's codes; 1.6 has its own spelling
                    frame[2] = self.codes[frame[2]]
                    message = json.dumps(frame)
                reason = self._reason or str(frame[2])
                self.gw.reject(reason, self.st.id, f"{frame[2]}: {frame[3]}")
            self._reason = None
        with contextlib.suppress(websockets.ConnectionClosed):  # the station left meanwhile: nobody to answer
            await super()._send(message)

    def _refuse(self, exc: RefusedError) -> _CallError:
        self._reason = exc.reason
        return _CallError(exc.code, str(exc))

    def _apply(self, fn: Callable[..., object], **kwargs: object) -> object:
        try:
            out = fn(self.st, **kwargs)
        except RefusedError as exc:
            raise self._refuse(exc) from None
        self.gw.changed()
        return out


class Link201(StationLink):
    """An OCPP 2.0.1 station: TransactionEvent, NotifyEVChargingNeeds …; TxProfiles by EVSE."""

    _call, _call_result, _ocpp_version = v201.call, v201.call_result, "2.0.1"
    version = "2.0.1"

    def tx_request(self, e: Evse, power_kw: float, valid_until: float) -> object:
        return call.SetChargingProfile(**tx_payload(e, power_kw, valid_until))

    async def configure(self) -> None:
        await self.gw.call_profile(self, call.SetChargingProfile(**self.gw.site.default_profile(self.st)), "default")

    @on(Action.boot_notification)
    def on_boot(self, charging_station: dict, reason: str, **_: object) -> call_result.BootNotification:
        self.st.booted = True
        return call_result.BootNotification(current_time=format_time(time.time()),
                                            interval=self.gw.config.heartbeat_s, status="Accepted")

    @after(Action.boot_notification)
    def after_boot(self, **_: object) -> asyncio.Task:
        return self.gw.start_setup(self)

    @on(Action.heartbeat)
    def on_heartbeat(self, **_: object) -> call_result.Heartbeat:
        return call_result.Heartbeat(current_time=format_time(time.time()))

    @on(Action.authorize)
    def on_authorize(self, id_token: dict, **_: object) -> call_result.Authorize:
        return call_result.Authorize(id_token_info={"status": "Accepted"})

    @on(Action.status_notification)
    def on_status(self, **kwargs: object) -> call_result.StatusNotification:
        self._apply(self.gw.site.status_notification, **kwargs)
        return call_result.StatusNotification()

    @on(Action.transaction_event)
    def on_transaction(self, **kwargs: object) -> call_result.TransactionEvent:
        self._apply(self.gw.site.transaction_event, **kwargs)
        token = kwargs.get("id_token")
        return call_result.TransactionEvent(id_token_info={"status": "Accepted"} if token else None)

    @on(Action.meter_values)
    def on_meter(self, **kwargs: object) -> call_result.MeterValues:
        self._apply(self.gw.site.meter_values, **kwargs)
        return call_result.MeterValues()

    @on(Action.notify_ev_charging_needs)
    def on_needs(self, **kwargs: object) -> call_result.NotifyEVChargingNeeds:
        self._apply(self.gw.site.charging_needs, **kwargs)
        return call_result.NotifyEVChargingNeeds(status="Accepted")


class Link16(StationLink):
    """An OCPP 1.6J charge point: StartTransaction numbered here, connectors, A or W as it allows."""

    _call, _call_result, _ocpp_version = v16.call, v16.call_result, "1.6"
    version = "1.6"
    codes = ocpp16.CALLERROR_CODES

    def __init__(self, gw: Gateway, st: Station, ws: ServerConnection) -> None:
        super().__init__(gw, st, ws)
        self._stopped: Evse | None = None

    def tx_request(self, e: Evse, power_kw: float, valid_until: float) -> object:
        return call16.SetChargingProfile(**ocpp16.tx_profile(e, power_kw, valid_until))

    async def configure(self) -> None:
        """GetConfiguration (the units it takes), MeterValueSampleInterval, the TxDefaultProfile, and the
        ChargePointMaxProfile where the station's limit is configured."""
        gw, st = self.gw, self.st
        res = await gw.call(self, call16.GetConfiguration(key=ocpp16.CONFIG_KEYS), "GetConfiguration")
        keys = {k.get("key"): k.get("value") for k in (getattr(res, "configuration_key", None) or [])
                if isinstance(k, dict)}
        st.allowed_units = ocpp16.allowed_units(keys.get(ocpp16.RATE_UNIT_KEY))
        if res is not None and st.allowed_units is None and st.entry.rate_unit is None:
            gw.refused(st.id, "GetConfiguration:no_rate_unit", f"{ocpp16.RATE_UNIT_KEY} not read: A assumed")
        interval = gw.config.meter_interval_s
        if interval and keys.get(ocpp16.INTERVAL_KEY) != str(interval):
            res = await gw.call(self, call16.ChangeConfiguration(key=ocpp16.INTERVAL_KEY, value=str(interval)),
                                "ChangeConfiguration")
            status = getattr(res, "status", None)
            if res is not None and status not in ("Accepted", "RebootRequired"):
                gw.refused(st.id, f"ChangeConfiguration:{status}", f"{ocpp16.INTERVAL_KEY}={interval}")
        await gw.call_profile(self, call16.SetChargingProfile(**ocpp16.default_profile(gw.site, st)), "default")
        limit = ocpp16.max_profile(st)
        if limit is not None:
            await gw.call_profile(self, call16.SetChargingProfile(**limit), "station_max")

    @on(Action16.boot_notification)
    def on_boot(self, charge_point_vendor: str, charge_point_model: str, **_: object) -> result16.BootNotification:
        self.st.booted = True
        return result16.BootNotification(current_time=format_time(time.time()), interval=self.gw.config.heartbeat_s,
                                         status="Accepted")

    @after(Action16.boot_notification)
    def after_boot(self, **_: object) -> asyncio.Task:
        return self.gw.start_setup(self)

    @on(Action16.heartbeat)
    def on_heartbeat(self, **_: object) -> result16.Heartbeat:
        return result16.Heartbeat(current_time=format_time(time.time()))

    @on(Action16.authorize)
    def on_authorize(self, id_tag: str, **_: object) -> result16.Authorize:
        return result16.Authorize(id_tag_info={"status": "Accepted"})

    @on(Action16.status_notification)
    def on_status(self, **kwargs: object) -> result16.StatusNotification:
        self._apply(lambda st, **kw: ocpp16.status_notification(self.gw.site, st, **kw), **kwargs)
        return result16.StatusNotification()

    @on(Action16.start_transaction)
    def on_start(self, **kwargs: object) -> result16.StartTransaction:
        tx = self._apply(lambda st, **kw: ocpp16.start_transaction(self.gw.site, st, **kw), **kwargs)
        return result16.StartTransaction(transaction_id=int(tx), id_tag_info={"status": "Accepted"})  # type: ignore[arg-type]

    @on(Action16.stop_transaction)
    def on_stop(self, **kwargs: object) -> result16.StopTransaction:
        self._stopped = self._apply(lambda st, **kw: ocpp16.stop_transaction(self.gw.site, st, **kw),
                                    **kwargs)  # type: ignore[assignment]
        return result16.StopTransaction(id_tag_info={"status": "Accepted"} if kwargs.get("id_tag") else None)

    @after(Action16.stop_transaction)
    def after_stop(self, **_: object) -> asyncio.Task | None:
        e, self._stopped = self._stopped, None
        return None if e is None else self.gw.start_clear(self, e)

    @on(Action16.meter_values)
    def on_meter(self, **kwargs: object) -> result16.MeterValues:
        self._apply(lambda st, **kw: ocpp16.meter_values(self.gw.site, st, **kw), **kwargs)
        return result16.MeterValues()

    @on(Action16.data_transfer)
    def on_data(self, **kwargs: object) -> result16.DataTransfer:
        status = self._apply(lambda st, **kw: ocpp16.data_transfer(self.gw.site, st, **kw), **kwargs)
        return result16.DataTransfer(status=status)  # type: ignore[arg-type]


LINKS: dict[str, type[StationLink]] = {SUBPROTOCOL: Link201, SUBPROTOCOL_16: Link16}


class Gateway:
    """The CSMS and its bus side, in one asyncio loop (zenoh's callbacks hand over with call_soon_threadsafe)."""

    def __init__(self, config: GatewayConfig, bus: BusConfig, opts: GatewayOptions,
                 credentials: CredentialsFile | None = None) -> None:
        self.config, self.bus, self.opts = config, bus, opts
        self.credentials = credentials
        self.site = Site(config)
        self.keys = Keys(bus.site)
        self.counters = Counters()
        self.log = RateLimitedLog(SERVICE)
        self.rejected = Rejections(self.log)  # OCPP refused (CALLERROR) by reason, and bus input refused
        self.answers_log = RateLimitedLog(f"{SERVICE} (stations' answers)")  # what stations refused us
        self.site.on_flag = self._on_flag
        self.links: dict[str, StationLink] = {}
        self.tokens: dict[str, object] = {}
        self.seq = 0
        self.last_batch: bytes | None = None
        self._dirty = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._q: asyncio.Queue | None = None
        self.session: zenoh.Session | None = None
        self.stopping = False  # set from any thread: the live loop ends within a batch interval

    # -- small helpers --------------------------------------------------------------------------

    def reject(self, reason: str, source: str, detail: str) -> None:
        self.rejected.add(reason, 1, source, detail)

    def _on_flag(self, e: Evse, kind: str, set_: bool) -> None:
        loop = e.loop
        limit = f"{loop.kw:g} kW TxProfile" if loop.kw is not None else "the default profile"
        self.say(f"station {e.station.id} connector {e.evse_id} ({e.ev_id}) at {format_time(e.last_time)}: {kind} "
                 f"{'set' if set_ else 'cleared'} (metered {e.power_kw:g} kW under {limit}"
                 f"{', SuspendedEV' if loop.suspended_ev else ''})")
        self.event("flag", (e.station.id, kind, set_))

    def refused(self, station_id: str, reason: str, detail: str = "") -> None:
        """A station answered no (or not at all): counted per station and reason, logged per both at most every 10 s."""
        table = self.counters.station_refusals.setdefault(station_id, {})
        table[reason] = table.get(reason, 0) + 1
        self.answers_log(f"{station_id}:{reason}", station_id, f"{reason} {detail}".strip())

    def changed(self) -> None:
        self._dirty = True

    def event(self, what: str, detail: object = None) -> None:
        if self.opts.on_event is not None:
            self.opts.on_event(what, detail)

    def say(self, text: str) -> None:
        if not self.opts.quiet:
            print(f"{SERVICE}: {text}", file=sys.stderr, flush=True)

    # -- WebSocket side -------------------------------------------------------------------------

    def _station_of(self, path: str) -> str:
        return path.split("?", 1)[0].rstrip("/").rsplit("/", 1)[-1]

    def process_request(self, connection: ServerConnection, request: websockets.http11.Request):
        """Refuse before the handshake: an unknown station (404), wrong or missing credentials (401)."""
        sid = self._station_of(request.path)
        if self.site.station(sid) is None:
            self.counters.bump(self.counters.refused_connections, "unknown_station")
            self.reject("unknown_station", sid[:48], "not in the gateway's stations")
            return connection.respond(HTTPStatus.NOT_FOUND, "unknown charging station\n")
        if self.config.security_profile >= 1 and not self._authorised(sid, request.headers.get("Authorization", "")):
            self.counters.bump(self.counters.refused_connections, "auth")
            self.reject("auth", sid, "HTTP basic auth refused")
            response = connection.respond(HTTPStatus.UNAUTHORIZED, "authentication required\n")
            response.headers["WWW-Authenticate"] = 'Basic realm="evfleet-ocpp", charset="UTF-8"'
            return response
        return None

    def _authorised(self, sid: str, header: str) -> bool:
        scheme, _, value = header.partition(" ")
        if scheme.lower() != "basic" or self.credentials is None:
            return False
        try:
            user, sep, password = base64.b64decode(value.strip(), validate=True).decode("utf-8").partition(":")
        except (ValueError, UnicodeDecodeError):
            return False
        cred = self.credentials.stations.get(sid)
        # OCPP 2.0.1 security profile 1: the user name is the station's identity.
        return bool(sep) and user == sid and cred is not None and cred.check(password)

    async def handler(self, ws: ServerConnection) -> None:
        sid = self._station_of(ws.request.path)
        st = self.site.station(sid)
        if st is None:
            return
        old = self.links.get(sid)
        if old is not None:  # the station reconnected before its old socket closed: the new one wins
            with contextlib.suppress(Exception):
                await old._connection.close()
        link = LINKS.get(ws.subprotocol or "", Link201)(self, st, ws)
        self.links[sid] = link
        st.connected, st.dropped_at, st.version = True, None, link.version
        self.counters.connections += 1
        self._token(sid, True)
        self.event("connected", sid)
        try:
            await link.start()
        except websockets.ConnectionClosed:
            pass
        finally:
            if self.links.get(sid) is link:
                del self.links[sid]
                st.connected, st.dropped_at = False, time.monotonic()
                self._token(sid, False)
                self.event("disconnected", sid)

    def _token(self, sid: str, up: bool) -> None:
        if self.session is None:
            return
        if up and sid not in self.tokens:
            self.tokens[sid] = self.session.liveliness().declare_token(self.keys.station_alive(sid))
        elif not up and sid in self.tokens:
            self.tokens.pop(sid).undeclare()  # type: ignore[attr-defined]

    def start_setup(self, link: StationLink) -> asyncio.Task:
        """After BootNotification: the version's set-up (TxDefaultProfile, the fail-safe the station keeps without
        us; 1.6: its configuration first), one at a time; TxProfiles to the station wait for it."""
        async def run(before: asyncio.Task | None) -> None:
            if before is not None:
                with contextlib.suppress(Exception):
                    await before
            await link.configure()

        link.setup = asyncio.ensure_future(run(link.setup))
        return link.setup

    def start_clear(self, link: StationLink, e: Evse) -> asyncio.Task:
        """1.6, after StopTransaction: ClearChargingProfile of the TxProfile we set (the next TxProfile on the
        connector waits for it, so the clear cannot remove the next transaction's)."""
        payload = ocpp16.clear_profile(e)

        async def run() -> None:
            res = await self.call(link, call16.ClearChargingProfile(**payload), "ClearChargingProfile")
            status = getattr(res, "status", None)
            if res is not None and status not in ("Accepted", "Unknown"):  # Unknown: it dropped it with the transaction
                self.refused(link.st.id, f"ClearChargingProfile:{status}")

        task = link.clearing[e.evse_id] = asyncio.ensure_future(run())
        task.add_done_callback(lambda t: link.clearing.get(e.evse_id) is t and link.clearing.pop(e.evse_id))
        return task

    async def call(self, link: StationLink, request: object, what: str) -> object | None:
        """A request to a station; its result, or None when it timed out, errored or left (counted per station)."""
        return (await self._request(link, request, what))[0]

    async def _request(self, link: StationLink, request: object, what: str) -> tuple[object | None, bool]:
        """(result or None, whether the station answered no: a CALLERROR such as NotImplemented, not a timeout)."""
        try:
            # Our own payloads are built to the schema; the station's answer is checked by the caller.
            return await link.call(request, suppress=False, skip_schema_validation=True), False
        except TimeoutError:
            reason, answered = "timeout", False
        except OCPPError as exc:
            reason, answered = f"callerror:{getattr(exc, 'code', '?')}", True
        except websockets.ConnectionClosed:
            reason, answered = "disconnected", False
        if what in ("tx", "default", "station_max"):
            self.counters.bump(self.counters.profiles_failed, reason)
        self.refused(link.st.id, f"{what}:{reason}")
        return None, answered

    async def call_profile(self, link: StationLink, request: object, what: str) -> bool | None:
        """A SetChargingProfile: True accepted, False refused (a status other than Accepted, or a CALLERROR), None
        not answered (a timeout, the station gone); a refusal counted by purpose and status."""
        res, answered_no = await self._request(link, request, what)
        if res is None:
            return False if answered_no else None
        status = getattr(res, "status", None)
        if status != "Accepted":
            self.counters.bump(self.counters.profiles_failed, f"{what}:{status}")
            self.refused(link.st.id, f"{what}:{status}")
            return False
        if what == "default":
            self.site.default_accepted(link.st, None if self.opts.lockstep else time.time())
        return True

    # -- commands → TxProfiles ------------------------------------------------------------------

    async def apply_commands(self, msg: ChargeCommandColumns | ChargeCommandBatch) -> int:
        """Send the TxProfiles a command batch asks for (only changes), all at once; how many commands it held."""
        if isinstance(msg, ChargeCommandColumns):
            rows = list(zip(msg.ev_id, msg.column("power_kw").tolist(), msg.column("valid_until").tolist(),
                            strict=True))
        else:
            rows = [(c.ev_id, c.power_kw, c.valid_until) for c in msg.commands]
        sends = []
        for ev_id, kw, until in rows:
            try:
                evse = self.site.to_send(ev_id, kw, until)
            except LookupError:
                self.counters.bump(self.counters.profiles_failed, "no_transaction")
                continue
            if evse is None:
                self.counters.profiles_unchanged += 1
                continue
            link = self.links.get(evse.station.id)
            if link is None:
                self.counters.bump(self.counters.profiles_failed, "disconnected")
                continue
            sends.append(self._send_profile(link, evse, kw, until))
        self.counters.commands += len(rows)
        if sends:
            await asyncio.gather(*sends)
        self.event("commands_applied", len(rows))
        return len(rows)

    async def _send_profile(self, link: StationLink, evse: Evse, kw: float, until: float) -> None:
        # Re-sent (a timeout, a refusal) while the command is still in force and still the latest for this EVSE.
        if link.setup is None and link.version == "1.6":  # connected without a boot here: read its units first
            self.start_setup(link)
        await link.ready()
        clearing = link.clearing.get(evse.evse_id)
        if clearing is not None:
            await asyncio.shield(clearing)
        tx = evse.tx_id
        if tx is None:
            return
        request = link.tx_request(evse, kw, until)
        for attempt in range(3):
            outcome = await self.call_profile(link, request, "tx")
            if outcome:
                if evse.tx_id == tx:
                    self.site.accepted(evse, kw, until, None if self.opts.lockstep else time.time())
                self.counters.profiles_sent += 1
                self.event("profile", (link.st.id, request))
                return
            if attempt == 2 and outcome is False and evse.tx_id == tx:
                self.site.refused_profile(evse)  # it cannot be controlled: its draw is a fixed load until it can
                self.changed()
            if attempt == 2 or evse.tx_id != tx or link.st.id not in self.links or \
                    (not self.opts.lockstep and time.time() + 1.0 >= until):
                return
            await asyncio.sleep(0.5 * (attempt + 1))

    # -- bus side ----------------------------------------------------------------------------------

    def _handoff(self, tag: str):
        inbox, model = self._inbox, {"cmd": (ChargeCommandBatch, ChargeCommandColumns), "tick": Tick, "ack": Tick}[tag]
        loop, q = self._loop, self._q

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            msg = inbox.admit(key, sample.payload.to_bytes(), model)
            if msg is not None:
                loop.call_soon_threadsafe(q.put_nowait, (tag, key, msg))  # type: ignore[union-attr]

        return on_sample

    def _on_query(self, query: zenoh.Query) -> None:
        data = self.last_batch
        if data is not None:
            query.reply(self.keys.gateway_status(self.config.gateway_id), data)

    def publish(self, time_s: float) -> None:
        self.seq += 1
        fields = self.site.columns(self.seq, time_s, self.config.gateway_id)
        if fields is None:  # no EV yet: an empty batch still answers the lockstep's count
            fields = {"v": 1, "seq": self.seq, "time": time_s, "gateway_id": self.config.gateway_id, "ev_id": [],
                      "station_id": [], "plugged": b"", "departure": b"", "energy_needed_kwh": b"",
                      "energy_to_full_kwh": b"", "power_kw": b"", "max_power_kw": b"", "soc": b""}
        data = pack(fields)
        self.last_batch = data
        self._status.put(data)
        self.site.published()
        self.counters.batches += 1
        self._dirty = False

    async def _lockstep(self) -> None:
        """Tick k → the batch of step k; the aggregator's ack k and its commands → profiles → our ack k."""
        assert self._q is not None and self.session is not None
        step: int | None = None
        at = 0.0
        acked: int | None = None
        pending: list = []
        received = 0
        relay = relay_ack_key(self.keys, self.config.gateway_id)
        while True:
            tag, _key, msg = await self._q.get()
            if tag == "tick":
                self._inbox.new_window(msg.time)
                self.publish(msg.time)
                if msg.end:
                    self.event("end", msg.step)
                    return
                step, at, acked, pending, received = msg.step, msg.time, None, [], 0
            elif tag == "ack":
                if msg.step == step:
                    acked = msg.commands or 0
            elif tag == "cmd":
                pending.append(msg)
                received += len(msg.ev_id) if isinstance(msg, ChargeCommandColumns) else len(msg.commands)
            if step is not None and acked is not None and received >= acked:
                for m in pending:
                    await self.apply_commands(m)
                self.seq += 1
                put(self.session, relay, Tick(seq=self.seq, time=at, step=step, commands=received))
                step, acked, pending, received = None, None, [], 0

    async def _live(self) -> None:
        """Batches on change (at most every batch_s, every EV at least every full_batch_s); commands at once."""
        assert self._q is not None
        last = 0.0
        tasks: set[asyncio.Task] = set()
        while not self.stopping:
            now = time.monotonic()
            timeout = max(0.0, min(self.config.batch_s, self.config.full_batch_s) - (now - last)) \
                if last else 0.0
            try:
                tag, _key, msg = await asyncio.wait_for(self._q.get(), timeout=max(timeout, 0.01))
            except TimeoutError:
                tag = None
            if tag == "cmd":
                t = asyncio.ensure_future(self.apply_commands(msg))
                tasks.add(t)
                t.add_done_callback(tasks.discard)
            now = time.monotonic()
            self._expire_stations(now)
            due = (self._dirty and now - last >= self.config.batch_s) or now - last >= self.config.full_batch_s
            if due and (self.site.evs or self._dirty):
                self._inbox.new_window(time.time())
                self.publish(time.time())
                last = now

    def _expire_stations(self, now: float) -> None:
        for st in self.site.stations.values():
            if st.dropped_at is not None and now - st.dropped_at > self.config.presence_grace_s:
                st.dropped_at = None
                n = self.site.station_gone(st)
                if n:
                    self.changed()
                    self.say(f"station {st.id} gone for {self.config.presence_grace_s:g} s: {n} EV(s) reported "
                             "unplugged")

    async def run(self) -> None:
        host, port, tls = parse_listen(self.opts.listen)
        ctx = None
        if tls:
            if self.config.tls_cert is None or self.config.tls_key is None:
                raise ValueError("wss:// needs tls_cert and tls_key in the gateway's config (security profile 2)")
            ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
            ctx.minimum_version = ssl.TLSVersion.TLSv1_2  # OCPP 2.0.1 A00.FR.318: TLS 1.2 or above
            ctx.load_cert_chain(self.config.tls_cert, self.config.tls_key)
        self._loop = asyncio.get_running_loop()
        self._q = asyncio.Queue()
        self._inbox = Inbox(SERVICE, rejected=self.rejected)
        if self.opts.lockstep:  # a lockstep status is stamped one simulated step ahead of the last tick
            self._inbox.guard.horizon_s = max(self._inbox.guard.horizon_s, 2 * 600.0)
            self._inbox.guard.lead_s = 600.0
        gw = self.config.gateway_id
        with open_session(self.bus) as session:
            self.session = session
            subs = [session.declare_subscriber(self.keys.gateway_cmd(gw), self._handoff("cmd"))]
            if self.opts.lockstep:
                subs += [session.declare_subscriber(self.keys.clock, self._handoff("tick")),
                         session.declare_subscriber(self.keys.ack, self._handoff("ack"))]
            self._status = publisher(session, self.keys.gateway_status(gw))
            queryable = session.declare_queryable(self.keys.gateway_status(gw), self._on_query)
            own = [session.liveliness().declare_token(self.keys.station_alive(gw)),
                   session.liveliness().declare_token(self.keys.alive(SERVICE))]
            try:
                async with serve(self.handler, host, port, subprotocols=list(SUBPROTOCOLS), ssl=ctx,
                                 process_request=self.process_request, max_size=1 << 20, ping_interval=None,
                                 compression=None, close_timeout=2):
                    self.say(f"listening on {self.opts.listen} for {len(self.config.stations)} listed station(s)"
                             f"{' and any other' if self.config.allow_unknown else ''}; bus gateway id {gw}"
                             f"{' (lockstep)' if self.opts.lockstep else ''}")
                    self.event("listening", port)
                    if self.opts.lockstep:
                        await self._lockstep()
                        await asyncio.sleep(0.2)  # the simulated stations close their sockets
                    else:
                        await self._live()
            finally:
                for t in list(self.tokens.values()) + own:
                    t.undeclare()  # type: ignore[attr-defined]
                self.tokens.clear()
                queryable.undeclare()
                self._status.undeclare()
                for s in subs:
                    s.undeclare()
                self.session = None

    def summary(self) -> dict:
        c = self.counters
        return {"ocpp_in": c.ocpp_in, "batches": c.batches, "commands": c.commands,
                "profiles_sent": c.profiles_sent, "profiles_unchanged": c.profiles_unchanged,
                "profiles_failed": dict(c.profiles_failed), "connections": c.connections,
                "refused_connections": dict(c.refused_connections), "rejected": self.rejected.snapshot(),
                "assumed": dict(self.site.assumed), "evs": len(self.site.evs),
                "station_refusals": {k: dict(v) for k, v in sorted(c.station_refusals.items())},
                "flagged": dict(self.site.flagged),
                "stations": {v: sum(1 for st in self.site.stations.values() if st.version == v and st.booted)
                             for v in ("2.0.1", "1.6")}}


def quiet_ocpp_logging() -> None:
    """The `ocpp` package logs every refused message with a traceback: we count and log them ourselves."""
    for name in ("ocpp", "websockets", "websockets.server", "websockets.asyncio.server"):
        logging.getLogger(name).setLevel(logging.CRITICAL)
    import ocpp.messages

    # Validation in a thread pool per message (the package's default) costs more than it saves here.
    ocpp.messages.ASYNC_VALIDATION = False


def run_gateway(config: GatewayConfig, bus: BusConfig, opts: GatewayOptions,
                credentials: CredentialsFile | None = None) -> dict:
    """Serve until Ctrl-C / SIGTERM (live) or the simulator's closing tick (lockstep); return the counters."""
    quiet_ocpp_logging()
    gw = Gateway(config, bus, opts, credentials)
    try:
        asyncio.run(gw.run())
    finally:
        gw.say(f"{gw.counters.ocpp_in} OCPP messages in, {gw.counters.batches} batches out, "
               f"{gw.counters.profiles_sent} profiles sent ({gw.counters.profiles_unchanged} unchanged not sent), "
               f"rejected {json.dumps(gw.rejected.snapshot(), sort_keys=True)}")
    return gw.summary()
