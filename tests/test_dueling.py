"""The dueling head: Q = V + A - mean(A), the fused learner's backward through it, checkpoints."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import Categorical, LazyTensorStorage, ReplayBuffer

from fe3lite.config import ConfigError
from rl.config import preset
from rl.learner import FusedLearner, TorchRLLearner, make_actor
from rl.policy import CheckpointError, DuelingHead, build_qnet, load_qnet, read_checkpoint, save_checkpoint


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_actions=st.integers(1, 91), shift=st.floats(-100, 100))
def test_q_is_value_plus_centred_advantage(seed, n_actions, shift):
    torch.manual_seed(seed)
    q = build_qnet(10, n_actions, (16, 8), dueling=True)
    assert isinstance(q[-1], DuelingHead) and q[-2].out_features == 1 + n_actions
    x = torch.rand(32, 10, dtype=torch.float64) * 2 - 1
    q = q.double()
    va = q[:-1](x)                                      # the trunk's [V, A]
    v, a = va[:, 0], va[:, 1:]
    out = q(x)
    torch.testing.assert_close(out, v[:, None] + a - a.mean(-1, keepdim=True))
    # mean over actions of Q is V; a constant added to every advantage changes nothing
    torch.testing.assert_close(out.mean(-1), v)
    with torch.no_grad():
        q[-2].bias[1:] += shift
    torch.testing.assert_close(q(x), out)


def _batch(n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    term = torch.rand(n, 1, generator=g) < 0.2
    return TensorDict({
        "observation": torch.rand(n, 10, generator=g) * 2 - 1,
        "action": torch.randint(0, 91, (n,), generator=g),
        "next": TensorDict({"observation": torch.rand(n, 10, generator=g) * 2 - 1,
                            "reward": torch.randn(n, 1, generator=g), "terminated": term, "done": term,
                            "truncated": torch.zeros(n, 1, dtype=torch.bool)}, [n]),
    }, [n])


def test_fused_backward_through_the_dueling_head_equals_autograd():
    """The fused learner's hand-written backward against TorchRL's DQNLoss (autograd) on the
    same batches: loss, gradients, parameters after Adam, target after the soft update."""
    torch.manual_seed(5)
    q1, q2 = build_qnet(dueling=True), build_qnet(dueling=True)
    q2.load_state_dict(q1.state_dict())
    rb = ReplayBuffer(storage=LazyTensorStorage(1000), batch_size=64)
    kw = dict(lr=1e-3, gamma=0.99, soft_update_zeta=0.9, batch_size=64)
    plain = TorchRLLearner(make_actor(q1, Categorical(91)), rb, **kw)
    fused = FusedLearner(q2, rb, **kw)
    assert fused.dueling
    for seed in range(3):
        b = _batch(64, seed)
        out = plain.loss(b)
        plain.optim.zero_grad()
        out["loss"].backward()
        loss_f, grads_f = fused.loss_and_grads(b["observation"], b["action"], b["next", "reward"],
                                               b["next", "observation"], b["next", "terminated"].float())
        assert float(loss_f) == pytest.approx(float(out["loss"]), rel=1e-5)
        for gp, gf in zip([p.grad for p in q1.parameters()], grads_f):
            torch.testing.assert_close(gf, gp, rtol=1e-4, atol=1e-6)
        plain.optim.step()
        fused._adam_step(grads_f)
        plain.soft_update()
        fused.soft_update()
        for pp, pf in zip(q1.parameters(), q2.parameters()):
            torch.testing.assert_close(pf, pp, rtol=1e-5, atol=1e-6)
        for tp, tf in zip(plain.target_parameters(), fused.target_parameters()):
            torch.testing.assert_close(tf, tp.data, rtol=1e-5, atol=1e-6)


def test_fused_margin_loss_gradient_through_the_dueling_head():
    """DQfD margin rows too: the fused gradient equals autograd of the same loss."""
    torch.manual_seed(6)
    q = build_qnet(dueling=True)
    fused = FusedLearner(q, None, lr=1e-3, gamma=0.99, soft_update_zeta=0.99, batch_size=32)
    fused.demo_margin, fused.demo_weight = 0.8, 2.0
    b = _batch(32, 7)
    obs, act, rew, nobs = b["observation"], b["action"], b["next", "reward"], b["next", "observation"]
    term = b["next", "terminated"].float()
    loss, grads = fused._loss_and_grads(torch.cat([obs, nobs]), act, rew, term, n_demo=8)
    with torch.no_grad():
        tgt = build_qnet(dueling=True)
        for p, t in zip(tgt.parameters(), fused.target):
            p.copy_(t)
        y = rew + 0.99 * (1 - term) * tgt(nobs).gather(-1, q(nobs).argmax(-1, keepdim=True))
    qs = q(obs)
    qsa = qs.gather(-1, act[:, None])
    qd, ad = qs[-8:], act[-8:, None]
    margin = torch.full_like(qd, 0.8).scatter_(-1, ad, 0.0)
    ref = ((qsa - y) ** 2).mean() + 2.0 * ((qd + margin).max(-1, keepdim=True).values - qd.gather(-1, ad)).mean()
    ref.backward()
    assert float(loss) == pytest.approx(float(ref), rel=1e-5)
    for p, g in zip(q.parameters(), grads):
        torch.testing.assert_close(g, p.grad, rtol=1e-4, atol=1e-6)


def test_dueling_checkpoint_records_the_head_and_refuses_a_mismatch(tmp_path):
    from rl.train import Trainer

    run = tmp_path / "duel"
    tr = Trainer(preset("tiny", epochs=1, dueling=True, log_tracks=False), run, progress=False)
    tr.run()
    ck = read_checkpoint(run / "checkpoints" / "best.pt")
    assert ck["net"]["dueling"] is True
    q = load_qnet(run / "checkpoints" / "best.pt")
    x = torch.rand(5, 10)
    torch.testing.assert_close(q(x), tr.qnet(x))
    # weights of a dueling net declared as a plain one, and the other way round
    plain = build_qnet(10, 91, (8,))
    for net, weights, says in (({**ck["net"], "dueling": False}, ck["qnet"], "plain head"),
                               ({**ck["net"], "hidden": [8], "dueling": True}, plain.state_dict(), "dueling head")):
        p = tmp_path / f"bad_{says.split()[0]}.pt"
        torch.save({"format": "fe3lite.ddqn", "version": 1, "net": net, "qnet": weights}, p)
        with pytest.raises(CheckpointError, match=f"do not match the network it declares, with a {says}"):
            load_qnet(p)
    p = tmp_path / "bad_flag.pt"
    save_checkpoint(p, plain, {"obs_dim": 10, "n_actions": 91, "hidden": [8], "activation": "leaky_relu",
                               "dueling": "yes"})
    with pytest.raises(CheckpointError, match="net dueling='yes' is invalid: must be true or false"):
        load_qnet(p)
    # a checkpoint without the field (written before it existed) is a plain network
    p = tmp_path / "old.pt"
    save_checkpoint(p, plain, {"obs_dim": 10, "n_actions": 91, "hidden": [8], "activation": "leaky_relu"})
    assert not isinstance(load_qnet(p)[-1], DuelingHead)


def test_bad_dueling_value_is_refused():
    with pytest.raises(ConfigError, match=r"TrainConfig.dueling='yes' is invalid: must be true or false"):
        preset("tiny", dueling="yes")
