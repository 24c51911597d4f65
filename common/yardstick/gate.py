"""The gate a new model passes before it drives a site (docs/design.md §9.8).

A candidate (a Q-function fitted overnight, with the driver model fitted with it) replaces the incumbent only
if, replayed on the site's last recorded days — the site's own stays as a sessions replay, against the
purchased curve and PV it had (`common.model.recorded`) — it beats **both** the incumbent and greedy on the
case's objective, **paired per day** (the same days, the same drivers: the sum over the days of its per-day
difference to each is positive), **with no controller miss** (no stay within reach at full power left short
while its driver stayed to the declared departure, `common.model.sessions.outcomes`). Otherwise the incumbent
stays; with no model yet greedy drives, so the first candidate must beat greedy. The figures are kept with
the verdict: per day, each contender's objective, the differences, the misses.

The objective is the case's (`common.yardstick.run.measure`): the reward per day in the tracking cases
(−Σ (P_ref − P)², kW²), the PV utilisation in the PV case.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.control.beliefs import StayPredictor
from common.control.policy import Policy
from common.control.registry import make_policy
from common.model.config import Case, Config
from common.model.recorded import RecordedSignals
from common.yardstick.run import PolicyRun, measure, run_policy

GREEDY = "greedy"
REL_TOL = 1e-9  # a difference within this share of the objective is a tie, and a tie is no win


@dataclass(frozen=True)
class Contender:
    name: str
    policy: Policy
    drivers: StayPredictor | None = None


@dataclass(frozen=True)
class Verdict:
    promoted: bool
    reason: str
    figures: dict  # JSON-ready: what the reason says, per day


def _controller_misses(run: PolicyRun) -> int:
    return int(run.drivers["controller"]) if run.drivers is not None else int(run.misses.sum())


def _unit(case: Case) -> tuple[str, float]:
    return ("percentage points of PV used", 100.0) if case is Case.pv else ("kW²", 1.0)


def judge(config: Config, case: Case, days: int, signals: RecordedSignals | None, candidate: Contender,
          incumbent: Contender | None) -> Verdict:
    """Replay `days` local days of `config` (a sessions replay of the site's history, from its epoch) under the
    candidate, the incumbent (None: greedy drives) and greedy; the verdict and its figures (module docstring)."""
    case = Case(case)

    def run(c: Contender) -> PolicyRun:
        return run_policy(config, case, c.policy, days, c.name, record_soc=False, drivers=c.drivers,
                          warmup_days=0, signals=signals)

    runs = {"candidate": run(candidate), GREEDY: run(Contender(GREEDY, make_policy(GREEDY)))}
    runs["incumbent"] = run(incumbent) if incumbent is not None else runs[GREEDY]
    obj = {k: np.asarray(measure(r), dtype=np.float64) for k, r in runs.items()}
    cal = config.time.calendar()
    figures = {"dates": [cal.date_of(d).isoformat() for d in range(days)],
               "deadline_misses": {k: int(r.misses.sum()) for k, r in runs.items()}}
    return verdict(case, obj, {k: _controller_misses(r) for k, r in runs.items()}, candidate.name,
                   incumbent.name if incumbent is not None else None, figures)


def verdict(case: Case, objective: dict[str, np.ndarray], controller_misses: dict[str, int], candidate: str,
            incumbent: str | None, figures: dict | None = None) -> Verdict:
    """The gate's rule on per-day objectives (keys candidate, incumbent, greedy; NaN: a day without a figure, 0)
    and the candidate's controller misses; `incumbent` None: greedy drives."""
    case = Case(case)
    obj = {k: np.nan_to_num(np.asarray(v, dtype=np.float64), nan=0.0) for k, v in objective.items()}
    days = int(obj["candidate"].size)
    unit, scale = _unit(case)
    dates = (figures or {}).get("dates") or [str(d) for d in range(days)]
    per_day = [{"date": dates[d], **{k: float(v[d]) for k, v in obj.items()},
                "vs_incumbent": float(obj["candidate"][d] - obj["incumbent"][d]),
                "vs_greedy": float(obj["candidate"][d] - obj[GREEDY][d])} for d in range(days)]
    margins = {}
    for other in ("incumbent", GREEDY):
        diff = obj["candidate"] - obj[other]
        tol = REL_TOL * max(1.0, float(np.abs(obj[other]).sum()))
        margins[other] = (float(diff.sum()), int(np.count_nonzero(diff > tol)), float(diff.sum()) > tol)
    inc_name = incumbent if incumbent is not None else f"{GREEDY} (no model yet)"
    figures = {
        **(figures or {}), "days": days, "objective": "pv_utilisation" if case is Case.pv else "reward", "unit": unit,
        "incumbent": inc_name, "candidate": candidate, "per_day": per_day,
        "total": {k: float(v.sum()) for k, v in obj.items()},
        "vs_incumbent": margins["incumbent"][0], "vs_greedy": margins[GREEDY][0],
        "days_better": {"incumbent": margins["incumbent"][1], GREEDY: margins[GREEDY][1]},
        "controller_misses": dict(controller_misses),
    }

    def said(x: float) -> str:
        v = x * scale / max(1, days)
        return f"{v:+,.0f} {unit} a day" if abs(v) >= 100 else f"{v:+.3g} {unit} a day"

    misses = int(controller_misses.get("candidate", 0))
    if misses:
        return Verdict(False, f"refused: {misses} controller miss(es) over {days} day(s) (stays within reach left "
                              "short)", figures)
    lost = [(n, m) for n, m in margins.items() if not m[2]]
    if lost:
        name, (total, better, _) = lost[0]
        against = inc_name if name == "incumbent" else GREEDY
        return Verdict(False, f"refused: {said(total)} against {against}, paired over {days} day(s) (better on "
                              f"{better})", figures)
    return Verdict(True, f"promoted: {said(margins['incumbent'][0])} over {inc_name} and "
                         f"{said(margins[GREEDY][0])} over {GREEDY}, paired over {days} day(s), no controller miss",
                   figures)
