"""What the portfolio page shows (`evfleet monitor --web --site '*'`): every site's figures, and their total.

`PortfolioState` keeps one `MonitorState` per site (`sites`), made when the site's first telemetry
arrives, and feeds each its own telemetry: a site's chart, latest figures, today's summary and quiet
state are exactly what its own page (`--site NAME`) would show. On top it adds the portfolio's:

- the total chart of the day shown (the latest day any site is on): at every step some site reported,
  the sum of the sites' fleet power, of their references (the portfolio's curve where `evfleet portfolio`
  splits one: the sites' shares add up to it, docs/design.md §8.2), of their PV, and of their bands
  `band_min_kw … band_max_kw` (when every site counted carries one). A site's point holds until its next
  one, its last for the site's usual spacing (one step in lockstep, a control step live), as the page's
  own chart draws it; `sites` says how many were counted at the step;
- the total now (`status()["totals"]`, sent every second: a site going stale sends nothing to say so):
  the sites' latest telemetry added up — fleet kW, the references of the sites on one and their error
  (a PV site has none to miss), PV, headroom under their limits and the limits (`headroom_kw`, `max_kw`,
  of the sites whose telemetry carries them), deadline misses — leaving out a stale site (quiet past
  its threshold), which is listed as such.

Only telemetry is subscribed (the feed's `Watch()`): no EV table, presence or latency. What the feed
refused is counted by reason and by site (`services.monitor.SiteRejections`); a site's own counts go
to its `MonitorState`, so its card shows them. Like `MonitorState` it is not thread-safe by itself:
the web app holds its lock around every call.
"""

from __future__ import annotations

import bisect
import re
import time

from common.model.config import Config
from common.wire.bus import SITE_PATTERN
from common.wire.messages import Telemetry
from services.monitor import ALL_SITES, BusEvent, portfolio_totals, site_of
from services.webmon.state import MonitorState

SITE_FIELDS = ("time", "step", "day", "fleet_kw", "reference_kw", "pv_kw", "n_min", "n_max", "band_min_kw",
               "band_max_kw", "headroom_kw", "max_kw", "capped", "action", "forced", "n_plugged", "n_charging",
               "policy", "deadline_misses", "departures", "shortfall_kwh", "rejected", "flags")


def _site_view(part: dict) -> dict:
    """A site's snapshot or delta for the portfolio page: no EV table, and only the telemetry fields it shows."""
    latest = part.get("latest")
    out = {k: v for k, v in part.items() if k not in ("evs", "latest", "zone", "kind")}
    out["latest"] = None if latest is None else {k: latest.get(k) for k in SITE_FIELDS}
    return out


