"""Exhaustive search: checked against a NumPy brute force over separately simulated
constant-offset runs; paper-set claims (none 0 %, exhaustive 100 %)."""

import numpy as np
import pytest
import torch

import fe3lite
from baselines import evaluate, make
from baselines.exhaustive import Exhaustive, ExhaustiveConfig, tie_break_order
from baselines.simple import NoResolution
from fe3lite import evalsets
from fe3lite.config import ConfigError

N_ACT = 91


class _FixedPerRow:
    """Row i of the batch holds action i % 91 (the brute force's one-offset-per-row runs)."""

    name = "fixed"

    def __call__(self, sim):
        return torch.arange(sim.batch_size, dtype=torch.int64) % N_ACT


def _brute_force(es):
    """Every (scenario, offset) pair as its own scenario row, reset from the scenario table and
    flown by rollout.run with fly-out; the choice made in NumPy, scenario by scenario."""
    n = len(es)
    rows = np.repeat(np.arange(n), N_ACT)
    big = evalsets.EvalSet("brute", "", es.scenarios.select(rows), es.sim_config)
    r = evaluate.run(_FixedPerRow(), big, batch_size=n * N_ACT)
    o = r.outcomes
    feasible = ((o["resolved"] == 1) & (o["nmac"] == 0) & (o["los_after"] == 0) & (o["nmac_after"] == 0)
                & r.flyout_valid).reshape(n, N_ACT)
    de = r.delta_e_j.reshape(n, N_ACT)
    choice = []
    for i in range(n):
        best, best_k = np.inf, None
        for k in tie_break_order(N_ACT, 45):
            if feasible[i, k] and de[i, k] < best:
                best, best_k = de[i, k], k
        choice.append(best_k)
    return np.array(choice), de, feasible


@pytest.fixture(scope="module")
def small_set():
    # both sides (left ones exercise the mirroring) and a non-zero miss distance
    a = evalsets.test_10k(4).scenarios
    b = evalsets.stress_offset(2).scenarios
    table = np.concatenate([a.table, b.table])
    labels = {k: np.concatenate([a.labels[k], b.labels[k]]) for k in a.labels}
    sc = fe3lite.ScenarioSet(table, labels, "custom", {}, 0)
    assert set(labels["side"]) == {-1.0, 1.0}
    return evalsets.EvalSet("small", "", sc, fe3lite.SimConfig())


def test_picks_the_least_energy_feasible_offset_like_the_brute_force(small_set):
    choice, de, feasible = _brute_force(small_set)
    assert all(c is not None for c in choice) and feasible.sum(1).min() >= 1
    ex = Exhaustive()
    r = evaluate.run(ex, small_set)
    search = ex.last_search
    assert search.action.tolist() == choice.tolist()
    np.testing.assert_array_equal(search.feasible.numpy(), feasible)
    # the state-copied replicas give the same energies as the separately reset runs
    np.testing.assert_allclose(search.delta_e_j.numpy(), de, rtol=0, atol=1e-6)
    # and the episode the resolver then flies reproduces the chosen replica
    chosen = de[np.arange(len(choice)), choice]
    np.testing.assert_array_equal(r.delta_e_j, chosen)
    assert r.deconflicted.all()
    # it is the optimum over single offsets: every other feasible offset costs at least as much
    assert (np.where(feasible, de, np.inf) >= chosen[:, None]).all()


def test_chunked_search_gives_the_same_choice(small_set):
    big, small = Exhaustive(), Exhaustive(ExhaustiveConfig(search_rows=2 * N_ACT))
    evaluate.run(big, small_set)
    evaluate.run(small, small_set)
    assert big.last_search.action.tolist() == small.last_search.action.tolist()


def test_termination_energy_ranking_uses_the_episode_estimate(small_set):
    ex = Exhaustive(ExhaustiveConfig(energy="termination"))
    r = evaluate.run(ex, small_set)
    s = ex.last_search
    est = np.where(s.feasible.numpy(), s.delta_e_j.numpy(), np.inf)
    assert s.action.tolist() == [int(tie_break_order(N_ACT, 45)[np.argmin(row[tie_break_order(N_ACT, 45)])])
                                 for row in est]
    np.testing.assert_allclose(r.outcomes["extra_energy_j"], est.min(1), rtol=0, atol=1e-6)


def test_paper_set_none_resolves_nothing_exhaustive_everything():
    es = evalsets.paper_validation(10)
    none = evaluate.summarize(evaluate.run(NoResolution(), es))
    ex = evaluate.summarize(evaluate.run(Exhaustive(), es))
    assert none["conflicts"] == 10 and none["deconflicted_pct"] == 0.0 and none["nmac_count"] == 10
    assert ex["deconflicted_pct"] == 100.0 and ex["nmac_count"] == 0 and ex["los_after_count"] == 0
    assert ex["delta_e_mean_kj"] > 0


def test_tie_break_order_and_config_errors():
    assert tie_break_order(7, 3) == [3, 4, 2, 5, 1, 6, 0]
    with pytest.raises(ConfigError, match=r"ExhaustiveConfig.energy='total' .*'flyout', 'termination'"):
        ExhaustiveConfig(energy="total")
    with pytest.raises(ConfigError, match=r"ExhaustiveConfig.search_rows=0"):
        ExhaustiveConfig(search_rows=0)
    assert make("exhaustive:energy=termination,search_rows=910").config == ExhaustiveConfig("termination", 910)
