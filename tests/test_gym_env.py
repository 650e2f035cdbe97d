"""Gymnasium adapters (rl/gym_env.py): API conformance, agreement with the bare simulator,
NEXT_STEP auto-reset, determinism, errors, a short Stable-Baselines3 run and the docs' loop."""

import importlib.util
import pathlib
import re
import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import fe3lite
from fe3lite.layout import SCENARIO, obs_markdown
from rl.gym_env import (ENV_ID, STEP_INFO, Fe3liteGymEnv, Fe3liteVectorEnv, obs_to_si, register)

DOCS = pathlib.Path(__file__).resolve().parents[1] / "docs" / "gymnasium.md"
HAS_SB3 = importlib.util.find_spec("stable_baselines3") is not None


def _oracle_episode(table_row, actions, config=None):
    """Fly one scenario row in a bare Simulator with the given actions: (obs list, rewards, flags)."""
    sim = fe3lite.Simulator(batch_size=1, config=config)
    sim.reset(torch.tensor(table_row[None], dtype=torch.float32))
    obs, rewards, ends = [sim.obs[0].clone().numpy()], [], []
    for a in actions:
        sim.step(torch.tensor([int(a)]))
        obs.append(sim.obs[0].clone().numpy())
        rewards.append(float(sim.reward[0]))
        ends.append((bool(sim.terminated[0]), bool(sim.truncated[0])))
    return obs, rewards, ends


def _set_with_no_conflict_row(n=4, row=1):
    """A fixed set whose row ``row`` never conflicts: the intruder flies 200 m higher."""
    s = fe3lite.generate("paper", n, seed=5)
    table = s.table.copy()
    table[row, SCENARIO.index("intr_alt")] += 200.0
    return fe3lite.ScenarioSet(table, s.labels, s.generator, s.params, s.seed)


# ------------------------------------------------------------------ single env --------
def test_check_env_passes_on_single_env():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(Fe3liteGymEnv(), skip_render_check=True)
        # through the registry the env has a spec, which turns on check_env's determinism checks
        env = gymnasium.make(ENV_ID, config=fe3lite.SimConfig())
        assert isinstance(env.unwrapped, Fe3liteGymEnv)
        check_env(env.unwrapped)
    gym_warnings = [str(w.message) for w in caught if "gymnasium" in w.filename]
    assert gym_warnings == []


def test_spaces_are_built_from_the_layout():
    env = Fe3liteGymEnv()
    assert env.observation_space.shape == (len(fe3lite.OBS),) == (10,)
    assert env.observation_space.dtype == np.float32
    assert np.all(env.observation_space.low == -1) and np.all(env.observation_space.high == 1)
    assert env.action_space.n == 91
    assert Fe3liteGymEnv(config=fe3lite.SimConfig(max_offset_deg=30, offset_step_deg=2)).action_space.n == 31
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs in env.observation_space
    si = obs_to_si(obs)
    o = fe3lite.OBS.idx
    assert si[o.time_to_conflict] == pytest.approx(info["time_to_conflict_s"], abs=0.05)
    assert si[o.sim_time] == pytest.approx(info["sim_time_s"], abs=0.05)
    assert 0 < info["time_to_conflict_s"] <= 180
    assert info["side"] == 1 and 20 <= info["relative_heading_deg"] <= 160


def test_single_env_episodes_match_the_simulator_and_the_generator():
    """Seeded with s, episode k plays scenario k of generate("paper", ..., seed=s); observations,
    rewards and flags are the simulator's, bit for bit."""
    env = Fe3liteGymEnv()
    rng = np.random.default_rng(1)
    table = fe3lite.generate("paper", 2, seed=3).table
    for k in range(2):
        obs, info = env.reset(seed=3) if k == 0 else env.reset()
        assert info["scenario_index"] == k and info["scenario_seed"] == 3
        actions = []
        got_obs, got_rewards, got_ends = [obs], [], []
        done = False
        while not done:
            a = int(rng.integers(0, 91))
            actions.append(a)
            obs, r, term, trunc, info = env.step(a)
            assert isinstance(r, float) and isinstance(term, bool) and isinstance(trunc, bool)
            got_obs.append(obs)
            got_rewards.append(r)
            got_ends.append((term, trunc))
            done = term or trunc
        want_obs, want_rewards, want_ends = _oracle_episode(table[k], actions)
        np.testing.assert_array_equal(np.stack(got_obs), np.stack(want_obs))
        assert got_rewards == want_rewards
        assert got_ends == want_ends
        assert info["resolved"] or info["nmac"] or got_ends[-1][1]


