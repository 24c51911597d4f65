"""The portfolio page (`evfleet monitor --web --site '*'`): `PortfolioState` fed hand-made telemetry of several
sites (the totals, a site gone quiet, a site's refused messages), the feed's refusals on a real router, and the
page's JSON over real HTTP with the single-site page's access rules."""

from __future__ import annotations

import contextlib
import json
import queue
import time

import pytest

from common.model.config import Config
from common.wire.bus import BusConfig, Keys, free_port, open_session, router_config
from common.wire.messages import encode
from services.monitor import ALL_SITES, BusEvent, MonitorFeed, SiteRejections
from services.webmon.app import WebMonitor
from services.webmon.portfolio import PortfolioState
from services.webmon.state import MonitorState
from tests.webmon.conftest import telemetry
from tests.webmon.test_app import TOKEN, get, read_events, serving


def tel(site: str, step: int, fleet: float, ref: float, at: float, **extra: object) -> BusEvent:
    return BusEvent("telemetry", Keys(site).telemetry, telemetry(step, fleet, pv=None, reference=ref, **extra), at)


def portfolio(**kw) -> PortfolioState:
    return PortfolioState(Config(), now=0.0, **kw)


def test_the_sites_add_up_to_the_total_at_every_step_and_now() -> None:
    st = portfolio()
    for k, (n, s) in enumerate([(20.0, 12.0), (24.0, 14.0), (22.0, None)]):
        st.apply(tel("north", k, n, 25.0, at=1000.0 + k, band_min_kw=5.0, band_max_kw=30.0))
        if s is not None:
            st.apply(tel("south", k, s, 10.0, at=1000.0 + k, headroom_kw=50.0 - s, max_kw=50.0,
                         band_min_kw=0.0, band_max_kw=40.0))
    assert set(st.sites) == {"north", "south"} and all(isinstance(s, MonitorState) for s in st.sites.values())
    snap = json.loads(json.dumps(st.snapshot(now=1003.0), allow_nan=False))  # what a page receives
    assert snap["kind"] == "portfolio" and snap["total"]["day"] == 0
    pts = snap["total"]["points"]
    assert [(p["step"], p["minute"], p["fleet_kw"], p["reference_kw"], p["sites"]) for p in pts] == [
        (0, 0, 32.0, 35.0, 2), (1, 10, 38.0, 35.0, 2), (2, 20, 22.0, 25.0, 1)]  # south's step 2 has not come
    assert (pts[0]["band_min_kw"], pts[0]["band_max_kw"], pts[0]["pv_kw"]) == (5.0, 70.0, None)
    # Each site's part is its own MonitorState's: its chart and latest figures.
    south = snap["sites"]["south"]
    assert [p["fleet_kw"] for p in south["chart"]["points"]] == [12.0, 14.0] and "evs" not in south
    assert south["latest"]["headroom_kw"] == 36.0 and south["latest"]["max_kw"] == 50.0
    assert south["today"]["tracking_rmse_kw"] == pytest.approx(((2**2 + 4**2) / 2) ** 0.5)
    tot = snap["status"]["totals"]
    assert (tot["fleet_kw"], tot["reference_kw"], tot["error_kw"]) == (22.0 + 14.0, 35.0, 1.0)
    assert (tot["headroom_kw"], tot["max_kw"], tot["limited"]) == (36.0, 50.0, 1)
    assert tot["counted"] == ["north", "south"] and tot["stale"] == []
    assert snap["counters"]["sites"] == 2 and snap["counters"]["telemetry"] == 5
    st.apply(tel("south", 2, 16.0, 10.0, at=1002.5))  # late: the total at step 2 is made whole again
    (last,) = [p for p in st.snapshot(now=1003.0)["total"]["points"] if p["step"] == 2]
    assert (last["fleet_kw"], last["reference_kw"], last["sites"], last["band_max_kw"]) == (38.0, 35.0, 2, None)


def test_a_pv_site_adds_its_power_to_the_total_and_its_pv_apart_never_to_the_references() -> None:
    st = portfolio()
    st.apply(tel("north", 0, 20.0, 25.0, at=1000.0))
    st.apply(BusEvent("telemetry", Keys("east").telemetry, telemetry(0, 6.0, pv=8.0), 1000.0))
    (p,) = st.total_chart()["points"]
    assert (p["fleet_kw"], p["reference_kw"], p["pv_kw"]) == (26.0, 25.0, 8.0)
    tot = st.status(now=1000.5)["totals"]
    assert (tot["fleet_kw"], tot["reference_kw"], tot["pv_kw"], tot["error_kw"], tot["tracking"]) == (
        26.0, 25.0, 8.0, -5.0, 1)


