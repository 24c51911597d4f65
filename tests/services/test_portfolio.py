"""The portfolio (issue 16 part 3): the split, its core on telemetry, and the service on the bus."""

from __future__ import annotations

import queue
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.control.portfolio import NEED_WEIGHT, fixed_shares, need_shares, split_kw
from common.model.config import Config
from common.wire.bus import BusConfig, Keys, free_port, open_session, router_config
from common.wire.messages import ReferenceSchedule, Telemetry, decode, encode
from services.portfolio.service import PortfolioCore, PortfolioOptions, run_portfolio
from services.reference_feed.curve import load_curve

CONFIG = Config()
EPOCH = CONFIG.time.calendar().epoch_s
CONTROL_S = 1200.0


def test_shares_inside_their_bands_are_kept():
    out = split_kw(30.0, np.array([0.0, 0.0]), np.array([40.0, 40.0]), np.array([5.0, 50.0]), np.array([0.5, 0.5]),
                   need_weight=0.0)
    assert out.tolist() == [15.0, 15.0]


def test_shares_lean_towards_the_sites_that_still_need_more():
    # Equal fixed shares; site 1 needs 9 times what site 0 needs: 30% of the way to 10% / 90%.
    shares = need_shares(np.array([0.5, 0.5]), np.array([5.0, 45.0]), 0.3)
    assert shares == pytest.approx([0.38, 0.62]) and shares.sum() == pytest.approx(1.0)
    out = split_kw(50.0, np.zeros(2), np.full(2, 40.0), np.array([5.0, 45.0]), np.array([0.5, 0.5]), need_weight=0.3)
    assert out == pytest.approx([19.0, 31.0])
    # Needs in the proportion of the shares, or nobody needing anything: the fixed shares.
    assert need_shares(np.array([0.25, 0.75]), np.array([2.0, 6.0])) == pytest.approx([0.25, 0.75])
    assert need_shares(np.array([0.25, 0.75]), np.zeros(2)).tolist() == [0.25, 0.75]


def test_what_one_site_cannot_take_goes_to_those_that_still_need_it():
    # Site 0 can take 5 kW of its 20; site 1 and 2 have room, site 2 needs three times what site 1 needs.
    out = split_kw(60.0, np.zeros(3), np.array([5.0, 100.0, 100.0]), np.array([0.0, 10.0, 30.0]),
                   np.array([1, 1, 1]) / 3, need_weight=0.0)
    assert out.sum() == pytest.approx(60.0)
    assert out[0] == 5.0 and out[2] - 20.0 == pytest.approx(3 * (out[1] - 20.0))


def test_a_site_that_must_take_more_leaves_less_to_the_others():
    out = split_kw(30.0, np.array([25.0, 0.0, 0.0]), np.full(3, 50.0), np.ones(3), np.full(3, 1 / 3))
    assert out[0] == 25.0 and out.sum() == pytest.approx(30.0) and out[1] == pytest.approx(2.5)


def test_a_curve_out_of_reach_asks_each_site_for_its_least_or_most_scaled_to_the_curve():
    # Below the least together: no site is asked for more than its part of the curve (each takes its least anyway,
    # and one whose band has shrunk since the telemetry takes no more than the curve has room for).
    lo, hi = np.array([10.0, 5.0]), np.array([20.0, 8.0])
    assert split_kw(3.0, lo, hi, np.ones(2), np.full(2, 0.5)) == pytest.approx([2.0, 1.0])
    assert split_kw(0.0, lo, hi, np.ones(2), np.full(2, 0.5)).tolist() == [0.0, 0.0]
    assert split_kw(56.0, lo, hi, np.ones(2), np.full(2, 0.5)) == pytest.approx([40.0, 16.0])
    # Nobody can charge: the curve by the shares.
    assert split_kw(6.0, np.zeros(2), np.zeros(2), np.zeros(2), np.array([0.5, 0.5])).tolist() == [3.0, 3.0]


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 50), st.floats(0, 50), st.floats(0, 100), st.floats(0.01, 1)), min_size=1,
                max_size=6), st.floats(0, 400), st.sampled_from([0.0, NEED_WEIGHT, 1.0]))
def test_the_split_sums_to_the_curve_and_stays_in_every_band_when_it_can(rows, total, weight):
    lo = np.array([min(a, b) for a, b, _, _ in rows])
    hi = np.array([max(a, b) for a, b, _, _ in rows])
    need = np.array([r[2] for r in rows])
    shares = fixed_shares(np.array([r[3] for r in rows]))
    out = split_kw(total, lo, hi, need, shares, need_weight=weight)
    assert np.all(out >= -1e-9) and out.sum() == pytest.approx(total, abs=1e-6)
    if lo.sum() <= total <= hi.sum():
        assert np.all(out >= lo - 1e-9) and np.all(out <= hi + 1e-9)
    elif total < lo.sum():
        assert np.all(out <= lo + 1e-9)
    else:
        assert np.all(out >= hi - 1e-9)