def test_terminated_and_truncated_are_separate_and_the_final_obs_is_kept():
    # holding the route flies into the intruder: terminated by an NMAC
    env = Fe3liteGymEnv()
    env.reset(seed=0)
    prev = None
    while True:
        obs, r, term, trunc, info = env.step(45)
        if term or trunc:
            break
        prev = obs
    assert term and not trunc and info["nmac"] and not info["resolved"]
    assert info["time_to_conflict_s"] < 60 and info["extra_energy_j"] != 0.0
    assert not np.array_equal(obs, prev)     # the final observation, not the one before
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(45)
    # a 5 s agent time limit: truncated after exactly 5 decision steps, not terminated
    env = Fe3liteGymEnv(config=fe3lite.SimConfig(agent_time_limit_s=5.0))
    env.reset(seed=0)
    ends = [env.step(45)[2:4] for _ in range(5)]
    assert ends == [(False, False)] * 4 + [(False, True)]


def test_fixed_set_is_cycled_and_no_conflict_scenarios_are_skipped():
    s = _set_with_no_conflict_row(4, row=1)
    env = Fe3liteGymEnv(s)
    seen = []
    for k in range(4):
        obs, info = env.reset(seed=0) if k == 0 else env.reset()
        seen.append((info["scenario_index"], info["skipped_no_conflict"]))
    assert seen == [(0, 0), (2, 1), (3, 0), (0, 0)]
    sim = fe3lite.Simulator(batch_size=1)
    sim.reset(s.select([0]))
    np.testing.assert_array_equal(obs, sim.obs[0].numpy())
    _, info = env.reset(options={"index": 3})
    assert info["scenario_index"] == 3
    _, info = env.reset(options={"index": 1})
    assert (info["scenario_index"], info["skipped_no_conflict"]) == (2, 1)
    _, info = env.reset(seed=0)
    assert info["scenario_index"] == 0          # a seed restarts the cycle


def test_streams_without_any_conflict_raise_a_clear_error():
    s = fe3lite.generate("paper", 3, seed=0)
    table = s.table.copy()
    table[:, SCENARIO.index("intr_alt")] += 200.0
    never = fe3lite.ScenarioSet(table, s.labels, s.generator, s.params, s.seed)
    with pytest.raises(RuntimeError, match="every scenario of the fixed set .* no detected conflict"):
        Fe3liteGymEnv(never).reset(seed=0)
    env = Fe3liteGymEnv(params={"altitude_offset_m": [200.0, 200.0]}, max_no_conflict_skips=3)
    with pytest.raises(RuntimeError, match="3 consecutive scenarios .* altitude_offset_m"):
        env.reset(seed=0)


def test_bad_actions_and_arguments_raise_clear_errors():
    env = Fe3liteGymEnv()
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(0)
    env.reset(seed=0)
    for bad in (91, -1):
        with pytest.raises(ValueError, match=r"action=-?\d+ is invalid: must be an integer action index in 0\.\.90"):
            env.step(bad)
    for bad in (3.0, "3", True, None, torch.tensor(3)):
        with pytest.raises(TypeError, match=r"0\.\.90"):
            env.step(bad)
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        env.step(np.array([1, 2]))
    assert not (env.step(np.int64(45))[2] or env.step(np.array(45))[2])   # NumPy integers are fine
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['indx'\]; allowed: \['index'\]"):
        env.reset(options={"indx": 0})
    with pytest.raises(ValueError, match=r"options\['index'\]=7 is invalid: must be an int in 0\.\.3"):
        Fe3liteGymEnv(fe3lite.generate("paper", 4, seed=0)).reset(options={"index": 7})
    with pytest.raises(ValueError, match=r"seed=-1 is invalid: must be None or an int in \[0, 2\*\*63\)"):
        env.reset(seed=-1)
    with pytest.raises(TypeError, match="seed=1.5 is invalid"):
        env.reset(seed=1.5)
    with pytest.raises(fe3lite.ScenarioError, match="params.side='up'"):
        Fe3liteGymEnv(params={"side": "up"})
    with pytest.raises(ValueError, match="params: only used to generate"):
        Fe3liteGymEnv(fe3lite.generate("paper", 2, seed=0), params={"side": "left"})
    with pytest.raises(TypeError, match="config: expected a fe3lite.SimConfig"):
        Fe3liteGymEnv(config={"agent_time_limit_s": 5})
    with pytest.raises(ValueError, match="render_mode='human' is invalid"):
        Fe3liteGymEnv(render_mode="human")


