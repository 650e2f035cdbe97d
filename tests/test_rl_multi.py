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
    # obs_to_si: the neighbour blocks in SI units, with the config's width
    env = Fe3liteGymEnv(config=CFG, generator="multi")
    obs, info = env.reset(seed=1)
    si = obs_to_si(obs, CFG)
    assert si[1] == pytest.approx(info["time_to_conflict_s"], abs=0.05)
    assert si[10] == 1.0 and 0 <= si[11] <= 180            # present, its time to conflict
    with pytest.raises(ValueError, match=r"expected \(\.\.\., 26 \(SimConfig.obs_ownship=False, obs_intruders=2\)\)"):
        obs_to_si(obs[:18], CFG)


# ------------------------------------------------------------------ training ----------


@pytest.fixture(scope="module")
def multi_run(tmp_path_factory):
    """One epoch of the tiny preset on the multi family, K = 4, two neighbours observed."""
    from rl.config import preset
    from rl.train import Trainer

    out = tmp_path_factory.mktemp("multi_run")
    cfg = preset("tiny", epochs=1, generator="multi", generator_params={"time_offset_s": [-10, 10]},
                 log_tracks=False, sim=CFG)
    trainer = Trainer(cfg, out, progress=False)
    final = trainer.run()
    return out, trainer, final


def test_training_on_the_multi_family_writes_a_checkpoint_that_flies_k4(multi_run):
    import baselines
    from fe3lite import rollout
    from rl.policy import read_checkpoint

    out, trainer, final = multi_run
    assert trainer.env.table.shape[1] == CFG.scenario_columns == 34
    assert trainer.train_set.n_intruders == trainer.val_set.n_intruders == K
    assert trainer.val_set.generator == "multi" and trainer.val_set.params["time_offset_s"] == [-10.0, 10.0]
    assert trainer.qnet[0].in_features == 26
    assert final["epochs"] == 1 and final["connected"] == 4
    ck = read_checkpoint(out / "checkpoints" / "last.pt")
    assert ck["net"]["obs_dim"] == 26
    assert (ck["run_config"]["sim"]["n_intruders"], ck["run_config"]["sim"]["obs_intruders"]) == (K, OBS_K)
    agent = baselines.make("ddqn", checkpoint=out / "checkpoints" / "best.pt")
    scen = fe3lite.generate("multi", 6, seed=11, params={"n_intruders": K})
    outcomes = rollout.run(fe3lite.Simulator(6, CFG), scen, agent, flyout=False)
    connected = outcomes["phase"] != fe3lite.Phase.NO_CONFLICT
    assert connected.sum() == 6 and np.all((outcomes["terminated"] | outcomes["truncated"])[connected] == 1)
    assert np.all(outcomes["steps"] > 0)


def test_a_checkpoint_refuses_a_simulator_of_another_observation_width(multi_run, tmp_path):
    import baselines
    from fe3lite import rollout
    from rl.policy import CheckpointError, build_qnet, save_checkpoint

    out, _, _ = multi_run
    scen = fe3lite.generate("multi", 2, seed=11, params={"n_intruders": K})
    path = tmp_path / "pairwise.pt"                     # obs_dim 10
    save_checkpoint(path, build_qnet(10, 91, (8,)), {"obs_dim": 10, "n_actions": 91, "hidden": [8],
                                                      "activation": "leaky_relu"})
    pairwise = baselines.make("ddqn", checkpoint=path)
    with pytest.raises(CheckpointError, match=r"pairwise.pt: the network reads 10 observation features "
                                              r"\(SimConfig obs_ownship=False, obs_intruders=0\), the simulator gives "
                                              r"26 \(obs_ownship=False, obs_intruders=2\): fly it with "
                                              r"SimConfig\(obs_ownship=False, obs_intruders=0\)"):
        rollout.run(fe3lite.Simulator(2, CFG), scen, pairwise)
    # with obs_intruders=0 it sees the most urgent intruder's 10 features and flies K = 4
    rollout.run(fe3lite.Simulator(2, CFG.replace(obs_intruders=0)), scen, pairwise, flyout=False)
    multi = baselines.make("ddqn", checkpoint=out / "checkpoints" / "last.pt")
    with pytest.raises(CheckpointError, match=r"reads 26 observation features .* gives 10"):
        rollout.run(fe3lite.Simulator(2), fe3lite.generate("paper", 2, seed=1), multi)


