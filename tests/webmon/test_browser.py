"""The live page and the report in a real headless browser (Debian's Chromium driven by playwright).

The live test runs `evfleet up` (20 EVs, one PV day paced to about 24 s) with `evfleet monitor --web` on its
router, and a plain subscriber of its own that records every telemetry and status. Two browser contexts
watch: the first from the start, the second opened mid-run. It checks that the chart and the EV table
move while the day runs, that what the page shows equals what the bus carried (and the run's own
`summary.json`), that the late page shows the same figures as the early one, and that both say 'no data
since …' once the services stop. A screenshot is kept in the test's tmp dir (and copied to
`$EVFLEET_MONITOR_SCREENSHOT` when set: how docs/monitor.png is made).

Chromium is /usr/bin/chromium (`apt-get install -y chromium`; `.ci/run` installs it): without it, or
without playwright, these tests skip with the reason — except in CI, where they fail.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common.wire.bus import BusConfig, Keys, free_port, open_session, router_config
from common.wire.messages import EVStatus, Telemetry, decode, encode
from tests.webmon.conftest import telemetry

pytestmark = pytest.mark.slow

CHROMIUM = Path("/usr/bin/chromium")
# The closed network of the CI machines refuses Chromium's background connections: none are made.
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
EVS = 20
SPEED = 3600  # a simulated day in 24 s of wall time: the page sees a hundred updates or so
QUIET_S = 3


def _need_browser():
    missing = []
    if not CHROMIUM.is_file():
        missing.append(f"{CHROMIUM} (apt-get install -y chromium)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        sync_playwright = None
        missing.append("the playwright package (pip install -e '.[test]')")
    if missing:
        if os.environ.get("CI"):
            pytest.fail(f"CI runs the browser tests, but this machine lacks {' and '.join(missing)}")
        pytest.skip(f"no headless browser here: {' and '.join(missing)}")
    return sync_playwright


@contextlib.contextmanager
def chromium():
    sync_playwright = _need_browser()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)  # a fresh profile each launch
        try:
            yield browser
        finally:
            browser.close()


def _stop(proc: subprocess.Popen) -> None:
    """Stop a process as Ctrl-C would: `up` then stops its router and services itself."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _wait_for_url(log: Path, proc: subprocess.Popen, timeout_s: float = 60) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = re.search(r"serving (http://\S+/)", log.read_text())
        if m:
            return m.group(1).rstrip(";")
        assert proc.poll() is None, log.read_text()
        time.sleep(0.1)
    raise AssertionError(f"the web monitor never said where it serves: {log.read_text()}")


def _chart(page) -> list[dict]:
    """The chart's points as the page holds them (its hover targets carry each point's figures)."""
    return page.eval_on_selector_all("#chart circle[data-step]", """cs => cs.map(c => ({
        step: +c.dataset.step, fleet_kw: +c.dataset.fleet, signal_kw: +c.dataset.signal, action: +c.dataset.action,
        n_min: +c.dataset.nMin, n_max: +c.dataset.nMax, reward: +c.dataset.reward}))""")


def _table(page) -> dict[str, dict[str, str]]:
    return page.eval_on_selector_all("#evs tbody tr[data-ev]", """rs => Object.fromEntries(rs.map(r => [r.dataset.ev,
        Object.fromEntries(Array.from(r.cells).map(c => [c.dataset.key, c.dataset.value]))]))""")


def _tiles(page) -> dict[str, str]:
    return page.eval_on_selector_all("[id^=v-]", "es => Object.fromEntries(es.map(e => [e.id, e.dataset.value]))")


class Recorder:
    """Every telemetry and the latest status of every EV on `up`'s router, from a session of its own
    (opened in a thread before the run, as the monitor is: both retry until the router is up)."""

    def __init__(self, endpoint: str) -> None:
        self.bus = BusConfig(site="up", connect=(endpoint,))
        self.telemetry: dict[int, Telemetry] = {}
        self.statuses: dict[str, EVStatus] = {}
        self.ready, self._stop = threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> Recorder:
        self._thread.start()
        return self

    def _on_telemetry(self, sample) -> None:
        t = decode(sample.payload.to_bytes(), Telemetry)
        self.telemetry[t.step] = t

    def _on_status(self, sample) -> None:
        s = decode(sample.payload.to_bytes(), EVStatus)
        self.statuses[s.ev_id] = s

    def _run(self) -> None:
        keys = Keys("up")
        with open_session(self.bus) as session:
            subs = [session.declare_subscriber(keys.telemetry, self._on_telemetry),
                    session.declare_subscriber(keys.all_status, self._on_status)]
            self.ready.set()
            self._stop.wait()
            for sub in subs:
                sub.undeclare()

    def wait_for(self, step: int, timeout_s: float = 5.0) -> Telemetry:
        deadline = time.monotonic() + timeout_s
        while step not in self.telemetry and time.monotonic() < deadline:
            time.sleep(0.02)
        return self.telemetry[step]

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(10)


def _one_instant(page) -> dict:
    """The tiles and the chart's last step, read in one go (the page renders synchronously): one telemetry's."""
    return page.evaluate("""() => { const v = (id) => +document.getElementById(id).dataset.value;
        return {time: v('v-when'), fleet: v('v-fleet'), signal: v('v-signal'), action: v('v-action'),
                step: +document.getElementById('chart').dataset.lastStep}; }""")


def _points(page) -> int:
    return page.eval_on_selector_all("#chart circle[data-step]", "cs => cs.length")


def test_the_live_page_follows_a_run_in_two_browsers_and_goes_quiet_when_it_ends(tmp_path) -> None:
    with chromium() as browser:
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        mon_log = tmp_path / "monitor.log"
        mon = subprocess.Popen([sys.executable, "-m", "services", "monitor", "--web", "--listen", "127.0.0.1:0",
                                "--connect", endpoint, "--site", "up", "--quiet-after", str(QUIET_S)],
                               stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=mon_log.open("w"))
        recorder = Recorder(endpoint)
        up = None
        try:
            url = _wait_for_url(mon_log, mon)
            page = browser.new_context(viewport={"width": 1400, "height": 1000}).new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url)
            page.wait_for_selector("#conn[data-state=waiting], #conn[data-state=quiet]", timeout=20_000)
            recorder.start()
            up = subprocess.Popen([sys.executable, "-m", "services", "up", "--case", "pv", "--policy", "greedy",
                                   "--days", "1", "--evs", str(EVS), "--speed", str(SPEED), "--port", str(port),
                                   "--out", str(tmp_path / "run")], stdin=subprocess.DEVNULL,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            assert recorder.ready.wait(60), "the recorder never reached the router"

            # -- while the day runs: the chart and the table move, the tiles are a telemetry's figures --
            page.wait_for_function("() => document.querySelectorAll('#chart circle[data-step]').length >= 10",
                                   timeout=60_000)
            early_points, early_table = _points(page), _table(page)
            shown = _one_instant(page)
            t = recorder.wait_for(shown["step"])
            assert (shown["time"], shown["fleet"], shown["signal"], shown["action"]) == (
                t.time, t.fleet_kw, t.pv_kw, t.action)
            page2 = browser.new_context(viewport={"width": 1400, "height": 1000}).new_page()  # a second viewer
            page2.on("pageerror", lambda e: errors.append(str(e)))
            page2.goto(url)
            page.wait_for_function("n => document.querySelectorAll('#chart circle[data-step]').length > n",
                                   arg=early_points + 20, timeout=60_000)
            assert _table(page) != early_table
            _, err = up.communicate(timeout=180)
            assert up.returncode == 0, err
            for p in (page, page2):  # the services are gone: both pages say so
                p.wait_for_selector("#quiet:not([hidden])", timeout=30_000)
                assert p.get_attribute("#conn", "data-state") == "quiet"
                assert "No data since" in p.inner_text("#quiet")
            recorder.stop()

            # -- after the run: both pages show the same, and it is what the bus carried -------------
            chart, table, tiles = _chart(page), _table(page), _tiles(page)
            assert (chart, table, tiles) == (_chart(page2), _table(page2), _tiles(page2))
            telemetry, statuses = recorder.telemetry, recorder.statuses
            assert len(chart) >= 100, len(chart)  # the monitor was on the router before the day began
            for point in chart:
                t = telemetry[point["step"]]
                assert point == {"step": t.step, "fleet_kw": t.fleet_kw, "signal_kw": t.pv_kw, "action": t.action,
                                 "n_min": t.n_min, "n_max": t.n_max, "reward": t.reward}
            last = telemetry[max(telemetry)]
            assert float(tiles["v-fleet"]) == last.fleet_kw and float(tiles["v-signal"]) == last.pv_kw
            assert int(tiles["v-plugged"]) == last.n_plugged and int(tiles["v-departures"]) == last.departures
            assert float(tiles["v-reward-today"]) == pytest.approx(sum(p["reward"] for p in chart), rel=1e-12)
            assert int(tiles["v-telemetry-n"]) == len(chart)
            assert int(tiles["v-failsafe-steps"]) == 0 and float(tiles["v-latency-p50"]) > 0
            assert set(table) == set(statuses) and len(table) == EVS
            for ev_id, s in statuses.items():
                row = table[ev_id]
                assert row["plugged"] == str(s.plugged).lower() and float(row["need"]) == s.soc
                assert row["departure"] == (repr(s.departure).removesuffix(".0") if s.plugged else "")
            summary = json.loads((tmp_path / "run" / "summary.json").read_text())["per_day"][0]
            day = page.eval_on_selector_all("#days tbody tr[data-day='0'] td",
                                            "cs => Object.fromEntries(cs.map(c => [c.dataset.key, c.dataset.value]))")
            if len(chart) == 144:  # seen whole: the run's own figures (the same function makes both)
                for k in ("reward", "energy_kwh", "pv_kwh", "pv_used_kwh", "pv_utilisation", "forced"):
                    assert float(day[k]) == pytest.approx(summary[k], rel=1e-9), k
            else:
                assert int(day["steps_seen"]) == len(chart) < 144
            shot = tmp_path / "monitor.png"
            page.screenshot(path=str(shot), full_page=True)
            assert shot.stat().st_size > 20_000
            if os.environ.get("EVFLEET_MONITOR_SCREENSHOT"):
                shutil.copyfile(shot, os.environ["EVFLEET_MONITOR_SCREENSHOT"])
            assert errors == []
        finally:
            if up is not None:
                _stop(up)
            recorder.stop()
            _stop(mon)
    text = mon_log.read_text()
    assert "Traceback" not in text, text


def _wait_for_log(log: Path, proc: subprocess.Popen, text: str, timeout_s: float = 30) -> None:
    deadline = time.monotonic() + timeout_s
    while text not in log.read_text():
        assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
        time.sleep(0.1)


def _cards(page) -> dict[str, dict[str, str]]:
    """Each site card's figures (`data-value`), its stale marker and its chart's last step."""
    return page.eval_on_selector_all("#sites .site-card", """cs => Object.fromEntries(cs.map(c => [c.dataset.site,
        Object.assign(Object.fromEntries(Array.from(c.querySelectorAll('[data-key]')).map(e => [e.dataset.key,
        e.dataset.value])), {stale: c.dataset.stale, last_step: c.querySelector('svg').dataset.lastStep})]))""")


def test_the_portfolio_page_shows_every_site_and_their_total(tmp_path) -> None:
    """`monitor --web --site '*'` on a router where three sites publish telemetry (two tracking a reference, one
    PV; one under a power limit): a card per site as its telemetry arrives, the total against the sum of the
    references; a site that stops is marked stale and left out of the total now; a refused message is counted
    on its site's card."""
    sites = {"north": dict(reference=25.0, band_min_kw=5.0, band_max_kw=30.0),
             "south": dict(reference=10.0, max_kw=50.0, band_min_kw=0.0, band_max_kw=40.0),
             "east": dict(pv=8.0, reference=None)}
    fleet = {"north": 20.0, "south": 12.0, "east": 6.0}
    sent: dict[str, dict[int, Telemetry]] = {s: {} for s in sites}

    def publish(pub, site: str, k: int) -> None:
        kw = fleet[site] + k
        extra = dict(sites[site])
        if "max_kw" in extra:
            extra["headroom_kw"] = extra["max_kw"] - kw
        t = telemetry(k, kw, pv=extra.pop("pv", None), **extra)
        sent[site][k] = t
        pub.put(Keys(site).telemetry, encode(t))

    with chromium() as browser:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        mon_log = tmp_path / "monitor.log"
        with open_session(router_config(endpoint)), open_session(BusConfig(site="x", connect=(endpoint,))) as pub:
            mon = subprocess.Popen([sys.executable, "-m", "services", "monitor", "--web", "--site", "*", "--listen",
                                    "127.0.0.1:0", "--connect", endpoint, "--quiet-after", str(QUIET_S)],
                                   stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=mon_log.open("w"))
            try:
                url = _wait_for_url(mon_log, mon)
                _wait_for_log(mon_log, mon, "subscribed to evfleet/*/telemetry")
                page = browser.new_context(viewport={"width": 1400, "height": 1000}).new_page()
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.goto(url)
                # 'waiting' lasts QUIET_S after the monitor starts: a browser slower than that to show the page
                # (a loaded machine) finds it already 'quiet', which must still say that nothing has come yet
                page.wait_for_selector("#conn[data-state=waiting], #conn[data-state=quiet]", timeout=20_000)
                if page.get_attribute("#conn", "data-state") == "quiet":
                    assert page.inner_text("#quiet").startswith("No telemetry yet")
                assert page.eval_on_selector_all("#sites .site-card", "cs => cs.length") == 0
                time.sleep(0.3)  # the monitor's subscription reaches the router

                # -- every site reports: a card each, the total at every step ----------------------------
                for k in range(6):
                    for site in sites:
                        publish(pub, site, k)
                    time.sleep(0.2)
                page.wait_for_function("() => document.querySelectorAll('#sites .site-card svg[data-last-step=\"5\"]')"
                                       ".length === 3 && document.getElementById('p-chart').dataset.lastStep === '5'",
                                       timeout=20_000)
                cards = _cards(page)
                assert list(cards) == sorted(sites)  # by name, whatever the order they came in
                for site, card in cards.items():
                    t = sent[site][5]
                    assert float(card["fleet_kw"]) == t.fleet_kw and card["stale"] == "false"
                    assert float(card["signal_kw"]) == (t.pv_kw if t.pv_kw is not None else t.reference_kw)
                    assert card["h"] == f"{t.n_min},{t.n_max}" and int(card["telemetry"]) == 6
                assert float(cards["south"]["headroom_kw"]) == 50.0 - 17.0 and float(cards["south"]["max_kw"]) == 50.0
                assert cards["east"]["headroom_kw"] == ""  # no limit: unknown, not 0
                chart = page.eval_on_selector_all("#p-chart circle[data-step]", """cs => cs.map(c => ({step:
                    +c.dataset.step, fleet: +c.dataset.fleetKw, ref: +c.dataset.referenceKw, pv: +c.dataset.pvKw,
                    sites: +c.dataset.sites}))""")
                assert [p["step"] for p in chart] == list(range(6))
                for p in chart:
                    k = p["step"]
                    assert p["sites"] == 3
                    assert p["fleet"] == pytest.approx(sum(sent[s][k].fleet_kw for s in sites))
                    assert p["ref"] == pytest.approx(25.0 + 10.0) and p["pv"] == pytest.approx(8.0)
                tiles = _tiles_p(page)
                assert float(tiles["p-fleet"]) == pytest.approx(sum(sent[s][5].fleet_kw for s in sites))
                assert float(tiles["p-ref"]) == pytest.approx(35.0) and int(tiles["p-sites"]) == 3
                # the error is the sites' on a reference (east, a PV site, has none to miss)
                assert float(tiles["p-error"]) == pytest.approx(sent["north"][5].fleet_kw + sent["south"][5].fleet_kw
                                                                - 35.0) and tiles["p-tracking"] == "2"
                assert page.get_attribute("#conn", "data-state") == "live"

                # -- east goes quiet, south sends garbage: east is stale, south's card counts it ----------
                pub.put(Keys("south").telemetry, b"\x93garbage")
                k = 6
                deadline = time.monotonic() + QUIET_S + 2.5
                while time.monotonic() < deadline:
                    publish(pub, "north", k)
                    publish(pub, "south", k)
                    k += 1
                    time.sleep(0.4)
                page.wait_for_selector(".site-card[data-site=east][data-stale=true]", timeout=15_000)
                cards, tiles = _cards(page), _tiles_p(page)
                assert cards["north"]["stale"] == cards["south"]["stale"] == "false"
                assert cards["south"]["rejected"] == "1" and cards["north"]["rejected"] == "0"
                assert (tiles["p-stale"], tiles["p-stale-names"], tiles["p-live"]) == ("1", "east", "2")
                last = k - 1
                assert float(tiles["p-fleet"]) == pytest.approx(sent["north"][last].fleet_kw
                                                                + sent["south"][last].fleet_kw)
                assert page.eval_on_selector_all("#p-rejected-table tr[data-site=south][data-reason=not_msgpack] td",
                                                 "cs => cs[2].dataset.value") == "1"
                assert page.get_attribute("#conn", "data-state") == "live"  # two sites still report
                shot = tmp_path / "portfolio.png"
                page.screenshot(path=str(shot), full_page=True)
                assert shot.stat().st_size > 20_000
                assert errors == []
            finally:
                _stop(mon)
    text = mon_log.read_text()
    assert "Traceback" not in text, text


def _tiles_p(page) -> dict[str, str]:
    return page.eval_on_selector_all("[id^=p-]", "es => Object.fromEntries(es.map(e => [e.id, e.dataset.value]))")


def test_the_report_draws_the_run_offline(tmp_path) -> None:
    from services.cli import main

    run = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--case", "pv", "--policy", "greedy", "--days", "2", "--evs", "10", "--out", str(run)])
    assert exc.value.code in (0, None)
    with pytest.raises(SystemExit) as exc:
        main(["report", str(run), "--out", str(tmp_path / "report.html")])
    assert exc.value.code in (0, None)
    summary = json.loads((run / "summary.json").read_text())
    with chromium() as browser:
        page = browser.new_page()
        requests: list[str] = []
        page.on("request", lambda r: requests.append(r.url))
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto((tmp_path / "report.html").as_uri())
        page.wait_for_selector("#chart circle[data-step]")
        assert requests == [(tmp_path / "report.html").as_uri()]  # nothing else is fetched
        assert page.eval_on_selector_all("#day-select option", "os => os.map(o => o.value)") == ["0", "1"]
        assert len(_chart(page)) == 144
        tiles = _tiles(page)
        assert float(tiles["v-reward-today"]) == summary["per_day"][1]["reward"]  # the last day is shown first
        assert float(tiles["v-metric-today"]) == summary["per_day"][1]["pv_utilisation"]
        page.select_option("#day-select", "0")
        assert float(_tiles(page)["v-reward-today"]) == summary["per_day"][0]["reward"]
        rows = page.eval_on_selector_all("#days tbody tr", "rs => rs.map(r => r.dataset.day)")
        assert rows == ["0", "1"] and errors == []
