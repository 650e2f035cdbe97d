"""TorchRL environment: specs, reward terms by hand, mirroring of actions, epoch schedule."""

import math

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import fe3lite
from fe3lite.config import RewardConfig, SimConfig
from fe3lite.layout import F, Phase, S
from rl.env import Fe3liteEnv


@pytest.fixture(scope="module")
def paper8():
    return fe3lite.generate("paper", 8, seed=5)


@pytest.mark.parametrize("schedule", ["cycle", "epoch"])
def test_check_env_specs(paper8, schedule):
    env = Fe3liteEnv(fe3lite.Simulator(4), paper8, schedule=schedule)
    if schedule == "epoch":
        env.start_epoch()
    check_env_specs(env)


def test_reward_terms_by_hand_on_a_scripted_episode(paper8):
    """Step reward w1*dE_s[kJ] + w2*dd_OD[m]; terminal 0.75 + w3*[t_c<60] + w4*dE_t[kJ] (+ w_nmac)."""
    rc = RewardConfig.named("paper", w_nmac=-0.7)
    cfg = SimConfig(reward=rc)
    sim = fe3lite.Simulator(1, cfg)
    env = Fe3liteEnv(sim, paper8.select([0]), schedule="cycle")
    td = env.reset()
    p_straight = float(sim.state[0, S.own_power_w])
    dest = np.array([float(sim.state[0, S.own_xd]), float(sim.state[0, S.own_yd])])
    total = 0.0
    for k in range(400):
        pos0 = np.array([float(sim.state[0, S.own_x]), float(sim.state[0, S.own_y])])
        energy0 = float(sim.state[0, S.own_energy_j])
        td["action"] = torch.tensor([15 if k < 40 else 45])      # 30 deg left for 40 s, then the route course
        out = env.step(td)["next"]
        pos1 = np.array([float(sim.state[0, S.own_x]), float(sim.state[0, S.own_y])])
        de = float(sim.state[0, S.own_energy_j]) - energy0
        assert de == pytest.approx(p_straight * 1.0, rel=1e-5)             # no turn load: P * 1 s
        dd = np.linalg.norm(dest - pos0) - np.linalg.norm(dest - pos1)
        expect = rc.w_energy * de / 1000.0 + rc.w_progress * dd
        term = bool(out["terminated"])
        if term:
            tc = float(sim.state[0, S.end_tc_s])
            nmac = bool(sim.flags[0, F.nmac])
            # dE_t: flown energy + direct leg to destination at the straight-flight power - route energy
            direct_t = np.linalg.norm(dest - pos1) / float(sim.state[0, S.own_airspeed])
            de_t = float(sim.state[0, S.own_energy_j]) + p_straight * direct_t - float(sim.state[0, S.route_energy_j])
            assert float(sim.state[0, S.extra_energy_j]) == pytest.approx(de_t, rel=1e-4, abs=0.5)
            expect += rc.terminal_base + rc.w_late * (tc < 60) + rc.w_extra_energy * de_t / 1000.0 + rc.w_nmac * nmac
        assert float(out["reward"]) == pytest.approx(expect, rel=1e-4, abs=2e-5)
        total += float(out["reward"])
        if bool(out["done"]):
            break
        td = out.clone()
    assert term and bool(sim.flags[0, F.resolved]), "the scripted left turn should resolve the conflict"
    assert 0.0 < float(sim.state[0, S.extra_energy_j]) < 5000.0


def test_late_and_nmac_terminal_terms():
    """Holding the route into the intruder ends in an NMAC with t_c = 0: the w3 and w_nmac terms apply."""
    rc = RewardConfig.named("paper", w_nmac=-2.0)
    sim = fe3lite.Simulator(1, SimConfig(reward=rc))
    env = Fe3liteEnv(sim, fe3lite.generate("paper", 1, seed=9), schedule="cycle")
    td = env.reset()
    while True:
        td["action"] = torch.tensor([45])
        out = env.step(td)["next"]
        if bool(out["done"]):
            break
        td = out.clone()
    assert bool(sim.flags[0, F.nmac]) and bool(out["terminated"]) and not bool(out["truncated"])
    assert float(sim.state[0, S.end_tc_s]) == 0.0
    de_t = float(sim.state[0, S.extra_energy_j])
    step = rc.w_energy * float(sim.state[0, S.step_energy_j]) / 1000 + rc.w_progress * float(sim.state[0, S.step_progress_m])
    expect = step + rc.terminal_base + rc.w_late + rc.w_extra_energy * de_t / 1000 + rc.w_nmac
    assert float(out["reward"]) == pytest.approx(expect, abs=1e-5)


