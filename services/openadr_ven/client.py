"""openleadr's `OpenADRClient` as the evfleet VEN: every request's fault counted by reason, the VTN's clock read.

Two of openleadr 0.5.36's methods are replaced (pinned: they are its internals): `_perform_request`,
so that a VTN that cannot be reached, an HTTP error, a payload that fails the OpenADR schema, a bad
signature or a foreign certificate are each counted and logged by reason (openleadr only logs them)
and the VTN's HTTP `Date` gives its clock; `_on_event`, so that the decisions and the response codes
are `VenCore`'s. Registration, polling and reports stay openleadr's; its re-registration (a VTN that
restarted or forgot us asks for it) is wrapped: openleadr's reads a loop only its `run` sets, and starts
a second report worker beside the first.
"""

from __future__ import annotations

import asyncio
import contextlib
import email.utils
import time
from collections.abc import Callable
from http import HTTPStatus

import aiohttp
from lxml.etree import XMLSyntaxError
from openleadr import OpenADRClient, errors, utils
from openleadr.messaging import parse_message, validate_xml_schema, validate_xml_signature
from signxml.exceptions import InvalidSignature

from services.openadr_ven.core import VenCore


class Ven(OpenADRClient):
    """An OpenADR 2.0b VEN whose events go to `core` and whose faults are counted in `core.counts`."""

    def __init__(self, core: VenCore, now: Callable[[], float], log: Callable[[str], None],
                 wall: Callable[[], float] = time.time, **kwargs) -> None:
        super().__init__(**kwargs)
        self.core, self.now, self.log, self.wall = core, now, log, wall  # now: the site's clock (maybe simulated)
        self.last_ok: float | None = None  # monotonic time of the last valid answer from the VTN
        self.last_error: str | None = None
        self.clock_offset_s: float | None = None  # the VTN's HTTP Date less our wall clock (`wall`), at the last answer
        self.has_reading: Callable[[], bool] = lambda: True  # a report with no reading is not sent (nothing to say)

    def _fault(self, reason: str, detail: str) -> None:
        self.core.counts[reason] += 1
        if detail != self.last_error:  # one line per change, not per poll of a VTN that stays down
            self.log(f"VTN {self.vtn_url}: {reason}: {detail}")
        self.last_error = detail

    async def _perform_request(self, service, message):
        await self._ensure_client_session()
        url = f"{self.vtn_url}/{service}"
        try:
            await self._execute_hooks("before_send_xml", utils.ensure_str(message))
            async with self.client_session.post(url, data=message) as req:
                content = await req.read()
                date = req.headers.get("Date")
                if req.status != HTTPStatus.OK:
                    self._fault("http_status", f"HTTP {req.status} from {service}")
                    return None, {}
        except (TimeoutError, aiohttp.ClientError, OSError) as exc:
            self._fault("vtn_unreachable", f"{type(exc).__name__}: {exc}".rstrip(": "))
            return None, {}
        wall = self.wall()
        if date:
            with contextlib.suppress(TypeError, ValueError):
                self.clock_offset_s = email.utils.parsedate_to_datetime(date).timestamp() - wall
        if not content:
            self.last_ok, self.last_error = time.monotonic(), None
            return None, {}
        try:
            tree = validate_xml_schema(content)
            if self.vtn_fingerprint:
                validate_xml_signature(tree, cert_fingerprint=self.vtn_fingerprint)
            message_type, payload = parse_message(content)
        except XMLSyntaxError as exc:
            self._fault("malformed_xml", f"a reply from {service} fails the OpenADR 2.0b schema: {exc}")
            return None, {}
        except errors.FingerprintMismatch as exc:
            self._fault("fingerprint", str(exc))
            return None, {}
        except InvalidSignature as exc:
            self._fault("signature", f"a reply from {service} has an invalid signature: {exc}")
            return None, {}
        except Exception as exc:  # openleadr's parser raises many types on what it cannot read
            self._fault("malformed_xml", f"a reply from {service} cannot be read: {type(exc).__name__}: {exc}")
            return None, {}
        self.last_ok, self.last_error = time.monotonic(), None
        response = payload.get("response") if isinstance(payload, dict) else None
        if isinstance(response, dict) and response.get("response_code") not in (None, 200):
            self._fault("vtn_error", f"{message_type}: {response.get('response_code')} "
                                     f"{response.get('response_description')}")
        return message_type, payload

    async def create_party_reregistration(self, registration_id=None):
        self.core.counts["reregistration"] += 1
        self.log(f"VTN {self.vtn_url} asked us to register again")
        self.loop = asyncio.get_running_loop()
        old = getattr(self, "report_queue_task", None)
        if old is not None:
            old.cancel()
        await super().create_party_reregistration(registration_id)

    async def update_report(self, report_request_id):
        if not self.has_reading():
            self.core.counts["report_no_telemetry"] += 1
            return None
        return await super().update_report(report_request_id)

    async def _on_event(self, message):
        events = message.get("events") or []
        responses = self.core.on_distribute(events, self.now())
        if not responses:
            return
        event_responses = [{**r, "request_id": message.get("request_id")} for r in responses]
        msg = self._create_message("oadrCreatedEvent", ven_id=self.ven_id, event_responses=event_responses,
                                   response={"response_code": 200, "response_description": "OK",
                                             "request_id": message.get("request_id")})
        await self._perform_request("EiEvent", msg)