class PortfolioState:
    """Every site's `MonitorState`, and the portfolio's total (see the module's doc)."""

    kind = "portfolio"

    def __init__(self, config: Config, quiet_after_s: float | None = None, now: float | None = None) -> None:
        self.config = config
        self.site = ALL_SITES
        self.zone = config.time.timezone
        self.step_min = config.time.sim_step_min
        self.calendar = config.time.calendar()
        self.quiet_after_s = quiet_after_s
        self.started_at = time.time() if now is None else now
        self.bus = "connecting"
        self.sites: dict[str, MonitorState] = {}
        self.evs: dict[str, dict] = {}  # no EV table here (the app's pacing of large tables reads it)
        self.monitor_rejected: dict[str, int] = {}
        self.rejected_by_site: dict[str, dict[str, int]] = {}
        self.refused = 0  # telemetry under a key of no site name that reached the state (the feed refuses it first)
        self._dirty_sites: set[str] = set()
        self._dirty = False
        self._blank = MonitorState(config, ALL_SITES, quiet_after_s)  # the quiet threshold before any telemetry

    # -- input ------------------------------------------------------------------------------------

    def apply(self, ev: BusEvent) -> None:
        """Fold one bus event in: a site's telemetry goes to that site's state (made on its first)."""
        if ev.tag != "telemetry" or not isinstance(ev.message, Telemetry):
            return
        site = site_of(ev.key)
        if not re.fullmatch(SITE_PATTERN, site):
            self.refused += 1
            return
        st = self.sites.get(site)
        if st is None:
            st = self.sites[site] = MonitorState(self.config, site, quiet_after_s=self.quiet_after_s, now=ev.at)
            st.bus = "portfolio"
            st.take_rejected(self.rejected_by_site.get(site, {}))
        st.apply(ev)
        self._dirty_sites.add(site)
        self._dirty = True

    def take_rejected(self, total: dict[str, int], by_site: dict[str, dict[str, int]] | None = None) -> None:
        """What the feed refused, by reason and by site; a site's counts go to its own state too."""
        by_site = by_site or {}
        if total != self.monitor_rejected or by_site != self.rejected_by_site:
            self._dirty = True
        for site, counts in by_site.items():
            st = self.sites.get(site)
            if st is not None and counts != st.monitor_rejected:
                st.take_rejected(counts)
                self._dirty_sites.add(site)
        self.monitor_rejected, self.rejected_by_site = dict(total), {s: dict(c) for s, c in by_site.items()}

    # -- output -----------------------------------------------------------------------------------

    def total_chart(self) -> dict:
        """The day's total, one point per step a site reported (see the module's doc)."""
        days = [st.chart_day for st in self.sites.values() if st.points and st.chart_day is not None]
        if not days:
            return {"day": None, "points": []}
        day = max(days)
        held = []  # per site on that day: its steps, its points, how long its last one holds, its signal
        for st in self.sites.values():
            if st.chart_day == day and st.points:
                held.append(([p["step"] for p in st.points], st.points, st.spacing(), st.signal))
        steps = sorted({k for ks, _, _, _ in held for k in ks})
        points = []
        for k in steps:
            fleet, ref, pv, lo, hi, n = 0.0, 0.0, 0.0, 0.0, 0.0, 0
            has_pv, band = False, True
            for ks, pts, spacing, signal in held:
                i = bisect.bisect_right(ks, k) - 1
                if i < 0 or (i == len(ks) - 1 and k >= ks[i] + spacing):
                    continue  # not begun yet, or gone quiet (its last point no longer holds)
                p = pts[i]
                n += 1
                fleet += p["fleet_kw"]
                if signal == "pv":
                    pv, has_pv = pv + p["signal_kw"], True
                else:
                    ref += p["signal_kw"]
                if p.get("band_min_kw") is None or p.get("band_max_kw") is None:
                    band = False
                else:
                    lo, hi = lo + p["band_min_kw"], hi + p["band_max_kw"]
            minute = self.calendar.day_step(k)[1] * self.step_min
            points.append({"step": k, "minute": minute, "fleet_kw": fleet, "reference_kw": ref,
                           "pv_kw": pv if has_pv else None, "band_min_kw": lo if band else None,
                           "band_max_kw": hi if band else None, "sites": n})
        return {"day": day, "points": points}

    def site_status(self, now: float) -> dict[str, dict]:
        return {name: st.status(now) for name, st in sorted(self.sites.items())}

    def totals(self, now: float | None = None, status: dict[str, dict] | None = None) -> dict:
        """The sites' latest telemetry added up, stale sites left out (and named): `portfolio_totals`, as the
        terminal's portfolio line."""
        now = time.time() if now is None else now
        status = self.site_status(now) if status is None else status
        latest = {name: st.latest for name, st in self.sites.items() if st.latest is not None}
        return portfolio_totals(latest, [name for name, s in status.items() if s["quiet"]])

    def status(self, now: float | None = None) -> dict:
        """The page's state (quiet once every site is), each site's (`sites`: its stale marker) and the total now
        (`totals`: a stale site leaves it without a telemetry to say so, so the status carries it every second)."""
        now = time.time() if now is None else now
        sites = self.site_status(now)
        seen = [s["last_telemetry_at"] for s in sites.values() if s["last_telemetry_at"] is not None]
        last = max(seen) if seen else None
        if sites:
            quiet_after = max(s["quiet_after_s"] for s in sites.values())
            quiet = all(s["quiet"] for s in sites.values())
        else:  # nobody yet: a site's threshold before its first telemetry
            quiet_after = self._blank.quiet_threshold_s()
            quiet = now - self.started_at > quiet_after
        return {"now": now, "bus": self.bus, "last_telemetry_at": last, "started_at": self.started_at,
                "quiet_after_s": quiet_after, "quiet": quiet, "waiting": last is None,
                "sites": {name: {k: s[k] for k in ("last_telemetry_at", "quiet_after_s", "quiet")}
                          for name, s in sites.items()},
                "totals": self.totals(now, sites)}

    def counters(self) -> dict:
        return {"sites": len(self.sites), "telemetry": sum(st.telemetry_n for st in self.sites.values()),
                "monitor_rejected": dict(self.monitor_rejected),
                "rejected_by_site": {s: dict(c) for s, c in sorted(self.rejected_by_site.items())}}

    def _meta(self) -> dict:
        return {"kind": self.kind, "site": self.site, "zone": self.zone, "step_min": self.step_min}

    def snapshot(self, now: float | None = None) -> dict:
        """Everything the page needs: the total, every site's own snapshot (trimmed), the counters, the status."""
        now = time.time() if now is None else now
        return {**self._meta(), "total": self.total_chart(),
                "sites": {name: _site_view(st.snapshot(now)) for name, st in sorted(self.sites.items())},
                "counters": self.counters(), "status": self.status(now)}

    def take_delta(self, now: float | None = None, evs: bool = True) -> dict:
        """The total (whole: a late site's step changes it back in time), the sites that changed (each its own
        delta, `MonitorState.take_delta`), the counters and the status."""
        now = time.time() if now is None else now
        changed = sorted(self._dirty_sites | {name for name, st in self.sites.items() if st.dirty})
        sites = {name: _site_view(self.sites[name].take_delta(now, evs=False)) for name in changed}
        self._dirty_sites.clear()
        self._dirty = False
        return {**self._meta(), "total": self.total_chart(), "sites": sites,
                "counters": self.counters(), "status": self.status(now)}

    @property
    def dirty(self) -> bool:
        return self._dirty or bool(self._dirty_sites) or any(st.dirty for st in self.sites.values())
