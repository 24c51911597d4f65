"""A live site of mixed chargers following a purchased curve from a file (issue 12): how close does it get?

    python benchmarks/live_site.py [--evs 12] [--days 2] [--speed 4800] [--seed 1] [--policy greedy]

`evfleet aggregator --live`'s loop (`run_live`, greedy, the curve from `--reference`-style CSV) against a gateway
of 12 EVs on 3.7, 7.4, 11 and 22 kW stations on the bus, on a clock running `--speed` times faster than the
wall (20 simulated minutes a quarter of a second at 4800×): statuses on the gateway's own schedule, commands
whenever the aggregator decides, the fail-safe when they lapse — the live path, not the lockstep. The gateway
is the simulated fleet (`services.charger_sim.Stations`: commute, batteries, the stations' kW limits), paced by
the wall clock instead of a tick. The purchased curve is a daily profile of hourly kW written to a CSV, the
case-0 shape (40 % of the site's daily energy over 00–06 h, 45 % over 09–16 h, 15 % over 19–23 h) for the energy
the site's drivers use — what the site bought, not what a fleet model says. Printed: the tracking error of each
simulated day (RMSE of the metered fleet power per 10-min step against the curve), the energy bought and
charged, deadline misses, with the stations on/off and then modulating.
"""

from __future__ import annotations

import argparse
import queue
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from common.control.reference import ReferenceCurve
from common.control.registry import make_policy
from common.model.config import Case, Config
from common.wire.bus import BusConfig, free_port, open_session, put, router_config
from common.wire.messages import ChargeCommand, decode, pack
from services.aggregator.live import LiveOptions, run_live
from services.charger_sim.service import Stations
from services.reference_feed.curve import CurveFeeder, load_curve

KINDS = [(0.30, 3.7, 1.4), (0.30, 7.4, 1.4), (0.25, 11.0, 4.1), (0.15, 22.0, 4.1)]  # share, max kW, min kW
BLOCKS = [(0, 6, 0.40), (9, 16, 0.45), (19, 23, 0.15)]


def site_config(evs: int, seed: int, modulating: bool) -> Config:
    chargers = [{"share": s, "max_power_kw": hi, "min_power_kw": lo, "modulating": modulating} for s, hi, lo in KINDS]
    return Config.model_validate({"seed": seed, "fleet": {"n_evs": evs, "chargers": chargers}})


def write_curve(path: Path, daily_kwh: float) -> None:
    kw = np.zeros(24)
    for start, end, share in BLOCKS:
        kw[start:end] = share * daily_kwh / (end - start)
    path.write_text("time,kW\n" + "".join(f"{h:02d}:00,{kw[h]:.3f}\n" for h in range(24)))


def run(cfg: Config, curve_path: Path, days: int, speed: float, policy: str) -> dict:
    st = Stations(cfg)
    step_s = cfg.time.sim_step_min * 60.0
    wall_step = step_s / speed
    clock = {"sim": st.clock.epoch(0), "wall": time.monotonic()}
    lock = threading.Lock()

    def now() -> float:  # the site's clock: the step's instant, plus the wall time since, sped up
        with lock:
            return clock["sim"] + min(step_s, (time.monotonic() - clock["wall"]) * speed)

    ep = f"tcp/127.0.0.1:{free_port()}"
    bus = BusConfig(connect=(ep,), site="livesite")
    cmds: queue.Queue = queue.Queue()
    stop = threading.Event()
    steps_total = cfg.time.calendar().day_start_step(days)
    fleet_kw = np.zeros(steps_total)
    misses = 0
    with open_session(router_config(ep)), open_session(bus) as z:
        z.declare_subscriber("evfleet/livesite/cmd/*", lambda s: cmds.put(s.payload.to_bytes()))
        opts = LiveOptions(period_s=cfg.time.control_step_min * 60.0 / speed, stop=stop,
                           validity_s=(cfg.time.control_step_min * 60.0 + step_s / 2),  # on the site's clock
                           reference=load_curve(curve_path, cfg.time.calendar().zone), query_timeout_s=0.5)
        agg = threading.Thread(target=run_live, args=(cfg, bus, Case.load, make_policy(policy), opts, now),
                               daemon=True)
        agg.start()
        time.sleep(1.0)
        seq = 0
        try:
            for k in range(steps_total):
                departed, _ = st.fleet.advance_events()
                misses += departed.misses
                with lock:
                    clock["sim"], clock["wall"] = st.clock.epoch(st.fleet.now), time.monotonic()
                for fields in st.status_fields(seq):
                    put(z, f"evfleet/livesite/ev/{fields['ev_id']}/status", pack(fields))
                seq += st.n
                time.sleep(wall_step)
                while True:  # the commands that came during the step: in force for the next one
                    try:
                        st.apply(decode(cmds.get_nowait(), ChargeCommand))
                    except queue.Empty:
                        break
                fleet_kw[k] = st.charge()
        finally:
            stop.set()
            agg.join(30)
    ref = ReferenceCurve(st.clock.epoch_s, step_s)
    for schedule in CurveFeeder(load_curve(curve_path, cfg.time.calendar().zone), cfg.time.calendar(), days).due(
            st.clock.epoch_s):
        ref.put(*schedule)
    signal = ref.steps(0, steps_total)
    spd = cfg.time.steps_per_day
    rmse = [float(np.sqrt(np.mean((signal[d * spd:(d + 1) * spd] - fleet_kw[d * spd:(d + 1) * spd]) ** 2)))
            for d in range(days)]
    return {"rmse": rmse, "bought": float(signal.sum() / 6), "charged": float(fleet_kw.sum() / 6), "misses": misses}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--evs", type=int, default=12)
    ap.add_argument("--days", type=int, default=2)
    ap.add_argument("--speed", type=float, default=4800.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--policy", default="greedy")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        curve = Path(tmp) / "curve.csv"
        # The site buys what its drivers use on an average day (2 × an average trip each, ~3 kWh): what an
        # operator's history would say, not the simulated fleet's hidden draws.
        write_curve(curve, a.evs * 2 * 3.0)
        print(f"{a.evs} EVs on 3.7–22 kW stations, purchased curve {curve.name}: {a.evs * 6.0:.0f} kWh a day, "
              f"{a.policy}, clock ×{a.speed:g}")
        for modulating in (False, True):
            r = run(site_config(a.evs, a.seed, modulating), curve, a.days, a.speed, a.policy)
            days = ", ".join(f"day {d}: {x:.2f} kW" for d, x in enumerate(r["rmse"]))
            print(f"{'modulating' if modulating else 'on/off':>10}: RMSE {days}; bought {r['bought']:.1f} kWh, "
                  f"charged {r['charged']:.1f} kWh, deadline misses {r['misses']}")


if __name__ == "__main__":
    main()