def test_subnormal_needs_do_not_stall_the_split():
    # Hypothesis found it: shares of subnormal weights times a fraction of a kW underflow to 0, and the
    # water-filling moved nothing forever. In a child process, so a stall fails here instead of hanging the suite.
    code = ("import numpy as np; from common.control.portfolio import split_kw; "
            "o = split_kw(5.9, np.zeros(2), np.array([10.0, 0.5]), np.array([5e-324, 5e-324]), np.array([0.5, 0.5]), "
            "need_weight=1.0); print(repr(float(o.sum())), repr(float(o[1])))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stderr
    total, second = map(float, done.stdout.split())
    assert total == pytest.approx(5.9) and second <= 0.5 + 1e-9


def _telemetry(seq: int, time_s: float, lo: float, hi: float, need: float) -> Telemetry:
    return Telemetry(seq=seq, time=time_s, step=0, day=0, state={"need_kwh": need}, action=0, n_min=0, n_max=0,
                     fleet_kw=0.0, reward=0.0, forced=0, n_plugged=0, n_charging=0, policy="greedy",
                     band_min_kw=lo, band_max_kw=hi)


@pytest.fixture
def curve(tmp_path):
    path = tmp_path / "curve.csv"
    path.write_text("time,kW\n00:00,60\n12:00,90\n")  # a daily profile: 60 kW until noon, then 90
    return load_curve(path, CONFIG.time.calendar().zone)


def test_the_core_publishes_shares_a_day_ahead_and_each_next_steps_split(curve):
    core = PortfolioCore(CONFIG, ["a", "b"], np.array([1.0, 2.0]), curve)
    out = core.on_telemetry("a", _telemetry(1, EPOCH + 60, 0.0, 10.0, 4.0))
    base = [s for s in out["a"] if s[1] != CONTROL_S]
    assert base and base[0][2][0] == pytest.approx(20.0)  # a third of 60 kW
    assert next(s for s in out["b"] if s[1] != CONTROL_S)[2][0] == pytest.approx(40.0)
    # Only a is heard from: the next step's split is among a alone, for its own share (20 kW: beyond its 10, so it
    # is asked for all of it — out of reach, the references still sum to the curve).
    assert [s for s in out["a"] if s[1] == CONTROL_S] == [(EPOCH + CONTROL_S, CONTROL_S, [20.0])]
    assert "b" not in core.split(1)
    core.on_telemetry("b", _telemetry(1, EPOCH + 120, 0.0, 100.0, 8.0))  # same control step: no new split
    out = core.on_telemetry("a", _telemetry(2, EPOCH + CONTROL_S + 60, 0.0, 10.0, 4.0))
    (start, _, (a_kw,)), = [s for s in out["a"] if s[1] == CONTROL_S]
    (_, _, (b_kw,)), = [s for s in out["b"] if s[1] == CONTROL_S]
    assert start == EPOCH + 2 * CONTROL_S and (a_kw, b_kw) == pytest.approx((10.0, 50.0))  # a's 10 kW short to b


def test_the_service_sets_each_sites_reference_and_shrugs_off_garbage(curve):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    got: queue.Queue[tuple[str, ReferenceSchedule]] = queue.Queue()
    opts = PortfolioOptions(sites=["a", "b"], curve=curve)
    with open_session(router_config(ep)), open_session(BusConfig(site="x", connect=(ep,))) as z:
        subs = [z.declare_subscriber(Keys(s).reference, lambda smp, s=s: got.put((s, decode(
            smp.payload.to_bytes(), ReferenceSchedule)))) for s in ("a", "b")]
        worker = threading.Thread(target=run_portfolio, args=(CONFIG, BusConfig(site="portfolio", connect=(ep,)),
                                                             opts), daemon=True)
        worker.start()
        time.sleep(1.0)  # its subscriptions reach the router
        z.put(Keys("a").telemetry, b"\x93garbage")  # rejected and counted; the service goes on
        for key, msg in [(Keys("a").telemetry, _telemetry(1, EPOCH + 60, 5.0, 50.0, 10.0)),
                         (Keys("b").telemetry, _telemetry(1, EPOCH + 90, 0.0, 12.0, 10.0)),
                         (Keys("a").telemetry, _telemetry(2, EPOCH + CONTROL_S + 60, 5.0, 50.0, 10.0))]:
            z.put(key, encode(msg))
            time.sleep(0.2)  # two sites' keys are two subscriptions: taken in the order sent, not raced
        splits: dict[str, list[float]] = {"a": [], "b": []}
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not (splits["a"] and splits["b"]):
            try:
                site, msg = got.get(timeout=0.5)
            except queue.Empty:
                continue
            if msg.step_s == CONTROL_S and msg.start == EPOCH + 2 * CONTROL_S:
                splits[site] += msg.values_kw
        opts.stop.set()
        worker.join(5)
        for s in subs:
            s.undeclare()
    # 60 kW, equal shares of 30: b can take 12, so a takes the 18 b leaves over.
    assert splits == {"a": [pytest.approx(48.0)], "b": [pytest.approx(12.0)]}
    assert not worker.is_alive()
