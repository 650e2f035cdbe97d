"""The TorchRL env, the Gymnasium envs and training with K > 1 intruders per scenario."""

import warnings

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


# ------------------------------------------------------------------ Gymnasium ---------
def test_gymnasium_env_checker_passes_at_k4():
    import gymnasium
    from gymnasium.utils.env_checker import check_env

    from rl.gym_env import MULTI_ENV_ID, Fe3liteGymEnv

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = Fe3liteGymEnv(config=CFG, generator="multi")
        assert env.observation_space.shape == (26,)
        check_env(env, skip_render_check=True)
        # the registered id: K = 4, two neighbours observed; through the registry check_env also
        # checks determinism
        made = gymnasium.make(MULTI_ENV_ID)
        assert made.unwrapped.config.n_intruders == 4 and made.observation_space.shape == (26,)
        check_env(made.unwrapped, skip_render_check=True)
    assert [str(w.message) for w in caught if "gymnasium" in w.filename] == []
    obs, info = made.reset(seed=3)
    assert obs.shape == (26,) and obs[10] == 1.0          # the first neighbour block is filled


def test_gymnasium_vector_env_at_k4_matches_the_simulator(multi8):
    from rl.gym_env import Fe3liteVectorEnv

    envs = Fe3liteVectorEnv(3, multi8, config=CFG)
    assert envs.single_observation_space.shape == (26,) and envs.observation_space.shape == (3, 26)
    obs, info = envs.reset(seed=0)
    sim = fe3lite.Simulator(3, CFG)
    sim.reset(multi8.select([0, 1, 2]))
    assert np.array_equal(obs, sim.obs.numpy())
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.integers(0, 91, 3)
        obs, reward, term, trunc, info = envs.step(a)
        if np.any(term | trunc):
            break
        sim.step(torch.from_numpy(a))
        assert np.array_equal(obs, sim.obs.numpy())
        assert np.array_equal(reward, sim.reward.numpy().astype(np.float64))


def test_gymnasium_env_infers_and_checks_the_number_of_intruders(multi8):
    from rl.gym_env import Fe3liteGymEnv, obs_to_si

    # config None: SimConfig() with the scenarios' K (observation: the primary's 10 features)
    assert Fe3liteGymEnv(multi8).config.n_intruders == 4
    assert Fe3liteGymEnv(generator="multi", params={"n_intruders": 3}).config.n_intruders == 3
    with pytest.raises(ValueError, match=r"4 intruder\(s\) per scenario, config.n_intruders=1"):
        Fe3liteGymEnv(multi8, config=SimConfig())
    with pytest.raises(ValueError, match=r"params.n_intruders=3 does not match config.n_intruders=4"):
        Fe3liteGymEnv(config=CFG, generator="multi", params={"n_intruders": 3})
    with pytest.raises(ValueError, match=r"generator='paper' makes pairwise scenarios, config.n_intruders=4"):
        Fe3liteGymEnv(config=CFG)
    with pytest.raises(ValueError, match=r"render_mode='rgb_array' draws one intruder"):
        Fe3liteGymEnv(config=CFG, generator="multi", render_mode="rgb_array")
    # obs_to_si: the neighbour blocks in SI units, with the config's width
    env = Fe3liteGymEnv(config=CFG, generator="multi")
    obs, info = env.reset(seed=1)
    si = obs_to_si(obs, CFG)
    assert si[1] == pytest.approx(info["time_to_conflict_s"], abs=0.05)
    assert si[10] == 1.0 and 0 <= si[11] <= 180            # present, its time to conflict
    with pytest.raises(ValueError, match=r"expected \(\.\.\., 26 \(SimConfig.obs_intruders=2\)\)"):
        obs_to_si(obs[:18], CFG)
