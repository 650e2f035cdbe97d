"""Double DQN learners: the plain TorchRL one and a fused one with the same maths.

Both minimise, over a uniformly sampled mini-batch of the replay buffer,

    L(theta) = mean_i ( Q(s_i, a_i; theta) - y_i )^2,
    y_i = r_i + gamma (1 - terminated_i) Q(s'_i, argmax_a Q(s'_i, a; theta); theta^-)

(memorandum Eq. 3; TorchRL's ``DQNLoss(loss_function="l2", double_dqn=True)`` omits the 1/2,
which Adam's scale invariance makes immaterial), with Adam, and soft-update the target
network once per collected time step, theta^- <- zeta theta^- + (1 - zeta) theta.

``TorchRLLearner`` is assembled from library parts (DQNLoss, value estimator, SoftUpdate,
ReplayBuffer.sample). ``FusedLearner`` does the same update with a hand-written forward and
backward pass of the MLP (no autograd graph, no TensorDict per update), sampling straight from
the replay buffer's storage on the training device and keeping the loss statistics on device,
so that its update loop makes no host round-trip. ``tests/test_learner.py`` checks that the two
give the same loss, gradients and parameters on the same batch.

With n-step returns (``rl/nstep.py``) a stored transition carries ``steps_to_next_obs`` = k and
the bootstrap term is discounted by gamma^k (TorchRL's TD(0) estimator reads the key; the fused
learner's ``n_step > 1`` does the same). Demonstration rows stay one-step (k = 1).
"""

import torch
from torch import nn
from torchrl.modules import EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, SoftUpdate


def make_actor(qnet: nn.Module, action_spec):
    return QValueActor(qnet, in_keys=["observation"], spec=action_spec)


def make_egreedy(action_spec, *, eps_init: float, eps_end: float, annealing_num_steps: int, device):
    """TorchRL's epsilon-greedy module with its epsilon on ``device``: TorchRL refuses to explore
    when the actions and epsilon live on different devices."""
    return EGreedyModule(action_spec, eps_init=eps_init, eps_end=eps_end, annealing_num_steps=annealing_num_steps,
                         device=device)


class _LossStats:
    """Update statistics since the last ``take_stats()``, accumulated on the device (one sync per
    read): mean TD loss over every update; mean and largest |TD error| and the batch mean of
    max_a Q(s, a) over every ``STATS_EVERY``-th update (a sample, to keep the update cheap)."""

    STATS_EVERY = 8

    def _init_stats(self, device):
        self.loss_sum = torch.zeros((), device=device)
        self._td_stats = torch.zeros(3, device=device)      # sum of mean |td|, max |td|, sum of mean max-Q
        self.count = 0
        self.sampled = 0

    def _record(self, td, q):
        """td: (b, 1) TD errors of one update; q: (b, n_actions) online Q-values of s."""
        if self.count % self.STATS_EVERY:
            return
        self.sampled += 1
        with torch.no_grad():
            a = td.detach().abs()
            st = self._td_stats
            st[0] += a.mean()
            torch.maximum(st[1], a.max(), out=st[1])
            st[2] += q.detach().max(dim=-1).values.mean()

    def take_stats(self):
        n, m = max(self.count, 1), max(self.sampled, 1)
        vals = torch.cat([(self.loss_sum / n).reshape(1), self._td_stats]).tolist()
        self.loss_sum.zero_()
        self._td_stats.zero_()
        self.count = self.sampled = 0
        return {"td_loss": vals[0], "td_abs_mean": vals[1] / m, "td_abs_max": vals[2], "q_max_mean": vals[3] / m}


