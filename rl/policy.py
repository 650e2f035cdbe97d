"""The Q-network, greedy policies over the simulator, and the checkpoint format.

Checkpoint (``torch.save`` dict, written atomically). Every checkpoint the trainer writes
(``checkpoints/epoch_NNN.pt``, ``best.pt``, ``last.pt``) holds::

    {"format": "fe3lite.ddqn", "version": 1,
     "net": {"obs_dim": 10, "n_actions": 91, "hidden": [64, 64, 64], "activation": "leaky_relu",
             "dueling": False, "obs_ownship": False},   # both optional; absent means False
     # obs_dim: SimConfig.obs_dim of its simulator, 10 (+ 2 with obs_ownship) + 8 x obs_intruders
     "qnet": <state_dict>,
     "run_config": <TrainConfig.to_dict(), the simulator config under "sim">,
     "progress": {"epoch": int, "transitions": int, "updates": int}}   # best.pt: also "best": True

``last.pt`` adds what resuming needs: ``"best"`` (the best epoch so far), ``"learner"``
(``{"optim": Adam state, "target": target-network parameters}``), ``"egreedy"``,
``"replay"`` (the replay buffer), ``"history"`` (the metrics rows) and ``"rng"``
(``{"torch": ..., "cuda": [...]}``). ``save_checkpoint`` writes the minimal form (format,
version, net, qnet, plus any extra keys given). Only "format", "version", "net" and "qnet"
are needed to act. A network reads observations of one width: a simulator whose
``config.obs_dim`` or ``obs_ownship`` differs (another ``obs_intruders``, or the ownship's block
with or without) is refused (``GreedyPolicy``,
``check_fits``); the number of intruders itself may differ.
"""

import os

import torch
from torch import nn

from fe3lite.atomic import atomic_file

CHECKPOINT_FORMAT = "fe3lite.ddqn"
CHECKPOINT_VERSION = 1
ACTIVATIONS = {"leaky_relu": nn.LeakyReLU, "relu": nn.ReLU, "tanh": nn.Tanh}


