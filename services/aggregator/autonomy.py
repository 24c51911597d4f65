"""`aggregator --live`'s history and `--live --learn`: the site records itself, learns every night, and only a
model that passed the gate drives (docs/services.md, "The site learns by itself").

- **`SiteLog`**: the site's history (`services.aggregator.history`) from the live loop, one transaction per
  control step, written after the step's commands are out.
- **`SiteLearning`** adds the learning loop on the site's wall clock and local days (DST included: the
  calendar's days):
  - every control step is a transition (s, a, r, s') into the same transaction; its reward is the case's
    over the step's simulation steps, from the metered power the stations reported for each (revised at the
    next step if the last metering interval came after the decision);
  - the first control step of a local day starts the night's work for the day before in a process of its own
    (`services.aggregator.nightly`: refit, gate, write down) — a control step never waits for it; a day that
    ends while one runs is folded into the next (which fits on everything);
  - the policy is `SitePolicy`: the incumbent — the last model the gate (or an operator) promoted, greedy
    while there is none — exploring inside the incumbent-relative window with probability `explore` (0: off);
  - each control step reads who drives from the file (one indexed row), so a promotion at night or an
    operator's `evfleet model promote|rollback` takes effect at the next control step; a restart drives with
    the incumbent of the file.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from common.control.beliefs import StayPredictor
from common.control.policy import Decision
from common.learn.drivers import DriverModel
from common.learn.experience import Observed
from common.learn.fqi import FittedQIteration, FQIPolicy
from common.learn.qmodel import QModel
from common.model.config import Case, Config, ConfigError
from services.aggregator.core import AggregatorCore, Transition
from services.aggregator.history import SiteRecorder, connect, write_meta
from services.aggregator.learn import ExperienceStore, StoreError
from services.aggregator.nightly import DEFAULT_GATE_DAYS, incumbent, model_name


class SitePolicy(FQIPolicy):
    """The incumbent's action (greedy's without a model), ε of the time moved inside the incumbent-relative
    window (`FQIPolicy.around`); remembers whether the last action explored."""

    def __init__(self, explore: float, width: int) -> None:
        super().__init__(None, epsilon=explore, explore="incumbent", explore_width=width)
        self.model: int | None = None
        self.explored = False

    @property
    def name(self) -> str:  # type: ignore[override]
        return "greedy" if self.q is None else f"fqi {model_name(self.model)}"

    def act(self, decision: Decision) -> int:
        a = self.incumbent(decision)
        out = self.around(a, decision.n_min, decision.n_max)
        self.explored = out != a
        return out


class SiteLog:
    """The site's history from the live loop (its `on_step`): stays, signals, steps and each control step's
    transition, a transaction a step (module docstring). `features`: what a transition keeps of a state (the
    learner's; default the default learner's, so that a site that runs a model now can learn from it later).

    In lockstep (`evfleet up`, `on_tick`) transitions are `--learn`'s (`services.aggregator.learn`)."""

    def __init__(self, path: Path, site: str, config: Config, case: Case, learner: dict | None = None,
                 learning: dict | None = None, log=print, features: tuple[str, ...] | None = None) -> None:
        self.path, self.site, self.config, self.case = Path(path), site, config, Case(case)
        self.log = log
        self.db = connect(self.path)
        write_meta(self.db, site, self.case, config, learner, learning)
        self.recorder = SiteRecorder(self.db, config, self.case)
        self.features = features or FittedQIteration().feature_names(self.case)
        self.store: ExperienceStore | None = None
        try:
            self.store = ExperienceStore(self.path, site, config, self.case, self.features, db=self.db)
        except StoreError as exc:
            if learning is not None:
                raise
            self.log(f"transitions not recorded: {exc}")  # the rest of the history is
        self.steps = self.recorded = 0
        self.control_s = config.time.control_step_min * 60.0
        self._prev: tuple[int, int, float, Observed, int] | None = None  # (day, index, time, s, a)
        self._revise: tuple[int, int] | None = None  # the transition before, whose reward may still move

    def attach(self, core: AggregatorCore) -> None:
        core.history = self.recorder

    def now_s(self, core: AggregatorCore) -> float:
        assert core.decision is not None
        return core.clock.epoch(core.decision.now_min)

    def before_epoch(self, core: AggregatorCore) -> bool:
        """A step before the configuration's epoch: a simulated site whose clock has not started (not recorded)."""
        return core.decision is None or core.decision.now_min < 0

    def on_step(self, core: AggregatorCore, late_s: float | None = None, compute_s: float | None = None,
                model: int | None = None, explored: bool = False, refit: bool = False) -> tuple[int, int] | None:
        """Record the control step just decided (live) and the transition it closes; its (day, index), or None
        before the epoch."""
        if self.before_epoch(core):
            return None
        d = core.decision
        assert d is not None
        now = self.now_s(core)
        day, index = self.recorder.control_step(core, now, model=model, explored=explored, late_s=late_s,
                                                compute_s=compute_s, refit=refit)
        s = Observed.of(d, self.features)
        with self.db:
            self.recorder.flush()
            if self.store is not None:
                self._transition(now, s)
        self._prev = (day, index, now, s, core.action)
        self.steps += 1
        return day, index

    def _transition(self, now: float, s: Observed) -> None:
        """Inside the step's transaction: the transition the step closes, and the revision of the one before."""
        assert self.store is not None
        if self._revise is not None:
            r = self.recorder.reward_of(*self._revise)
            if r is not None:
                self.store.set_reward(*self._revise, r)
            self._revise = None
        prev = self._prev
        if prev is not None and 0.5 * self.control_s <= now - prev[2] <= 1.5 * self.control_s:
            r = self.recorder.reward_of(prev[0], prev[1])
            if r is not None and self.store.add(Transition(prev[0], prev[1], prev[3], prev[4], r, s), commit=False):
                self.recorded += 1
                self._revise = (prev[0], prev[1])

    def on_tick(self, core: AggregatorCore, tick, out) -> None:
        """Lockstep (`evfleet up`): the step the tick closed and the decision it made, a transaction a control
        step."""
        if self.recorder.tick(core, tick, out):
            self.recorder.commit()

    def close(self) -> None:
        self.db.close()


