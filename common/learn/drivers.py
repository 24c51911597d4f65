"""The site's drivers, learned from its history: how long each stay really lasts, and what it really takes
(docs/design.md §9.7).

At plug-in a site knows the time, the day of the week, the declared departure and request, the station
and, where the data or the station's id token names one, the driver (`common.control.beliefs.StayFacts`).
`DriverModel` predicts from these the quantiles of the stay's real length (hours) and of the energy the
car really takes (kWh), so that control can plan with a departure it believes
(`common.control.beliefs.DepartureBeliefs`) instead of the declared one.

- **Inputs.** The stay's facts, and what the site's history says of its station and its driver: the
  median real stay, the median ratio of real to declared stay and the count of their earlier stays
  (missing for a new station or driver, which gradient boosting routes by itself). A training row sees
  only the stays of its station and driver that came before it, as a prediction at plug-in does; a
  prediction sees all the stays the model was fitted on.
- **Quantiles, not a mean.** One scikit-learn `HistGradientBoostingRegressor` with quantile loss per
  level and target (`levels`: 5 % … 95 %); the quantiles of a row are sorted (they may cross).
- **Safe to load.** The boosted trees are kept as plain arrays (`common.learn.forest.FlatForest`, with the
  side each split sends a missing value to) and the station and driver tables as JSON, in one `.npz`
  with a SHA-256 of its arrays: loaded without pickle, predicting exactly what scikit-learn predicts
  (tested).
- **Calibration** (`calibration`): on stays the model has not seen, the pinball loss of every level
  against the rule "the declared departure (request) is the truth", and each level's coverage (the share
  of stays at or below it; a calibrated level τ covers τ).
"""

from __future__ import annotations

import bisect
import json
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from common.control.beliefs import StayFacts, stay_facts
from common.learn.forest import FlatForest, ForestFormatError, walk
from common.model.config import Calendar, Config, ConfigError
from common.model.history import SessionTable

FORMAT = "evfleet-driver-model"
FORMAT_VERSION = 1
LEVELS: tuple[float, ...] = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95)
TARGETS: tuple[str, ...] = ("stay_h", "energy_kwh")
FEATURES: tuple[str, ...] = ("arrival_h", "weekday", "declared_h", "request_kwh", "station_stay_h",
                             "station_ratio", "station_n", "driver_stay_h", "driver_ratio", "driver_n")
_ARRAYS = ("feature", "threshold", "left", "right", "value", "roots", "missing_left", "group", "baseline", "arrivals")


class DriverModelError(ConfigError):
    """A driver-model file that cannot be used; the message is one readable line."""


@dataclass(frozen=True)
class Prior:
    """What the history says of one station or driver: count, median real stay, median real / declared."""

    n: int
    stay_h: float
    ratio: float


class _Running:
    """Medians of a stream of stays and ratios, kept sorted (earlier stays of one station or driver)."""

    def __init__(self) -> None:
        self.stays: list[float] = []
        self.ratios: list[float] = []

    def add(self, stay_h: float, ratio: float) -> None:
        bisect.insort(self.stays, stay_h)
        if np.isfinite(ratio):
            bisect.insort(self.ratios, ratio)

    def prior(self) -> Prior | None:
        if not self.stays:
            return None
        ratio = float(np.median(self.ratios)) if self.ratios else float("nan")
        return Prior(len(self.stays), float(np.median(self.stays)), ratio)


def _prior_columns(priors: list[Prior | None]) -> np.ndarray:
    nan = float("nan")
    return np.array([(nan, nan, 0.0) if p is None else (p.stay_h, p.ratio, float(p.n)) for p in priors],
                    dtype=np.float64).reshape(len(priors), 3)


def _matrix(facts: StayFacts, station: list[Prior | None], driver: list[Prior | None]) -> np.ndarray:
    base = np.column_stack([facts.arrival_h, facts.weekday, facts.declared_h, facts.request_kwh])
    return np.hstack([base, _prior_columns(station), _prior_columns(driver)])


def _ratio(stay_h: np.ndarray, declared_h: np.ndarray) -> np.ndarray:
    return np.divide(stay_h, declared_h, out=np.full_like(stay_h, np.nan), where=declared_h > 0)


