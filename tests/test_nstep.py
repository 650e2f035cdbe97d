"""n-step returns: the stored transitions against the discounted sum written out by hand, the
gamma^k bootstrap in both learners, n_step=1 unchanged, and a resumed n-step run."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical, LazyTensorStorage, ReplayBuffer

from fe3lite.config import ConfigError
from rl.config import preset
from rl.learner import FusedLearner, TorchRLLearner, make_actor
from rl.nstep import NStepReturns
from rl.policy import build_qnet

KEYS = ("observation", "action", ("next", "observation"), ("next", "reward"), ("next", "terminated"),
        ("next", "truncated"), ("next", "done"))


def _episodes(rng, rows, steps):
    """Per row, a step sequence of episodes that end terminated or truncated, each followed by a
    random number of idle steps (valid False, truncated True), as the epoch schedule makes."""
    seqs = []
    for _ in range(rows):
        seq = []
        while len(seq) < steps:
            length = int(rng.integers(1, 9))
            ends_terminated = bool(rng.integers(2))
            for i in range(length):
                last = i == length - 1
                seq.append({"valid": True, "reward": float(rng.normal()), "terminated": last and ends_terminated,
                            "truncated": last and not ends_terminated})
            for _ in range(int(rng.integers(0, 3))):
                seq.append({"valid": False, "reward": 0.0, "terminated": False, "truncated": True})
        seqs.append(seq[:steps] + [{"valid": False, "reward": 0.0, "terminated": False, "truncated": True}] * 8)
    return seqs


def _step_td(seqs, t):
    """Time step t of every row; observation = 100 * row + t (so each s and s' names its step)."""
    rows = len(seqs)
    col = lambda k: torch.tensor([[seqs[r][t][k]] for r in range(rows)])  # noqa: E731
    obs = torch.tensor([[100.0 * r + t] for r in range(rows)])
    term, trunc = col("terminated"), col("truncated")
    return TensorDict({
        "observation": obs, "action": torch.full((rows,), t),
        "next": TensorDict({"observation": obs + 1, "reward": col("reward").float(), "terminated": term,
                            "truncated": trunc, "done": term | trunc, "valid": col("valid").reshape(-1)}, [rows]),
    }, [rows])


def _expected(seqs, n, gamma):
    """The n-step transition of every valid step, from the definition: sum the discounted rewards
    up to n steps or to the episode's last step, whichever comes first."""
    out = {}
    for r, seq in enumerate(seqs):
        for t, s in enumerate(seq):
            if not s["valid"]:
                continue
            ret, k = 0.0, 0
            while k < n:
                step = seq[t + k]
                ret += gamma ** k * step["reward"]
                k += 1
                if step["terminated"] or step["truncated"]:
                    break
            end = seq[t + k - 1]
            out[(r, t)] = (ret, 100.0 * r + t + k, k, end["terminated"], end["truncated"])
    return out


@pytest.mark.parametrize("n,seed", [(2, 0), (3, 1), (5, 2)])
def test_nstep_transitions_equal_the_discounted_sum_by_hand(n, seed):
    gamma = 0.9
    rng = np.random.default_rng(seed)
    seqs = _episodes(rng, rows=4, steps=30)
    ns = NStepReturns(n, gamma)
    got = {}
    for t in range(len(seqs[0])):
        out = ns.push(_step_td(seqs, t), KEYS)
        if out is None:
            continue
        for i in range(out.shape[0]):
            o = float(out["observation"][i, 0])
            key = (int(o // 100), int(out["action"][i]))
            assert key not in got, f"transition {key} stored twice"
            got[key] = (float(out["next", "reward"][i, 0]), float(out["next", "observation"][i, 0]),
                        int(out["steps_to_next_obs"][i]), bool(out["next", "terminated"][i, 0]),
                        bool(out["next", "truncated"][i, 0]))
    want = _expected(seqs, n, gamma)
    assert set(got) == set(want)            # every valid step once, no idle step
    for key, (ret, nobs, k, term, trunc) in want.items():
        g = got[key]
        assert g[0] == pytest.approx(ret, rel=1e-5, abs=1e-6), key
        assert g[1:] == (nobs, k, term, trunc), key
    # an episode end inside a window shortens it: some windows are shorter than n, and the
    # terminal flag is the one of the window's last step
    assert any(v[2] < n for v in want.values()) and any(v[3] for v in want.values())


def _nstep_batch(n=64, seed=0, k_max=5):
    g = torch.Generator().manual_seed(seed)
    term = torch.rand(n, 1, generator=g) < 0.2
    return TensorDict({
        "observation": torch.rand(n, 10, generator=g) * 2 - 1,
        "action": torch.randint(0, 91, (n,), generator=g),
        "steps_to_next_obs": torch.randint(1, k_max + 1, (n,), generator=g),
        "next": TensorDict({"observation": torch.rand(n, 10, generator=g) * 2 - 1,
                            "reward": torch.randn(n, 1, generator=g), "terminated": term, "done": term,
                            "truncated": torch.zeros(n, 1, dtype=torch.bool)}, [n]),
    }, [n])


def _learners(n_step, gamma=0.9):
    torch.manual_seed(3)
    q1, q2 = build_qnet(), build_qnet()
    q2.load_state_dict(q1.state_dict())
    rb = ReplayBuffer(storage=LazyTensorStorage(1000), batch_size=64)
    kw = dict(lr=1e-3, gamma=gamma, soft_update_zeta=0.99, batch_size=64)
    return TorchRLLearner(make_actor(q1, Categorical(91)), rb, **kw), FusedLearner(q2, rb, n_step=n_step, **kw)


def test_both_learners_bootstrap_with_gamma_to_the_window_length():
    gamma = 0.9
    plain, fused = _learners(5, gamma)
    with torch.no_grad():
        for t in fused.target:
            t.mul_(0.5)
        for tp, tf in zip(plain.target_parameters(), fused.target):
            tp.data.copy_(tf)
    b = _nstep_batch(64)
    k = b["steps_to_next_obs"].double().numpy()
    # by hand: Double DQN target with gamma^k
    def mlp(x, params):
        h = x
        for j in range(0, len(params), 2):
            h = h @ params[j].T + params[j + 1]
            if j < len(params) - 2:
                h = np.where(h > 0, h, 0.01 * h)
        return h
    on = [p.detach().double().numpy() for p in fused.params]
    tg = [p.double().numpy() for p in fused.target]
    xn = b["next", "observation"].double().numpy()
    v = mlp(xn, tg)[np.arange(64), mlp(xn, on).argmax(-1)]
    y = b["next", "reward"].double().numpy()[:, 0] + gamma ** k * (1 - b["next", "terminated"].double().numpy()[:, 0]) * v
    q_sa = mlp(b["observation"].double().numpy(), on)[np.arange(64), b["action"].numpy()]
    want = np.mean((q_sa - y) ** 2)
    # the fused learner, from the replay storage (the path training takes)
    fused.replay.extend(b)
    x, act, rew, term, disc = fused._sample_stacked()
    rows = (x[:64, None, :] == b["observation"][None]).all(-1).float().argmax(-1)    # each sampled row's index
    assert torch.equal(x[64:], b["next", "observation"][rows]) and torch.equal(act, b["action"][rows])
    torch.testing.assert_close(disc[:, 0], (gamma ** b["steps_to_next_obs"][rows].double()).float())
    loss_f, _ = fused._loss_and_grads(torch.cat([b["observation"], b["next", "observation"]]), b["action"],
                                      b["next", "reward"], b["next", "terminated"].float(),
                                      discount=fused._discount(b["steps_to_next_obs"]))
    assert float(loss_f) == pytest.approx(want, rel=1e-5)
    # TorchRL's DQNLoss reads steps_to_next_obs itself
    assert float(plain.loss(b.clone())["loss"]) == pytest.approx(want, rel=1e-5)
    # without the key it would be the one-step target: the test can tell the two apart
    one = b.exclude("steps_to_next_obs")
    assert abs(float(plain.loss(one)["loss"]) - want) > 1e-3 * want


def test_window_of_one_step_gives_the_one_step_loss_bit_for_bit():
    """n_step=1 is the one-step code path; the discounted path with k = 1 gives the same bits."""
    _, one = _learners(1)
    _, disc = _learners(2)
    b = _nstep_batch(64)
    b["steps_to_next_obs"] = torch.ones(64, dtype=torch.int64)
    args = (torch.cat([b["observation"], b["next", "observation"]]), b["action"], b["next", "reward"],
            b["next", "terminated"].float())
    l1, g1 = one._loss_and_grads(*args)
    l2, g2 = disc._loss_and_grads(*args, discount=disc._discount(b["steps_to_next_obs"]))
    assert torch.equal(l1, l2) and all(torch.equal(a, c) for a, c in zip(g1, g2))


def test_nstep_with_demonstrations_and_resume(tmp_path):
    """An n-step run with demonstrations trains; resumed after one epoch it matches the
    uninterrupted run (the transform's held steps are saved in last.pt)."""
    from rl.train import Trainer

    kw = dict(n_step=3, shuffle=True, demo_scenarios=2, demo_fraction=0.25, pretrain_updates=2, log_tracks=False)
    full = Trainer(preset("tiny", epochs=2, **kw), tmp_path / "full", progress=False)
    full.run()
    assert "steps_to_next_obs" in full.replay.storage.get(slice(None)).keys()
    assert int(full.replay.storage.get(slice(None))["steps_to_next_obs"].max()) == 3
    Trainer(preset("tiny", epochs=1, **kw), tmp_path / "part", progress=False).run()
    resumed = Trainer(preset("tiny", epochs=2, **kw), tmp_path / "part", resume=True, progress=False)
    resumed.run()
    strip = lambda h: [{k: v for k, v in r.items() if not k.startswith("time/")} for r in h]  # noqa: E731
    assert strip(resumed.history) == strip(full.history)
    for a, b in zip(full.qnet.parameters(), resumed.qnet.parameters()):
        assert torch.equal(a, b)


@pytest.mark.parametrize("value", [0, -1, 65, 2.0, True])
def test_bad_n_step_is_refused(value):
    with pytest.raises(ConfigError, match=r"TrainConfig.n_step=.* must be an int in 1..64"):
        preset("tiny", n_step=value)


def test_n_step_and_dueling_can_be_swept_and_bad_values_fail_at_load():
    from rl.sweep_space import SpaceError, from_dict

    space = from_dict({"preset": "tiny", "design": "one_at_a_time",
                       "params": {"n_step": {"grid": [1, 3, 5]}, "dueling": {"grid": [False, True]}}})
    cfgs = [space.config(t["params"], t["seed"]) for t in space.trials()]
    assert [(c.n_step, c.dueling) for c in cfgs] == [(1, False), (3, False), (5, False), (1, True)]
    with pytest.raises(SpaceError, match=r"params.n_step.grid\[1\]: .*n_step=0 is invalid: must be an int in 1..64"):
        from_dict({"preset": "tiny", "params": {"n_step": {"grid": [1, 0]}}})
    with pytest.raises(SpaceError, match=r"params.n_step.uniform\[0\]: override 'n_step': expected an int"):
        from_dict({"preset": "tiny", "params": {"n_step": {"uniform": [1, 5]}}})