def test_a_site_that_goes_quiet_is_stale_and_left_out_of_the_total_now() -> None:
    st = portfolio(quiet_after_s=5.0)
    assert st.status(now=1.0)["waiting"] and not st.status(now=1.0)["quiet"]
    st.apply(tel("north", 0, 20.0, 25.0, at=1000.0))
    for k in range(3):
        st.apply(tel("south", k, 12.0, 10.0, at=1000.0 + 4 * k))
    s = st.status(now=1009.0)
    assert s["sites"]["north"]["quiet"] and not s["sites"]["south"]["quiet"]
    assert not s["quiet"] and not s["waiting"] and s["last_telemetry_at"] == 1008.0
    assert (s["totals"]["counted"], s["totals"]["stale"], s["totals"]["fleet_kw"]) == (["south"], ["north"], 12.0)
    # On the chart north's one point holds for its step only: the total beyond it is south's alone.
    assert [p["sites"] for p in st.total_chart()["points"]] == [2, 1, 1]
    assert st.status(now=1100.0)["quiet"]  # every site quiet: the page says 'no data since …'


def test_a_sites_refused_messages_are_counted_on_its_card_and_the_page() -> None:
    st = portfolio()
    st.apply(tel("south", 0, 12.0, 10.0, at=1000.0))
    st.take_delta(now=1000.0)
    assert not st.dirty
    st.take_rejected({"not_msgpack": 2, "bad_site": 1}, {"south": {"not_msgpack": 1}, "ghost": {"not_msgpack": 1}})
    assert st.dirty
    d = st.take_delta(now=1001.0)
    assert list(d["sites"]) == ["south"] and d["sites"]["south"]["counters"]["monitor_rejected"] == {"not_msgpack": 1}
    assert d["counters"]["monitor_rejected"] == {"not_msgpack": 2, "bad_site": 1}
    assert d["counters"]["rejected_by_site"]["ghost"] == {"not_msgpack": 1}  # no telemetry yet: no card, counted
    st.take_rejected({"not_msgpack": 2, "bad_site": 1}, {"south": {"not_msgpack": 1}, "ghost": {"not_msgpack": 1}})
    assert not st.dirty  # the same counts: nothing to send
    st.apply(BusEvent("telemetry", "evfleet/bad site/telemetry", telemetry(0, 1.0), 1000.0))
    assert st.refused == 1 and set(st.sites) == {"south"}  # never a card for a name no site can have


def test_deltas_carry_the_sites_that_changed_and_the_whole_total() -> None:
    st = portfolio()
    st.apply(tel("north", 0, 20.0, 25.0, at=1000.0))
    st.apply(tel("south", 0, 12.0, 10.0, at=1000.0))
    first = st.take_delta(now=1000.0)
    assert sorted(first["sites"]) == ["north", "south"]
    st.apply(tel("north", 1, 21.0, 25.0, at=1001.0))
    d = st.take_delta(now=1001.0)
    assert list(d["sites"]) == ["north"]
    chart = d["sites"]["north"]["chart"]
    assert chart["from"] == 1 and [p["fleet_kw"] for p in chart["points"]] == [21.0]
    assert [p["fleet_kw"] for p in d["total"]["points"]] == [32.0, 21.0]


def test_site_rejections_count_by_site_and_leave_keys_of_no_site_by_reason_only() -> None:
    r = SiteRejections(max_sites=2)
    r.add("not_msgpack", 1, "evfleet/a/telemetry")
    r.add("not_msgpack", 2, "evfleet/a/telemetry")
    r.add("bad_site", 1, "evfleet/a+b/telemetry")
    r.add("future", 1, "evfleet/b/telemetry")
    r.add("future", 1, "evfleet/c/telemetry")  # a third site: by reason only
    assert r.snapshot() == {"not_msgpack": 3, "bad_site": 1, "future": 2}
    assert r.snapshot_by_site() == {"a": {"not_msgpack": 3}, "b": {"future": 1}}


def _drain(feed: MonitorFeed, n: int, timeout_s: float = 10.0) -> list:
    out, deadline = [], time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        with contextlib.suppress(queue.Empty):
            out.append(feed.get(timeout=0.2))
    return out


