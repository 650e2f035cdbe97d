"""The comparison metrics on hand-made outcomes (every number checkable by eye)."""

import math

import numpy as np
import pytest

from baselines import evaluate
from fe3lite.layout import Phase
from fe3lite.rollout import Outcomes


def _run(resolved, nmac, los_after, own_energy, own_path, end_path, end_dist, tc_before, steps):
    n = len(resolved)
    z = np.zeros(n)
    cols = {"phase": np.full(n, Phase.FLYOUT_DONE), "resolved": np.array(resolved), "nmac": np.array(nmac),
            "los_after": np.array(los_after), "nmac_after": np.zeros(n, dtype=int), "truncated": np.zeros(n, dtype=int),
            "own_energy_j": np.array(own_energy, dtype=float), "route_energy_j": np.full(n, 40_000.0),
            "extra_energy_j": np.array(own_energy, dtype=float) - 40_000.0, "own_path_m": np.array(own_path, float),
            "min_sep_connected_m": np.array([200.0, 300.0, 150.0, 400.0][:n]), "end_tc_s": np.full(n, 180.0),
            "steps": np.array(steps)}
    return evaluate.Run("r", "s", Outcomes(cols, True), 1.5, z, np.full(n, 8000.0), np.array(end_path, float),
                        np.array(end_dist, float), np.array(tc_before, float))


def test_summary_numbers():
    # 4 scenarios: ok, ok but its fly-out skipped 3 km (invalid), NMAC, resolved but LoS after
    r = _run(resolved=[1, 1, 0, 1], nmac=[0, 0, 1, 0], los_after=[0, 0, 0, 1],
             own_energy=[40_100, 39_000, 40_000, 40_300], own_path=[8020, 7000, 8000, 8060],
             end_path=[4000, 4000, 4000, 4000], end_dist=[4020, 6000, 4000, 4060], tc_before=[180, 120, 0, 45],
             steps=[10, 20, 30, 40])
    np.testing.assert_array_equal(r.flyout_valid, [True, False, True, True])
    m = evaluate.summarize(r)
    assert m["conflicts"] == 4 and m["deconflicted_pct"] == 50.0 and m["resolved_pct"] == 75.0
    assert m["nmac_count"] == 1 and m["los_after_count"] == 1
    assert m["delta_e_mean_kj"] == pytest.approx(0.1)              # only scenario 0 is valid and deconflicted
    assert m["path_extension_mean_m"] == pytest.approx(20.0)
    assert m["closest_min_m"] == 150.0 and m["closest_mean_m"] == 262.5
    assert m["tc_before_resolution_min_s"] == 45.0 and m["tc_before_resolution_mean_s"] == 115.0
    assert m["late_resolution_count"] == 1                         # the one resolved at t_c = 45 s
    assert m["decisions_mean"] == 25.0 and m["wall_s"] == 1.5
    assert math.isnan(m["delta_e_ratio_to_exhaustive"])


def test_ratio_to_exhaustive_is_over_the_scenarios_both_deconflict():
    ref = _run(resolved=[1, 1, 1, 1], nmac=[0] * 4, los_after=[0] * 4, own_energy=[40_050, 40_100, 40_100, 40_100],
               own_path=[8010] * 4, end_path=[4000] * 4, end_dist=[4000] * 4, tc_before=[180] * 4, steps=[1] * 4)
    r = _run(resolved=[1, 1, 0, 1], nmac=[0, 0, 1, 0], los_after=[0] * 4, own_energy=[40_150, 40_100, 40_000, 40_300],
             own_path=[8010] * 4, end_path=[4000] * 4, end_dist=[4000] * 4, tc_before=[180] * 4, steps=[1] * 4)
    m = evaluate.summarize(r, reference=ref)
    assert m["paired_with_exhaustive"] == 3
    assert m["delta_e_ratio_to_exhaustive"] == pytest.approx((150 + 100 + 300) / (50 + 100 + 100))
    assert m["delta_e_excess_mean_kj"] == pytest.approx((100 + 0 + 200) / 3 / 1000)
    with pytest.raises(ValueError, match="same evaluation set"):
        evaluate.summarize(r, reference=_run([1], [0], [0], [40_000], [8000], [0], [0], [0], [1]))


def test_aggregate_over_seeds():
    agg = evaluate.aggregate([{"a": 1.0, "b": math.nan}, {"a": 2.0, "b": 4.0}, {"a": 6.0, "b": 5.0}])
    assert agg["a"]["mean"] == 3.0 and agg["a"]["std"] == pytest.approx(np.std([1, 2, 6], ddof=1))
    assert agg["a"]["values"] == [1.0, 2.0, 6.0]
    assert agg["b"]["mean"] == 4.5                                  # NaN seeds are left out of the spread
    assert evaluate.aggregate([{"a": 2.0}])["a"] == {"mean": 2.0, "std": 0.0, "values": [2.0]}
    with pytest.raises(ValueError):
        evaluate.aggregate([])
