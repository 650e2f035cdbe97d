"""Double DQN learners: hand-calculated target, fused == TorchRL DQNLoss, epsilon schedule."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical, LazyTensorStorage, ReplayBuffer
from torchrl.modules import EGreedyModule

from rl.learner import FusedLearner, TorchRLLearner, make_actor
from rl.policy import build_qnet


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


def _pair(lr=1e-3):
    torch.manual_seed(3)
    q1 = build_qnet()
    q2 = build_qnet()
    q2.load_state_dict(q1.state_dict())
    rb = ReplayBuffer(storage=LazyTensorStorage(1000), batch_size=64)
    plain = TorchRLLearner(make_actor(q1, Categorical(91)), rb, lr=lr, gamma=0.99, soft_update_zeta=0.99, batch_size=64)
    fused = FusedLearner(q2, rb, lr=lr, gamma=0.99, soft_update_zeta=0.99, batch_size=64)
    return q1, q2, plain, fused, rb


def _flat(b):
    return (b["observation"], b["action"], b["next", "reward"], b["next", "observation"],
            b["next", "terminated"].float())


def test_double_dqn_target_against_hand_calculation():
    q1, q2, plain, fused, _ = _pair()
    with torch.no_grad():        # make the target net differ from the online net
        for t in fused.target:
            t.mul_(0.5)
    b = _batch(16)
    obs, act, rew, nobs, term = _flat(b)
    loss, _ = fused.loss_and_grads(obs, act, rew, nobs, term)
    # by hand in NumPy, float64: argmax with the online net, value with the target net
    def mlp(x, params):
        h = x
        for k in range(0, len(params), 2):
            h = h @ params[k].T + params[k + 1]
            if k < len(params) - 2:
                h = np.where(h > 0, h, 0.01 * h)
        return h
    on = [p.detach().double().numpy() for p in fused.params]
    tg = [p.double().numpy() for p in fused.target]
    x, xn = obs.double().numpy(), nobs.double().numpy()
    a_star = mlp(xn, on).argmax(-1)
    v = mlp(xn, tg)[np.arange(16), a_star]
    y = rew.double().numpy()[:, 0] + 0.99 * (1 - term.double().numpy()[:, 0]) * v
    q_sa = mlp(x, on)[np.arange(16), act.numpy()]
    assert float(loss) == pytest.approx(np.mean((q_sa - y) ** 2), rel=1e-5)


def test_fused_update_equals_torchrl_dqnloss():
    """Same batch: same loss, same gradients, same parameters after the Adam step and the soft update."""
    q1, q2, plain, fused, _ = _pair()
    for seed in range(3):
        b = _batch(64, seed)
        out = plain.loss(b)
        plain.optim.zero_grad()
        out["loss"].backward()
        grads_plain = [p.grad.clone() for p in q1.parameters()]
        loss_f, grads_f = fused.loss_and_grads(*_flat(b))
        assert float(loss_f) == pytest.approx(float(out["loss"].detach()), rel=1e-5)
        for gp, gf in zip(grads_plain, grads_f):
            torch.testing.assert_close(gf, gp, rtol=1e-4, atol=1e-6)
        plain.optim.step()
        fused._adam_step(grads_f)
        for pp, pf in zip(q1.parameters(), q2.parameters()):
            torch.testing.assert_close(pf, pp, rtol=1e-5, atol=1e-6)
        plain.soft_update()
        fused.soft_update()
        for tp, tf in zip(plain.target_parameters(), fused.target_parameters()):
            torch.testing.assert_close(tf, tp.data, rtol=1e-5, atol=1e-6)


def test_fused_sampling_reads_the_replay_storage():
    q1, q2, plain, fused, rb = _pair()
    b = _batch(200)
    rb.extend(b)
    obs, act, rew, nobs, term = fused.sample()
    assert obs.shape == (64, 10) and act.shape == (64,) and rew.shape == (64, 1)
    # every sampled row is a row of the buffer, with its fields kept together
    rows = {tuple(np.round(o.numpy(), 6)): i for i, o in enumerate(b["observation"])}
    for o, a in zip(obs, act):
        i = rows[tuple(np.round(o.numpy(), 6))]
        assert int(b["action"][i]) == int(a)
    fused.update(3)
    assert fused.count == 3 and fused.take_stats()["td_loss"] > 0


def test_epsilon_schedule_is_linear_in_transitions():
    from rl.config import preset
    from rl.train import epsilon_at

    cfg = preset("paper")
    for n, expect in ((0, 1.0), (100_000, 0.85), (250_000, 0.625), (500_000, 0.25), (900_000, 0.25)):
        assert epsilon_at(cfg, n) == pytest.approx(expect, abs=1e-12)
    # the value drives TorchRL's epsilon-greedy module: with eps=0 it never explores
    eg = EGreedyModule(Categorical(91), eps_init=1.0, eps_end=0.0, annealing_num_steps=10)
    eg.eps.fill_(0.0)
    td = TensorDict({"action": torch.full((500,), 7)}, [500])
    assert torch.all(eg(td)["action"] == 7)
    eg.eps.fill_(1.0)
    assert (eg(TensorDict({"action": torch.full((500,), 7)}, [500]))["action"] != 7).float().mean() > 0.9


@pytest.mark.parametrize("activation", ["leaky_relu", "relu", "tanh"])
def test_public_fallbacks_give_the_private_ops_results(activation):
    """Without torch's private ops (fused Adam kernel, aten activation backward, the replay
    storage's tensors) the fused learner takes public paths to the same numbers."""
    torch.manual_seed(5)
    q_a = build_qnet(activation=activation)
    q_b = build_qnet(activation=activation)
    q_b.load_state_dict(q_a.state_dict())
    rb = ReplayBuffer(storage=LazyTensorStorage(1000), batch_size=64)
    rb.extend(_batch(100, seed=1))
    kw = dict(lr=1e-3, gamma=0.99, soft_update_zeta=0.9, batch_size=64)
    private = FusedLearner(q_a, rb, **kw)
    public = FusedLearner(q_b, rb, **kw, private_ops=False)
    assert all(private.private.values()) and not any(public.private.values())
    for step in range(4):
        if step == 2:
            rb.extend(_batch(50, seed=2))              # the public storage view follows the growth
        torch.manual_seed(10 + step)
        private.update(1)
        torch.manual_seed(10 + step)
        public.update(1)
        private.soft_update()
        public.soft_update()
    for a, b in zip(private.params + private.target, public.params + public.target):
        torch.testing.assert_close(b, a, rtol=1e-6, atol=1e-7)
    assert private.take_stats()["td_loss"] == pytest.approx(public.take_stats()["td_loss"], rel=1e-6)


