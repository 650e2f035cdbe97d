"""The resolvers with K intruders: MVP sums the resolution vectors of all conflicts (closed-form
two-intruder geometries), is the pairwise MVP at K = 1 and deterministic; the exhaustive search
never picks an offset that comes within the NMAC radius of any intruder when a feasible one
exists and costs no more than MVP; the optimal resolver costs no more than the exhaustive search;
a checkpoint whose observation does not fit the simulator is refused in one line."""

import math

import numpy as np
import pytest
import torch

import baselines
import fe3lite
from baselines import evaluate
from baselines.mvp import MVP, MVPConfig
from fe3lite import evalsets, rollout
from fe3lite.config import SimConfig
from fe3lite.layout import I, S
from fe3lite.sim import MultiSimulator

R_NMAC = 152.4


def _mixed_paper(n, seed=77):
    return fe3lite.generate("paper", n, seed=seed, params={
        "side": "both", "crossing_time_offset_s": [-7.0, 7.0], "own_speed_m_s": [10.0, 20.0],
        "intruder_speed_m_s": [10.0, 20.0], "wind_speed_m_s": [0.0, 5.0]})


@pytest.mark.parametrize("mvp_config", [MVPConfig(), MVPConfig(head_on_turn="bluesky", quantise="nearest")])
def test_mvp_with_one_intruder_is_the_pairwise_mvp_bit_for_bit(mvp_config):
    sc = _mixed_paper(24)
    pair, multi = fe3lite.Simulator(24), MultiSimulator(24, SimConfig())
    pair.reset(sc)
    multi.reset(sc)
    mvp = MVP(mvp_config)
    steps = 0
    while bool(pair.connected.any()):
        a, b = mvp(pair), mvp(multi)
        assert torch.equal(a, b), f"step {steps}"
        pair.step(a)
        multi.step(b)
        steps += 1
    assert steps > 100
    assert torch.equal(pair.state, multi.state) and torch.equal(pair.flags, multi.flags)


def _two_intruders(mirror_second: bool):
    """The 90 deg paper crossing (intruder 0 from the right, meeting at t = 200 s) plus a second
    intruder on intruder 0's track mirrored to the left (symmetric) or on the same track."""
    row = fe3lite.generate("paper", 1, seed=0, params={"relative_heading_deg": [90.0, 90.0]}).table[0]
    x0, y0, xd, yd, speed, alt = (row[fe3lite.layout.SCENARIO.index(f"intr_{c}")]
                                  for c in ("x0", "y0", "xd", "yd", "airspeed", "alt"))
    sign = -1.0 if mirror_second else 1.0
    table = np.concatenate([row, [sign * x0, y0, sign * xd, yd, speed, alt]])[None]
    sim = fe3lite.Simulator(1, SimConfig(n_intruders=2))
    sim.reset(table)
    return sim


def _hand_dv():
    # as tests/test_baselines_mvp.py: at t = 15 s, r = (+-3700, 3700), t_cpa = 185 s, d_cpa = 0 (head-on rule)
    r_m = R_NMAC * 1.05
    dist = math.hypot(3700.0, 3700.0)
    erratum = math.cos(math.asin(r_m / dist) - math.asin(10.0 / dist))
    return (r_m / erratum - 10.0) / 185.0


def test_mvp_two_symmetric_intruders_lateral_vectors_cancel():
    sim = _two_intruders(mirror_second=True)
    assert float(sim.state[0, S.time_s]) == pytest.approx(15.0)
    mvp = MVP()
    dv, conflict = mvp.resolution_dv(sim)
    assert conflict.tolist() == [[True, True]]
    d = _hand_dv()
    # each pair alone: turn towards its intruder's side and behind it (south-east, south-west)
    s = d / math.sqrt(2.0)
    assert dv[0, 0].tolist() == pytest.approx([s, -s], abs=1e-4)
    assert dv[0, 1].tolist() == pytest.approx([-s, -s], abs=1e-4)
    offset, any_conflict = mvp.desired_offset_deg(sim)
    assert bool(any_conflict[0])
    assert abs(float(offset[0])) < 1e-6            # the sum (0, -2 s) slows down, no turn
    assert int(mvp(sim)[0]) == sim.config.center_action


def test_mvp_two_coincident_intruders_vectors_add():
    sim = _two_intruders(mirror_second=False)
    mvp = MVP()
    dv, conflict = mvp.resolution_dv(sim)
    assert conflict.tolist() == [[True, True]]
    s = _hand_dv() / math.sqrt(2.0)
    expected = math.degrees(math.atan2(2 * s, 20.0 - 2 * s))    # twice one pair's push
    assert expected == pytest.approx(3.48, abs=0.01)
    offset, _ = mvp.desired_offset_deg(sim)
    assert float(offset[0]) == pytest.approx(expected, abs=1e-3)
    single = fe3lite.Simulator(1)
    single.reset(fe3lite.generate("paper", 1, seed=0, params={"relative_heading_deg": [90.0, 90.0]}))
    assert float(MVP().desired_offset_deg(single)[0][0]) < float(offset[0]) / 1.9


def test_mvp_with_k_intruders_same_seed_same_result_whatever_the_batch():
    es = evalsets.multi_k4(10)
    runs = [rollout.run(fe3lite.Simulator(b, es.sim_config), es.scenarios, MVP(), flyout=True) for b in (10, 10, 4)]
    for o in runs[1:]:
        for col, v in runs[0].columns.items():
            assert np.array_equal(v, o.columns[col], equal_nan=True), col