def test_left_encounters_mirror_actions():
    """A left encounter executes the negated offset, and its observations equal its right twin's."""
    right = fe3lite.generate("paper", 3, seed=4, params={"side": "right"})
    left = fe3lite.generate("paper", 3, seed=4, params={"side": "left"})
    sims = [fe3lite.Simulator(3), fe3lite.Simulator(3)]
    envs = [Fe3liteEnv(sims[0], right), Fe3liteEnv(sims[1], left)]
    tds = [e.reset() for e in envs]
    torch.testing.assert_close(tds[0]["observation"], tds[1]["observation"], rtol=0, atol=0)
    for k in (10, 80, 30):
        outs = []
        for e, td in zip(envs, tds):
            td["action"] = torch.full((3,), k)
            outs.append(e.step(td)["next"])
        assert torch.all(sims[1].state[:, S.offset_deg] == -(k - 45)) and torch.all(sims[0].state[:, S.offset_deg] == k - 45)
        torch.testing.assert_close(outs[0]["observation"], outs[1]["observation"], rtol=0, atol=0)
        torch.testing.assert_close(outs[0]["reward"], outs[1]["reward"], rtol=0, atol=0)
        torch.testing.assert_close(sims[0].state[:, S.own_x], -sims[1].state[:, S.own_x], rtol=0, atol=0)
        tds = [o.clone() for o in outs]


def test_epoch_schedule_runs_each_scenario_once_and_idles(paper8):
    sim = fe3lite.Simulator(3)
    env = Fe3liteEnv(sim, paper8, schedule="epoch")
    env.start_epoch()
    td = env.reset()
    seen = set(td["scenario"].tolist())
    valid_steps = 0
    for _ in range(2000):
        td["action"] = torch.randint(0, 91, (3,))
        out, td = env.step_and_maybe_reset(td)
        valid_steps += int(out["next", "valid"].sum())
        seen |= set(td["scenario"].tolist())
        if env.epoch_finished():
            break
    assert env.epoch_finished()
    seen.discard(-1)
    assert seen == set(range(8))
    res = env.epoch_results()
    assert np.all(res["phase"] == Phase.ENDED)
    assert int(res["steps"].sum()) == valid_steps       # every valid transition belongs to one episode
    assert np.all(res["resolved"] | res["nmac"] | res["truncated"])


def test_never_detected_scenarios_are_reported_not_trained_on():
    sc = fe3lite.generate("paper", 4, seed=1, params={"altitude_offset_m": [200.0, 200.0]})
    env = Fe3liteEnv(fe3lite.Simulator(2), sc, schedule="epoch")
    env.start_epoch()
    td = env.reset()
    for _ in range(5):
        td["action"] = torch.zeros(2, dtype=torch.int64)
        out, td = env.step_and_maybe_reset(td)
        assert not bool(out["next", "valid"].any())
    assert env.never_detected == 4 and env.epoch_finished()


def test_bad_inputs_are_refused(paper8):
    with pytest.raises(ValueError, match="schedule"):
        Fe3liteEnv(fe3lite.Simulator(2), paper8, schedule="sometimes")
    env = Fe3liteEnv(fe3lite.Simulator(2), paper8)
    td = env.reset()
    td["action"] = torch.tensor([3, 91])
    with pytest.raises(ValueError, match=r"action\[1\] = 91 is out of range"):
        env.step(td)
    with pytest.raises(RuntimeError, match="schedule='epoch'"):
        env.start_epoch()
    bad = paper8.table.copy()
    bad[0, 4] = math.nan
    with pytest.raises(fe3lite.ScenarioError, match="own_airspeed"):
        Fe3liteEnv(fe3lite.Simulator(2), torch.tensor(bad))