class TorchRLLearner(_LossStats):
    """DQNLoss(l2, double_dqn, delay_value) + Adam + SoftUpdate, sampling with rb.sample()."""

    name = "torchrl"

    def __init__(self, actor, replay, *, lr, gamma, soft_update_zeta, batch_size):
        self.loss = DQNLoss(actor, loss_function="l2", delay_value=True, double_dqn=True)
        self.loss.make_value_estimator(gamma=gamma)
        self.updater = SoftUpdate(self.loss, eps=soft_update_zeta)
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=lr)
        self.replay = replay
        self.batch_size = batch_size
        self._init_stats(_device(actor))

    def update_on(self, batch):
        out = self.loss(batch)
        if self.count % self.STATS_EVERY == 0:
            # DQNLoss leaves the squared TD error in the batch as its priority; Q(s, .) of the
            # parameters the loss saw (before the step) needs one more forward pass
            td2 = batch.get(self.loss.tensor_keys.priority, None)
            if td2 is not None:
                with torch.no_grad():
                    q = self.loss.value_network(batch.select("observation").clone())["action_value"]
                self._record(td2.reshape(-1, 1).sqrt(), q)
        self.optim.zero_grad(set_to_none=True)
        out["loss"].backward()
        self.optim.step()
        self.loss_sum += out["loss"].detach()
        self.count += 1

    def update(self, n: int):
        for _ in range(n):
            self.update_on(self.replay.sample(self.batch_size))

    def soft_update(self):
        self.updater.step()

    def target_parameters(self):
        return list(self.loss.target_value_network_params.flatten_keys().values())

    def state_dict(self):
        return {"optim": self.optim.state_dict(), "target": self.loss.target_value_network_params.state_dict()}

    def load_state_dict(self, sd):
        self.optim.load_state_dict(sd["optim"])
        self.loss.target_value_network_params.load_state_dict(sd["target"])



def _device(module):
    return next(module.parameters()).device


def _has_aten(*names):
    return all(hasattr(torch.ops.aten, n) for n in names)


