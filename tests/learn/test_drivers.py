"""The driver model (docs/design.md §9.7): what it learns, that its files are safe, that it is calibrated."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from common.learn import drivers as dm
from common.learn.drivers import CrossFitted, DriverModel, DriverModelError, calibration, fit_site_model
from common.model.sessions import build_replay
from tests.drivers_data import habits_config


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    # Small ensembles: what is tested does not depend on their size, and the suite stays quick.
    cfg = habits_config(tmp_path_factory.mktemp("habits"), start="2020-05-18",
                        drivers={"max_iter": 30, "folds": 2})
    table = build_replay(cfg).history
    model = fit_site_model(cfg, table, 0.0)  # the two weeks before day 0
    return cfg, table, model


def test_it_predicts_exactly_what_scikit_learn_does(site):
    from sklearn.ensemble import HistGradientBoostingRegressor

    cfg, table, _ = site
    cal = cfg.time.calendar()
    rows = np.flatnonzero(table.depart_min <= 0)
    model = DriverModel(levels=(0.1, 0.5, 0.9), max_iter=30, random_state=4).fit(table, cal, rows)
    order = rows[np.argsort(table.arrive_min[rows], kind="stable")]
    x, used = dm.training_design(table, cal, order)
    later = np.flatnonzero(table.arrive_min >= 0)
    facts = dm.table_facts(table, cal, later)
    xq = dm.prediction_design(model, facts)
    ours = model.quantiles(facts)
    y = {"stay_h": (table.depart_min[order] - table.arrive_min[order]) / 60.0,
         "energy_kwh": table.real_delivered_kwh[order]}
    for target in dm.TARGETS:
        theirs = []
        for level in model.levels:
            est = HistGradientBoostingRegressor(loss="quantile", quantile=level, max_iter=model.max_iter,
                                                learning_rate=model.learning_rate, max_depth=model.max_depth,
                                                min_samples_leaf=model.min_samples_leaf, early_stopping=False,
                                                random_state=model.random_state).fit(x[:, used], y[target])
            theirs.append(est.predict(xq[:, used]))
        np.testing.assert_allclose(ours[target], np.sort(np.column_stack(theirs), axis=1), rtol=1e-9, atol=1e-9)


def test_it_learns_who_leaves_early(site):
    cfg, table, model = site
    later = np.flatnonzero(table.arrive_min >= 0)
    q = model.stay_quantiles(dm.table_facts(table, cfg.time.calendar(), later))
    median = q[:, model.levels.index(0.5)]
    early = np.array([table.station_id[i].startswith("CA-2") for i in later.tolist()])
    real = (table.depart_min[later] - table.arrive_min[later]) / 60.0
    declared = (table.declared_min[later] - table.arrive_min[later]) / 60.0
    assert np.all(declared[early] > 7)  # they declare a whole working day …
    assert np.all(np.abs(median[early] - real[early]) < 1.5)  # … and the model knows they stay about 2–3.5 h
    assert np.all(np.abs(median[~early] - real[~early]) < 1.5)
    c = calibration(model, table, cfg.time.calendar(), later)
    assert c["stays"] == later.size and c["fitted_on"] == model.n_train_
    stay = c["stay_h"]
    assert stay["pinball"] < 0.5 * stay["pinball_declared"] and stay["skill"] > 0.5
    assert stay["coverage_error"] < 0.25
    assert [p["level"] for p in stay["per_level"]] == list(model.levels)
    assert c["energy_kwh"]["pinball"] < c["energy_kwh"]["pinball_declared"]


def test_a_training_row_sees_only_the_stays_before_it(site):
    cfg, table, _ = site
    cal = cfg.time.calendar()
    rows = np.flatnonzero(table.depart_min <= 0)
    order = rows[np.argsort(table.arrive_min[rows], kind="stable")]
    x, _ = dm.training_design(table, cal, order)
    n_col = dm.FEATURES.index("station_n")
    seen: dict[str, int] = {}
    for j, i in enumerate(order.tolist()):
        s = table.station_id[i]
        assert x[j, n_col] == seen.get(s, 0)  # its station's earlier stays, never itself or later ones
        seen[s] = seen.get(s, 0) + 1


def test_files_round_trip_and_refuse_what_is_not_a_model(site, tmp_path):
    cfg, table, model = site
    path = model.save(tmp_path / "drivers.npz")
    back = DriverModel.load(path)
    facts = dm.table_facts(table, cfg.time.calendar())
    for t in dm.TARGETS:
        assert np.array_equal(back.quantiles(facts)[t], model.quantiles(facts)[t])
    assert np.array_equal(back.arrivals_kwh(), model.arrivals_kwh())
    with np.load(path, allow_pickle=False) as z:  # altered arrays: refused by their hash
        arrays = {k: z[k] for k in z.files}
    arrays["value"] = arrays["value"] + 1.0
    np.savez(tmp_path / "tampered.npz", **arrays)
    with pytest.raises(DriverModelError, match="hash"):
        DriverModel.load(tmp_path / "tampered.npz")
    np.savez(tmp_path / "objects.npz", meta=np.array([{"a": 1}], dtype=object))  # pickled objects: never loaded
    with pytest.raises(DriverModelError, match="not"):
        DriverModel.load(tmp_path / "objects.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(DriverModelError, match="not a readable"):
        DriverModel.load(tmp_path / "text.npz")
    with pytest.raises(DriverModelError, match="does not exist"):
        DriverModel.load(tmp_path / "missing.npz")
    meta = json.loads(str(arrays["meta"]))
    meta["features"] = ["something", "else"]
    arrays = {**arrays, "meta": np.array(json.dumps(meta))}
    arrays["value"] = arrays["value"] - 1.0
    np.savez(tmp_path / "other.npz", **arrays)
    with pytest.raises(DriverModelError, match="inputs"):
        DriverModel.load(tmp_path / "other.npz")
    assert zipfile.is_zipfile(path)


def test_parameters_and_fitted_attributes_follow_scikit_learn(site):
    cfg, table, _ = site
    m = DriverModel(max_iter=20, targets=("stay_h",))
    assert not hasattr(m, "forest_") and m.get_params()["max_iter"] == 20
    with pytest.raises(RuntimeError, match="not fitted"):
        m.quantiles(dm.table_facts(table, cfg.time.calendar()))
    assert m.fit(table, cfg.time.calendar(), np.flatnonzero(table.depart_min <= 0)) is m
    with pytest.raises(ValueError, match="not fitted for"):
        m.quantiles(dm.table_facts(table, cfg.time.calendar()), ("energy_kwh",))
    with pytest.raises(ValueError, match="at least"):
        DriverModel().fit(table, cfg.time.calendar(), np.arange(5))


def test_training_days_are_predicted_by_models_that_did_not_see_them(site):
    cfg, table, _ = site
    cf = CrossFitted(cfg, table, 7)
    assert len(cf.models) == 2
    cal = cfg.time.calendar()
    for k, (lo, hi) in enumerate(zip(cf.edges[:-1], cf.edges[1:], strict=True)):
        fold = np.flatnonzero((table.arrive_min >= lo) & (table.arrive_min < hi))
        model = cf.models[k]
        assert model is not None and model.n_train_ == int(np.count_nonzero(
            (table.depart_min <= cf.edges[-1]) & ~((table.arrive_min >= lo) & (table.arrive_min < hi))))
        facts = dm.table_facts(table, cal, fold)
        np.testing.assert_array_equal(cf.stay_quantiles(facts), model.stay_quantiles(facts))


def test_a_live_driver_is_known_in_either_case(site):
    """The site's history names a driver in lower case (`driver_key`); a status from another gateway may name him in
    upper case: the facts fold it, so the model still reads his priors."""
    import copy

    from common.control.beliefs import stay_facts

    cfg, _, model = site
    model = copy.copy(model)
    model.drivers_ = {"04a2b3c4": dm.Prior(12, 3.5, 0.4)}
    facts = stay_facts(cfg.time.calendar(), np.array([600.0, 610.0]), np.array([1100.0, 1100.0]),
                       np.array([10.0, 10.0]), ["CA-1", "CA-1"], ["04A2B3C4", "04a2b3c4"])
    x = dm.prediction_design(model, facts)
    cols = [dm.FEATURES.index(f) for f in ("driver_stay_h", "driver_ratio", "driver_n")]
    np.testing.assert_allclose(x[:, cols], [[3.5, 0.4, 12], [3.5, 0.4, 12]])
