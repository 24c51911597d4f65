"""A lab VTN on openleadr's `OpenADRServer` (`evfleet openadr-vtn`): what the VEN is tried on, never a utility's.

It registers every VEN that asks (or those named), with the venID its name, offers it a poll period,
requests its `TELEMETRY_USAGE` report at `report_s` and keeps what arrives; `send` queues an event
(one signal, intervals in epoch seconds), `modify` changes one's payloads (modification number + 1),
`cancel` cancels one, and `opts` holds each VEN's answers. `evfleet up --reference openadr` runs one
that sends the case's purchased curve as a `LOAD_DISPATCH` setpoint event (kW) when the VEN registers.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path

from openleadr import OpenADRServer, enums, objects, utils

KW = dataclasses.replace(enums.MEASUREMENTS.REAL_POWER, scale="k")  # kW: the scale a curve's values are in


def _at(t: float) -> datetime:
    return datetime.fromtimestamp(t, UTC)


@contextlib.contextmanager
def _quiet_ven_lookup_advice():
    """openleadr advises a `ven_lookup` at every server built without one; ours is set on the server's services
    just after (below), so the advice would be wrong."""
    def drop(record: logging.LogRecord) -> bool:
        return "ven_lookup" not in record.getMessage()

    log = logging.getLogger("openleadr")
    log.addFilter(drop)
    try:
        yield
    finally:
        log.removeFilter(drop)


@dataclass
class LabVtn:
    vtn_id: str = "EVFLEET-LAB-VTN"
    host: str = "127.0.0.1"
    port: int = 8080
    poll_s: float = 1.0
    report_s: float = 1.0
    ven_names: tuple[str, ...] = ()  # empty: any
    now: Callable[[], float] = time.time  # the VTN's clock, for the events' status (a simulated day: its own)
    tls: dict = field(default_factory=dict)  # OpenADRServer's http_cert, http_key, http_ca_file, cert, key
    ven_fingerprints: dict[str, str] = field(default_factory=dict)  # venID → its certificate's fingerprint
    on_enrol: Callable[[str], None] | None = None
    middlewares: tuple = ()  # aiohttp middlewares (a test's faults on the wire)
    reports: dict[str, list[tuple[datetime, float]]] = field(default_factory=dict)
    opts: dict[str, str] = field(default_factory=dict)  # event id → the VEN's last opt
    registered: list[str] = field(default_factory=list)
    forgotten: set[str] = field(default_factory=set)

    def __post_init__(self) -> None:
        with _quiet_ven_lookup_advice():
            self.server = OpenADRServer(vtn_id=self.vtn_id, http_host=self.host, http_port=self.port,
                                        requested_poll_freq=timedelta(seconds=self.poll_s), show_fingerprint=False,
                                        **self.tls)
        # openleadr keeps a `ven_lookup` given to its constructor on the VTNService *class*: every later server in
        # the process would ask a dead lab's lookup and send its VENs re-registration requests. Ours goes on this
        # server's own services. Over TLS without fingerprints there is none (openleadr would refuse every VEN).
        if self.ven_fingerprints or not self.tls.get("http_cert"):
            for service in self.server.services.values():
                service.ven_lookup = self._lookup
        self.server.app.middlewares.extend(self.middlewares)
        # Our own event queue (openleadr's "external" polling): openleadr's internal one dates the events' status
        # from the wall clock and drops the "completed" ones, which a simulated day's all are.
        self.events: dict[str, list[objects.Event]] = {}
        self._updated: dict[str, bool] = {}
        for name, fn in (("on_create_party_registration", self._register), ("on_register_report",
                         self._register_report), ("on_poll", self._poll), ("on_request_event", self._request_event),
                         ("on_created_event", self._opted)):
            self.server.add_handler(name, fn)

    def _poll(self, ven_id: str):
        if not self._updated.get(ven_id):
            return None
        self._updated[ven_id] = False
        return "oadrDistributeEvent", {"events": list(self.events.get(ven_id, []))}

    def _request_event(self, ven_id: str) -> list | None:
        self._updated[ven_id] = False
        return list(self.events.get(ven_id, [])) or None

    @property
    def url(self) -> str:
        scheme = "https" if self.tls.get("http_cert") else "http"
        return f"{scheme}://{self.host}:{self.port}/OpenADR2/Simple/2.0b"

    def _register(self, payload: dict) -> tuple[str, str] | bool:
        name = payload.get("ven_name") or ""
        if self.ven_names and name not in self.ven_names:
            return False
        self.forgotten.discard(name)
        if name not in self.registered:
            self.registered.append(name)
            if self.on_enrol is not None:
                self.on_enrol(name)
        return name, f"reg-{name}"

    def _lookup(self, ven_id: str) -> dict:
        """What the VTN knows of a VEN: without a registration id (a VEN it never registered, or `forget`s) openleadr
        answers the VEN's next request with oadrRequestReregistration."""
        info = {"ven_id": ven_id, "ven_name": ven_id}
        if self.ven_fingerprints:
            if ven_id not in self.ven_fingerprints:
                return {}
            info["fingerprint"] = self.ven_fingerprints[ven_id]
        if (self.ven_fingerprints or ven_id in self.registered) and ven_id not in self.forgotten:
            info["registration_id"] = f"reg-{ven_id}"
        return info

    def forget(self, ven_id: str) -> None:
        """Drop a VEN's registration, as a restarted VTN would; its events stay queued for it."""
        self.forgotten.add(ven_id)

    def _register_report(self, ven_id, resource_id, measurement, unit, scale, min_sampling_interval,
                         max_sampling_interval):
        interval = min(max(timedelta(seconds=self.report_s), min_sampling_interval), max_sampling_interval)

        def got(values: list) -> None:
            self.reports.setdefault(ven_id, []).extend((dt, float(v)) for dt, v in values)

        return got, interval

    def send(self, ven_id: str, intervals: list[tuple[float, float, float]], signal_name: str = "LOAD_DISPATCH",
             signal_type: str = "setpoint", measurement: objects.Measurement | None = KW, priority: int = 0,
             event_id: str | None = None, response_required: str = "always", test: bool = False) -> str:
        """Queue an event of one signal: `(start epoch s, duration s, payload)` per interval."""
        event_id = event_id or utils.generate_id()
        ivs = [objects.Interval(dtstart=_at(a), duration=timedelta(seconds=d), signal_payload=v)
               for a, d, v in intervals]
        signal = objects.EventSignal(intervals=ivs, signal_name=signal_name, signal_type=signal_type,
                                     signal_id=utils.generate_id(), measurement=measurement)
        start, end = intervals[0][0], intervals[-1][0] + intervals[-1][1]
        event = objects.Event(
            event_descriptor=objects.EventDescriptor(event_id=event_id, modification_number=0,
                                                     market_context="oadr://evfleet.lab", event_status="far",
                                                     priority=priority, test_event=test),
            active_period=objects.ActivePeriod(dtstart=_at(start), duration=timedelta(seconds=end - start)),
            event_signals=[signal], targets=[objects.Target(ven_id=ven_id)], response_required=response_required)
        self._status(event)
        self.events.setdefault(ven_id, []).append(event)
        self._updated[ven_id] = True
        return event_id

    def _status(self, event: objects.Event) -> None:
        # openleadr stamps the status from the wall clock; the lab's clock may be a simulated day's.
        a = event.active_period.dtstart.timestamp()
        b = a + event.active_period.duration.total_seconds()
        t = self.now()
        event.event_descriptor.event_status = "far" if t < a else "active" if t < b else "completed"

    def _opted(self, ven_id: str, event_id: str, opt_type: str) -> None:
        self.opts[event_id] = opt_type
        event = self._find(ven_id, event_id)
        if event is not None and event.event_descriptor.event_status == "cancelled":  # the cancel is confirmed
            self.events[ven_id].remove(event)

    def _find(self, ven_id: str, event_id: str) -> objects.Event | None:
        return next((e for e in self.events.get(ven_id, []) if e.event_descriptor.event_id == event_id), None)

    def _event(self, ven_id: str, event_id: str) -> objects.Event:
        event = self._find(ven_id, event_id)
        if event is None:
            raise KeyError(f"no event {event_id} for {ven_id}")
        return event

    def modify(self, ven_id: str, event_id: str, payloads: list[float]) -> None:
        """New payloads for the event's intervals (modification number + 1), delivered at the next poll."""
        event = self._event(ven_id, event_id)
        for iv, v in zip(event.event_signals[0].intervals, payloads, strict=True):
            iv.signal_payload = v
        event.event_descriptor.modification_number += 1
        self._updated[ven_id] = True

    def cancel(self, ven_id: str, event_id: str) -> None:
        """Cancel the event (modification number + 1); it goes once the VEN has answered the cancellation."""
        event = self._event(ven_id, event_id)
        event.event_descriptor.event_status = "cancelled"
        event.event_descriptor.modification_number += 1
        self._updated[ven_id] = True

    async def start(self) -> None:
        await self.server.run()

    async def stop(self) -> None:
        await self.server.stop()


