"""`--learn`: the paper's Algorithm 1 live — record every transition durably, refit at day end, swap Q.

- **Store** (`ExperienceStore`): SQLite (stdlib), WAL, one row per control step keyed by
  `(run, day, step)` with `step` the control-step index within the day, inserted with
  `INSERT OR IGNORE` and committed at once: a transition is never duplicated, and an aggregator
  restarted on the same file carries on (`load` gives the experience back in order, bit-exact:
  states are stored as float64 bytes).
- **Protocol** (`common.learn.training.OnlineTrainer`, shared with `train()`): day 0 random, day d
  ε_d-greedy on the Q of the last finished refit.
- **Refit** (`Refitter`): `FittedQIteration.fit` on a snapshot of all experience, in a background
  thread; the new Q is installed by one reference assignment under the trainer's lock and saved
  with `QModel.save` (atomic rename). In lockstep (`sync=True`, `--speed 0`) the decision that
  follows a day's last transition waits for that day's refit — the simulator waits for the
  decision's ack, so the next day starts on the new Q, exactly as in `train()`. Otherwise
  (`--speed X`, live) control never waits: the swap happens whenever the refit ends, and a day
  that ends while a refit is running is folded into the next one (which fits on everything).
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from pathlib import Path

import numpy as np

from common.control.policy import Decision, Policy
from common.learn.experience import Experience, Observed
from common.learn.fqi import FittedQIteration
from common.learn.training import OnlineTrainer
from common.model.config import Case, Config
from common.wire.bus import WAKE_S
from services.aggregator.core import Transition
from services.aggregator.history import EXPERIENCE_SCHEMA as SCHEMA  # noqa: F401  (the site file's tables)
from services.aggregator.history import connect

# r̂ and the energy over H of s and s' (the residual learner's inputs, docs/design.md §7.6) came with this layout.
COLUMNS = ("run", "day", "step", "state", "n_min", "n_max", "rhat", "energy", "action", "reward", "next_state",
           "next_n_min", "next_n_max", "next_rhat", "next_energy", "recorded_at")


def _f8(a: np.ndarray) -> bytes:
    return np.asarray(a, dtype="<f8").tobytes()


def _array(b: bytes) -> np.ndarray:
    return np.frombuffer(b, dtype="<f8")


class StoreError(RuntimeError):
    """An experience store that belongs to another case or feature set."""


class ExperienceStore:
    """Durable transitions of one run (site) in SQLite; safe to reopen and append to."""

    def __init__(self, path: Path, run: str, config: Config, case: Case, features: tuple[str, ...],
                 db: sqlite3.Connection | None = None) -> None:
        """`db`: a connection to share (the site's history, `services.aggregator.history`: one file per site)."""
        self.path, self.run, self.n_features, self.features = Path(path), run, len(features), tuple(features)
        self.shared = db is not None
        if db is None:
            db = connect(self.path)  # the site's file: its history tables beside the transitions
        self.db = db
        cols = tuple(r[1] for r in self.db.execute("PRAGMA table_info(transitions)"))
        if cols != COLUMNS:
            raise StoreError(f"{self.path} was written by an older evfleet (its transitions lack r̂, which the "
                             "learner needs): start a new store")
        row = self.db.execute("SELECT case_name, features, config_digest FROM runs WHERE run = ?", (run,)).fetchone()
        if row is None:
            with self.db:
                self.db.execute("INSERT INTO runs VALUES (?, ?, ?, ?)",
                                (run, Case(case).value, json.dumps(list(features)), config.digest()))
        elif row[:2] != (Case(case).value, json.dumps(list(features))):
            raise StoreError(f"{self.path}: run {run!r} was recorded for case {row[0]} with features {row[1]}")
        elif row[2] != config.digest():  # a restart carries on the same run; another configuration is another run
            raise StoreError(f"{self.path}: run {run!r} was recorded with another configuration "
                             f"(digest {row[2][:12]}…, this one {config.digest()[:12]}…)")

    def add(self, t: Transition, commit: bool = True) -> bool:
        """Record one transition; False when (run, day, step) is already there (a replay). `commit` False: inside
        the caller's transaction (a live step writes its transition with the rest of its history)."""
        s, s2 = t.state, t.next_state
        row = (self.run, t.day, t.step, _f8(s.state), s.n_min, s.n_max, _f8(s.rhat), _f8(s.energy), int(t.action),
               float(t.reward), _f8(s2.state), s2.n_min, s2.n_max, _f8(s2.rhat), _f8(s2.energy), time.time())
        sql = f"INSERT OR IGNORE INTO transitions VALUES ({', '.join('?' * len(COLUMNS))})"
        if not commit:
            return self.db.execute(sql, row).rowcount == 1
        with self.db:
            cur = self.db.execute(sql, row)
        return cur.rowcount == 1

    def set_reward(self, day: int, step: int, reward: float) -> None:
        """Revise a transition's reward (inside the caller's transaction): live, a step's last metering
        interval may come after the decision that closed it."""
        self.db.execute("UPDATE transitions SET reward = ? WHERE run = ? AND day = ? AND step = ?",
                        (float(reward), self.run, day, step))

    def count(self) -> int:
        return int(self.db.execute("SELECT COUNT(*) FROM transitions WHERE run = ?", (self.run,)).fetchone()[0])

    def recorded_keys(self) -> list[tuple[int, int]]:
        return [tuple(r) for r in self.db.execute(
            "SELECT day, step FROM transitions WHERE run = ? ORDER BY day, step", (self.run,))]

    def load(self, until_day: int | None = None) -> Experience:
        """All transitions of the run (those of days up to `until_day`), in (day, step) order."""
        exp = Experience(self.n_features, features=self.features)
        last = until_day if until_day is not None else 2**62
        for s, lo, hi, rh, e, a, r, s2, lo2, hi2, rh2, e2 in self.db.execute(
                "SELECT state, n_min, n_max, rhat, energy, action, reward, next_state, next_n_min, next_n_max, "
                "next_rhat, next_energy FROM transitions WHERE run = ? AND day <= ? ORDER BY day, step",
                (self.run, last)):
            exp.add_observed(Observed(_array(s), lo, hi, _array(rh), _array(e)), a, r,
                             Observed(_array(s2), lo2, hi2, _array(rh2), _array(e2)))
        return exp

    def close(self) -> None:
        if not self.shared:
            self.db.close()


class Refitter:
    """Runs `trainer.fit` in a background thread on request; installs and saves each new Q."""

    def __init__(self, trainer: OnlineTrainer, model_path: Path | None, sync: bool, log=print) -> None:
        self.trainer, self.model_path, self.sync, self.log = trainer, model_path, sync, log
        self.reports: list = []
        self.model = None
        self.error: BaseException | None = None
        self._cv = threading.Condition()
        self._want: tuple[int, int, Experience] | None = None  # (request id, trained days, experience)
        self._requested = self._done = 0
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="refit", daemon=True)
        self._thread.start()

    def request(self, trained_days: int) -> None:
        """Refit on all experience so far; in sync mode return once the new Q is installed."""
        snap = self.trainer.experience.copy()
        with self._cv:
            self._raise()
            self._requested += 1
            self._want = (self._requested, trained_days, snap)
            self._cv.notify_all()
        if self.sync:
            self.wait()

    def wait(self, timeout: float | None = None) -> bool:
        # In slices of WAKE_S: the main thread waits here (common.wire.bus).
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cv:
            while not (ok := self._done >= self._requested or self.error is not None):
                left = WAKE_S if deadline is None else min(WAKE_S, deadline - time.monotonic())
                if left <= 0:
                    break
                self._cv.wait(left)
            self._raise()
            return ok

    def _raise(self) -> None:
        if self.error is not None:
            raise RuntimeError(f"refit failed: {self.error!r}") from self.error

    def _run(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._want is not None or self._closing)
                if self._want is None:
                    return
                rid, days, exp = self._want
                self._want = None
            try:
                report, model = self.trainer.fit(days, exp)
                self.trainer.install(model.q_function())  # one reference assignment under the lock
                if self.model_path is not None:
                    model.save(self.model_path)
                self.log(f"refit: {exp.n} transitions, {days} day(s), {report.seconds:.2f} s"
                         + (f", C {report.convergence[-1]:.2e}" if report.convergence else ""))
            except BaseException as exc:  # surfaced in the control loop at its next request / close
                with self._cv:
                    self.error = exc
                    self._cv.notify_all()
                return
            with self._cv:
                self.reports.append(report)
                self.model = model
                self._done = rid
                self._cv.notify_all()

    def close(self, timeout: float | None = None) -> None:
        """Finish the pending refit (the run's last), then stop the thread."""
        try:
            self.wait(timeout)
        finally:
            with self._cv:
                self._closing = True
                self._cv.notify_all()
            self._thread.join(timeout)