def test_evaluate_cli_flies_a_multi_checkpoint_on_its_family(multi_run, tmp_path, capsys):
    import json

    from fe3lite_cli import evaluate

    out, _, _ = multi_run
    res = tmp_path / "eval.json"
    rc = evaluate.main([str(out / "checkpoints" / "last.pt"), "--count", "3", "--seed", "7", "--out", str(res),
                        "--no-log", "--no-progress", "--json"])
    assert rc == 0, capsys.readouterr().err
    doc = json.loads(res.read_text())
    assert doc["metrics"]["connected"] == 3 and doc["generator"] == "multi"
    # a pairwise set is refused: the network observes 2 neighbours
    pw = tmp_path / "pw.json"
    fe3lite.generate("paper", 3, seed=1).save(pw)
    rc = evaluate.main([str(out / "checkpoints" / "last.pt"), "--scenarios", str(pw), "--out", str(res), "--no-log",
                        "--no-progress"])
    assert rc == 2 and "needs sets of more than 2 intruders" in capsys.readouterr().err


@pytest.mark.parametrize("overrides, message", [
    (dict(sim=CFG), "TrainConfig.generator='paper' is invalid: must be 'multi' when sim.n_intruders > 1"),
    (dict(generator="dense"), "TrainConfig.generator='dense' is invalid: must be 'paper' or 'multi'"),
    (dict(generator_params={"time_offset_s": [-1, 1]}), "TrainConfig.generator_params=.* must be {} with "
                                                        "generator='paper'"),
    (dict(generator="multi", sim=CFG, generator_params={"n_intruders": 3}), "without 'n_intruders'"),
    (dict(generator="multi", sim=CFG, generator_params={"intruder_side": "up"}),
     "TrainConfig.generator_params: params.intruder_side='up' is invalid"),
    (dict(generator="multi", sim=CFG, train_scenarios=8, demo_scenarios=4),
     "TrainConfig.demo_scenarios=4 is invalid: must be 0 with generator='multi'"),
])
def test_bad_multi_training_configs_are_refused(overrides, message):
    from fe3lite.config import ConfigError
    from rl.config import preset

    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        preset("tiny", **overrides)


def test_multi_quick_preset_and_overrides():
    import json

    from rl.config import TrainConfig, apply_overrides, preset

    c = preset("multi-quick")
    assert (c.generator, c.sim.n_intruders, c.sim.obs_intruders, c.sim.obs_dim) == ("multi", 4, 2, 26)
    assert TrainConfig.from_dict(c.to_dict()) == c
    t = preset("tiny", generator="multi", sim=CFG, generator_params={"time_offset_s": (-10, 10)})
    assert t.generator_params == {"time_offset_s": [-10, 10]}                 # the JSON form
    assert TrainConfig.from_dict(json.loads(json.dumps(t.to_dict()))) == t    # as read back from config.json
    c8 = apply_overrides(preset("quick"), ["generator=multi", "sim.n_intruders=8", "sim.obs_intruders=3",
                                           'generator_params={"crossing_distance_m": [1000, 5000]}'])
    assert (c8.sim.n_intruders, c8.sim.obs_dim, c8.generator_params) == (8, 34, {"crossing_distance_m": [1000, 5000]})


def test_mixed_pool_of_the_multi_family():
    from rl.pools import MIXED_PARTS, training_pool

    pool = training_pool(8, 1, "mixed", "both", "multi", {"time_offset_s": [-5, 5]}, 3)
    assert (len(pool), pool.n_intruders, pool.generator) == (8, 3, "multi")
    assert [p["paper"] for p in pool.params["mixed"]] == [dict(p) for p in MIXED_PARTS]
    # intruder 0 and the ownship are the paper pool's (the pairwise part of each multi scenario)
    paper = training_pool(8, 1, "mixed", "both")
    assert np.array_equal(pool.table[:, :16], paper.table)
