"""Bad arguments to Simulator.reset/step/flyout and detect raise a clear error, naming the
argument and what is allowed, before any kernel runs (the buffers are left as they were)."""

import math

import numpy as np
import pytest
import torch

import fe3lite
from fe3lite.scenarios import ScenarioError

B = 4


@pytest.fixture(scope="module")
def scenarios():
    return fe3lite.generate("paper", B, seed=0)


@pytest.fixture
def sim(scenarios):
    s = fe3lite.Simulator(B)
    s.reset(scenarios)
    s.step(torch.full((B,), 45))
    return s


def with_nan(scenarios, row, col):
    t = scenarios.tensor()
    t[row, fe3lite.SCENARIO.index(col)] = math.nan
    return t


RESET_CASES = [
    ("wrong dtype", lambda sc: sc.tensor().double(), TypeError, ["scenarios", "float64", "float32"]),
    ("wrong device", lambda sc: torch.zeros(B, 16, device="meta"), ValueError, ["scenarios", "meta", "cpu"]),
    ("non-contiguous", lambda sc: sc.tensor().T.contiguous().T, ValueError, ["scenarios", "contiguous"]),
    ("wrong shape", lambda sc: sc.tensor()[:3].contiguous(), ValueError, ["scenarios", "(3, 16)", "(4, 16)"]),
    ("too few scenarios in a set", lambda sc: sc.select([0, 1]), ValueError, ["scenarios", "(2, 16)"]),
    ("not a tensor", lambda sc: sc.table.tolist(), TypeError, ["scenarios", "torch.Tensor", "list"]),
    ("NaN in a tensor", lambda sc: with_nan(sc, 2, "intr_x0"), ScenarioError, ["intr_x0[2]", "finite"]),
    ("NaN in an array", lambda sc: np.where(np.arange(16) == 5, np.nan, sc.table), ScenarioError,
     ["own_alt[0]", "finite"]),
    ("array of the wrong shape", lambda sc: sc.table[:, :15], ScenarioError, ["(N, 16)", "(4, 15)"]),
    ("airspeed out of range", lambda sc: torch.where(torch.arange(16) == 4, 99.0, sc.tensor()), ScenarioError,
     ["own_airspeed[0] = 99.0", "60 m/s"]),
]


@pytest.mark.parametrize("name,make,exc,words", RESET_CASES, ids=[c[0] for c in RESET_CASES])
def test_bad_scenarios_are_refused_before_the_kernel(sim, scenarios, name, make, exc, words):
    before = sim.snapshot()
    with pytest.raises(exc) as info:
        sim.reset(make(scenarios))
    for w in words:
        assert w in str(info.value), f"{w!r} not in {info.value}"
    after = sim.snapshot()
    assert all(torch.equal(before[k], after[k]) for k in before)


MASK_CASES = [
    ("wrong dtype", torch.ones(B, dtype=torch.int64), TypeError, ["mask", "int64", "bool"]),
    ("wrong shape", torch.ones(B + 1, dtype=torch.bool), ValueError, ["mask", "(5,)", "(4,)"]),
    ("wrong device", torch.ones(B, dtype=torch.bool, device="meta"), ValueError, ["mask", "meta"]),
]


@pytest.mark.parametrize("name,mask,exc,words", MASK_CASES, ids=[c[0] for c in MASK_CASES])
def test_bad_masks_are_refused(sim, scenarios, name, mask, exc, words):
    before = sim.snapshot()
    for call in (lambda: sim.reset(scenarios, mask), lambda: sim.flyout(mask)):
        with pytest.raises(exc) as info:
            call()
        for w in words:
            assert w in str(info.value)
    assert torch.equal(before["state"], sim.state) and torch.equal(before["flags"], sim.flags)


