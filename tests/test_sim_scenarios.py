"""Scenario generator determinism and scenario-set files: exact round trip, malformed files refused."""

import copy
import json

import numpy as np
import pytest
import torch
from simcheck import VARIED

import fe3lite
from fe3lite.layout import SCENARIO, S
from fe3lite.scenarios import ScenarioError, ScenarioSet


def test_round_trip_is_bit_identical(tmp_path):
    scen = fe3lite.generate("paper", 40, seed=123, params={**VARIED, "altitude_offset_m": [-50.0, 50.0]},
                            first_index=7)
    path = tmp_path / "set.json"
    scen.save(path)
    back = ScenarioSet.load(path)
    assert back.equals(scen)
    assert back.table.tobytes() == scen.table.tobytes()
    assert (back.generator, back.params, back.seed, back.first_index) == ("paper", scen.params, 123, 7)
    # writing the loaded set again gives the same bytes
    path2 = tmp_path / "again.json"
    back.save(path2)
    assert path2.read_bytes() == path.read_bytes()
    # and the simulator starts from exactly the same state
    a, b = fe3lite.Simulator(40), fe3lite.Simulator(40)
    a.reset(scen)
    b.reset(back)
    assert torch.equal(a.state, b.state) and torch.equal(a.flags, b.flags)


def test_generation_depends_only_on_seed_and_index():
    whole = fe3lite.generate("paper", 50, seed=9, params=VARIED)
    part = fe3lite.generate("paper", 10, seed=9, params=VARIED, first_index=20)
    assert part.table.tobytes() == whole.table[20:30].tobytes()
    other = fe3lite.generate("paper", 50, seed=10, params=VARIED)
    assert not np.array_equal(other.table, whole.table)


def _doc():
    return fe3lite.generate("paper", 3, seed=1).to_json()


def _set(path, value):
    def mutate(d):
        *head, last = path
        for k in head:
            d = d[k]
        d[last] = value
    return mutate


def _pop(*path):
    def mutate(d):
        *head, last = path
        for k in head:
            d = d[k]
        del d[last]
    return mutate


# (name, mutation of the JSON document or raw text replacement, words the error must contain)
MALFORMED = [
    ("not JSON", "{not json", ["not a JSON scenario file"]),
    ("empty file", "", ["not a JSON scenario file"]),
    ("top level array", "[1, 2]", ["top level must be an object"]),
    ("wrong format tag", _set(["format"], "bluesky.scn"), ["format='bluesky.scn'", "fe3lite.scenarios"]),
    ("wrong version", _set(["version"], 2), ["version=2", "version 1"]),
    ("missing field", _pop("seed"), ["'seed'", "missing"]),
    ("unknown field (misspelt first_index)", _set(["first_idx"], 5), ["unknown field", "first_idx", "first_index"]),
    ("unknown label", _set(["labels", "speed"], [1, 2, 3]), ["labels", "unknown", "speed"]),
    ("unknown generator", _set(["generator"], "random"), ["generator='random'", "paper"]),
    ("bad params value", _set(["params", "side"], "up"), ["params.side='up'", "'right'"]),
    ("unknown params field", _set(["params", "speed"], 3), ["params", "'speed'"]),
    ("bad params range", _set(["params", "relative_heading_deg"], [20, 200]), ["params.relative_heading_deg",
                                                                            "180"]),
    ("count mismatch", _set(["count"], 4), ["scenarios.own_x0", "count=4"]),
    ("NaN literal", ("NaN",), ["scenarios.own_y0[1]", "finite", "NaN"]),
    ("Infinity literal", ("Infinity",), ["scenarios.own_y0[1]", "finite"]),
    ("out-of-range airspeed", _set(["scenarios", "own_airspeed", 1], 100.0),
     ["scenarios.own_airspeed[1] = 100.0", "60 m/s"]),
    ("out-of-range altitude", _set(["scenarios", "intr_alt", 0], 1e6), ["scenarios.intr_alt[0]", "altitude"]),
    ("non-numeric value", _set(["scenarios", "own_x0", 2], "east"), ["scenarios.own_x0[2] = 'east'", "number"]),
    ("boolean value", _set(["scenarios", "wind_x", 0], True), ["scenarios.wind_x[0]", "number"]),
    ("wrong columns", lambda d: d["columns"].reverse(), ["columns=", "expected exactly"]),
    ("missing column", _pop("scenarios", "intr_yd"), ["scenarios.intr_yd is missing"]),
    ("unknown column", _set(["scenarios", "speed"], [1, 2, 3]), ["unknown column", "speed"]),
    ("column not a list", _set(["scenarios", "own_alt"], 121.92), ["scenarios.own_alt", "list"]),
    ("negative seed", _set(["seed"], -1), ["seed=-1", "2**63"]),
    ("float count", _set(["count"], 3.0), ["count=3.0", "int"]),
    ("bad label", _set(["labels", "side", 0], 0.5), ["labels.side", "-1"]),
    ("missing label", _pop("labels", "relative_heading_deg"), ["labels.relative_heading_deg is missing"]),
    ("destination at the start", _set(["scenarios", "own_yd", 0], -4000.0), ["own_xd[0]", "1 m"]),
]