NET_KEYS = ("obs_dim", "n_actions", "hidden", "activation")       # required; "dueling" is optional (False)


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message says why."""


class DuelingHead(nn.Module):
    """Q(s, a) = V(s) + A(s, a) - mean_a A(s, a) from one (..., 1 + n_actions) tensor [V, A]
    (Wang et al. 2016, Eq. 9; the combination of TorchRL's ``DuelingMlpDQNet``)."""

    def forward(self, va):
        v, a = va[..., :1], va[..., 1:]
        return v + a - a.mean(dim=-1, keepdim=True)


def build_qnet(obs_dim: int = 10, n_actions: int = 91, hidden=(64, 64, 64), activation: str = "leaky_relu",
               dueling: bool = False):
    """MLP obs_dim -> hidden... -> n_actions (memorandum 3: 10 -> 64 -> 64 -> 64 -> 91, LeakyReLU).

    dueling: the last layer gives [V, A] (1 + n_actions outputs from the shared trunk), combined
    by ``DuelingHead``. TorchRL's ``DuelingMlpDQNet`` gives each stream its own hidden layers;
    linear streams on the shared trunk keep the network a ``Sequential`` of Linear layers, which
    the fused learner's hand-written backward pass needs."""
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation={activation!r} is invalid: must be one of {sorted(ACTIVATIONS)}")
    layers, d = [], obs_dim
    for h in hidden:
        layers += [nn.Linear(d, h), ACTIVATIONS[activation]()]
        d = h
    if dueling:
        return nn.Sequential(*layers, nn.Linear(d, 1 + n_actions), DuelingHead())
    layers.append(nn.Linear(d, n_actions))
    return nn.Sequential(*layers)


def obs_ownship_of(obs_dim: int) -> bool:
    """Whether an observation of ``obs_dim`` features carries the ownship's block: the widths are
    10 + 8 k without it and 12 + 8 k with it, so the width tells."""
    from fe3lite.layout import OBS_DIM, OBS_NEIGHBOUR, OBS_OWN

    return (obs_dim - OBS_DIM) % len(OBS_NEIGHBOUR) == len(OBS_OWN)


def obs_intruders_of(obs_dim: int) -> int:
    """The ``SimConfig.obs_intruders`` whose observation has ``obs_dim`` features."""
    from fe3lite.layout import OBS_DIM, OBS_NEIGHBOUR, OBS_OWN

    return (obs_dim - OBS_DIM - obs_ownship_of(obs_dim) * len(OBS_OWN)) // len(OBS_NEIGHBOUR)


def _obs_fields(obs_dim: int) -> str:
    return f"obs_ownship={obs_ownship_of(obs_dim)}, obs_intruders={obs_intruders_of(obs_dim)}"


def fit_error(source, net_obs_dim: int, sim_obs_dim: int) -> str:
    mine = _obs_fields(net_obs_dim)
    return (f"{source}: the network reads {net_obs_dim} observation features (SimConfig {mine}), the simulator "
            f"gives {sim_obs_dim} ({_obs_fields(sim_obs_dim)}): fly it with SimConfig({mine})")


def check_fits(net: dict, config, path="checkpoint"):
    """Refuse a checkpoint's "net" whose observation is not ``config``'s (its width ``obs_dim``,
    which also tells the ownship's block)."""
    if net["obs_dim"] != config.obs_dim:
        raise CheckpointError(fit_error(path, net["obs_dim"], config.obs_dim))


class GreedyPolicy:
    """policy(sim) -> argmax_a Q(sim.obs, a) as int64 (B,), for ``fe3lite.rollout.run``.
    A simulator whose observation width is not the network's input width is refused
    (CheckpointError naming ``source``)."""

    def __init__(self, qnet: nn.Module, source: str = "policy"):
        self.qnet = qnet
        self.source = source
        first = next((m for m in qnet.modules() if isinstance(m, nn.Linear)), None)
        self.obs_dim = first.in_features if first is not None else None

    @torch.no_grad()
    def q_values(self, sim) -> torch.Tensor:
        """Q(sim.obs, .) as (B, n_actions)."""
        if self.obs_dim is not None and sim.obs.shape[-1] != self.obs_dim:
            raise CheckpointError(fit_error(self.source, self.obs_dim, sim.obs.shape[-1]))
        return self.qnet(sim.obs)

    @torch.no_grad()
    def __call__(self, sim):
        return self.q_values(sim).argmax(dim=-1)


class ShieldedPolicy(GreedyPolicy):
    """``GreedyPolicy`` through the geometric shield (``baselines.shield``): the greedy action
    among the courses it leaves."""

    def __init__(self, qnet: nn.Module, source: str = "policy", shield=None):
        from baselines.shield import ShieldConfig

        super().__init__(qnet, source)
        self.shield = shield if shield is not None else ShieldConfig()

    @torch.no_grad()
    def __call__(self, sim):
        from baselines.shield import shielded

        return shielded(self.q_values(sim), sim, self.shield)


class _ShieldStage(nn.Module):
    def __init__(self, sim, shield):
        super().__init__()
        self.sim, self.shield = sim, shield

    @torch.no_grad()
    def forward(self, action, action_value):
        from baselines.shield import pick, safe_actions

        safe, miss = safe_actions(self.sim, self.shield)
        a = action.reshape(-1).long()
        best = pick(action_value.reshape(safe.shape), safe, miss)
        ok = safe.gather(1, a.clamp(0, safe.shape[1] - 1)[:, None])[:, 0]
        return torch.where(ok, a, best).reshape(action.shape).to(action.dtype)


def shield_module(sim, shield=None):
    """Collector stage after epsilon-greedy (a ``TensorDictModule``): an action the shield
    (``baselines.shield``) forbids on ``sim`` now is replaced by the greedy action among the ones
    it leaves (``action_value``: the actor's Q-values); explored actions it allows are kept."""
    from baselines.shield import ShieldConfig
    from tensordict.nn import TensorDictModule

    stage = _ShieldStage(sim, shield if shield is not None else ShieldConfig())
    return TensorDictModule(stage, in_keys=["action", "action_value"], out_keys=["action"])


def atomic_torch_save(obj, path):
    """torch.save, atomically (see ``fe3lite.atomic``)."""
    with atomic_file(path, "wb") as f:
        torch.save(obj, f)


def save_checkpoint(path, qnet, net_spec: dict, **extra):
    atomic_torch_save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "net": dict(net_spec),
                       "qnet": qnet.state_dict(), **extra}, path)


