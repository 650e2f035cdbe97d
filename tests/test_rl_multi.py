"""The TorchRL env, the Gymnasium envs and training with K > 1 intruders per scenario."""

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import fe3lite
from fe3lite.config import SimConfig
from fe3lite.scenarios import ScenarioError
from rl.env import Fe3liteEnv

K, OBS_K = 4, 2
CFG = SimConfig(n_intruders=K, obs_intruders=OBS_K)


@pytest.fixture(scope="module")
def multi8():
    return fe3lite.generate("multi", 8, seed=5, params={"n_intruders": K})


@pytest.mark.parametrize("schedule", ["cycle", "epoch"])
def test_torchrl_env_specs_at_k4(multi8, schedule):
    env = Fe3liteEnv(fe3lite.Simulator(4, CFG), multi8, schedule=schedule)
    assert env.observation_spec["observation"].shape == (4, CFG.obs_dim) == (4, 26)
    if schedule == "epoch":
        env.start_epoch()
    check_env_specs(env)


def test_torchrl_rollout_at_k4_sees_the_neighbours(multi8):
    sim = fe3lite.Simulator(4, CFG)
    env = Fe3liteEnv(sim, multi8, schedule="cycle")
    td = env.rollout(30, break_when_any_done=False)
    obs = td["next", "observation"]
    assert obs.shape == (4, 30, 26)
    assert torch.isfinite(obs).all() and (obs.abs() <= 1).all()
    # the neighbour blocks are filled (present = +1) for some rows: K = 4 intruders, 2 observed
    present = obs[..., 10::8]
    assert present.shape[-1] == OBS_K and (present == 1).any()


def test_torchrl_env_refuses_a_table_of_another_k(multi8):
    pairwise = fe3lite.generate("paper", 8, seed=5)
    with pytest.raises(ScenarioError, match=r"1 intruder\(s\).*n_intruders=4"):
        Fe3liteEnv(fe3lite.Simulator(4, CFG), pairwise)
    with pytest.raises(ScenarioError, match=r"4 intruder\(s\).*n_intruders=1"):
        Fe3liteEnv(fe3lite.Simulator(4), multi8)
    with pytest.raises(ScenarioError, match=r"shape \(N, 34\) for n_intruders=4"):
        Fe3liteEnv(fe3lite.Simulator(4, CFG), pairwise.tensor())
    # a raw tensor of the right width is accepted
    Fe3liteEnv(fe3lite.Simulator(4, CFG), multi8.tensor())