class LearningPolicy(Policy):
    """The trainer's ε-greedy FQI policy, with the day's ε set from the decision."""

    name = "fqi-learn"

    def __init__(self, trainer: OnlineTrainer) -> None:
        self.trainer = trainer
        self._day: int | None = None

    def reset(self, config: Config, case: Case) -> None:
        self.trainer.policy.reset(config, case)
        self._day = None

    def act(self, decision: Decision) -> int:
        if decision.day != self._day:
            self._day = decision.day
            self.trainer.begin_day(decision.day)
        return self.trainer.act(decision)


class Learning:
    """Wires store, trainer and refitter onto an `AggregatorCore` (its `on_transition` hook)."""

    def __init__(self, config: Config, case: Case, learner: FittedQIteration, store_path: Path, run: str,
                 model_path: Path | None, sync: bool, log=print) -> None:
        self.cpd = config.time.controls_per_day
        self.trainer = OnlineTrainer(config, case, learner)
        self.features = self.trainer.features
        self.policy = LearningPolicy(self.trainer)
        self.store = ExperienceStore(store_path, run, config, case, self.features)
        self.refitter = Refitter(self.trainer, model_path, sync, log)
        self.recorded = self.replayed = 0
        past = self.store.load()  # a restart carries on from what is recorded (issue 6)
        if past.n:
            self.trainer.experience = past
            self.refitter.request(len({d for d, _ in self.store.recorded_keys()}))

    def attach(self, core: object) -> None:
        """Hook this learning onto an `AggregatorCore`: it observes every decision and records every step."""
        core.observe = self.trainer.observe  # type: ignore[attr-defined]
        core.on_transition = self.on_transition  # type: ignore[attr-defined]

    def on_transition(self, t: Transition) -> None:
        if self.store.add(t):
            self.trainer.record(t.state, t.action, t.reward, t.next_state)
            self.recorded += 1
        else:
            self.replayed += 1
        if t.step == self.cpd - 1:  # the day's last control step: refit on everything (Algorithm 1)
            self.refitter.request(t.day + 1)

    def close(self, timeout: float | None = None) -> None:
        try:
            self.refitter.close(timeout)
        finally:
            self.store.close()


