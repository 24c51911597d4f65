"""The VEN against openleadr's own VTN (`OpenADRServer`) on loopback: an event followed by `aggregator --live`, the
fleet's power reported back, a modify and a cancel at the next control step, the VTN lost and back, and the faults
of docs/openadr.md (VTN down at start, a malformed payload, a past, a broken and overlapping events, clock skew),
TLS with signatures, SIGTERM."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading
import time

import pytest
from aiohttp import web

from common.control.registry import make_policy
from common.model.config import Case, Config
from common.model.openadr import OpenADRConfig, OpenADRSecurity
from common.wire.bus import Keys, open_session
from common.wire.messages import EVStatus, Telemetry, decode, encode
from services.aggregator.live import LiveOptions, run_live
from services.openadr_ven.vtn import curve_intervals
from tests.openadr.conftest import SITE, STEP, grid_now, lab_vtn

pytestmark = pytest.mark.slow


def test_an_event_is_followed_live_reported_and_a_modify_cancel_and_lost_vtn_take_effect_at_the_next_step(
        bus, ven, tmp_path):
    base = tmp_path / "base.csv"
    base.write_text("".join(f"{h:02d}:00,3.0\n" for h in range(24)))  # the curve without events: 3 kW
    period = 0.4
    tel: list[Telemetry] = []
    stop = threading.Event()
    with lab_vtn(poll_s=1, report_s=1) as vt, open_session(bus) as session:
        port = vt.vtn.port
        sub = session.declare_subscriber(Keys(SITE).telemetry, lambda s: tel.append(decode(s.payload.to_bytes(),
                                                                                          Telemetry)))
        agg = threading.Thread(target=run_live, args=(Config(), bus, Case.load, make_policy("greedy"), LiveOptions(
            period_s=period, stop=stop, query_timeout_s=0.3)), daemon=True)
        agg.start()

        def stations() -> None:  # two EVs drawing 3.5 kW each: the fleet's 7 kW
            seq = 0
            while not stop.wait(0.3):
                for ev in ("ev-1", "ev-2"):
                    seq += 1
                    session.put(Keys(SITE).status(ev), encode(EVStatus(
                        seq=seq, time=time.time(), ev_id=ev, station_id=f"st-{ev}", plugged=True,
                        departure=time.time() + 8 * 3600, energy_needed_kwh=10.0, energy_to_full_kwh=12.0,
                        power_kw=3.5, max_power_kw=7.0)))

        threading.Thread(target=stations, daemon=True).start()
        ven.start(vt.vtn.url, OpenADRConfig(base_curve=base, vtn_timeout_s=2.0, retry_s=0.2))
        t0 = grid_now()
        eid = vt.call(vt.vtn.send, SITE, curve_intervals(t0, STEP, [12.5] * 6))

        def shows(kw: float, after: float = 0.0) -> bool:
            return any(t.reference_kw == kw and t.time > after for t in tel)

        ven.wait(lambda: shows(12.5), what="the event's setpoint in the aggregator's telemetry")
        ven.wait(lambda: 7.0 in [v for _, v in vt.vtn.reports.get(SITE, [])], what="a report of the fleet's 7 kW")
        assert vt.vtn.opts[eid] == "optIn"

        for change, kw in ((lambda: vt.call(vt.vtn.modify, SITE, eid, [20.0] * 6), 20.0),
                           (lambda: vt.call(vt.vtn.cancel, SITE, eid), 3.0)):
            n = len(ven.refs)
            change()
            ven.wait(lambda n=n, kw=kw: any(m.values_kw[0] == kw for _, m in ven.refs[n:]), what=f"{kw} kW published")
            stamp = next(m.time for _, m in ven.refs[n:] if m.values_kw[0] == kw)
            ven.wait(lambda stamp=stamp: any(t.time > stamp + 0.1 for t in tel), what="the next control step")
            first = next(t for t in tel if t.time > stamp + 0.1)
            assert first.reference_kw == kw, (kw, first.reference_kw)  # the first step after it follows it

        vt.stop()  # the VTN goes away: the curve in force stays, flagged
        ven.wait(lambda: any("unreachable" in t.flags.get("reference_feed", "") for t in tel), what="the flag")
        flagged = next(t for t in tel if "reference_feed" in t.flags)
        assert flagged.reference_kw == 3.0 and "the last accepted schedule stays in force" in \
            flagged.flags["reference_feed"]
        n = len(tel)
        with lab_vtn(poll_s=1, port=port):  # back on the same address: the flag goes
            ven.wait(lambda: any("reference_feed" not in t.flags for t in tel[n:] if t.time > flagged.time),
                     timeout=15, what="the flag cleared")
        stop.set()
        agg.join(10)
        sub.undeclare()
    counts = ven.finish()
    assert counts["opt_in"] == 2 and counts["modified"] == 1 and counts["cancelled"] == 1 and counts["vtn_lost"] >= 1


def test_a_vtn_down_at_start_gives_no_schedule_until_it_is_up_then_the_event_arrives(bus, ven):
    from common.wire.bus import free_port

    port = free_port()
    ven.start(f"http://127.0.0.1:{port}/OpenADR2/Simple/2.0b", OpenADRConfig(retry_s=0.2, retry_max_s=0.4))
    time.sleep(1.5)
    assert ven.refs == []  # nothing to publish: the aggregator's own fallback (0 kW, flagged `reference`)
    with lab_vtn(port=port, poll_s=1) as vt:
        vt.call(vt.vtn.send, SITE, curve_intervals(grid_now(), STEP, [9.0] * 3))
        ven.wait(lambda: any(m.values_kw == [9.0] * 3 for _, m in ven.refs), what="the event after the VTN came up")
    counts = ven.finish()
    assert counts["not_registered"] >= 2 and counts["vtn_unreachable"] >= 2
    assert any("not registered" in line and "trying again" in line for line in ven.lines)


def test_a_vtn_that_forgets_the_ven_gets_it_registered_again_and_its_next_event_answered(bus, ven):
    with lab_vtn(poll_s=1) as vt:
        ven.start(vt.vtn.url, OpenADRConfig(retry_s=0.2))
        ven.wait(lambda: SITE in vt.vtn.registered, what="the registration")
        vt.call(vt.vtn.forget, SITE)  # as a restarted VTN: the next poll is answered with oadrRequestReregistration
        ven.wait(lambda: SITE not in vt.vtn.forgotten, what="the VEN registering again")
        eid = vt.call(vt.vtn.send, SITE, curve_intervals(grid_now(), STEP, [7.5] * 3))
        ven.wait(lambda: vt.vtn.opts.get(eid) == "optIn", what="the answer to the event sent after")
        ven.wait(lambda: any(m.values_kw == [7.5] * 3 for _, m in ven.refs), what="the event's curve published")
    counts = ven.finish()
    assert counts["reregistration"] == 1 and counts["opt_in"] == 1
    assert any("asked us to register again" in line for line in ven.lines)


def test_malformed_past_broken_and_overlapping_events_each_handled_logged_and_counted(bus, ven):
    garble = {"polls": 0}

    @web.middleware
    async def garbled(request, handler):  # a poll answered with what the OpenADR schema does not allow
        response = await handler(request)
        if garble["polls"] and request.path.endswith("OadrPoll"):
            garble["polls"] -= 1
            return web.Response(body=b"<oadrPayload><not-openadr/></oadrPayload>", content_type="application/xml")
        return response

    with lab_vtn(poll_s=1, middlewares=(garbled,)) as vt:
        t0 = grid_now()
        ven.start(vt.vtn.url, OpenADRConfig(retry_s=0.2))
        ven.wait(lambda: any("enrolled" in line for line in ven.lines), what="enrolment")
        garble["polls"] = 2
        ven.wait(lambda: garble["polls"] == 0, what="two garbled polls")
        past = vt.call(vt.vtn.send, SITE, curve_intervals(t0 - 4 * STEP, STEP, [5.0, 5.0]))
        bad = vt.call(vt.vtn.send, SITE, curve_intervals(t0, STEP, [-5.0]))
        low = vt.call(vt.vtn.send, SITE, curve_intervals(t0, STEP, [1.0, 1.0, 1.0]), priority=2)
        high = vt.call(vt.vtn.send, SITE, curve_intervals(t0 + STEP, STEP, [7.0]), priority=1)
        ven.wait(lambda: bad in vt.vtn.opts and high in vt.vtn.opts, what="the answers")
        assert vt.vtn.opts[bad] == "optOut" and vt.vtn.opts[low] == vt.vtn.opts[high] == "optIn"
        assert past not in vt.vtn.opts  # a completed event is not answered
        ven.wait(lambda: any(m.start == t0 and m.values_kw == [1.0, 7.0, 1.0] for _, m in ven.refs),
                 what="priority 1 over priority 2 where they meet")
        assert not any(m.start < t0 for _, m in ven.refs)  # nothing of the past event
    counts = ven.finish()
    assert counts["malformed_xml"] == 2 and counts["past"] == 1 and counts["malformed_event"] == 1
    assert counts["overlap"] >= 1
    assert any("fails the OpenADR 2.0b schema" in line for line in ven.lines)
    assert any("refused (malformed_event)" in line and "out of range" in line for line in ven.lines)


def test_a_skewed_clock_moves_the_events_onto_ours_flagged(bus, ven):
    with lab_vtn(poll_s=1) as vt:
        t0 = grid_now()
        vt.call(vt.vtn.send, SITE, curve_intervals(t0 + 2 * STEP, STEP, [4.0]))
        # Our clock 15 min ahead of the VTN's (its HTTP Date): its t0 + 2 steps is our t0 + 2 steps + 900 s.
        ven.start(vt.vtn.url, OpenADRConfig(retry_s=0.2, max_clock_skew_s=30), now=lambda: time.time() + 900)
        ven.wait(lambda: any(m.flag and "clock" in m.flag for _, m in ven.refs), what="the clock flag")
        moved = [m for _, m in ven.refs if m.flag and "clock" in m.flag][-1]
        offset = float(re.search(r"clock is ([-+]\d+) s from ours", moved.flag)[1])
        assert -902 <= offset <= -899  # the HTTP Date's whole seconds
        # The 4 kW over t0 + 2 steps … + 1 step of the VTN's clock, 900 s later on ours: across two of our steps.
        # When the event came before the skew was measured, it was first placed on the VTN's times: the moved
        # schedule then begins at that step, withdrawn (0 kW) — a CI run saw [0, 2, 2] from t0 + 2 steps.
        kw = {round(moved.start + i * STEP): v for i, v in enumerate(moved.values_kw)}
        first, second = round(t0 + 3 * STEP), round(t0 + 4 * STEP)
        assert min(kw) >= t0 + 2 * STEP and all(v == 0.0 for k, v in kw.items() if k < first), kw
        assert kw[first] + kw[second] == pytest.approx(4.0)
        # The event starts |offset| − 600 s into our step t0 + 3 steps and covers the rest of it (the test read the
        # covered part as the uncovered one, which agrees only at exactly 900 s: it failed whenever the Date's whole
        # seconds gave 899 or 901).
        assert kw[first] == pytest.approx(4.0 * (600 - (-offset - 600)) / 600)
    assert ven.finish()["clock_skew"] == 1


def test_tls_with_signed_messages_and_the_vtns_fingerprint(bus, ven, tmp_path):
    from openleadr.utils import certificate_fingerprint

    from services.security import _openssl_path, issue, make_ca

    openssl = _openssl_path()
    ca = make_ca(openssl, tmp_path / "ca", "lab")
    issue(openssl, ca, tmp_path / "vtn.pem", tmp_path / "vtn.key", "vtn", ["127.0.0.1"])
    issue(openssl, ca, tmp_path / "ven.pem", tmp_path / "ven.key", SITE)
    vtn_fp = certificate_fingerprint((tmp_path / "vtn.pem").read_text())
    ven_fp = certificate_fingerprint((tmp_path / "ven.pem").read_text())
    tls = {"http_cert": str(tmp_path / "vtn.pem"), "http_key": str(tmp_path / "vtn.key"),
           "http_ca_file": str(ca[0]), "cert": str(tmp_path / "vtn.pem"), "key": str(tmp_path / "vtn.key")}
    sec = OpenADRSecurity(cert=tmp_path / "ven.pem", key=tmp_path / "ven.key", ca_file=ca[0], vtn_fingerprint=vtn_fp)
    with lab_vtn(poll_s=1, tls=tls, ven_fingerprints={SITE: ven_fp}) as vt:
        assert vt.vtn.url.startswith("https://")
        vt.call(vt.vtn.send, SITE, curve_intervals(grid_now(), STEP, [6.0]))
        ven.start(vt.vtn.url, OpenADRConfig(retry_s=0.2, security=sec))
        ven.wait(lambda: any(m.values_kw == [6.0] for _, m in ven.refs), what="the event over TLS, signed")
        ven.finish()
        wrong = OpenADRSecurity(cert=tmp_path / "ven.pem", key=tmp_path / "ven.key", ca_file=ca[0],
                         vtn_fingerprint="00:11:22:33:44:55:66:77:88:99")
        ven.stop.clear()
        ven.lines.clear()
        ven.start(vt.vtn.url, OpenADRConfig(retry_s=0.2, security=wrong))
        # the fault's own line ("VTN …: fingerprint: …"), not the start-up line that shows our certificate's
        ven.wait(lambda: any(": fingerprint: " in line for line in ven.lines), what="the foreign fingerprint refused")
    counts = ven.finish()
    assert counts["fingerprint"] >= 1 and "opt_in" not in counts


def test_the_cli_ven_reads_openadr_from_config_stops_cleanly_on_sigterm_writes_counters(bus, tmp_path):
    config = tmp_path / "site.toml"  # the common config: the fleet's section and the VEN's side by side
    config.write_text('[fleet]\nn_evs = 4\n\n[openadr]\nopt = "never"\nretry_s = 0.2\n')
    with lab_vtn(poll_s=1) as vt:
        vt.call(vt.vtn.send, SITE, curve_intervals(grid_now(), STEP, [2.0]))
        stats = tmp_path / "stats.json"
        p = subprocess.Popen([sys.executable, "-m", "services", "openadr-ven", "--vtn-url", vt.vtn.url, "--ven-name",
                              SITE, "--site", SITE, "--connect", bus.connect[0], "--config", str(config),
                              "--stats", str(stats)], stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 30
        while not vt.vtn.opts and time.monotonic() < deadline:
            time.sleep(0.1)
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=15)
    assert p.returncode == 0, err
    assert list(vt.vtn.opts.values()) == ["optOut"]  # `[openadr] opt = "never"` was read from --config
    assert json.loads(stats.read_text())["opt_out"] == 1 and "stopped" in err
