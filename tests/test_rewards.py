"""Named rewards: the registry, the config plumbing, and the ``energy`` reward's closed form
(its step terms telescope to -dE_t / E0 on a scripted episode; an NMAC costs more than any
manoeuvre)."""

import numpy as np
import pytest
import torch

import fe3lite
from fe3lite.config import REWARDS, ConfigError, RewardConfig, SimConfig, from_dict, to_dict
from fe3lite.layout import F, S
from rl.config import TrainConfig, apply_overrides, preset


def test_paper_reward_is_table_3():
    r = RewardConfig.named("paper")
    assert (r.w_energy, r.w_progress, r.terminal_base, r.w_late, r.late_threshold_s, r.w_extra_energy, r.w_nmac,
            r.energy_unit_j, r.distance_unit_m, r.w_energy_to_go) == (
        -0.002, 0.001, 0.75, -0.5, 60.0, -0.001, 0.0, 1000.0, 1.0, 0.0)
    km = RewardConfig.named("paper-km")
    assert km.distance_unit_m == 1000.0 and km.w_nmac == -1.0 and km.w_energy_to_go == 0.0


def test_default_reward_is_energy_and_names_round_trip():
    assert RewardConfig() == RewardConfig.named("energy") and SimConfig().reward.name == "energy"
    for name in REWARDS:
        r = RewardConfig.named(name)
        assert r.matches_name() and from_dict(RewardConfig, to_dict(r)) == r
    assert not RewardConfig.named("energy", w_nmac=-3.0).matches_name()
    with pytest.raises(ConfigError, match="reward 'nope' is unknown"):
        RewardConfig.named("nope")
    with pytest.raises(ConfigError, match="RewardConfig.name"):
        RewardConfig(name="nope")
    # a reward dict written before names existed keeps its weights and has no energy-to-go term
    old = {k: v for k, v in to_dict(RewardConfig.named("paper")).items() if k not in ("name", "w_energy_to_go")}
    assert from_dict(RewardConfig, old) == RewardConfig(**{**REWARDS["paper"], "name": "custom"})


def test_presets_and_overrides_select_rewards_by_name():
    assert preset("paper").sim.reward == RewardConfig.named("paper")
    assert TrainConfig() == preset("paper")                 # the defaults are the paper preset, reward included
    assert preset("tiny").sim.reward == preset("default").sim.reward == RewardConfig.named("energy")
    assert preset("quick").sim.reward == RewardConfig.named("paper-km")
    cfg = apply_overrides(preset("paper"), ["sim.reward=energy", "sim.reward.w_nmac=-20"])
    assert cfg.sim.reward == RewardConfig.named("energy", w_nmac=-20.0)
    with pytest.raises(ConfigError, match="sim.reward.*unknown"):
        apply_overrides(preset("paper"), ["sim.reward=bogus"])


def _scripted(reward, actions, seed=3):
    """Fly one paper scenario with the scripted action list (the last repeated); per step the
    reward, the ownship energy and position, and the cruise-power energy of the direct leg."""
    sim = fe3lite.Simulator(1, SimConfig(reward=reward))
    sim.reset(fe3lite.generate("paper", 1, seed=seed))
    st = sim.state[0]
    p, va = float(st[S.own_power_w]), float(st[S.own_airspeed])

    def to_go():        # no wind: cruise power x straight distance / airspeed
        return p * float(np.hypot(float(st[S.own_xd] - st[S.own_x]), float(st[S.own_yd] - st[S.own_y]))) / va

    rows = [(0.0, float(st[S.own_energy_j]), to_go())]
    k = 0
    while bool(sim.connected[0]):
        a = actions[min(k, len(actions) - 1)]
        sim.step(torch.tensor([a]))
        rows.append((float(sim.reward[0]), float(st[S.own_energy_j]), to_go()))
        k += 1
    return sim, np.array(rows, dtype=np.float64)


def test_energy_reward_step_terms_telescope_to_minus_delta_e():
    """Scripted: 20 deg right for 25 s, then back on the route course until resolved."""
    rc = RewardConfig.named("energy")
    sim, rows = _scripted(rc, [65] * 25 + [45])
    assert bool(sim.flags[0, F.resolved]) and not bool(sim.flags[0, F.nmac])
    e0 = rc.energy_unit_j
    # each step by hand: -(energy flown + change of the energy to go) / E0
    by_hand = -(np.diff(rows[:, 1]) + np.diff(rows[:, 2])) / e0
    np.testing.assert_allclose(rows[1:, 0], by_hand, rtol=1e-4, atol=2e-4)
    # summed: -(dE_t at termination - dE_t at connection) / E0, and dE_t at connection is ~0
    de_t = float(sim.state[0, S.extra_energy_j])
    assert de_t > 50.0
    assert rows[1:, 0].sum() == pytest.approx(-de_t / e0, rel=2e-3, abs=2e-3)
    # the whole flight's measured extra energy after the fly-out is the same up to the last turn
    sim.flyout()
    measured = float(sim.state[0, S.own_energy_j] - sim.state[0, S.route_energy_j])
    assert measured == pytest.approx(de_t, rel=0.01, abs=1.0)


def test_energy_reward_nmac_costs_more_than_the_largest_turn():
    rc = RewardConfig.named("energy")
    sim, hold = _scripted(rc, [45])
    assert bool(sim.flags[0, F.nmac])
    _, big = _scripted(rc, [90])                 # 45 deg right held until resolved
    assert hold[1:, 0].sum() < big[1:, 0].sum() < 0.0
    assert hold[-1, 0] == pytest.approx(rc.w_nmac, abs=0.5)       # the NMAC step: the penalty
    assert -big[1:, 0].sum() < -rc.w_nmac / 5