def lived_transitions(acks: list[tuple[int, int]], total: int, steps_per_day: int,
                      steps_per_control: int) -> tuple[set[tuple[int, int]], set[tuple[int, int]]]:
    """What the store of a lockstep learning run must hold, judged from its acks on the bus (`(seq, step)` in
    arrival order; an aggregator's seq starts again at 1, so a restart shows): `(keys, maybe)`.

    `keys`: the (day, control index) of every transition an aggregator lived — between two of its own
    decisions, and the final one's last decision (its s' is the closing state). `maybe`: the transitions a
    killed aggregator may have stored beyond them — its last acked decision's, when it had taken the next
    decision (and stored the transition that ends there, which comes before that step's ack) as it died.
    The check of the restart test and of the soak (`benchmarks/soak.py`)."""
    runs: list[list[int]] = []
    last = None
    for seq, step in acks:
        if last is None or seq <= last:
            runs.append([])
        runs[-1].append(step)
        last = seq

    def key(k: int) -> tuple[int, int]:
        return k // steps_per_day, (k % steps_per_day) // steps_per_control

    keys: set[tuple[int, int]] = set()
    maybe: set[tuple[int, int]] = set()
    for n, steps in enumerate(runs):
        decisions = [k for k in steps if k % steps_per_control == 0 and k < total]
        final = n == len(runs) - 1
        keys |= {key(k) for k in (decisions if final else decisions[:-1])}
        if not final and decisions:
            maybe.add(key(decisions[-1]))
    return keys, maybe - keys