@pytest.mark.parametrize("private_ops", [True, False])
def test_fused_learner_follows_an_lr_schedule(private_ops):
    """The learning rate is read from the optimiser at every step: a scheduler's change applies,
    and lr = 0 leaves the parameters where they are."""
    torch.manual_seed(6)
    q = build_qnet()
    rb = ReplayBuffer(storage=LazyTensorStorage(1000), batch_size=64)
    rb.extend(_batch(100))
    fused = FusedLearner(q, rb, lr=1e-3, gamma=0.99, soft_update_zeta=0.99, batch_size=64,
                         private_ops=private_ops)
    sched = torch.optim.lr_scheduler.LambdaLR(fused.optim, lambda epoch: 0.0 if epoch >= 1 else 1.0)
    before = [p.detach().clone() for p in fused.params]
    fused.update(1)
    assert any(not torch.equal(a, b) for a, b in zip(before, fused.params))
    sched.step()
    assert fused.optim.param_groups[0]["lr"] == 0.0
    frozen = [p.detach().clone() for p in fused.params]
    fused.update(3)
    for a, b in zip(frozen, fused.params):
        torch.testing.assert_close(b, a, rtol=0, atol=0)


def test_update_statistics_agree_between_learners_and_with_a_hand_calculation():
    """|TD error| and max-Q statistics: the same numbers from both learners on the same batch,
    and what they should be by hand (first update of the window is the sampled one)."""
    q1, q2, plain, fused, _ = _pair()
    b = _batch(64, 5)
    obs, act, rew, nobs, term = _flat(b)
    with torch.no_grad():
        q = q2(obs)
        a_star = q2(nobs).argmax(-1, keepdim=True)
        y = rew + 0.99 * (1 - term) * q2(nobs).gather(-1, a_star)      # target net == online net at start
        td = (q.gather(-1, act[:, None]) - y).abs()
    plain.update_on(b.clone())
    fused._apply(*fused.loss_and_grads(obs, act, rew, nobs, term))   # one update on this batch
    sp, sf = plain.take_stats(), fused.take_stats()
    for s in (sp, sf):
        assert s["td_abs_mean"] == pytest.approx(float(td.mean()), rel=1e-4)
        assert s["td_abs_max"] == pytest.approx(float(td.max()), rel=1e-4)
        assert s["q_max_mean"] == pytest.approx(float(q.max(-1).values.mean()), rel=1e-4)
    assert sp["td_loss"] == pytest.approx(sf["td_loss"], rel=1e-5)
    assert fused.take_stats()["td_abs_max"] == 0.0          # the window restarts after a read


def test_demonstration_margin_loss_and_gradients_match_autograd():
    """The fused learner's DQfD term: loss and gradients equal autograd's on the written formula,
    TD over the whole batch + weight * mean over the demo rows of max_a[Q + margin [a != a_E]] - Q(a_E)."""
    _, q2, _, fused, _ = _pair()
    fused.set_demos({"obs": torch.zeros(1, 10), "action": torch.zeros(1, dtype=torch.int64),
                     "reward": torch.zeros(1), "next_obs": torch.zeros(1, 10), "terminated": torch.zeros(1)},
                    fraction=0.25, margin=0.3, weight=0.7)
    b = _batch(64, seed=5)
    obs, act, rew, nobs, term = _flat(b)
    nd = 16
    loss, grads = fused._loss_and_grads(torch.cat([obs, nobs]), act, rew, term, n_demo=nd)
    # autograd on a copy of the online net, the target from the fused learner's target params
    params = [p.detach().clone().requires_grad_(True) for p in fused.params]

    def mlp(x, ps):
        h = x
        for k in range(0, len(ps), 2):
            h = h @ ps[k].T + ps[k + 1]
            if k < len(ps) - 2:
                h = torch.nn.functional.leaky_relu(h, 0.01)
        return h

    q = mlp(obs, params)
    with torch.no_grad():
        a_star = mlp(nobs, params).argmax(-1, keepdim=True)
        y = rew + 0.99 * (1 - term) * mlp(nobs, fused.target).gather(-1, a_star)
    td = ((q.gather(-1, act[:, None]) - y) ** 2).mean()
    qd, ad = q[-nd:], act[-nd:, None]
    plus = qd + 0.3 * (1 - torch.nn.functional.one_hot(ad[:, 0], 91).float())
    want = td + 0.7 * (plus.max(-1).values - qd.gather(-1, ad)[:, 0]).mean()
    want.backward()
    assert float(loss) == pytest.approx(float(want), rel=1e-5)
    for g, p in zip(grads, params):
        torch.testing.assert_close(g, p.grad, rtol=1e-4, atol=1e-6)
    assert fused.n_demo == 16