# ------------------------------------------------------------------ vector env --------
def _run_vector(env, actions, seed):
    obs, info = env.reset(seed=seed)
    out = [(obs, info)]
    for a in actions:
        out.append(env.step(a))
    return out


def test_vector_env_autoresets_next_step_and_agrees_with_the_simulator():
    """Every finished episode of every sub-environment is replayed in a bare Simulator: initial
    obs, per-step obs and rewards, flags and the final obs agree; the step after the end is the
    reset step (reward 0, not done, next scenario); RecordEpisodeStatistics returns are the sums
    of the simulator's rewards."""
    n, steps, seed = 3, 160, 11
    config = fe3lite.SimConfig(agent_time_limit_s=40.0)   # random actions mostly truncate at 40 s
    env = Fe3liteVectorEnv(n, config=config)
    assert env.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    stats = gymnasium.wrappers.vector.RecordEpisodeStatistics(env)
    rng = np.random.default_rng(0)
    obs, info = stats.reset(seed=seed)
    assert obs.shape == (n, 10) and obs.dtype == np.float32
    assert list(info["scenario_index"]) == list(range(n))
    episodes = [[{"index": int(info["scenario_index"][i]), "obs": [obs[i]], "actions": [], "rewards": []}]
                for i in range(n)]
    reset_next = np.zeros(n, dtype=bool)
    returns_seen = []
    for _ in range(steps):
        actions = rng.integers(0, 91, n)
        actions[0] = rng.integers(80, 91)      # turning hard right resolves in ~20 s: terminated
        obs, rew, term, trunc, info = stats.step(actions)
        assert obs in env.observation_space and rew.dtype == np.float64
        for i in range(n):
            ep = episodes[i][-1]
            if reset_next[i]:      # NEXT_STEP: this step reset sub-env i, its action was ignored
                assert rew[i] == 0.0 and not term[i] and not trunc[i]
                assert info.get("_skipped_no_conflict", np.zeros(n, bool))[i] and not info["_resolved"][i]
                assert info["scenario_index"][i] == ep["index"] + n   # stride num_envs
                episodes[i].append({"index": int(info["scenario_index"][i]), "obs": [obs[i]], "actions": [],
                                    "rewards": []})
            else:
                assert info["_resolved"][i] and not info.get("_skipped_no_conflict", np.zeros(n, bool))[i]
                ep["actions"].append(int(actions[i]))
                ep["rewards"].append(float(rew[i]))
                ep["obs"].append(obs[i])
                ep["ends"] = (bool(term[i]), bool(trunc[i]))
        if "episode" in info:
            for i in np.flatnonzero(info["_episode"]):
                returns_seen.append((i, float(info["episode"]["r"][i]), int(info["episode"]["l"][i])))
        reset_next = term | trunc

    table = fe3lite.generate("paper", 10 * n, seed=seed).table
    finished = [ep for eps in episodes for ep in eps if "ends" in ep and any(ep["ends"])]
    kinds = {ep["ends"] for ep in finished}
    assert (True, False) in kinds and (False, True) in kinds, kinds   # both kinds of end were seen
    for ep in finished:
        want_obs, want_rewards, want_ends = _oracle_episode(table[ep["index"]], ep["actions"], config)
        np.testing.assert_array_equal(np.stack(ep["obs"]), np.stack(want_obs))   # incl. initial and final obs
        assert ep["rewards"] == want_rewards
        assert want_ends[-1] == ep["ends"] and not any(any(e) for e in want_ends[:-1])
    # episode statistics of Gymnasium's wrapper: return = sum of the simulator's rewards
    assert len(returns_seen) == len(finished)
    by_row = {i: [ep for ep in episodes[i] if "ends" in ep and any(ep["ends"])] for i in range(n)}
    for i, r, length in returns_seen:
        ep = by_row[i].pop(0)
        assert length == len(ep["actions"])
        assert r == pytest.approx(sum(ep["rewards"]), rel=1e-12, abs=1e-12)


