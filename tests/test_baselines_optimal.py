"""The optimal resolver (best single turn, fine angle and switch time) is never worse than the
exhaustive search, deconflicts everything it does, and refuses a simulator it was not built for."""

import numpy as np
import pytest

import baselines
import fe3lite
from baselines import evaluate
from fe3lite import evalsets

# the same plan flown in the 1 s and in the 0.1 s simulator differs a little (float32 energy
# summed over 10x as many kernel steps; in wind, the guidance re-aimed 10x as often): measured
# up to 0.8 J without wind and 3.2 J (0.7 %) with wind on these sets
ENERGY_NOISE_J = 1.0
ENERGY_NOISE_REL = 0.01


@pytest.fixture(scope="module")
def runs():
    out = {}
    for name in ("paper_validation", "stress_offset", "stress_wind"):
        es = evalsets.get(name, 8)
        out[name] = (evaluate.run(baselines.make("exhaustive"), es), evaluate.run(baselines.make("optimal"), es))
    return out


@pytest.mark.parametrize("name", ["paper_validation", "stress_offset", "stress_wind"])
def test_optimal_is_never_worse_than_exhaustive(runs, name):
    ex, op = runs[name]
    assert op.deconflicted[ex.deconflicted].all()
    both = ex.deconflicted & op.deconflicted
    assert np.all(op.delta_e_j[both] <= ex.delta_e_j[both] * (1 + ENERGY_NOISE_REL) + ENERGY_NOISE_J)
    s = evaluate.summarize(op, ex, op)
    assert s["delta_e_ratio_to_exhaustive"] <= 1.0 and s["delta_e_ratio_to_optimal"] == pytest.approx(1.0)


def test_optimal_beats_exhaustive_on_the_paper_set(runs):
    ex, op = runs["paper_validation"]
    # the 1 deg grid and the 1 s decision step cost several percent of the manoeuvre's energy
    assert op.delta_e_j[op.deconflicted].sum() < 0.98 * ex.delta_e_j[ex.deconflicted].sum()


def test_optimal_refuses_a_simulator_it_was_not_built_for():
    sim = fe3lite.Simulator(2)
    sim.reset(fe3lite.generate("paper", 2, seed=0))
    with pytest.raises(ValueError, match="sim_config"):
        baselines.make("optimal")(sim)
    with pytest.raises(fe3lite.ConfigError, match="angle_step_deg"):
        baselines.make("optimal:angle_step_deg=0.3")