class SiteLearning(SiteLog):
    """`--live --learn` (module docstring)."""

    def __init__(self, path: Path, site: str, config: Config, case: Case, learner: FittedQIteration,
                 explore: float = 0.1, gate_days: int = DEFAULT_GATE_DAYS, drivers: StayPredictor | None = None,
                 bad_nights: frozenset[int] = frozenset(), log=print) -> None:
        if not 0.0 <= explore <= 1.0:
            raise ValueError(f"explore must be in [0, 1], not {explore}")
        super().__init__(path, site, config, case, learner.model_params(),
                         {"drivers": drivers is not None, "explore": explore, "gate_days": gate_days}, log,
                         learner.feature_names(Case(case)))
        self.policy = SitePolicy(explore, learner.explore_width)
        self.explore, self.width, self.gate_days = explore, learner.explore_width, gate_days
        self.start_drivers, self.bad_nights = drivers, bad_nights
        self.core: AggregatorCore | None = None
        self.child: subprocess.Popen | None = None
        self.child_day: int | None = None
        self.pending: int | None = None
        self._incumbent_row: int | None = None  # the `incumbents` row in force (-1: none yet)
        self._decision_row = -1
        self._day: int | None = None

    def attach(self, core: AggregatorCore) -> None:
        super().attach(core)
        self.core = core
        self._poll_incumbent(core)

    # -- who drives

    def _poll_incumbent(self, core: AggregatorCore) -> None:
        row = self.db.execute("SELECT id, model, why FROM incumbents ORDER BY id DESC LIMIT 1").fetchone()
        rid = -1 if row is None else int(row[0])
        if rid == self._incumbent_row:
            return
        self._incumbent_row = rid
        inc = incumbent(self.db, self.path)
        q, drivers, why = None, self.start_drivers, "no model yet" if row is None else row[2]
        if inc.model is not None:
            try:
                q = QModel.load(inc.path, case=self.case, features=self.features).q_function()
                if inc.drivers_path is not None:
                    drivers = DriverModel.load(inc.drivers_path)
            except ConfigError as exc:  # a model that cannot be used: the one driving goes on, said everywhere
                self.log(f"model {model_name(inc.model)} cannot drive: {exc}; {self.policy.name} goes on")
                core.flags["policy"] = f"{model_name(inc.model)} refused: {exc}"
                return
        core.flags.pop("policy", None)
        self.policy.q, self.policy.model = q, inc.model
        core.use_drivers(drivers)
        core.learning["model"] = f"{self.policy.name.removeprefix('fqi ')} ({why.split(':')[0]})"
        self.log(f"driving: {core.learning['model']}")

    def _poll_decisions(self, core: AggregatorCore) -> None:
        row = self.db.execute("SELECT id, night, candidate, reason FROM decisions ORDER BY id DESC LIMIT 1").fetchone()
        if row is not None and row[0] != self._decision_row:
            self._decision_row = int(row[0])
            core.learning["gate"] = f"night {row[1]}: m{row[2]} {row[3]}"

    # -- the night's work

    def _running(self) -> bool:
        if self.child is not None and self.child.poll() is not None:
            if self.child.returncode:
                self.log(f"night {self.child_day}: the refit exited with {self.child.returncode}")
            self.child, self.child_day = None, None
            if self.pending is not None:
                day, self.pending = self.pending, None
                self._spawn(day)
        return self.child is not None

    def _spawn(self, day: int) -> None:
        if self._running():
            self.pending = day if self.pending is None else max(self.pending, day)
            return
        cmd = [sys.executable, "-m", "services.aggregator.nightly", str(self.path), "--day", str(day), "--gate-days",
               str(self.gate_days), *(["--bad"] if day in self.bad_nights else [])]
        self.child = subprocess.Popen(cmd, stdin=subprocess.DEVNULL)
        self.child_day = day
        with self.db:
            self.db.execute("INSERT INTO nights (day, started_s, pid, status) VALUES (?, ?, ?, 'running') "
                            "ON CONFLICT(day) DO UPDATE SET started_s = excluded.started_s, pid = excluded.pid, "
                            "status = 'running'", (day, self.now_s(self.core), self.child.pid))
        self.log(f"night {day}: refit started (pid {self.child.pid})")

    def _unfinished_night(self, today: int) -> int | None:
        """At start: the last recorded day before today whose night did not finish (killed, or never started)."""
        row = self.db.execute("SELECT MAX(day) FROM steps WHERE day < ?", (today,)).fetchone()
        if row is None or row[0] is None:
            return None
        last = int(row[0])
        night = self.db.execute("SELECT status, pid FROM nights WHERE day = ?", (last,)).fetchone()
        if night is not None and (night[0] == "done" or (night[0] == "running" and _alive(night[1]))):
            return None
        return last

    # -- the step

    def on_step(self, core: AggregatorCore, late_s: float | None = None, compute_s: float | None = None,
                model: int | None = None, explored: bool = False, refit: bool = False) -> tuple[int, int] | None:
        key = super().on_step(core, late_s, compute_s, self.policy.model, self.policy.explored, self._running())
        if key is None:
            return None
        day = key[0]
        if self._day is None:
            missed = self._unfinished_night(day)
            if missed is not None:
                self._spawn(missed)
        elif day > self._day:
            self._spawn(day - 1)  # the local day that just ended (a day across a DST switch is 23 or 25 h)
        self._day = day
        self._poll_incumbent(core)
        self._poll_decisions(core)
        core.learning["explore"] = (f"{self.explore:g} within ±{self.width} EV(s) of the incumbent"
                                    if self.explore > 0 else "off")
        core.learning["refit"] = f"night {self.child_day} running" if self._running() else "idle"
        return key

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the night's process if one runs (its night is started again by the next aggregator)."""
        try:
            if self.child is not None and self.child.poll() is None:
                self.child.terminate()
                try:
                    self.child.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    self.child.kill()
                    self.child.wait()
        finally:
            super().close()


def _alive(pid: int | None) -> bool:
    if pid is None:
        return False
    try:
        os.kill(int(pid), 0)
    except (OSError, ValueError):
        return False
    return True