STEP_CASES = [
    ("float actions", torch.zeros(B), TypeError, ["action", "float32", "int64"]),
    ("int32 actions", torch.zeros(B, dtype=torch.int32), TypeError, ["action", "int32", "int64"]),
    ("wrong device", torch.zeros(B, dtype=torch.int64, device="meta"), ValueError, ["action", "meta", "cpu"]),
    ("non-contiguous", torch.zeros(B, 2, dtype=torch.int64)[:, 0], ValueError, ["action", "contiguous"]),
    ("wrong length", torch.zeros(B + 1, dtype=torch.int64), ValueError, ["action", "(5,)", "(4,)"]),
    ("two-dimensional", torch.zeros(B, 1, dtype=torch.int64), ValueError, ["action", "(4, 1)", "(4,)"]),
    ("index too large", torch.tensor([0, 91, 0, 0]), ValueError, ["action[1] = 91", "0..90"]),
    ("negative index", torch.tensor([0, 0, -1, 0]), ValueError, ["action[2] = -1", "0..90"]),
    ("NumPy array", np.zeros(B, dtype=np.int64), TypeError, ["action", "torch.Tensor", "ndarray"]),
]


@pytest.mark.parametrize("name,action,exc,words", STEP_CASES, ids=[c[0] for c in STEP_CASES])
def test_bad_actions_are_refused_before_the_kernel(sim, name, action, exc, words):
    before = sim.snapshot()
    with pytest.raises(exc) as info:
        sim.step(action)
    for w in words:
        assert w in str(info.value), f"{w!r} not in {info.value}"
    after = sim.snapshot()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_other_bad_arguments(sim):
    with pytest.raises(ValueError, match="max_steps=0 is invalid"):
        sim.flyout(max_steps=0)
    with pytest.raises(KeyError, match="unknown column 'speed'.*own_airspeed"):
        sim.column("speed")
    with pytest.raises(ValueError, match="batch_size=0"):
        fe3lite.Simulator(0)
    with pytest.raises(TypeError, match="config: expected a SimConfig"):
        fe3lite.Simulator(2, {"decision_dt_s": 1.0})
    with pytest.raises(fe3lite.ConfigError, match="SimConfig.substep_dt_s=0.3"):
        fe3lite.SimConfig(substep_dt_s=0.3)


P = torch.zeros(B, 2)
DETECT_KW = dict(radius_m=152.4, lookahead_s=180.0)


def nan_at(t, i, j=None):
    t = t.clone()
    if j is None:
        t[i] = math.nan
    else:
        t[i, j] = math.nan
    return t


DETECT_CASES = [
    ("wrong dtype", dict(own_pos=P.double()), TypeError, ["own_pos", "float64", "float32"]),
    ("wrong device, first", dict(own_pos=torch.zeros(B, 2, device="meta")), ValueError, ["own_pos", "meta"]),
    ("wrong device, later", dict(intruder_vel=torch.zeros(B, 2, device="meta")), ValueError,
     ["intruder_vel", "meta"]),
    ("non-contiguous", dict(own_vel=torch.zeros(2, B).T), ValueError, ["own_vel", "contiguous"]),
    ("wrong shape", dict(intruder_pos=torch.zeros(B - 1, 2)), ValueError, ["intruder_pos", "(3, 2)", "(4, 2)"]),
    ("not a tensor", dict(own_pos=[[0.0, 0.0]] * B), TypeError, ["own_pos", "torch.Tensor"]),
    ("NaN position", dict(intruder_pos=nan_at(P, 1, 0)), ValueError, ["intruder_pos", "NaN"]),
    ("inf velocity", dict(own_vel=P.clone().fill_(math.inf)), ValueError, ["own_vel", "finite"]),
    ("NaN altitude", dict(own_alt=nan_at(torch.zeros(B), 2)), ValueError, ["own_alt", "NaN"]),
    ("altitude shape", dict(intruder_alt=torch.zeros(B, 1)), ValueError, ["intruder_alt", "(4,)"]),
    ("negative radius", dict(radius_m=-1.0), ValueError, ["radius_m=-1.0", "> 0"]),
    ("NaN look-ahead", dict(lookahead_s=math.nan), ValueError, ["lookahead_s=nan", "finite"]),
    ("NaN broadcast range", dict(broadcast_range_m=math.nan), ValueError, ["broadcast_range_m=nan", "> 0"]),
]


@pytest.mark.parametrize("name,change,exc,words", DETECT_CASES, ids=[c[0] for c in DETECT_CASES])
def test_bad_detect_inputs_are_refused(name, change, exc, words):
    args = {"own_pos": P, "own_vel": P, "intruder_pos": P, "intruder_vel": P, **DETECT_KW, **change}
    with pytest.raises(exc) as info:
        fe3lite.detect(**args)
    for w in words:
        assert w in str(info.value), f"{w!r} not in {info.value}"
