/* evfleet monitor: the live page (Server-Sent Events from `evfleet monitor --web`) and the report of a
   finished run (`evfleet report`, data embedded in the file). No library, nothing fetched from elsewhere:
   the chart is hand-written SVG. Every figure's element carries its raw value in `data-value`. */
(function () {
  "use strict";

  const SVGNS = "http://www.w3.org/2000/svg";
  const MAX_ROWS = 500; // EV rows drawn at once: a 10,000-EV site stays responsive (filter to see others)
  const LOST_AFTER_MS = 5000; // no event from the monitor server this long: it is unreachable
  const $ = (id) => document.getElementById(id);

  const S = {
    meta: {}, chart: { day: null, points: [] }, latest: null, today: null, days: [], evs: new Map(),
    counters: null, status: null, statusAt: 0, lastEventAt: 0, sort: { key: "laxity_min", dir: 1 },
    report: null, reportDay: null,
  };

  // -- formatting ----------------------------------------------------------------------------------

  const isNum = (v) => typeof v === "number" && Number.isFinite(v);
  function num(v, digits) {
    if (!isNum(v)) return "—";
    return v.toLocaleString("en-US", { minimumFractionDigits: digits, maximumFractionDigits: digits });
  }
  function pct(v) { return isNum(v) ? (100 * v).toFixed(1) + "%" : "—"; }
  function setv(id, value, text) {
    const el = $(id);
    if (!el) return;
    el.dataset.value = value === null || value === undefined ? "" : String(value);
    el.textContent = text === undefined ? String(value) : text;
  }
  let siteFormat = null;
  function siteTime(epoch) {
    if (!isNum(epoch)) return "—";
    if (!siteFormat) {
      const opts = { month: "2-digit", day: "2-digit", hour: "2-digit", minute: "2-digit", hourCycle: "h23" };
      try { siteFormat = new Intl.DateTimeFormat("en-GB", Object.assign({ timeZone: S.meta.zone }, opts)); }
      catch (e) { siteFormat = new Intl.DateTimeFormat("en-GB", opts); }
    }
    return siteFormat.format(new Date(epoch * 1000));
  }
  function wallTime(epoch) {
    return new Date(epoch * 1000).toLocaleTimeString("en-GB", { hour12: false });
  }
  function hhmm(minutes) {
    const m = Math.round(minutes);
    return String(Math.floor(m / 60)).padStart(2, "0") + ":" + String(m % 60).padStart(2, "0");
  }
  function duration(minutes) {
    if (!isNum(minutes)) return "—";
    const sign = minutes < 0 ? "−" : "";
    const m = Math.round(Math.abs(minutes));
    return sign + Math.floor(m / 60) + ":" + String(m % 60).padStart(2, "0");
  }
  function el(tag, attrs, text) {
    const e = document.createElement(tag);
    for (const k in attrs || {}) e.setAttribute(k, attrs[k]);
    if (text !== undefined) e.textContent = text;
    return e;
  }
  function svg(tag, attrs) {
    const e = document.createElementNS(SVGNS, tag);
    for (const k in attrs || {}) e.setAttribute(k, attrs[k]);
    return e;
  }
  const signalName = () => (S.meta.signal === "pv" ? "PV" : "reference");

  // -- the chart -----------------------------------------------------------------------------------

  function niceMax(v) {
    if (!(v > 0)) return 1;
    const p = Math.pow(10, Math.floor(Math.log10(v)));
    for (const m of [1, 1.5, 2, 2.5, 3, 4, 5, 6, 8, 10]) if (m * p >= v) return m * p;
    return 10 * p;
  }

  // Each point holds until the next one (a step, or a control step live); the last for the usual gap.
  function holds(points) {
    const gaps = [];
    for (let i = 1; i < points.length; i++) gaps.push(points[i].minute - points[i - 1].minute);
    const usual = gaps.length ? gaps.slice().sort((a, b) => a - b)[Math.floor(gaps.length / 2)] : S.meta.step_min;
    return (i) => (i + 1 < points.length ? points[i + 1].minute : points[i].minute + usual);
  }

  function drawChart(points, dayMinutes) {
    const box = $("chart");
    while (box.firstChild) box.removeChild(box.firstChild);
    const W = 960, H = 320, L = 56, R = 12, T = 12, B = 28;
    const P = S.meta.p_kw || 0;
    const xmax = dayMinutes || 1440;
    // The scale follows what is drawn as lines (and the band's floor): a large fleet's P·n_max would
    // otherwise flatten the fleet and its signal into the axis, so the band is cut at the top instead.
    let top = 1, bandTop = 0;
    for (const p of points) {
      top = Math.max(top, p.fleet_kw, p.signal_kw, P * p.action, P * p.n_min);
      bandTop = Math.max(bandTop, P * p.n_max);
    }
    const ymax = niceMax(top * 1.25);
    const X = (m) => L + (W - L - R) * Math.min(1, Math.max(0, m / xmax));
    const Y = (kw) => T + (H - T - B) * (1 - Math.min(kw, ymax) / ymax);
    const axis = svg("g", { class: "axis" });
    for (let i = 0; i <= 5; i++) {
      const kw = (ymax * i) / 5;
      axis.appendChild(svg("line", { x1: L, x2: W - R, y1: Y(kw), y2: Y(kw), class: "grid-line" }));
      const t = svg("text", { x: L - 6, y: Y(kw) + 4, "text-anchor": "end" });
      t.textContent = num(kw, kw < 10 ? 1 : 0);
      axis.appendChild(t);
    }
    for (let m = 0; m <= xmax; m += 180) {
      const t = svg("text", { x: X(m), y: H - 8, "text-anchor": "middle" });
      t.textContent = hhmm(m);
      axis.appendChild(t);
    }
    const unit = svg("text", { x: 4, y: T + 10 });
    unit.textContent = "kW";
    axis.appendChild(unit);
    box.appendChild(axis);
    box.dataset.points = String(points.length);
    box.dataset.day = S.chart.day === null || S.chart.day === undefined ? "" : String(S.chart.day);
    if (!points.length) {
      const t = svg("text", { x: W / 2, y: H / 2, "text-anchor": "middle", class: "empty" });
      t.textContent = S.report ? "no steps this day" : "waiting for telemetry…";
      box.appendChild(t);
      delete box.dataset.lastStep;
      return;
    }
    box.dataset.lastStep = String(points[points.length - 1].step);
    if (bandTop > ymax) {
      const t = svg("text", { x: W - R - 4, y: T + 12, "text-anchor": "end", class: "clip-note" });
      t.textContent = "band cut at the top: P·n_max reaches " + num(bandTop, 0) + " kW";
      box.appendChild(t);
    }
    const end = holds(points);
    const steps = (f) => {
      let d = "";
      points.forEach((p, i) => { d += (i ? " L" : "M") + X(p.minute) + "," + Y(f(p)) + " L" + X(end(i)) + "," + Y(f(p)); });
      return d;
    };
    let band = "";
    points.forEach((p, i) => { band += (i ? " L" : "M") + X(p.minute) + "," + Y(P * p.n_max) + " L" + X(end(i)) + "," + Y(P * p.n_max); });
    for (let i = points.length - 1; i >= 0; i--) {
      const p = points[i];
      band += " L" + X(end(i)) + "," + Y(P * p.n_min) + " L" + X(p.minute) + "," + Y(P * p.n_min);
    }
    box.appendChild(svg("path", { d: band + " Z", class: "band" }));
    box.appendChild(svg("path", { d: steps((p) => P * p.action), class: "action", "data-series": "action" }));
    box.appendChild(svg("path", { d: steps((p) => p.signal_kw), class: "signal", "data-series": "signal" }));
    box.appendChild(svg("path", { d: steps((p) => p.fleet_kw), class: "fleet", "data-series": "fleet" }));
    const hits = svg("g", { class: "hits" });
    points.forEach((p, i) => {
      const c = svg("circle", {
        cx: (X(p.minute) + X(end(i))) / 2, cy: Y(p.fleet_kw), r: 4, class: "hit", "data-step": p.step,
        "data-minute": p.minute, "data-fleet": p.fleet_kw, "data-signal": p.signal_kw, "data-action": p.action,
        "data-n-min": p.n_min, "data-n-max": p.n_max, "data-reward": p.reward,
      });
      c.addEventListener("mouseenter", () => showTip(c, p));
      c.addEventListener("mouseleave", () => { $("chart-tip").hidden = true; });
      hits.appendChild(c);
    });
    box.appendChild(hits);
  }

  function showTip(circle, p) {
    const tip = $("chart-tip");
    tip.textContent = hhmm(p.minute) + "  step " + p.step + "\nfleet " + num(p.fleet_kw, 1) + " kW\n" + signalName() +
      " " + num(p.signal_kw, 1) + " kW\na " + p.action + " in [" + p.n_min + ", " + p.n_max + "]\nreward " + num(p.reward, 2);
    const box = $("chart").getBoundingClientRect(), card = tip.parentElement.getBoundingClientRect();
    const r = circle.getBoundingClientRect();
    tip.style.left = Math.min(box.right - card.left - 160, r.left - card.left + 10) + "px";
    tip.style.top = (r.top - card.top + 10) + "px";
    tip.hidden = false;
  }

  // -- tiles, lists, tables ------------------------------------------------------------------------

  function renderTiles() {
    const t = S.latest || {};
    const sig = S.meta.signal === "pv" ? t.pv_kw : t.reference_kw;
    $("l-signal").textContent = signalName();
    $("legend-signal").textContent = signalName();
    setv("v-fleet", t.fleet_kw, num(t.fleet_kw, 1));
    setv("v-signal", sig, num(sig, 1));
    setv("v-when", t.time, isNum(t.time) ? siteTime(t.time) + " · step " + t.step : "—");
    setv("v-action", t.action, isNum(t.action) ? String(t.action) : "—");
    setv("v-nmin", t.n_min, isNum(t.n_min) ? String(t.n_min) : "—");
    setv("v-nmax", t.n_max, isNum(t.n_max) ? String(t.n_max) : "—");
    setv("v-p", S.meta.p_kw, num(S.meta.p_kw, 1));
    const flags = t.flags || {};
    setv("v-policy", t.policy, t.policy ? t.policy + (flags.policy ? " (fallback)" : "") : "—");
    const d = S.today || {};
    setv("v-reward-today", d.reward, num(d.reward, S.meta.signal === "pv" ? 1 : 0));
    if (S.meta.signal === "pv") {
      $("l-metric").textContent = "PV utilisation";
      setv("v-metric-today", d.pv_utilisation, pct(d.pv_utilisation));
    } else {
      $("l-metric").textContent = "tracking RMSE";
      setv("v-metric-today", d.tracking_rmse_kw, isNum(d.tracking_rmse_kw) ? num(d.tracking_rmse_kw, 2) + " kW" : "—");
    }
    setv("v-day", d.day, isNum(d.day) ? "day " + d.day + " · " + d.steps_seen + " steps" + (d.partial ? " so far" : "") : "—");
    setv("v-plugged", t.n_plugged, isNum(t.n_plugged) ? String(t.n_plugged) : "—");
    setv("v-charging", t.n_charging, isNum(t.n_charging) ? String(t.n_charging) : "—");
    setv("v-forced", t.forced, isNum(t.forced) ? String(t.forced) : "—");
    setv("v-overstays", t.overstays, isNum(t.overstays) ? String(t.overstays) : "—");
    const fb = t.fallbacks || {};
    const fbKeys = Object.keys(fb).filter((k) => fb[k]);
    setv("v-fallbacks", fbKeys.reduce((a, k) => a + fb[k], 0),
      fbKeys.length ? fbKeys.map((k) => k + " " + fb[k]).join(", ") : (t.fallbacks ? "none" : "—"));
    setv("v-departures", t.departures, isNum(t.departures) ? String(t.departures) : "—");
    setv("v-misses", t.deadline_misses, isNum(t.deadline_misses) ? String(t.deadline_misses) : "—");
    setv("v-shortfall", t.shortfall_kwh, num(t.shortfall_kwh, 1));
    setv("v-left-early", t.left_early, isNum(t.left_early) ? String(t.left_early) : "—");
    setv("v-left-early-kwh", t.left_early_kwh, num(t.left_early_kwh, 1));
    const c = S.counters;
    if (!c) return;
    const lat = c.latency || {};
    setv("v-latency-p50", lat.p50_ms, num(lat.p50_ms, 1));
    setv("v-latency-p95", lat.p95_ms, num(lat.p95_ms, 1));
    setv("v-latency-last", lat.last_ms, num(lat.last_ms, 1));
    setv("v-latency-source", lat.source, lat.source ? lat.source + " · " + lat.n + " decisions" : "no decision timed yet");
    const st = c.stations || {};
    const absent = Object.keys(st.absent || {});
    setv("v-stations-present", (st.present || []).length, String((st.present || []).length));
    setv("v-stations-absent", absent.length, absent.length
      ? absent.length + " (" + absent.slice(0, 5).map((k) => k + " since " + wallTime(st.absent[k])).join(", ") +
        (absent.length > 5 ? ", …" : "") + ")" : "none");
    const svc = c.services || {};
    setv("v-services", Object.keys(svc).join(","),
      Object.keys(svc).map((k) => k + (svc[k].up ? " ✓" : " ✗")).join(" · ") || "no service tokens seen");
    const cl = c.closed_loop || {};
    const listed = (ids) => (ids || []).length ? ids.slice(0, 5).join(", ") + (ids.length > 5 ? ", … (" + ids.length + ")" : "") : "none";
    setv("v-not-following", (cl.not_following || []).join(","), listed(cl.not_following));
    setv("v-not-drawing", (cl.not_drawing || []).join(","), listed(cl.not_drawing));
    setv("v-fixed-kw", cl.fixed_kw, isNum(cl.fixed_kw) ? num(cl.fixed_kw, 1) : "—");
    setv("v-failsafe-steps", c.failsafe_steps, c.failsafe_steps === null ? "—" : String(c.failsafe_steps));
    setv("v-failsafe-evs", c.evs_on_failsafe, String(c.evs_on_failsafe));
    setv("v-telemetry-n", c.telemetry, String(c.telemetry));
  }

  function renderLists() {
    const t = S.latest || {};
    const flags = $("flags");
    flags.replaceChildren();
    const fk = Object.keys(t.flags || {});
    if (!fk.length) flags.appendChild(el("li", { class: "muted" }, "none"));
    for (const k of fk) { // whatever the aggregator flags, shown as it comes
      const li = el("li", { "data-flag": k });
      li.appendChild(el("b", {}, k));
      li.appendChild(document.createTextNode(t.flags[k]));
      flags.appendChild(li);
    }
    const learning = $("learning"); // a learning site: who drives, the refit, the gate's last word
    learning.replaceChildren();
    const lk = Object.keys(t.learning || {});
    if (!lk.length) learning.appendChild(el("li", { class: "muted" }, "not learning"));
    for (const k of lk) {
      const li = el("li", { "data-learning": k });
      li.appendChild(el("b", {}, k));
      li.appendChild(document.createTextNode(t.learning[k]));
      learning.appendChild(li);
    }
    const rej = $("rejected");
    rej.replaceChildren();
    const a = (S.counters && S.counters.rejected) || {}, m = (S.counters && S.counters.monitor_rejected) || {};
    const reasons = Array.from(new Set(Object.keys(a).concat(Object.keys(m)))).sort();
    if (!reasons.length) {
      const tr = el("tr");
      tr.appendChild(el("td", { colspan: "3", class: "muted" }, "none"));
      rej.appendChild(tr);
    }
    for (const r of reasons) {
      const tr = el("tr", { "data-reason": r });
      tr.appendChild(el("td", {}, r));
      tr.appendChild(el("td", { "data-value": a[r] || 0 }, String(a[r] || 0)));
      tr.appendChild(el("td", { "data-value": m[r] || 0 }, String(m[r] || 0)));
      rej.appendChild(tr);
    }
    const state = $("state");
    state.replaceChildren();
    const sk = Object.keys(t.state || {});
    if (!sk.length) state.appendChild(el("li", { class: "muted" }, "—"));
    for (const k of sk) {
      const li = el("li");
      li.appendChild(el("b", {}, k));
      li.appendChild(document.createTextNode(num(t.state[k], 3)));
      state.appendChild(li);
    }
  }

  function flagsOf(r) {
    const f = [];
    if (r.overstay) f.push(["overstay", "overstay"]);
    for (const a of r.assumed || []) f.push(["assumed", a + " assumed"]);
    if (r.failsafe) f.push(["failsafe", "fail-safe"]);
    if (r.deviation === "not_following") f.push(["deviant", "not following"]);
    if (r.deviation === "not_drawing") f.push(["deviant", "not drawing"]);
    return f;
  }
  function sortValue(r, key) {
    if (key === "need") return isNum(r.soc) ? r.soc : r.energy_needed_kwh;
    if (key === "flags") return flagsOf(r).length;
    if (key === "plugged" || key === "forced") return r[key] ? 1 : 0;
    return r[key];
  }
  function compare(a, b) {
    const k = S.sort.key, d = S.sort.dir;
    const x = sortValue(a, k), y = sortValue(b, k);
    const xn = x === null || x === undefined, yn = y === null || y === undefined;
    if (xn || yn) return xn === yn ? (a.ev_id < b.ev_id ? -1 : 1) : xn ? 1 : -1; // unknowns last, either way
    if (x < y) return -d;
    if (x > y) return d;
    return a.ev_id < b.ev_id ? -1 : 1;
  }

  function renderEVs() {
    const text = $("ev-filter").value.trim().toLowerCase();
    const show = $("ev-show").value;
    let rows = Array.from(S.evs.values()).filter((r) => {
      if (text && !(r.ev_id.toLowerCase().includes(text) || String(r.station_id || "").toLowerCase().includes(text))) return false;
      if (show === "plugged") return !!r.plugged;
      if (show === "charging") return r.cmd_kw > 0;
      if (show === "flagged") return flagsOf(r).length > 0 || r.forced;
      return true;
    });
    rows.sort(compare);
    const total = rows.length;
    rows = rows.slice(0, MAX_ROWS);
    const body = $("evs").tBodies[0];
    const frag = document.createDocumentFragment();
    for (const r of rows) {
      const tr = el("tr", { "data-ev": r.ev_id });
      const td = (key, value, text, cls) => {
        const c = el("td", { "data-key": key, "data-value": value === null || value === undefined ? "" : String(value) }, text);
        if (cls) c.className = cls;
        tr.appendChild(c);
        return c;
      };
      td("ev_id", r.ev_id, r.ev_id);
      td("station_id", r.station_id, (r.station_id || "—") + (r.gateway_id && r.gateway_id !== r.station_id ? " @" + r.gateway_id : ""));
      td("plugged", r.plugged, r.plugged === null ? "—" : r.plugged ? "yes" : "no");
      const need = isNum(r.energy_needed_kwh) ? num(r.energy_needed_kwh, 2) + " kWh" : "—";
      td("need", isNum(r.soc) ? r.soc : r.energy_needed_kwh, isNum(r.soc) ? pct(r.soc) + " · " + need : need, "num");
      const assumedDep = (r.assumed || []).includes("departure");
      td("departure", r.departure, isNum(r.departure) ? siteTime(r.departure) : assumedDep ? "assumed" : "—");
      td("laxity_min", r.laxity_min, duration(r.laxity_min), "num" + (r.laxity_min < 0 ? " neg" : ""));
      td("power_kw", r.power_kw, num(r.power_kw, 1), "num");
      td("cmd_kw", r.cmd_kw, num(r.cmd_kw, 1), "num");
      td("forced", r.forced, r.forced ? "forced" : "");
      const f = td("flags", flagsOf(r).map((x) => x[1]).join(","), "");
      for (const [cls, label] of flagsOf(r)) f.appendChild(el("span", { class: "flag " + cls }, label));
      frag.appendChild(tr);
    }
    body.replaceChildren(frag);
    setv("ev-count", S.evs.size, S.evs.size ? "(" + S.evs.size + ")" : "");
    $("ev-more").textContent = total > MAX_ROWS ? "showing " + MAX_ROWS + " of " + total + ": filter to see others" :
      S.evs.size ? "" : "no EV status received yet (a secure profile's monitor role receives telemetry only)";
    for (const th of $("evs").tHead.rows[0].cells) {
      if (th.dataset.key === S.sort.key) th.dataset.sort = String(S.sort.dir); else delete th.dataset.sort;
    }
  }

  function renderDays() {
    const pv = S.meta.signal === "pv";
    const cols = [["day", "day", 0], ["reward", "reward", pv ? 1 : 0], ["energy_kwh", "energy kWh", 1],
      ["forced", "forced", 0], ["deadline_misses", "misses", 0], ["departures", "departures", 0],
      ["shortfall_kwh", "shortfall kWh", 1]].concat(pv
      ? [["pv_kwh", "PV kWh", 1], ["pv_used_kwh", "PV used kWh", 1], ["pv_utilisation", "PV utilisation", -1]]
      : [["reference_kwh", "ref kWh", 1], ["tracking_rmse_kw", "RMSE kW", 2]]);
    if (!S.report) cols.push(["steps_seen", "steps seen", 0]);
    const head = $("days").tHead;
    head.replaceChildren();
    const hr = el("tr");
    for (const c of cols) hr.appendChild(el("th", {}, c[1]));
    head.appendChild(hr);
    const body = $("days").tBodies[0];
    body.replaceChildren();
    if (!S.days.length) {
      const tr = el("tr");
      tr.appendChild(el("td", { colspan: String(cols.length), class: "muted" }, "no day closed yet"));
      body.appendChild(tr);
    }
    for (const d of S.days) {
      const tr = el("tr", { "data-day": d.day });
      if (d.partial) tr.className = "partial";
      for (const [k, , digits] of cols) {
        const v = d[k];
        tr.appendChild(el("td", { "data-key": k, "data-value": v === null || v === undefined ? "" : String(v), class: "num" },
          digits < 0 ? pct(v) : num(v, digits) + (k === "steps_seen" && d.partial ? " (partial)" : "")));
      }
      body.appendChild(tr);
    }
  }

  function renderStatus() {
    const conn = $("conn"), banner = $("quiet");
    if (S.report) {
      conn.dataset.state = "report";
      conn.textContent = "finished run";
      banner.hidden = true;
      return;
    }
    const now = Date.now();
    if (now - S.lastEventAt > LOST_AFTER_MS) {
      conn.dataset.state = "lost";
      conn.textContent = "monitor unreachable";
      banner.dataset.state = "lost";
      banner.textContent = "The monitor server is unreachable since " + wallTime(S.lastEventAt / 1000) +
        " — the page reconnects by itself.";
      banner.hidden = false;
      return;
    }
    const st = S.status;
    if (!st) return;
    // The server's clock, moved on by the time since its last word: ages do not depend on this machine's clock.
    const serverNow = st.now + (now - S.statusAt) / 1000;
    const since = st.last_telemetry_at === null ? st.started_at : st.last_telemetry_at;
    const age = Math.max(0, serverNow - since);
    const quiet = age > st.quiet_after_s;
    if (st.waiting && !quiet) {
      conn.dataset.state = "waiting";
      conn.textContent = "waiting for telemetry · " + st.bus;
    } else if (quiet) {
      conn.dataset.state = "quiet";
      conn.textContent = "quiet";
    } else {
      conn.dataset.state = "live";
      conn.textContent = "live · " + st.bus;
    }
    banner.dataset.state = "quiet";
    banner.hidden = !quiet;
    if (quiet) {
      banner.textContent = (st.waiting ? "No telemetry yet: waiting since " : "No data since ") + wallTime(since) +
        " (" + Math.round(age) + " s ago; quiet after " + Math.round(st.quiet_after_s) + " s) · " + st.bus;
    }
  }

  let pending = false;
  function schedule() {
    if (pending) return;
    pending = true;
    setTimeout(render, 0);
  }
  function render() {
    pending = false;
    $("site").textContent = S.report ? "" : "site " + (S.meta.site || "?");
    renderStatus();
    renderTiles();
    renderLists();
    if (S.report) {
      drawChart(S.chart.points, S.chart.minutes);
    } else {
      drawChart(S.chart.points, 1440);
      renderEVs();
    }
    renderDays();
  }

  // -- live: Server-Sent Events --------------------------------------------------------------------

  function applySnapshot(s) {
    S.meta = { site: s.site, zone: s.zone, step_min: s.step_min, p_kw: s.p_kw, signal: s.signal };
    siteFormat = null;
    S.chart = { day: s.chart.day, points: s.chart.points || [] };
    S.latest = s.latest; S.today = s.today; S.days = s.days || []; S.counters = s.counters;
    S.status = s.status; S.statusAt = Date.now();
    S.evs = new Map((s.evs || []).map((r) => [r.ev_id, r]));
    schedule();
  }

  // A delta's chart onto the one held: false when it cannot be (a day not seen begin, a gap): a fresh snapshot.
  function mergeChart(held, c) {
    if (c.day !== held.day) {
      if (c.from !== 0) return null;
      held = { day: c.day, points: [] };
    }
    if (c.from > held.points.length) return null;
    return { day: held.day, points: held.points.slice(0, c.from).concat(c.points) };
  }

  function applyDelta(d) {
    const chart = mergeChart(S.chart, d.chart);
    if (!chart) return false;
    S.chart = chart;
    if (d.signal) S.meta.signal = d.signal;
    S.latest = d.latest; S.today = d.today; S.counters = d.counters; S.status = d.status; S.statusAt = Date.now();
    if (d.days) S.days = d.days;
    for (const r of d.evs || []) S.evs.set(r.ev_id, r);
    schedule();
    return true;
  }

  // `on`: what a snapshot, a delta (false: ask for a fresh snapshot) and the status are applied with.
  function connect(boot, on) {
    let source = null;
    const open = () => {
      source = new EventSource(boot.events);
      source.addEventListener("snapshot", (e) => { S.lastEventAt = Date.now(); on.snapshot(JSON.parse(e.data)); });
      source.addEventListener("delta", (e) => {
        S.lastEventAt = Date.now();
        if (!on.delta(JSON.parse(e.data))) { source.close(); setTimeout(open, 100); }
      });
      source.addEventListener("status", (e) => {
        S.lastEventAt = Date.now();
        S.status = JSON.parse(e.data);
        S.statusAt = Date.now();
        on.status();
      });
    };
    S.lastEventAt = Date.now();
    open();
    setInterval(on.status, 1000);
  }

  // -- the portfolio page (`monitor --web --site '*'`): the total, and a card per site ------------------

  const PF = { total: { day: null, points: [] }, counters: null, sites: new Map() };

  // A step chart of `series` ([key, class] of the points; a null value leaves a gap) over a band [lo key, hi key].
  function drawLines(box, points, series, band, opts) {
    while (box.firstChild) box.removeChild(box.firstChild);
    const vb = box.viewBox.baseVal, W = vb.width, H = vb.height;
    const L = opts.axis ? 56 : 2, R = opts.axis ? 12 : 2, T = opts.axis ? 12 : 4, B = opts.axis ? 28 : 2;
    let top = 1;
    for (const p of points) {
      for (const [k] of series) if (isNum(p[k])) top = Math.max(top, p[k]);
      if (band && isNum(p[band[0]])) top = Math.max(top, p[band[0]]);
    }
    const ymax = niceMax(top * 1.2);
    const X = (m) => L + (W - L - R) * Math.min(1, Math.max(0, m / 1440));
    const Y = (kw) => T + (H - T - B) * (1 - Math.min(kw, ymax) / ymax);
    if (opts.axis) {
      const axis = svg("g", { class: "axis" });
      for (let i = 0; i <= 4; i++) {
        const kw = (ymax * i) / 4;
        axis.appendChild(svg("line", { x1: L, x2: W - R, y1: Y(kw), y2: Y(kw), class: "grid-line" }));
        const t = svg("text", { x: L - 6, y: Y(kw) + 4, "text-anchor": "end" });
        t.textContent = num(kw, kw < 10 ? 1 : 0);
        axis.appendChild(t);
      }
      for (let m = 0; m <= 1440; m += 180) {
        const t = svg("text", { x: X(m), y: H - 8, "text-anchor": "middle" });
        t.textContent = hhmm(m);
        axis.appendChild(t);
      }
      box.appendChild(axis);
    }
    box.dataset.points = String(points.length);
    box.dataset.ymax = String(ymax);
    if (!points.length) {
      if (opts.axis) {
        const t = svg("text", { x: W / 2, y: H / 2, "text-anchor": "middle", class: "empty" });
        t.textContent = "waiting for telemetry…";
        box.appendChild(t);
      }
      delete box.dataset.lastStep;
      return;
    }
    box.dataset.lastStep = String(points[points.length - 1].step);
    const end = holds(points);
    if (band) {
      let d = "";
      points.forEach((p, i) => {
        const lo = p[band[0]], hi = p[band[1]];
        if (isNum(lo) && isNum(hi)) d += "M" + X(p.minute) + "," + Y(hi) + " H" + X(end(i)) + " V" + Y(lo) + " H" + X(p.minute) + " Z";
      });
      if (d) box.appendChild(svg("path", { d: d, class: "band" }));
    }
    for (const [k, cls] of series) {
      let d = "", on = false;
      points.forEach((p, i) => {
        if (!isNum(p[k])) { on = false; return; }
        d += (on ? " L" : " M") + X(p.minute) + "," + Y(p[k]) + " L" + X(end(i)) + "," + Y(p[k]);
        on = true;
      });
      if (d) box.appendChild(svg("path", { d: d.trim(), class: cls, "data-series": k }));
    }
    if (!opts.hits) return;
    const hits = svg("g", { class: "hits" });
    points.forEach((p, i) => {
      const attrs = { cx: (X(p.minute) + X(end(i))) / 2, cy: Y(p.fleet_kw), r: 4, class: "hit", "data-step": p.step,
        "data-minute": p.minute, "data-sites": p.sites };
      for (const [k] of series.concat(band ? [[band[0]], [band[1]]] : [])) attrs["data-" + k.replace(/_/g, "-")] = isNum(p[k]) ? p[k] : "";
      const c = svg("circle", attrs);
      c.addEventListener("mouseenter", () => opts.hits(c, p));
      c.addEventListener("mouseleave", () => { $("p-tip").hidden = true; });
      hits.appendChild(c);
    });
    box.appendChild(hits);
  }

  function showTotalTip(circle, p) {
    const tip = $("p-tip");
    tip.textContent = hhmm(p.minute) + "  step " + p.step + " · " + p.sites + (p.sites === 1 ? " site" : " sites") +
      "\ntotal " + num(p.fleet_kw, 1) + " kW\nreferences " + num(p.reference_kw, 1) + " kW" +
      (isNum(p.pv_kw) ? "\nPV " + num(p.pv_kw, 1) + " kW" : "") +
      (isNum(p.band_min_kw) ? "\nband " + num(p.band_min_kw, 1) + " … " + num(p.band_max_kw, 1) + " kW" : "");
    const card = tip.parentElement.getBoundingClientRect(), r = circle.getBoundingClientRect();
    tip.style.left = Math.min(card.width - 200, r.left - card.left + 10) + "px";
    tip.style.top = (r.top - card.top + 10) + "px";
    tip.hidden = false;
  }

  function serverNow() {
    const st = S.status;
    return st ? st.now + (Date.now() - S.statusAt) / 1000 : Date.now() / 1000;
  }

  function siteCard(name) {
    const box = $("sites");
    for (const c of box.children) if (c.dataset.site === name) return c;
    const card = el("div", { class: "site-card", "data-site": name, "data-stale": "false" });
    const h = el("h3");
    h.appendChild(el("span", { class: "name" }, name));
    h.appendChild(el("span", { class: "badge rejected", "data-key": "rejected", hidden: "" }));
    h.appendChild(el("span", { class: "badge", "data-key": "state" }, "live"));
    card.appendChild(h);
    const figures = el("div", { class: "figures" });
    const line = (parts, into) => {
      const box = into || el("div");
      for (const [key, label] of parts) {
        if (label) box.appendChild(document.createTextNode(label));
        if (key) box.appendChild(el("span", { "data-key": key, "data-value": "" }, "—"));
      }
      if (!into) figures.appendChild(box);
      return box;
    };
    line([["fleet_kw", "fleet "], [null, " kW · "], ["signal_name", ""], ["signal_kw", " "], [null, " kW"],
      ["error_kw", " · error "]]);
    line([["h", "H "], ["band", " · band "]]);
    const limit = line([]);
    line([["headroom_kw", "headroom "], [null, " kW under its limit of "], ["max_kw", ""], [null, " kW"]],
      limit.appendChild(el("span", { class: "limited" })));
    limit.appendChild(el("span", { class: "unlimited" }, "no power limit"));
    line([["deadline_misses", " · misses "]], limit);
    line([["seen", "last seen "], [null, " · "], ["telemetry", ""], [null, " telemetry"]]);
    card.appendChild(figures);
    card.appendChild(svg("svg", { class: "pchart", viewBox: "0 0 320 90", preserveAspectRatio: "none", role: "img",
      "aria-label": name + " power", "data-points": "0" }));
    const after = Array.from(box.children).find((c) => c.dataset.site && c.dataset.site > name);
    box.insertBefore(card, after || null);
    const empty = $("sites-empty");
    if (empty) empty.remove();
    return card;
  }

  function field(card, key, value, text) {
    const e = card.querySelector('[data-key="' + key + '"]');
    e.dataset.value = value === null || value === undefined ? "" : String(value);
    e.textContent = text === undefined ? String(value) : text;
  }

  function renderSite(name) {
    const s = PF.sites.get(name), card = siteCard(name), t = s.latest || {};
    const pv = s.signal === "pv", sig = pv ? t.pv_kw : t.reference_kw;
    field(card, "fleet_kw", t.fleet_kw, num(t.fleet_kw, 1));
    field(card, "signal_name", pv ? "PV" : "ref", pv ? "PV" : "ref");
    field(card, "signal_kw", sig, num(sig, 1));
    const err = isNum(t.fleet_kw) && isNum(sig) && !pv ? t.fleet_kw - sig : null;
    field(card, "error_kw", err, isNum(err) ? (err >= 0 ? "+" : "") + num(err, 1) + " kW" : "—");
    field(card, "h", isNum(t.n_min) ? t.n_min + "," + t.n_max : "", isNum(t.n_min) ? "[" + t.n_min + ", " + t.n_max + "]" : "—");
    field(card, "band", isNum(t.band_min_kw) ? t.band_min_kw + "," + t.band_max_kw : "",
      isNum(t.band_min_kw) && isNum(t.band_max_kw) ? num(t.band_min_kw, 1) + " … " + num(t.band_max_kw, 1) + " kW" : "—");
    field(card, "headroom_kw", t.headroom_kw, num(t.headroom_kw, 1));
    field(card, "max_kw", t.max_kw, num(t.max_kw, 1));
    card.querySelector(".limited").hidden = !isNum(t.max_kw);
    card.querySelector(".unlimited").hidden = isNum(t.max_kw);
    field(card, "deadline_misses", t.deadline_misses, isNum(t.deadline_misses) ? String(t.deadline_misses) : "—");
    const c = s.counters || {};
    field(card, "telemetry", c.telemetry, String(c.telemetry || 0));
    const rej = Object.values(c.monitor_rejected || {}).reduce((a, b) => a + b, 0);
    const badge = card.querySelector('[data-key="rejected"]');
    badge.dataset.value = String(rej);
    badge.textContent = rej + " rejected";
    badge.hidden = !rej;
    drawLines(card.querySelector("svg"), (s.chart && s.chart.points) || [], [["signal_kw", "signal"], ["fleet_kw", "fleet"]],
      ["band_min_kw", "band_max_kw"], {});
  }

  // The stale markers and ages: they move with the clock, between the server's words too.
  function renderSiteAges() {
    const st = S.status || {}, sites = st.sites || {}, now = serverNow();
    for (const card of $("sites").children) {
      const name = card.dataset.site;
      if (!name) continue;
      const s = sites[name] || (PF.sites.get(name) || {}).status;
      if (!s || s.last_telemetry_at === null || s.last_telemetry_at === undefined) continue;
      const age = Math.max(0, now - s.last_telemetry_at), stale = age > s.quiet_after_s;
      card.dataset.stale = String(stale);
      const badge = card.querySelector('[data-key="state"]');
      badge.className = "badge" + (stale ? " stale" : "");
      badge.textContent = stale ? "stale · no data for " + Math.round(age) + " s" : "live";
      field(card, "seen", s.last_telemetry_at, wallTime(s.last_telemetry_at) + " (" + Math.round(age) + " s ago)");
    }
  }

  function renderPortfolio() {
    const tot = (S.status && S.status.totals) || {};
    setv("p-fleet", tot.fleet_kw, num(tot.fleet_kw, 1));
    setv("p-ref", tot.reference_kw, num(tot.reference_kw, 1));
    setv("p-error", tot.error_kw, isNum(tot.error_kw) ? (tot.error_kw >= 0 ? "+" : "") + num(tot.error_kw, 1) : "—");
    setv("p-tracking", tot.tracking, isNum(tot.tracking) ? String(tot.tracking) : "—");
    $("p-pv-wrap").hidden = !isNum(tot.pv_kw);
    setv("p-pv", tot.pv_kw, num(tot.pv_kw, 1));
    setv("p-sites", PF.sites.size, String(PF.sites.size));
    const counted = tot.counted || [], stale = tot.stale || [];
    setv("p-live", counted.length, String(counted.length));
    setv("p-stale", stale.length, String(stale.length));
    setv("p-stale-names", stale.join(","), stale.length ? "stale: " + stale.slice(0, 8).join(", ") +
      (stale.length > 8 ? ", …" : "") + " (not in the total now)" : "no site stale");
    setv("p-headroom", tot.headroom_kw, num(tot.headroom_kw, 1));
    setv("p-maxkw", tot.max_kw, num(tot.max_kw, 1));
    setv("p-limited", tot.limited, isNum(tot.limited) ? String(tot.limited) : "—");
    setv("p-misses", tot.deadline_misses, isNum(tot.deadline_misses) ? String(tot.deadline_misses) : "—");
    setv("p-count", PF.sites.size, PF.sites.size ? "(" + PF.sites.size + ")" : "");
    renderSiteAges();
  }

  function renderPortfolioData() {
    const c = PF.counters || {};
    setv("p-telemetry", c.telemetry || 0, String(c.telemetry || 0));
    const mine = c.monitor_rejected || {};
    setv("p-rejected", Object.values(mine).reduce((a, b) => a + b, 0), String(Object.values(mine).reduce((a, b) => a + b, 0)));
    const body = $("p-rejected-table");
    body.replaceChildren();
    const bySite = c.rejected_by_site || {};
    let attributed = {};
    for (const site of Object.keys(bySite).sort()) {
      for (const r of Object.keys(bySite[site]).sort()) {
        const tr = el("tr", { "data-site": site, "data-reason": r });
        tr.appendChild(el("td", {}, site));
        tr.appendChild(el("td", {}, r));
        tr.appendChild(el("td", { "data-value": bySite[site][r] }, String(bySite[site][r])));
        body.appendChild(tr);
        attributed[r] = (attributed[r] || 0) + bySite[site][r];
      }
    }
    for (const r of Object.keys(mine).sort()) { // keys of no site name (`bad_site`, …): by reason only
      const n = mine[r] - (attributed[r] || 0);
      if (n <= 0) continue;
      const tr = el("tr", { "data-site": "", "data-reason": r });
      tr.appendChild(el("td", { class: "muted" }, "(no site)"));
      tr.appendChild(el("td", {}, r));
      tr.appendChild(el("td", { "data-value": n }, String(n)));
      body.appendChild(tr);
    }
    if (!body.children.length) {
      const tr = el("tr");
      tr.appendChild(el("td", { colspan: "3", class: "muted" }, "none"));
      body.appendChild(tr);
    }
    $("p-legend-pv").hidden = !PF.total.points.some((p) => isNum(p.pv_kw));
    setv("p-day", PF.total.day, PF.total.day === null || PF.total.day === undefined ? "" : "day " + PF.total.day);
    drawLines($("p-chart"), PF.total.points, [["reference_kw", "signal"], ["pv_kw", "pv"], ["fleet_kw", "fleet"]],
      ["band_min_kw", "band_max_kw"], { axis: true, hits: showTotalTip });
    renderPortfolio();
  }

  function portfolioStatus() {
    renderStatus();
    renderPortfolio();
  }

  function applyPortfolioSnapshot(s) {
    S.meta = { site: s.site, zone: s.zone, step_min: s.step_min };
    siteFormat = null;
    PF.total = s.total; PF.counters = s.counters;
    S.status = s.status; S.statusAt = Date.now();
    PF.sites = new Map(Object.entries(s.sites));
    for (const c of Array.from($("sites").children)) if (c.dataset.site && !PF.sites.has(c.dataset.site)) c.remove();
    for (const name of PF.sites.keys()) renderSite(name);
    renderStatus();
    renderPortfolioData();
  }

  function applyPortfolioDelta(d) {
    for (const [name, part] of Object.entries(d.sites)) {
      const held = PF.sites.get(name) || { chart: { day: null, points: [] } };
      const chart = mergeChart(held.chart, part.chart);
      if (!chart) return false;
      PF.sites.set(name, Object.assign({}, held, part, { chart: chart }));
    }
    PF.total = d.total; PF.counters = d.counters;
    S.status = d.status; S.statusAt = Date.now();
    for (const name of Object.keys(d.sites)) renderSite(name);
    renderStatus();
    renderPortfolioData();
    return true;
  }

  function portfolio(boot) {
    document.body.dataset.mode = "portfolio";
    document.title = "evfleet portfolio monitor";
    $("title-kind").textContent = "portfolio monitor";
    $("site").textContent = "every site (evfleet/*/telemetry)";
    $("footer-note").textContent = "every site's telemetry as the bus carries it; nothing is sent back";
    connect(boot, { snapshot: applyPortfolioSnapshot, delta: applyPortfolioDelta, status: portfolioStatus });
  }

  // -- report: a finished run ----------------------------------------------------------------------

  function showReportDay(day) {
    const rep = S.report;
    const chart = rep.charts.find((c) => c.day === day) || { day: day, points: [], minutes: 1440 };
    S.reportDay = day;
    S.chart = { day: day, points: chart.points, minutes: chart.minutes };
    const last = chart.points[chart.points.length - 1];
    const summary = rep.days.find((d) => d.day === day) || {};
    S.latest = last ? {
      fleet_kw: last.fleet_kw, pv_kw: S.meta.signal === "pv" ? last.signal_kw : null,
      reference_kw: S.meta.signal === "pv" ? null : last.signal_kw, action: last.action, n_min: last.n_min,
      n_max: last.n_max, forced: last.forced, n_plugged: last.n_plugged, n_charging: last.n_charging,
      policy: rep.run.policy, departures: summary.departures, deadline_misses: summary.deadline_misses,
      shortfall_kwh: summary.shortfall_kwh,
    } : { policy: rep.run.policy };
    S.today = summary;
    render();
    $("v-when").textContent = last ? "day " + day + " at " + hhmm(last.minute) + " · its last step" : "—";
  }

  function report(data) {
    S.report = data;
    S.meta = { zone: data.zone, step_min: data.step_min, p_kw: data.p_kw, signal: data.signal };
    S.days = data.days || [];
    document.body.dataset.mode = "report";
    document.title = "evfleet report · " + data.run.case + " · " + data.run.policy;
    $("title-kind").textContent = "report";
    const r = data.run;
    $("run-meta").textContent = [r.case + " case", r.policy, "seed " + r.seed, r.n_evs + " EVs",
      r.days + (r.days === 1 ? " day" : " days"), "config " + String(r.config_digest || "").slice(0, 12)].join(" · ");
    $("l-reward").textContent = "Day's reward";
    $("footer-note").textContent = "a finished run: " + (r.source || "") + (data.note ? " · " + data.note : "");
    const sel = $("day-select");
    for (const c of data.charts) sel.appendChild(el("option", { value: String(c.day) }, "day " + c.day));
    sel.addEventListener("change", () => showReportDay(Number(sel.value)));
    const lastDay = data.charts.length ? data.charts[data.charts.length - 1].day : 0;
    sel.value = String(lastDay);
    $("chart-title").textContent = "Fleet power";
    showReportDay(lastDay);
  }

  // -- start ---------------------------------------------------------------------------------------

  document.addEventListener("DOMContentLoaded", () => {
    for (const th of $("evs").tHead.rows[0].cells) {
      th.addEventListener("click", () => {
        const k = th.dataset.key;
        S.sort = { key: k, dir: S.sort.key === k ? -S.sort.dir : 1 };
        renderEVs();
      });
    }
    $("ev-filter").addEventListener("input", renderEVs);
    $("ev-show").addEventListener("change", renderEVs);
    const data = $("evfleet-data");
    if (data) { report(JSON.parse(data.textContent)); return; }
    const boot = JSON.parse($("evfleet-boot").textContent);
    if (boot.mode === "portfolio") { portfolio(boot); return; }
    $("footer-note").textContent = "figures as the bus carries them; nothing is sent back";
    connect(boot, { snapshot: applySnapshot, delta: applyDelta, status: renderStatus });
  });
})();