def test_vector_env_is_deterministic_per_seed():
    rng = np.random.default_rng(4)
    actions = [rng.integers(0, 91, 4) for _ in range(120)]
    a = _run_vector(Fe3liteVectorEnv(4), actions, seed=7)
    env = Fe3liteVectorEnv(4)
    b = _run_vector(env, actions, seed=7)
    c = _run_vector(env, actions, seed=7)          # re-seeding the same env restarts the streams
    d = _run_vector(env, actions, seed=8)
    for x, y in ((a, b), (a, c)):
        for rx, ry in zip(x, y):
            for ex, ey in zip(rx, ry):
                if isinstance(ex, dict):
                    assert ex.keys() == ey.keys()
                    for k in ex:
                        np.testing.assert_array_equal(ex[k], ey[k], err_msg=k)
                else:
                    np.testing.assert_array_equal(ex, ey)
    assert not np.array_equal(a[0][0], d[0][0])
    assert sum(bool(np.any(r[2] | r[3])) for r in a[1:]) > 0      # some episodes ended (and auto-reset)


def test_vector_env_fixed_set_strides_and_skips():
    s = _set_with_no_conflict_row(5, row=1)
    env = Fe3liteVectorEnv(2, s, config=fe3lite.SimConfig(agent_time_limit_s=2.0))
    _, info = env.reset(seed=0)
    assert list(info["scenario_index"]) == [0, 3] and list(info["skipped_no_conflict"]) == [0, 1]
    order = [[0], [3]]
    for _ in range(9):       # episodes of 2 steps, then a reset step
        _, _, term, trunc, info = env.step(np.full(2, 45))
        for i in np.flatnonzero(info.get("_skipped_no_conflict", np.zeros(2, bool))):
            order[i].append(int(info["scenario_index"][i]))
    # sub-env 0 plays rows 0, 2, 4, 1 (no conflict: skipped) -> 3; sub-env 1 plays 1 (skipped) -> 3, 0, 2, 4
    assert order == [[0, 2, 4, 3], [3, 0, 2, 4]]


def test_vector_env_bad_actions_and_arguments_raise_clear_errors():
    env = Fe3liteVectorEnv(3)
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(np.zeros(3, dtype=np.int64))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions: shape is \(2,\), expected \(3,\)"):
        env.step(np.zeros(2, dtype=np.int64))
    with pytest.raises(TypeError, match="actions: dtype is float64, expected an integer dtype"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match=r"actions\[2\]=91 is invalid: must be an integer action index in 0\.\.90"):
        env.step(np.array([0, 45, 91]))
    with pytest.raises(TypeError, match="per-sub-environment seed lists are not supported"):
        env.reset(seed=[0, 1, 2])
    with pytest.raises(ValueError, match="Fe3liteVectorEnv.reset takes none"):
        env.reset(options={"reset_mask": np.ones(3, bool)})
    with pytest.raises(ValueError, match="num_envs=0 is invalid"):
        Fe3liteVectorEnv(0)
    env.step([45, 45, 45])                       # a list of ints is accepted


def test_make_vec_builds_the_vector_env():
    envs = gymnasium.make_vec(register(), num_envs=2, vectorization_mode="vector_entry_point",
                              config=fe3lite.SimConfig(agent_time_limit_s=3.0))
    assert isinstance(envs, Fe3liteVectorEnv) and envs.num_envs == 2
    assert envs.action_space == gymnasium.spaces.MultiDiscrete([91, 91])
    envs.reset(seed=0)
    ends = [envs.step(np.array([45, 45]))[3] for _ in range(3)]
    assert [list(e) for e in ends] == [[False, False], [False, False], [True, True]]