class DriverModel:
    """Quantiles of each stay's real length and energy from what is known at plug-in (module docstring).

    scikit-learn's conventions: parameters in `__init__`, `fit` returns the model, fitted attributes end
    in `_` and exist only after `fit` (or `load`).
    """

    def __init__(self, levels: tuple[float, ...] = LEVELS, max_iter: int = 100, learning_rate: float = 0.1,
                 max_depth: int | None = 4, min_samples_leaf: int = 20, random_state: int = 0,
                 targets: tuple[str, ...] = TARGETS) -> None:
        self.levels = tuple(float(x) for x in levels)
        self.max_iter, self.learning_rate, self.max_depth = max_iter, learning_rate, max_depth
        self.min_samples_leaf, self.random_state = min_samples_leaf, random_state
        unknown = [t for t in targets if t not in TARGETS]
        if unknown or not targets:
            raise ValueError(f"targets must be among {TARGETS}, not {list(targets)}")
        self.targets = tuple(t for t in TARGETS if t in targets)

    @classmethod
    def from_config(cls, config: Config, targets: tuple[str, ...] = TARGETS) -> DriverModel:
        """A model with the configuration's parameters (`[drivers]`), seeded by its seed."""
        d = config.drivers
        return cls(max_iter=d.max_iter, learning_rate=d.learning_rate, max_depth=d.max_depth,
                   min_samples_leaf=d.min_samples_leaf, random_state=config.seed, targets=targets)

    def get_params(self) -> dict:
        return {"levels": list(self.levels), "max_iter": self.max_iter, "learning_rate": self.learning_rate,
                "max_depth": self.max_depth, "min_samples_leaf": self.min_samples_leaf,
                "random_state": self.random_state, "targets": list(self.targets)}

    # -- fitting ------------------------------------------------------------------------------------

    def fit(self, table: SessionTable, calendar: Calendar, rows: np.ndarray | None = None) -> DriverModel:
        """Fit on the stays `rows` of `table` (default all; they must have left: their real departure is the
        target). Needs at least `2 × min_samples_leaf` stays."""
        from sklearn.ensemble import HistGradientBoostingRegressor

        idx = np.arange(table.n) if rows is None else np.asarray(rows, dtype=np.int64)
        if idx.size < 2 * self.min_samples_leaf:
            raise ValueError(f"a driver model needs at least {2 * self.min_samples_leaf} stays, not {idx.size}")
        idx = idx[np.argsort(table.arrive_min[idx], kind="stable")]
        x, used, by_station, by_driver = _design(table, calendar, idx)
        stay_h = (table.depart_min[idx] - table.arrive_min[idx]) / 60.0
        targets = {"stay_h": stay_h, "energy_kwh": table.real_delivered_kwh[idx]}
        trees: list[FlatForest] = []
        missing: list[np.ndarray] = []
        group: list[int] = []
        baseline: list[float] = []
        for g, (name, level) in enumerate((t, lv) for t in self.targets for lv in self.levels):
            est = HistGradientBoostingRegressor(
                loss="quantile", quantile=level, max_iter=self.max_iter, learning_rate=self.learning_rate,
                max_depth=self.max_depth, min_samples_leaf=self.min_samples_leaf, early_stopping=False,
                random_state=self.random_state)
            # One OpenMP thread: a site's few thousand stays are too few to share out, and on a busy machine
            # OpenMP's spinning threads made the fit 20–30 times slower (measured: 49–72 s against 2–4 s).
            with threadpool_limits(limits=1, user_api="openmp"):
                est.fit(x[:, used], targets[name])
            forest, miss = _flatten(est, used, x.shape[1])
            trees.append(forest)
            missing.append(miss)
            group += [g] * forest.n_trees
            baseline.append(float(np.asarray(est._baseline_prediction).ravel()[0]))
        self._set(_concat(trees), np.concatenate(missing), np.asarray(group, dtype=np.int64),
                  np.asarray(baseline, dtype=np.float64),
                  {k: v.prior() for k, v in by_station.items()}, {k: v.prior() for k, v in by_driver.items()},
                  int(idx.size), arrival_profile(table, calendar, idx))
        return self

    def _set(self, forest: FlatForest, missing: np.ndarray, group: np.ndarray, baseline: np.ndarray,
             stations: dict, drivers: dict, n_train: int, arrivals: np.ndarray) -> None:
        n_groups = len(self.targets) * len(self.levels)
        if missing.size != forest.value.size or group.size != forest.n_trees or baseline.size != n_groups:
            raise ForestFormatError("driver-model arrays differ in length")
        if group.size and (np.any(np.diff(group) < 0) or group[0] != 0 or group[-1] != n_groups - 1
                           or np.unique(group).size != n_groups):
            raise ForestFormatError("driver-model trees are not grouped by target and level")
        self.forest_, self.missing_left_, self.group_, self.baseline_ = forest, missing.astype(bool), group, baseline
        self.stations_: dict[str, Prior | None] = stations
        self.drivers_: dict[str, Prior | None] = drivers
        self.n_train_ = n_train
        arrivals = np.asarray(arrivals, dtype=np.float64)
        if arrivals.shape != (2, 24) or not np.all(np.isfinite(arrivals)):
            raise ForestFormatError("the arrival profile is not 2 × 24 finite values")
        self.arrivals_ = arrivals
        self._starts = np.flatnonzero(np.concatenate([[True], np.diff(group) != 0]))

    # -- predicting -----------------------------------------------------------------------------

    def _check_fitted(self) -> None:
        if not hasattr(self, "forest_"):
            raise RuntimeError("the driver model is not fitted (fit or load it first)")

    def quantiles(self, facts: StayFacts, targets: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """Per target (default: all it was fitted for), (stays, levels) quantiles, non-decreasing along each row."""
        self._check_fitted()
        targets = self.targets if targets is None else targets
        missing = [t for t in targets if t not in self.targets]
        if missing:
            raise ValueError(f"the driver model was not fitted for {missing}")
        m = len(self.levels)
        if facts.n == 0:
            return {t: np.zeros((0, m)) for t in targets}
        x = prediction_design(self, facts)
        f = self.forest_
        out = {}
        bounds = np.concatenate([self._starts, [f.n_trees]])  # each (target, level)'s first tree, and the end
        for t in targets:  # only the trees of the targets asked for (control reads the stay alone)
            i = self.targets.index(t)
            groups = bounds[i * m:(i + 1) * m + 1]
            roots = f.roots[groups[0]:groups[-1]]
            leaves = walk(x, roots, f.feature, f.threshold, f.left, f.right, self.missing_left_)
            raw = np.add.reduceat(f.value[leaves], groups[:-1] - groups[0], axis=1)
            out[t] = np.sort(raw + self.baseline_[None, i * m:(i + 1) * m], axis=1)
        return out

    def arrivals_kwh(self) -> np.ndarray:
        """(2, 24) kWh asked for per local hour on a weekday and a weekend day (`StayPredictor`)."""
        self._check_fitted()
        return self.arrivals_

    def stay_quantiles(self, facts: StayFacts) -> np.ndarray:
        """(stays, levels) hours of stay (what `DepartureBeliefs` reads)."""
        return np.maximum(self.quantiles(facts, ("stay_h",))["stay_h"], 0.0)

    # -- persistence ----------------------------------------------------------------------------

    def meta(self) -> dict:
        self._check_fitted()

        def table(priors: dict[str, Prior | None]) -> dict[str, list]:
            return {k: [p.n, p.stay_h, None if not np.isfinite(p.ratio) else p.ratio]
                    for k, p in sorted(priors.items()) if p is not None}

        return {"format": FORMAT, "format_version": FORMAT_VERSION, "params": self.get_params(),
                "features": list(FEATURES), "n_features": self.forest_.n_features,
                "n_train": self.n_train_, "stations": table(self.stations_), "drivers": table(self.drivers_),
                "arrays_sha256": self._digest()}

    def _arrays(self) -> dict[str, np.ndarray]:
        return {**self.forest_.arrays(), "missing_left": self.missing_left_, "group": self.group_,
                "baseline": self.baseline_, "arrivals": self.arrivals_}

    def _digest(self) -> str:
        import hashlib

        h = hashlib.sha256()
        for name, a in sorted(self._arrays().items()):
            h.update(name.encode())
            h.update(str(a.dtype).encode())
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()

    def save(self, path: Path | str) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        with tmp.open("wb") as fh:
            np.savez_compressed(fh, meta=np.array(json.dumps(self.meta(), sort_keys=True)), **self._arrays())
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: Path | str) -> DriverModel:
        """Read a driver model; refuse, with one line, a file that is not one or was altered."""
        path = Path(path)
        if not path.is_file():
            raise DriverModelError(f"driver model {path} does not exist")
        try:
            with np.load(path, allow_pickle=False) as z:
                if set(z.files) != {"meta", *_ARRAYS}:
                    raise DriverModelError(f"{path}: not an evfleet driver model (it holds {sorted(z.files)})")
                meta = json.loads(str(z["meta"]))
                arrays = {k: z[k] for k in _ARRAYS}
        except DriverModelError:
            raise
        except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError, zlib.error) as exc:
            raise DriverModelError(f"{path}: not a readable evfleet driver model ({type(exc).__name__})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise DriverModelError(f"{path}: not an evfleet driver model (no metadata)")
        if meta.get("format_version") != FORMAT_VERSION:
            raise DriverModelError(f"{path}: driver-model format {meta.get('format_version')} is not "
                                   f"{FORMAT_VERSION}")
        if tuple(meta.get("features", ())) != FEATURES:
            raise DriverModelError(f"{path}: the driver model reads inputs this evfleet does not compute")
        try:
            params = dict(meta["params"])
            model = cls(levels=tuple(params.pop("levels")), targets=tuple(params.pop("targets")), **params)
            forest = FlatForest(**{k: arrays[k] for k in ("feature", "threshold", "left", "right", "value", "roots")},
                                n_features=int(meta["n_features"]))

            def table(data: dict) -> dict[str, Prior]:
                return {str(k): Prior(int(v[0]), float(v[1]), float("nan") if v[2] is None else float(v[2]))
                        for k, v in data.items()}

            model._set(forest, arrays["missing_left"], arrays["group"].astype(np.int64),
                       arrays["baseline"].astype(np.float64), table(meta["stations"]), table(meta["drivers"]),
                       int(meta["n_train"]), arrays["arrivals"])
        except (ForestFormatError, KeyError, ValueError, TypeError, IndexError) as exc:
            raise DriverModelError(f"{path}: corrupt driver model ({exc})") from None
        if model._digest() != meta.get("arrays_sha256"):
            raise DriverModelError(f"{path}: the driver model's arrays do not match their recorded hash "
                                   "(corrupt or tampered)")
        return model


def _flatten(est: object, used: np.ndarray, n_features: int) -> tuple[FlatForest, np.ndarray]:
    """A fitted `HistGradientBoostingRegressor`'s trees as a `FlatForest` (sum, not mean) and, per node, the side
    a missing value goes (scikit-learn's `TreePredictor` nodes: raw thresholds on the unbinned inputs); it was
    fitted on the columns `used` of `n_features`."""
    feats, thr, left, right, val, miss, roots = [], [], [], [], [], [], []
    offset = 0
    for (tree,) in est._predictors:  # type: ignore[attr-defined]  # one tree per iteration (regression)
        nodes = tree.nodes
        leaf = nodes["is_leaf"].astype(bool)
        roots.append(offset)
        feats.append(np.where(leaf, -1, used[nodes["feature_idx"]]).astype(np.int32))
        thr.append(nodes["num_threshold"].astype(np.float64))
        left.append(np.where(leaf, -1, nodes["left"].astype(np.int64) + offset))
        right.append(np.where(leaf, -1, nodes["right"].astype(np.int64) + offset))
        val.append(nodes["value"].astype(np.float64))
        miss.append(nodes["missing_go_to_left"].astype(bool))
        offset += nodes.size
    forest = FlatForest(np.concatenate(feats), np.concatenate(thr), np.concatenate(left), np.concatenate(right),
                        np.concatenate(val), np.asarray(roots, dtype=np.int64), n_features)
    return forest, np.concatenate(miss)


def _concat(forests: list[FlatForest]) -> FlatForest:
    offsets = np.cumsum([0] + [f.value.size for f in forests[:-1]])
    shift = lambda a, o: np.where(a >= 0, a + o, -1)  # noqa: E731
    return FlatForest(np.concatenate([f.feature for f in forests]), np.concatenate([f.threshold for f in forests]),
                      np.concatenate([shift(f.left, o) for f, o in zip(forests, offsets, strict=True)]),
                      np.concatenate([shift(f.right, o) for f, o in zip(forests, offsets, strict=True)]),
                      np.concatenate([f.value for f in forests]),
                      np.concatenate([f.roots + o for f, o in zip(forests, offsets, strict=True)]),
                      forests[0].n_features)


def arrival_profile(table: SessionTable, calendar: Calendar, idx: np.ndarray) -> np.ndarray:
    """(2, 24): the mean energy the stays `idx` asked for when they plugged in, per local hour, over the weekdays
    (row 0) and weekend days (row 1) from the first stay's day to the last's (days without a stay count)."""
    out = np.zeros((2, 24))
    if idx.size == 0:
        return out
    days = np.array([calendar.day_of_min(float(m)) for m in table.arrive_min[idx]], dtype=np.int64)
    hours = np.array([int(calendar.minute_of_day(float(m)) // 60) % 24 for m in table.arrive_min[idx]])
    kind = np.array([calendar.date_of(int(d)).weekday() >= 5 for d in days], dtype=np.int64)
    np.add.at(out, (kind, hours), table.request_kwh[idx])
    span = range(int(days.min()), int(days.max()) + 1)
    n = np.bincount([int(calendar.date_of(d).weekday() >= 5) for d in span], minlength=2).astype(np.float64)
    return np.divide(out, np.maximum(n, 1.0)[:, None])


def _design(table: SessionTable, calendar: Calendar, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict, dict]:
    """The inputs of the stays `idx` (in arrival order) as training rows: each row's station and driver priors from
    the stays before it alone; the columns with something to learn from; the running tables at the end."""
    facts = _facts(table, calendar, idx)
    stay_h = (table.depart_min[idx] - table.arrive_min[idx]) / 60.0
    ratio = _ratio(stay_h, facts.declared_h)
    by_station: dict[str, _Running] = {}
    by_driver: dict[str, _Running] = {}
    st_prior: list[Prior | None] = []
    dr_prior: list[Prior | None] = []
    for i in range(idx.size):  # what was known of its station and driver when each stay plugged in
        s, d = facts.station[i], facts.driver[i]
        st_prior.append(by_station[s].prior() if s in by_station else None)
        dr_prior.append(by_driver[d].prior() if d is not None and d in by_driver else None)
        by_station.setdefault(s, _Running()).add(float(stay_h[i]), float(ratio[i]))  # type: ignore[arg-type]
        if d is not None:
            by_driver.setdefault(d, _Running()).add(float(stay_h[i]), float(ratio[i]))
    x = _matrix(facts, st_prior, dr_prior)
    # A column without two distinct values (no driver ids in the file, one station) says nothing, and
    # scikit-learn's binning refuses it: the trees are grown on the others.
    used = np.flatnonzero([np.unique(c[~np.isnan(c)]).size > 1 for c in x.T])
    return x, used, by_station, by_driver


def training_design(table: SessionTable, calendar: Calendar, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(inputs, the columns grown on) of the stays `idx`, in that (arrival) order, as `DriverModel.fit` sees them."""
    x, used, _, _ = _design(table, calendar, np.asarray(idx, dtype=np.int64))
    return x, used


def prediction_design(model: DriverModel, facts: StayFacts) -> np.ndarray:
    """The inputs of stays plugging in now, with the station and driver tables of a fitted model."""
    return _matrix(facts, [model.stations_.get(s) if s is not None else None for s in facts.station],
                   [model.drivers_.get(d) if d is not None else None for d in facts.driver])


def _facts(table: SessionTable, calendar: Calendar, idx: np.ndarray) -> StayFacts:
    return stay_facts(calendar, table.arrive_min[idx], table.declared_min[idx], table.request_kwh[idx],
                      [table.station_id[i] for i in idx.tolist()], [table.user_id[i] for i in idx.tolist()])


def table_facts(table: SessionTable, calendar: Calendar, idx: np.ndarray | None = None) -> StayFacts:
    """The plug-in facts of the stays `idx` of `table` (default all), as control would see them."""
    return _facts(table, calendar, np.arange(table.n) if idx is None else np.asarray(idx, dtype=np.int64))


# -- calibration ---------------------------------------------------------------------------------------


def pinball(y: np.ndarray, q: np.ndarray, level: float) -> float:
    """The mean pinball (quantile) loss of predictions `q` of `y` at `level`."""
    e = np.asarray(y, dtype=np.float64) - np.asarray(q, dtype=np.float64)
    return float(np.mean(np.maximum(level * e, (level - 1.0) * e))) if e.size else float("nan")


def calibration(model: DriverModel, table: SessionTable, calendar: Calendar, rows: np.ndarray) -> dict:
    """How the model did on the stays `rows` (that it was not fitted on): per target, each level's pinball loss
    and the rule's (the declared stay, or the request, as every quantile), its coverage, and their means
    (JSON-ready; docs/design.md §9.7)."""
    idx = np.asarray(rows, dtype=np.int64)
    facts = _facts(table, calendar, idx)
    q = model.quantiles(facts)
    truth = {"stay_h": (table.depart_min[idx] - table.arrive_min[idx]) / 60.0,
             "energy_kwh": table.real_delivered_kwh[idx]}
    rule = {"stay_h": facts.declared_h, "energy_kwh": facts.request_kwh}
    out: dict = {"stays": int(idx.size), "fitted_on": model.n_train_, "levels": list(model.levels)}
    for t in model.targets:
        per = [{"level": lv, "pinball": pinball(truth[t], q[t][:, i], lv),
                "pinball_declared": pinball(truth[t], rule[t], lv),
                "coverage": float(np.mean(truth[t] <= q[t][:, i])) if idx.size else None}
               for i, lv in enumerate(model.levels)]
        mean = float(np.mean([p["pinball"] for p in per]))
        base = float(np.mean([p["pinball_declared"] for p in per]))
        out[t] = {"per_level": per, "pinball": mean, "pinball_declared": base,
                  "skill": 1.0 - mean / base if base > 0 else None,
                  "coverage_error": float(np.mean([abs(p["coverage"] - p["level"]) for p in per]))
                  if idx.size else None}
    return out


# -- a site's model, and training on a replay's days ----------------------------------------------------


def fit_site_model(config: Config, table: SessionTable, until_min: float, targets: tuple[str, ...] = TARGETS,
                   exclude: np.ndarray | None = None) -> DriverModel | None:
    """The configuration's driver model fitted on the stays of `table` that had left by `until_min` (and are not
    in `exclude`, a mask); None when they are too few to fit (`2 × drivers.min_samples_leaf`)."""
    known = table.depart_min <= until_min
    if exclude is not None:
        known &= ~exclude
    rows = np.flatnonzero(known)
    model = DriverModel.from_config(config, targets)
    if rows.size < 2 * model.min_samples_leaf:
        return None
    return model.fit(table, config.time.calendar(), rows)


class CrossFitted:
    """A driver model for training on a replay's days: each stay is predicted by a model fitted without the block
    of days it arrived in (the history before the replay and the other blocks), so that the learner trains on
    beliefs as good as a site's own and not better (docs/design.md §9.7)."""

    levels: tuple[float, ...]

    def __init__(self, config: Config, table: SessionTable, days: int) -> None:
        cal = config.time.calendar()
        k = max(2, min(config.drivers.folds, days))
        bounds = np.linspace(0, days, k + 1).round().astype(int)
        self.edges = np.array([cal.day_start_min(int(b)) for b in bounds], dtype=np.float64)
        until = float(self.edges[-1])
        self.models: list[DriverModel | None] = []
        for lo, hi in zip(self.edges[:-1], self.edges[1:], strict=True):
            fold = (table.arrive_min >= lo) & (table.arrive_min < hi)
            self.models.append(fit_site_model(config, table, until, ("stay_h",), exclude=fold))
        if all(m is None for m in self.models):
            raise ValueError("too few stays to fit a driver model on this replay")
        self.levels = next(m for m in self.models if m is not None).levels
        window = np.flatnonzero(table.depart_min <= until)
        self._arrivals = arrival_profile(table, cal, window)

    def arrivals_kwh(self) -> np.ndarray:
        return self._arrivals

    def stay_quantiles(self, facts: StayFacts) -> np.ndarray:
        fold = np.clip(np.searchsorted(self.edges, facts.arrival_min, side="right") - 1, 0, len(self.models) - 1)
        out = np.empty((facts.n, len(self.levels)))
        for f in np.unique(fold).tolist():
            rows = np.flatnonzero(fold == f)
            model = self.models[f] or next(m for m in self.models if m is not None)
            out[rows] = model.stay_quantiles(_select(facts, rows))
        return out


def _select(facts: StayFacts, rows: np.ndarray) -> StayFacts:
    return StayFacts(facts.arrival_min[rows], facts.arrival_h[rows], facts.weekday[rows], facts.declared_h[rows],
                     facts.request_kwh[rows], [facts.station[i] for i in rows.tolist()],
                     [facts.driver[i] for i in rows.tolist()])