@pytest.mark.parametrize("name,mutation,words", MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_file_is_refused_naming_the_field(tmp_path, name, mutation, words):
    path = tmp_path / "bad.json"
    if isinstance(mutation, str):
        text = mutation
    elif isinstance(mutation, tuple):     # a JSON literal the standard refuses, written into own_y0[1]
        text = json.dumps(_doc(), separators=(",", ":"))
        text = text.replace('"own_y0":[-4000.0,-4000.0', '"own_y0":[-4000.0,' + mutation[0], 1)
        assert mutation[0] in text
    else:
        doc = copy.deepcopy(_doc())
        mutation(doc)
        text = json.dumps(doc)
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        ScenarioSet.load(path)
    msg = str(info.value)
    assert str(path) in msg
    for w in words:
        assert w in msg, f"{name}: {w!r} not in {msg!r}"


def test_missing_file_and_directory_are_refused(tmp_path):
    with pytest.raises(ScenarioError, match="no such scenario file"):
        ScenarioSet.load(tmp_path / "nope.json")
    with pytest.raises(ScenarioError, match="is a directory"):
        ScenarioSet.load(tmp_path)


def test_generator_options_are_validated():
    with pytest.raises(ScenarioError, match="generator='nope' is unknown"):
        fe3lite.generate("nope", 3)
    with pytest.raises(ScenarioError, match="count=0"):
        fe3lite.generate("paper", 0)
    with pytest.raises(ScenarioError, match="params.wind_speed_m_s"):
        fe3lite.generate("paper", 3, params={"wind_speed_m_s": [0, 19]})
    with pytest.raises(ScenarioError, match="params.crossing_time_offset_s"):
        fe3lite.generate("paper", 3, params={"crossing_time_offset_s": [-150, -150], "distance_to_conflict_m": 1000})


def test_generator_variations():
    """The options a researcher needs next change exactly what they say (docs/spec.md §1)."""
    base = fe3lite.generate("paper", 20, seed=2)
    alt = fe3lite.generate("paper", 20, seed=2, params={"altitude_offset_m": [200.0, 200.0]})
    np.testing.assert_array_equal(alt.column("intr_alt") - alt.column("own_alt"), 200.0)
    late = fe3lite.generate("paper", 20, seed=2, params={"crossing_time_offset_s": [10.0, 10.0]})
    d0 = np.hypot(late.column("intr_x0") - late.column("cp_x"), late.column("intr_y0") - late.column("cp_y"))
    np.testing.assert_allclose(d0 / late.column("intr_airspeed"), 210.0)
    windy = fe3lite.generate("paper", 20, seed=2, params={"wind_speed_m_s": [5.0, 5.0]})
    np.testing.assert_allclose(np.hypot(windy.column("wind_x"), windy.column("wind_y")), 5.0)
    fast = fe3lite.generate("paper", 20, seed=2, params={"intruder_speed_m_s": [30.0, 30.0]})
    np.testing.assert_array_equal(fast.column("intr_airspeed"), 30.0)
    # the relative heading draw is shared, so only the intended column changed
    for s in (alt, late, windy, fast):
        np.testing.assert_array_equal(s.labels["relative_heading_deg"], base.labels["relative_heading_deg"])
    assert base.table[:, S.cp_x].tolist() == [0.0] * 20 and SCENARIO.names[S.cp_x] == "cp_x"