# ------------------------------------------------------------------ SB3 and docs ------
@pytest.mark.skipif(not HAS_SB3, reason="stable_baselines3 is not installed (dev dependency group)")
def test_stable_baselines3_dqn_runs_updates_its_network_and_predicts_valid_actions():
    """SB3 accepts the env and its DQN runs on it end to end. Not a learning test: 1,000 steps
    of SB3's DQN do not reliably beat a random policy on this task."""
    from stable_baselines3 import DQN
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = Fe3liteGymEnv(config=fe3lite.SimConfig(agent_time_limit_s=60.0))
    sb3_check_env(env, warn=True)
    model = DQN("MlpPolicy", env, learning_starts=100, buffer_size=2_000, batch_size=32, train_freq=4,
                target_update_interval=100, policy_kwargs={"net_arch": [32, 32]}, seed=0, device="cpu")
    before = [p.detach().clone() for p in model.q_net.parameters()]
    model.learn(total_timesteps=1_000)
    assert model.num_timesteps == 1_000
    assert model._n_updates == (1_000 - 100) // 4            # one gradient step per train_freq after learning_starts
    assert any(not torch.equal(p0, p1) for p0, p1 in zip(before, model.q_net.parameters()))
    assert len(model.ep_info_buffer) > 0 and all(np.isfinite(e["r"]) for e in model.ep_info_buffer)
    obs, _ = env.reset(seed=123)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(int(action))
    _, reward, _, _, info = env.step(int(action))
    assert np.isfinite(reward) and info["steps"] == 1


def test_docs_tables_match_the_code():
    text = DOCS.read_text()
    assert obs_markdown() in text
    for key in STEP_INFO:
        assert f"`{key}`" in text, key


def test_docs_cleanrl_style_loop_runs():
    text = DOCS.read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    loop = next(b for b in blocks if "Fe3liteVectorEnv(" in b and "TOTAL_STEPS" in b)
    small = loop.replace("TOTAL_STEPS = 20_000", "TOTAL_STEPS = 150").replace("LEARNING_STARTS = 1_000",
                                                                               "LEARNING_STARTS = 200")
    assert small != loop and "TOTAL_STEPS = 150" in small and "LEARNING_STARTS = 200" in small
    ns = {"__name__": "docs_loop"}
    exec(compile(small, str(DOCS), "exec"), ns)
    envs = ns["envs"]
    assert len(ns["returns"]) > 0 and np.all(np.isfinite(ns["returns"]))
    # NEXT_STEP: the reset step after each episode end (but the ends of the last step) stores nothing
    reset_steps = len(ns["returns"]) - int(ns["autoreset"].sum())
    assert ns["size"] == 150 * envs.num_envs - reset_steps


def test_the_id_is_registered_when_gymnasium_was_only_probed_before_import():
    """Libraries probe with ``importlib.util.find_spec("gymnasium")`` (TorchRL does) before anything
    imports it; the registration made by ``import fe3lite`` must survive that probe."""
    import subprocess
    import sys

    code = ("import importlib.util, fe3lite; assert importlib.util.find_spec('gymnasium'); import gymnasium; "
            "print('fe3lite/Pairwise-v0' in gymnasium.registry)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip().splitlines()[-1] == "True", out.stderr


def test_default_reward_ranks_resolving_above_colliding():
    """The adapter's default reward (``energy``): on every scenario, holding the route into the
    intruder returns less than the 15 deg and the 45 deg constant turns, which resolve."""
    env = Fe3liteGymEnv()
    assert env.config.reward.name == "energy"
    for index in range(4):
        returns = {}
        for label, action in (("collide", 45), ("resolve_15", 60), ("resolve_45", 90)):
            env.reset(seed=11, options={"index": index})
            total, done, info = 0.0, False, {}
            while not done:
                _, r, term, trunc, info = env.step(action)
                total += r
                done = term or trunc
            returns[label] = (total, info["nmac"], info["resolved"])
        assert returns["collide"][1] and not returns["resolve_15"][1] and returns["resolve_45"][2]
        assert returns["collide"][0] < returns["resolve_45"][0] < returns["resolve_15"][0] < 0.0