@pytest.fixture(scope="module")
def k_runs():
    out = {}
    for name in ("multi_k2", "multi_k4"):
        es = evalsets.get(name, 10)
        out[name] = (es, evaluate.run(baselines.make("exhaustive"), es), evaluate.run(baselines.make("mvp"), es))
    return out


@pytest.mark.parametrize("name", ["multi_k2", "multi_k4"])
def test_exhaustive_with_k_intruders_costs_no_more_than_mvp(k_runs, name):
    _, ex, mvp = k_runs[name]
    assert ex.deconflicted[mvp.deconflicted].all()
    s = evaluate.summarize(mvp, ex)
    assert s["paired_with_exhaustive"] > 0 and s["delta_e_ratio_to_exhaustive"] >= 1.0


@pytest.mark.parametrize("name", ["multi_k2", "multi_k4"])
def test_exhaustive_never_picks_an_offset_that_comes_near_any_intruder(k_runs, name):
    es, ex, _ = k_runs[name]
    k = es.sim_config.n_intruders
    sim = fe3lite.Simulator(len(es), es.sim_config)
    sim.reset(es.scenarios)
    resolver = baselines.make("exhaustive")
    act = resolver(sim)
    feasible_exists = torch.zeros(len(es), dtype=torch.bool)
    feasible_exists[resolver.last_search.rows] = resolver.last_search.feasible_count > 0
    assert bool(feasible_exists.any())
    # independent check: the distance to every intruder at every decision step and fly-out step
    closest = torch.full((len(es),), math.inf, dtype=torch.float64)

    def track():
        d = (sim.intruders[..., [I.x, I.y]] - sim.state[:, None, [S.own_x, S.own_y]]).double().norm(dim=-1)
        live = sim.intruders[..., I.arrived] == 0
        return torch.minimum(closest, torch.where(live, d, math.inf).min(1).values)

    first_offset = torch.full((len(es),), math.nan)
    flipped = torch.zeros(len(es), dtype=torch.bool)
    mirror0 = sim.state[:, S.mirror].clone()
    while bool(sim.connected.any()):
        stepped = sim.connected.clone()
        flipped |= stepped & (sim.state[:, S.mirror] != mirror0)
        sim.step(act)
        closest = track()
        # the offset is held in the world even where the most urgent intruder changed sides
        off = sim.state[:, S.offset_deg]
        first_offset = torch.where(stepped & first_offset.isnan(), off, first_offset)
        assert torch.equal(off[stepped], first_offset[stepped])
        act = resolver(sim)
    for _ in range(400):
        sim.flyout(max_steps=1)
        closest = track()
    assert sim.intruders.shape[1] == k and bool(flipped.any())
    assert (closest[feasible_exists] > R_NMAC).all()
    assert ex.deconflicted[feasible_exists.numpy()].all()


def test_optimal_with_two_intruders_is_never_worse_than_exhaustive():
    es = evalsets.multi_k2(4)
    ex = evaluate.run(baselines.make("exhaustive"), es)
    op = evaluate.run(baselines.make("optimal"), es)
    assert op.deconflicted[ex.deconflicted].all()
    both = ex.deconflicted & op.deconflicted
    assert both.any()
    # float32 energy over 10x as many steps (tests/test_baselines_optimal.py): 1 J + 1 %
    assert np.all(op.delta_e_j[both] <= ex.delta_e_j[both] * 1.01 + 1.0)


def test_multi_sets_carry_k_and_fresh_seeds():
    seeds = {evalsets.get(n, 2).scenarios.seed for n in evalsets.SETS}
    assert len(seeds) == len(evalsets.SETS) and seeds <= set(evalsets.RESERVED_SEEDS)
    for name, k in zip(evalsets.MULTI_NAMES, (2, 4, 8)):
        es = evalsets.get(name, 3)
        assert es.sim_config.n_intruders == k == es.scenarios.n_intruders and es.sim_config.obs_dim == 10
    # intruder 0 and the ownship are the paper family
    assert np.array_equal(evalsets.multi_k2(5).scenarios.table[:, :16],
                          fe3lite.generate("paper", 5, seed=evalsets.MULTI_SEEDS["multi_k2"],
                                           params={"side": "both"}).table)


def test_ddqn_refuses_a_simulator_whose_observation_it_cannot_read(tmp_path):
    from rl.policy import CheckpointError, build_qnet, save_checkpoint

    path = tmp_path / "pairwise.pt"                     # a pairwise network: 10 features
    save_checkpoint(path, build_qnet(10, 91, (8,)), {"obs_dim": 10, "n_actions": 91, "hidden": [8],
                                                      "activation": "leaky_relu"})
    res = baselines.make("ddqn", checkpoint=path)
    cfg = SimConfig(n_intruders=3, obs_intruders=2)
    with pytest.raises(CheckpointError, match=r"reads 10 observation features \(SimConfig obs_ownship=False, "
                                              r"obs_intruders=0\), the simulator gives 26 \(obs_ownship=False, "
                                              r"obs_intruders=2\)"):
        res(fe3lite.Simulator(2, cfg))
    # the configuration it is flown in observes what it was trained on
    assert res.sim_config_for(cfg) == cfg.replace(obs_intruders=0)
    assert res.sim_config_for(evalsets.multi_k4(2).sim_config).obs_dim == 10