class VtnThread:
    """A `LabVtn` on an event loop of its own thread (tests, `evfleet up`): `call(fn)` runs fn on that loop."""

    def __init__(self, vtn: LabVtn) -> None:
        self.vtn = vtn
        self.loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lab-vtn", daemon=True)

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.loop.run_until_complete(self.vtn.start())
        self._ready.set()
        self.loop.run_forever()

    def start(self) -> VtnThread:
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("the lab VTN did not start")
        return self

    def call(self, fn: Callable, *args, **kwargs):
        """Run `fn(*args, **kwargs)` on the VTN's loop (openleadr's server is not thread-safe) and return it."""
        async def run():
            return fn(*args, **kwargs)

        return asyncio.run_coroutine_threadsafe(run(), self.loop).result(10)

    def stop(self) -> None:
        asyncio.run_coroutine_threadsafe(self.vtn.stop(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(10)


def curve_intervals(start_s: float, step_s: float, values: list[float]) -> list[tuple[float, float, float]]:
    """A schedule as an event's intervals, one per value."""
    return [(start_s + i * step_s, step_s, float(v)) for i, v in enumerate(values)]


def run_lab_vtn(vtn: LabVtn, schedules: list[tuple[float, float, list[float]]], reports_out: Path | None,
                stop: threading.Event | None = None) -> int:
    """Serve until stopped: each VEN that registers gets the schedules as LOAD_DISPATCH setpoint events (kW)."""
    def enrol(ven_id: str) -> None:
        for start, step, values in schedules:
            vtn.send(ven_id, curve_intervals(start, step, values))
        print(f"openadr_vtn: {ven_id} registered: {len(schedules)} event(s) queued", file=sys.stderr, flush=True)

    vtn.on_enrol = enrol
    stop = stop or threading.Event()

    async def main() -> None:
        await vtn.start()
        print(f"openadr_vtn: listening at {vtn.url}", file=sys.stderr, flush=True)
        try:
            while not stop.is_set():
                await asyncio.sleep(0.1)
        finally:
            await vtn.stop()
            _write_reports(vtn, reports_out)

    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(main())
    return sum(len(v) for v in vtn.reports.values())


def _write_reports(vtn: LabVtn, path: Path | None) -> None:
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"reports": {v: [[dt.timestamp(), x] for dt, x in r] for v, r in vtn.reports.items()}, "opts": vtn.opts}
    path.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