class FusedLearner(_LossStats):
    """The same Double DQN update with a manual MLP forward/backward and fused Adam.

    qnet must be an ``nn.Sequential`` of Linear layers separated by one kind of elementwise
    activation (LeakyReLU, ReLU or Tanh), optionally ending in a ``DuelingHead``, as built by
    ``rl.policy.build_qnet``.
    """

    name = "fused"

    def __init__(self, qnet: nn.Sequential, replay, *, lr, gamma, soft_update_zeta, batch_size,
                 private_ops: bool = True, n_step: int = 1):
        from .policy import DuelingHead

        self.qnet = qnet
        self.n_step = n_step
        self.dueling = isinstance(qnet[-1], DuelingHead)
        # torch._fused_adam_, aten.leaky_relu_backward and the replay storage's tensors are not
        # public API: use them where this torch / TorchRL has them (private_ops=True), else the
        # public equivalents (Optimizer.step, elementwise backward, storage.get)
        self.private = {"fused_adam": private_ops and hasattr(torch, "_fused_adam_"),
                        "act_backward": private_ops and _has_aten("leaky_relu_backward", "threshold_backward",
                                                                  "tanh_backward"),
                        "storage": private_ops}
        self.linears = [m for m in qnet if isinstance(m, nn.Linear)]
        acts = [m for m in qnet if not isinstance(m, (nn.Linear, DuelingHead))]
        if len(acts) != len(self.linears) - 1 or len({type(a) for a in acts}) > 1:
            raise ValueError("FusedLearner needs Linear layers separated by one kind of activation")
        self.act = acts[0] if acts else None
        self.params = [p for lin in self.linears for p in (lin.weight, lin.bias)]
        self.target = [p.detach().clone() for p in self.params]
        dev = self.params[0].device
        # a regular torch Adam holds the state (so state_dict() and checkpoints are standard);
        # the step itself calls the fused Adam kernel directly, skipping Optimizer.step's
        # Python overhead (~0.2 ms per call on CPU, more than the kernel itself)
        self.optim = torch.optim.Adam(self.params, lr=lr, fused=True)
        for prm in self.params:
            self.optim.state[prm] = {"step": torch.zeros((), dtype=torch.float32, device=dev),
                                     "exp_avg": torch.zeros_like(prm), "exp_avg_sq": torch.zeros_like(prm)}
        self._adam_state()
        self.replay = replay
        self.gamma = gamma
        self.soft_update_zeta = soft_update_zeta
        self.batch_size = batch_size
        self._init_stats(dev)
        self._views = None
        self._views_len = None

    def _adam_state(self):
        st = [self.optim.state[prm] for prm in self.params]
        self._steps = [s["step"] for s in st]
        self._exp_avg = [s["exp_avg"] for s in st]
        self._exp_avg_sq = [s["exp_avg_sq"] for s in st]

    def _adam_step(self, grads):
        """torch.optim.Adam(fused=True).step(), minus the Python wrapper. The settings are read
        from the optimiser's param_groups at every step, so an lr schedule applies."""
        if not self.private["fused_adam"]:
            for prm, g in zip(self.params, grads):
                prm.grad = g
            self.optim.step()
            return
        g = self.optim.param_groups[0]
        torch._foreach_add_(self._steps, 1)
        torch._fused_adam_(self.params, grads, self._exp_avg, self._exp_avg_sq, [], self._steps, amsgrad=False,
                           lr=g["lr"], beta1=g["betas"][0], beta2=g["betas"][1], weight_decay=g["weight_decay"],
                           eps=g["eps"], maximize=False, grad_scale=None, found_inf=None)

    # -- activation and the backward of the activation
    def _act(self, z):
        a = self.act
        if isinstance(a, nn.LeakyReLU):
            return torch.nn.functional.leaky_relu(z, a.negative_slope)
        if isinstance(a, nn.ReLU):
            return torch.relu(z)
        return torch.tanh(z)

    def _act_backward(self, g, z, h):
        a = self.act
        if not self.private["act_backward"]:       # the same values with public elementwise ops
            if isinstance(a, nn.LeakyReLU):
                return torch.where(z > 0, g, g * a.negative_slope)
            if isinstance(a, nn.ReLU):
                return torch.where(h > 0, g, torch.zeros_like(g))
            return g * (1 - h * h)
        if isinstance(a, nn.LeakyReLU):
            return torch.ops.aten.leaky_relu_backward(g, z, a.negative_slope, False)
        if isinstance(a, nn.ReLU):
            return torch.ops.aten.threshold_backward(g, h, 0.0)
        return torch.ops.aten.tanh_backward(g, h)

    def _forward(self, x, params, keep=False):
        zs, hs = [], [x]
        h = x
        n = len(params) // 2
        for k in range(n):
            z = torch.addmm(params[2 * k + 1], h, params[2 * k].t())
            if k < n - 1:
                h = self._act(z)
                if keep:
                    zs.append(z)
                    hs.append(h)
            elif self.dueling:                 # [V, A] -> V + A - mean(A)
                h = z[:, :1] + z[:, 1:] - z[:, 1:].mean(dim=-1, keepdim=True)
            else:
                h = z
        return h, zs, hs

    def loss_and_grads(self, obs, action, reward, next_obs, terminated):
        """Loss and gradients of the Double DQN objective on one batch (no optimiser step)."""
        return self._loss_and_grads(torch.cat([obs, next_obs]), action, reward, terminated)

    def _loss_and_grads(self, obs_both, action, reward, terminated, n_demo=0, td_weight=None, discount=None):
        """As ``loss_and_grads`` with s and s' stacked in one (2b, obs_dim) tensor. The last
        ``n_demo`` rows are demonstrations: they add the large-margin loss of DQfD (Hester et
        al. 2018), demo_weight * mean(max_a [Q(s, a) + margin [a != a_E]] - Q(s, a_E)).
        discount: per-row gamma^k of n-step transitions (b, 1); None: gamma."""
        p = [t.detach() for t in self.params]
        b = obs_both.shape[0] // 2
        next_obs = obs_both[b:]
        # one online pass over [s; s'] (the s' half is only used for the argmax)
        q_both, zs, hs = self._forward(obs_both, p, keep=True)
        q, q_next_online = q_both[:b], q_both[b:]
        zs = [z[:b] for z in zs]
        hs = [h[:b] for h in hs]
        with torch.no_grad():
            q_next_target, _, _ = self._forward(next_obs, self.target)
            # max(...).indices: the first maximum, as argmax, at half its cost on the CPU
            a_star = q_next_online.max(dim=-1, keepdim=True).indices
            v_next = q_next_target.gather(-1, a_star)
            y = reward + (self.gamma if discount is None else discount) * (1.0 - terminated) * v_next
        a = action.unsqueeze(-1)
        q_sa = q.gather(-1, a)
        td = q_sa - y
        if td_weight is not None:             # rows that carry a label but no transition: no TD term
            td = td * td_weight
        self._last_td_q = (td, q)
        loss = (td * td).mean()
        g = torch.zeros_like(q).scatter_(-1, a, td * (2.0 / td.shape[0]))
        if n_demo:
            qd = q[b - n_demo:].detach()
            ad = a[b - n_demo:]
            plus = (qd + self.demo_margin).scatter_(-1, ad, qd.gather(-1, ad))
            best = plus.max(dim=-1, keepdim=True)
            loss = loss + self.demo_weight * (best.values - qd.gather(-1, ad)).mean()
            w = self.demo_weight / n_demo
            minus = torch.full((n_demo, 1), -w, dtype=qd.dtype, device=qd.device)
            g[b - n_demo:] += torch.zeros_like(qd).scatter_(-1, best.indices, w).scatter_add_(-1, ad, minus)
        if self.dueling:                      # dQ/dV = 1, dQ_j/dA_i = [i == j] - 1/n_actions
            g = torch.cat([g.sum(dim=-1, keepdim=True), g - g.mean(dim=-1, keepdim=True)], dim=-1)
        grads = [None] * len(p)
        n = len(p) // 2
        for k in range(n - 1, -1, -1):
            grads[2 * k] = g.t().mm(hs[k])
            grads[2 * k + 1] = g.sum(0)
            if k > 0:
                g = self._act_backward(g.mm(p[2 * k]), zs[k - 1], hs[k])
        return loss, grads

    def _storage_views(self):
        """The replay storage's tensors. The private TensorDict covers the whole capacity and is
        fetched once; the public ``storage.get`` covers the rows written so far, so it is fetched
        again whenever the buffer has grown."""
        st = getattr(self.replay.storage, "_storage", None) if self.private["storage"] else None
        if st is None:
            st = self.replay.storage.get(slice(None))
            self._views_len = len(self.replay)
        self._views = (st["observation"], st["action"], st["next", "reward"], st["next", "observation"],
                       st["next", "terminated"])
        if self.n_step > 1:
            self._views += (st["steps_to_next_obs"],)
        return self._views

    def _discount(self, steps):
        """gamma^k (b, 1) in the dtype TorchRL's estimator computes it in (its gamma buffer's)."""
        return torch.as_tensor(self.gamma, dtype=torch.float32, device=steps.device).pow(steps).reshape(-1, 1)

    def _sample_stacked(self):
        """A uniform mini-batch: ([s; s'] (2b, obs_dim), a, r, terminated, discount or None),
        gathered from the replay storage into a preallocated buffer (no concatenation)."""
        stale = self._views is None or (self._views_len is not None and self._views_len != len(self.replay))
        obs, act, rew, nobs, term, *steps = self._storage_views() if stale else self._views
        b = self.batch_size
        if getattr(self, "_x", None) is None or self._x.shape[1] != obs.shape[1]:
            self._x = torch.empty(2 * b, obs.shape[1], dtype=obs.dtype, device=obs.device)
        idx = torch.randint(len(self.replay), (b,), device=obs.device)
        torch.index_select(obs, 0, idx, out=self._x[:b])
        torch.index_select(nobs, 0, idx, out=self._x[b:])
        pick = lambda t: torch.index_select(t, 0, idx)  # noqa: E731
        disc = self._discount(pick(steps[0])) if steps else None
        return self._x, pick(act), pick(rew).reshape(-1, 1), pick(term).reshape(-1, 1).to(obs.dtype), disc

    def sample(self):
        """A uniform mini-batch (s, a, r, s', terminated)."""
        x, act, rew, term, _ = self._sample_stacked()
        b = self.batch_size
        return x[:b].clone(), act, rew, x[b:].clone(), term

    def _apply(self, loss, grads):
        self._adam_step(grads)
        self.loss_sum += loss
        self._record(*self._last_td_q)
        self.count += 1

    def update(self, n: int):
        if self.demos is not None and self.n_demo:
            for _ in range(n):
                x, act, rew, term, disc = self._sample_with_demos(self.batch_size - self.n_demo)
                self._apply(*self._loss_and_grads(x, act, rew, term, n_demo=self.n_demo, td_weight=self._td_weight,
                                                  discount=disc))
            return
        for _ in range(n):
            x, act, rew, term, disc = self._sample_stacked()
            self._apply(*self._loss_and_grads(x, act, rew, term, discount=disc))

    # -- demonstrations (DQfD-style): a fixed set of expert transitions, a share of every batch
    demos = None
    n_demo = 0              # trailing rows of a batch with the margin loss: demo transitions + labels
    n_demo_tr = 0
    demo_margin = 0.8
    demo_weight = 1.0

    def set_demos(self, demos: dict, *, fraction: float, margin: float, weight: float):
        """demos: tensors obs (N, d), action (N,), reward (N,), next_obs (N, d), terminated (N,)."""
        self.demos = {k: v.to(self.params[0].device) for k, v in demos.items()}
        self.n_demo_tr = max(1, round(fraction * self.batch_size)) if fraction > 0 else 0
        self.n_demo = self.n_demo_tr + self.n_label
        self.demo_margin, self.demo_weight = float(margin), float(weight)

    labels = None           # DAgger labels: states the agent visited, with the expert's action
    n_label = 0
    _td_weight = None

    def add_labels(self, obs, action, *, fraction: float, cap: int = 200_000):
        """Expert actions for states the agent visited (margin loss only, no TD); the newest cap kept."""
        obs, action = obs.to(self.params[0].device), action.to(self.params[0].device)
        if self.labels is not None:
            obs = torch.cat([self.labels["obs"], obs])[-cap:]
            action = torch.cat([self.labels["action"], action])[-cap:]
        self.labels = {"obs": obs, "action": action}
        if self.demos is None:
            raise ValueError("add_labels needs demonstrations first (set_demos)")
        self.n_label = max(1, round(fraction * self.batch_size)) if fraction > 0 else 0
        self.n_demo = self.n_demo_tr + self.n_label
        w = torch.ones(self.batch_size, 1, device=obs.device)
        w[self.batch_size - self.n_label:] = 0.0
        self._td_weight = w

    def _sample_with_demos(self, n_replay: int):
        """[s; s'] (2b, d), a, r, terminated, discount or None: n_replay rows from the replay, then
        the demo rows (one-step transitions, then DAgger labels, which carry s' = s and no TD weight)."""
        d = self.demos
        nd = self.batch_size - n_replay - (self.n_label if self.labels is not None else 0)
        j = torch.randint(d["obs"].shape[0], (nd,), device=d["obs"].device)
        ones = torch.ones(nd, dtype=torch.int64, device=d["obs"].device)
        parts = [(d["obs"][j], d["action"][j], d["reward"][j].reshape(-1, 1), d["next_obs"][j],
                  d["terminated"][j].reshape(-1, 1), ones)]
        if self.labels is not None and self.n_label:
            lab = self.labels
            k = torch.randint(lab["obs"].shape[0], (self.n_label,), device=lab["obs"].device)
            zero = torch.zeros(self.n_label, 1, device=lab["obs"].device)
            parts.append((lab["obs"][k], lab["action"][k], zero, lab["obs"][k], zero + 1.0,
                          torch.ones(self.n_label, dtype=torch.int64, device=zero.device)))
        if n_replay:
            obs, act, rew, nobs, term, *steps = self._views or self._storage_views()
            i = torch.randint(len(self.replay), (n_replay,), device=obs.device)
            parts.insert(0, (obs[i], act[i], rew[i].reshape(-1, 1), nobs[i], term[i].reshape(-1, 1).to(obs.dtype),
                             steps[0][i] if steps else torch.ones_like(act[i])))
        o, a, r, no, t, k = (torch.cat(x) for x in zip(*parts))
        return torch.cat([o, no]), a, r, t, (self._discount(k) if self.n_step > 1 else None)

    def pretrain(self, n: int):
        """n updates on demonstrations only (before any environment step)."""
        for _ in range(n):
            x, act, rew, term, disc = self._sample_with_demos(0)
            self._apply(*self._loss_and_grads(x, act, rew, term, n_demo=self.batch_size, discount=disc))

    @torch.no_grad()
    def soft_update(self):
        torch._foreach_lerp_(self.target, [p.detach() for p in self.params], 1.0 - self.soft_update_zeta)

    def target_parameters(self):
        return self.target

    def state_dict(self):
        sd = {"optim": self.optim.state_dict(), "target": [t.clone() for t in self.target]}
        if self.labels is not None:         # DAgger labels are run state (demonstrations are regenerated)
            sd["labels"] = {**self.labels, "n_label": self.n_label}
        return sd

    def load_state_dict(self, sd):
        self.optim.load_state_dict(sd["optim"])
        self._adam_state()
        for t, s in zip(self.target, sd["target"]):
            t.copy_(s)
        if "labels" in sd:
            lab = sd["labels"]
            self.labels = None
            self.add_labels(lab["obs"], lab["action"], fraction=lab["n_label"] / self.batch_size)