def test_the_feed_of_every_site_refuses_bad_site_names_garbage_and_sites_beyond_its_limit() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(router_config(ep)), open_session(BusConfig(site="x", connect=(ep,))) as pub, \
            open_session(BusConfig(site="portfolio", connect=(ep,))) as sub:
        feed = MonitorFeed(sub, ALL_SITES, max_sites=2)
        try:
            time.sleep(0.3)  # the subscription reaches the router
            pub.put(Keys("north").telemetry, encode(telemetry(0, 20.0, pv=None, reference=25.0)))
            pub.put(Keys("south").telemetry, encode(telemetry(0, 12.0, pv=None, reference=10.0)))
            pub.put(Keys("south").telemetry, b"\x93garbage")
            pub.put("evfleet/bad+site/telemetry", encode(telemetry(0, 1.0)))
            pub.put(Keys("third").telemetry, encode(telemetry(0, 1.0)))
            pub.put(Keys("north").reference, b"not telemetry, not subscribed")
            events = _drain(feed, 2)
            time.sleep(0.3)
            assert sorted(e.key for e in events) == [Keys("north").telemetry, Keys("south").telemetry]
            assert feed.rejected == {"not_msgpack": 1, "bad_site": 1, "site_limit": 1}
            assert feed.rejected_by_site == {"south": {"not_msgpack": 1}, "third": {"site_limit": 1}}
            assert feed.sites == {"north", "south"}
        finally:
            feed.close()


def test_the_portfolio_json_over_http_with_the_single_site_pages_access_rules() -> None:
    st = portfolio()
    web = WebMonitor(st, token=TOKEN, loopback_only=False)
    web.apply(tel("north", 0, 20.0, 25.0, at=time.time()))
    web.apply(tel("south", 0, 12.0, 10.0, at=time.time()))
    web.flush({"not_msgpack": 1}, by_site={"south": {"not_msgpack": 1}})
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with serving(web) as url:
        for path in ("/", "/events", "/api/snapshot"):
            assert get(url + path)[0] == 403, path  # the same guard as one site's page
        code, headers, body = get(url + "/api/snapshot", auth)
        assert code == 200 and headers["content-type"] == "application/json"
        assert "default-src 'self'" in headers["content-security-policy"]
        snap = json.loads(body)
        assert sorted(snap["sites"]) == ["north", "south"] and snap["site"] == "*"
        assert [p["fleet_kw"] for p in snap["total"]["points"]] == [32.0]
        assert snap["status"]["totals"]["reference_kw"] == 35.0
        assert snap["sites"]["south"]["counters"]["monitor_rejected"] == {"not_msgpack": 1}
        code, _, page = get(url + "/", auth)
        assert code == 200 and '"mode":"portfolio"' in page
        (kind, first), (kind2, status) = read_events(url, 2, auth)
        assert kind == "snapshot" and sorted(first["sites"]) == ["north", "south"]
        assert kind2 == "status" and set(status["sites"]) == {"north", "south"} and "totals" in status


def test_the_terminal_and_the_page_total_the_portfolio_alike() -> None:
    """One definition (`services.monitor.portfolio_totals`): a PV site's charging is no tracking error, and a site
    gone quiet is left out of the total, in the terminal's portfolio line as on the page."""
    from zoneinfo import ZoneInfo

    from services.monitor import PortfolioView

    page, line = portfolio(quiet_after_s=30.0), PortfolioView(control_s=1200.0, quiet_after=30.0)
    events = [tel("north", 0, 20.0, 25.0, at=1000.0),
              BusEvent("telemetry", Keys("sunny").telemetry, telemetry(0, 40.0, pv=45.0), 1000.0),
              tel("south", 0, 12.0, 10.0, at=960.0)]  # 40 s before: quiet past 30 s
    for ev in events:
        page.apply(ev)
        line.take(ev.key, ev.message, ev.at)
    tot = page.status(now=1000.0)["totals"]
    assert (tot["fleet_kw"], tot["reference_kw"], tot["error_kw"], tot["pv_kw"]) == (60.0, 25.0, -5.0, 45.0)
    assert tot["counted"] == ["north", "sunny"] and tot["stale"] == ["south"]
    text = line.line(ZoneInfo(Config().time.timezone), now=1000.0)
    assert "portfolio of 2: fleet     60.0 kW  ref     25.0 kW  error     -5.0 kW  PV     45.0 kW" in text
    assert text.endswith("stale south")
