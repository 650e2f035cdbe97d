"""Evaluation-set definitions: fixed seeds, the properties each stress set promises."""

import dataclasses

import numpy as np
import pytest

import fe3lite
from fe3lite import evalsets
from fe3lite.layout import Phase, S


def test_paper_validation_is_the_fixed_right_side_set():
    es = evalsets.paper_validation()
    assert len(es) == 100 and es.scenarios.seed == evalsets.VALIDATION_SEED
    assert (es.scenarios.labels["side"] == 1.0).all()
    ref = fe3lite.generate("paper", 100, seed=evalsets.VALIDATION_SEED, params={"side": "right"})
    assert es.scenarios.equals(ref)
    assert es.sim_config == fe3lite.SimConfig()


def test_training_validates_on_the_same_set():
    from rl.config import TrainConfig

    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    assert defaults["val_seed"] == evalsets.VALIDATION_SEED and defaults["val_side"] == "right"
    assert defaults["val_scenarios"] == 100
    assert defaults["train_seed"] not in evalsets.RESERVED_SEEDS


def test_test_set_has_both_sides_and_smaller_sets_are_prefixes():
    full = evalsets.test_10k()
    assert len(full) == 10_000
    left = int((full.scenarios.labels["side"] < 0).sum())
    assert 4_800 < left < 5_200
    head = evalsets.test_10k(50)
    np.testing.assert_array_equal(head.scenarios.table, full.scenarios.table[:50])


def _connect(es):
    sim = fe3lite.Simulator(len(es), es.sim_config)
    sim.reset(es.scenarios)
    return sim


def test_stress_sets_keep_every_scenario_a_real_conflict_with_their_variation():
    n = 40
    off = _connect(evalsets.stress_offset(n))
    assert bool((off.phase == Phase.CONNECTED).all())
    d = off.state[:, S.d_cpa_m]
    assert float(d.max()) < 152.4 and float(d.median()) > 10.0           # d_cpa != 0, still an NMAC

    sp = evalsets.stress_speed(n).scenarios
    for col in ("own_airspeed", "intr_airspeed"):
        v = sp.column(col)
        assert v.min() >= 10.0 and v.max() <= 20.0 and v.std() > 1.0
    assert bool((_connect(evalsets.stress_speed(n)).phase == Phase.CONNECTED).all())

    w = evalsets.stress_wind(n).scenarios
    speed = np.hypot(w.column("wind_x"), w.column("wind_y"))
    assert speed.max() <= 10.0 and speed.max() > 5.0

    late = evalsets.stress_late(n)
    assert late.sim_config.lookahead_s == 90.0
    sim = _connect(late)
    assert float(sim.state[:, S.connect_tc_s].max()) <= 90.0


def test_sets_by_name_and_errors():
    assert evalsets.NAMES == ("paper_validation", "test_10k", "stress_offset", "stress_speed", "stress_wind",
                              "stress_late")
    assert len({evalsets.get(n, 3).scenarios.seed for n in evalsets.NAMES}) == len(evalsets.NAMES)
    with pytest.raises(ValueError, match=r"'nope' is unknown; available: paper_validation, test_10k"):
        evalsets.get("nope")
    with pytest.raises(ValueError, match=r"count=0 is invalid"):
        evalsets.get("test_10k", 0)