def read_checkpoint(path, map_location="cpu") -> dict:
    path = os.fspath(path)
    if os.path.isdir(path):
        raise CheckpointError(f"{path}: is a directory; give a checkpoint file (e.g. {path}/checkpoints/best.pt)")
    if not os.path.isfile(path):
        raise CheckpointError(f"{path}: no such checkpoint file")
    if os.path.getsize(path) == 0:
        raise CheckpointError(f"{path}: is empty (0 bytes), not a checkpoint")
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for corrupt files
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not an fe3lite DDQN checkpoint (format tag missing)")
    if ck.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint version {ck.get('version')!r} is not supported "
                              f"(expected {CHECKPOINT_VERSION})")
    for k in ("net", "qnet"):
        if k not in ck:
            raise CheckpointError(f"{path}: field {k!r} is missing")
    check_net_spec(ck["net"], path)
    if not isinstance(ck["qnet"], dict) or not all(isinstance(v, torch.Tensor) for v in ck["qnet"].values()):
        raise CheckpointError(f"{path}: field 'qnet' must be a state dict (parameter name -> tensor), "
                              f"got {type(ck['qnet']).__name__}")
    run_cfg = ck.get("run_config")
    if run_cfg is not None and not isinstance(run_cfg, dict):
        raise CheckpointError(f"{path}: field 'run_config' must be a dict, got {type(run_cfg).__name__}")
    if run_cfg:                         # every field checked, named as in the run that wrote it
        from fe3lite.config import ConfigError

        from .config import TrainConfig

        try:
            TrainConfig.from_dict(run_cfg)
        except ConfigError as e:
            raise CheckpointError(f"{path}: run_config: {e}") from None
    return ck


def check_net_spec(net, path="checkpoint"):
    """Refuse a "net" entry that does not describe a Q-network this simulator can feed."""
    from fe3lite.layout import MAX_INTRUDERS, OBS_DIM, OBS_NEIGHBOUR, OBS_OWN
    from fe3lite.params import MAX_ACTIONS

    if not isinstance(net, dict):
        raise CheckpointError(f"{path}: field 'net' must be a dict ({NET_KEYS}), got {type(net).__name__}")
    missing = [k for k in NET_KEYS if k not in net]
    if missing:
        raise CheckpointError(f"{path}: net metadata lacks {missing} (needs {NET_KEYS})")
    hidden, n = net["hidden"], net["n_actions"]
    own = net.get("obs_ownship", False)
    if not isinstance(own, bool):
        raise CheckpointError(f"{path}: net obs_ownship={own!r} is invalid: must be true or false")
    d, nb, first = net["obs_dim"], len(OBS_NEIGHBOUR), OBS_DIM + own * len(OBS_OWN)
    if (not isinstance(d, int) or isinstance(d, bool) or d < first or (d - first) % nb
            or (d - first) // nb >= MAX_INTRUDERS):
        raise CheckpointError(f"{path}: net obs_dim={d!r} is invalid: with obs_ownship={own} the simulator's "
                              f"observation has {first} + {nb} x obs_intruders entries (obs_intruders in "
                              f"0..{MAX_INTRUDERS - 1})")
    if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= MAX_ACTIONS:
        raise CheckpointError(f"{path}: net n_actions={n!r} is invalid: must be an int in 1..{MAX_ACTIONS}")
    from .config import MAX_LAYERS, MAX_WIDTH

    if (not isinstance(hidden, (list, tuple)) or not 1 <= len(hidden) <= MAX_LAYERS
            or not all(isinstance(h, int) and not isinstance(h, bool) and 0 < h <= MAX_WIDTH for h in hidden)):
        raise CheckpointError(f"{path}: net hidden={hidden!r} is invalid: must be a list of 1..{MAX_LAYERS} layer "
                              f"widths, each an int in 1..{MAX_WIDTH:,}")
    if not isinstance(net["activation"], str) or net["activation"] not in ACTIVATIONS:
        raise CheckpointError(f"{path}: net activation={net['activation']!r} is invalid: must be one of "
                              f"{sorted(ACTIVATIONS)}")
    if not isinstance(net.get("dueling", False), bool):
        raise CheckpointError(f"{path}: net dueling={net['dueling']!r} is invalid: must be true or false")


def load_qnet(path, device="cpu") -> nn.Module:
    ck = read_checkpoint(path)
    net = ck["net"]
    dueling = net.get("dueling", False)
    qnet = build_qnet(net["obs_dim"], net["n_actions"], tuple(net["hidden"]), net["activation"], dueling)
    try:
        qnet.load_state_dict(ck["qnet"])
    except RuntimeError as e:
        kind = "a dueling head (dueling: true)" if dueling else "a plain head (no 'dueling', or dueling: false)"
        raise CheckpointError(f"{path}: weights do not match the network it declares, with {kind} "
                              f"({' '.join(str(e).split())})") from None
    for name, t in qnet.state_dict().items():
        if not torch.isfinite(t).all():
            raise CheckpointError(f"{path}: weight {name} holds NaN or inf: this network cannot act "
                                  "(a diverged run? use an earlier epoch_NNN.pt)")
    return qnet.to(device).eval()


def load_policy(path, device="cpu") -> GreedyPolicy:
    """Greedy policy of a checkpoint, ready for ``fe3lite.rollout.run``."""
    return GreedyPolicy(load_qnet(path, device), source=os.fspath(path))
