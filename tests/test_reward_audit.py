"""experiments/reward_audit.py on a few validation scenarios: the ordering of fixed policies
under the memorandum's reward, the km variant and the energy reward."""

import importlib.util
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
POLICIES = ["hold", "+45", "exhaustive"]


@pytest.fixture(scope="module")
def audit():
    spec = importlib.util.spec_from_file_location("reward_audit", os.path.join(ROOT, "experiments", "reward_audit.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(audit, reward):
    return audit.audit_reward(reward, POLICIES, count=4, gamma=0.99, cheap_tolerance=0.10)


def test_paper_reward_pays_an_nmac_almost_as_well_as_a_resolution(audit):
    a = _run(audit, "paper")
    p = a["policies"]
    assert p["hold"]["nmac"] == 4 and p["exhaustive"]["deconflicted_pct"] == 100.0
    # holding the route into the intruder returns more than the fastest escape, and within 0.1 of the best
    assert p["hold"]["return_mean"] > p["+45"]["return_mean"]
    assert 0.0 < a["margin_safe_over_unsafe"] < 0.1 and audit.thin_margin(a)


def test_paper_km_reward_ranks_the_fastest_escape_first(audit):
    a = _run(audit, "paper-km")
    assert a["best"] == "+45" and a["flagged"]
    assert a["policies"]["+45"]["delta_e_mean_j"] > 3 * a["policies"]["exhaustive"]["delta_e_mean_j"]


def test_energy_reward_ranks_the_safe_cheap_manoeuvre_first(audit, tmp_path):
    a = _run(audit, "energy")
    p = a["policies"]
    assert a["best"] == "exhaustive" and not a["flagged"] and not audit.thin_margin(a)
    assert a["per_scenario_good_pct"] == 100.0
    assert p["hold"]["return_mean"] < p["+45"]["return_mean"] < p["exhaustive"]["return_mean"] < 0.0
    md = audit.markdown([a], {"count": 4, "cheap_tolerance": 0.1, "wall_s": 1.0, "command": "test",
                              "machine": {"cpu": "cpu", "cores": 2}, "backend": "cpu"})
    assert "## `energy`" in md and "| exhaustive |" in md
