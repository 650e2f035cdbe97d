"""Training configuration: one frozen dataclass per run, presets, and command-line overrides.

Presets:

- ``paper``: exactly the memorandum / docs/spec.md §4.5 protocol (150 right-side training scenarios,
  50 epochs, 100 fixed validation scenarios, 100 updates of 256 per collected time step,
  epsilon 1 -> 0.25 over 500k transitions, replay 300k, Adam 1e-5, gamma 0.99, soft update
  zeta 0.99, MLP 3 x 64 LeakyReLU, no NMAC penalty, reward distance in m).
- ``quick``: the README's main job: a few minutes on 2 CPU cores.
- ``large``: thousands of parallel scenarios (for a GPU).
- ``default``: the shipped model ``models/default.pt``: the ``energy`` reward, a mixed pool of
  100,000 training scenarios (256 per epoch; ``mixed-late``: the paper family, the stress
  families' ranges and late-detection encounters), demonstrations from the exhaustive search
  (pretraining and a share of every batch), the ownship's block in the observation
  (``sim.obs_ownship``), acting through the geometric shield (``shield``, baselines/shield.py),
  validation on seed 3 (no evaluation set).
- ``tiny``: seconds; for smoke tests.
- ``multi-quick``: the multi-intruder family (docs/spec.md §7): 4 intruders per scenario, the 2
  nearest besides the most urgent one in the observation (26 features), intruders from both
  sides, 3 short epochs (a few minutes on 2 CPU cores).
"""

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from fe3lite.config import ConfigError, RewardConfig, SimConfig, from_dict, to_dict


SEED_LIMIT = 2 ** 63 - 1         # torch and NumPy seeds are 64-bit
MAX_SCENARIOS = 10_000_000       # as fe3lite.generate
MAX_LAYERS, MAX_WIDTH = 64, 16_384
# upper bounds of the int fields (what the seeding, the scenario generator and memory allow)
_INT_CAPS = {"seed": SEED_LIMIT, "train_seed": SEED_LIMIT, "val_seed": SEED_LIMIT,
             "train_scenarios": MAX_SCENARIOS, "val_scenarios": MAX_SCENARIOS, "pool_scenarios": MAX_SCENARIOS,
             "demo_scenarios": MAX_SCENARIOS, "replay_size": 100_000_000, "batch_size": 1_000_000,
             "warmup_transitions": 100_000_000, "num_envs": MAX_SCENARIOS, "torch_threads": 1024}


def _bad(name, value, allowed):
    raise ConfigError(f"TrainConfig.{name}={value!r} is invalid: must be {allowed}")


@dataclass(frozen=True)
class TrainConfig:
    preset: str = "paper"
    name: str = ""                       # run name; runs/<name>/ (default: preset-seed<seed>)
    seed: int = 0                        # torch seed: network init, exploration, replay sampling
    device: str = "cpu"                  # "cpu", "cuda" or "auto"
    # data (docs/spec.md §4.5): scenario sets are generated with the 'paper' generator
    train_scenarios: int = 150
    train_seed: int = 1
    train_side: str = "right"            # the memorandum trains on right-side encounters only
    val_scenarios: int = 100
    val_seed: int = 2
    val_side: str = "right"
    # scenario family of the training and validation sets (docs/spec.md §7): with "multi", intruder 0
    # and the ownship are the paper family of train_side / val_side
    generator: str = "paper"             # "paper" (pairwise) or "multi" (sim.n_intruders intruders)
    generator_params: dict = field(default_factory=dict)  # multi: MultiParams fields but n_intruders, paper
    num_envs: int = 0                    # parallel scenarios in the env; 0 = all training scenarios
    shuffle: bool = False                # shuffle the training order each epoch
    epochs: int = 50
    # Double DQN (docs/spec.md §4.5)
    hidden: tuple = (64, 64, 64)
    activation: str = "leaky_relu"
    lr: float = 1e-5
    gamma: float = 0.99
    soft_update_zeta: float = 0.99       # theta- <- zeta theta- + (1 - zeta) theta, once per time step
    batch_size: int = 256
    updates_per_step: int = 100          # gradient updates per collected time step
    replay_size: int = 300_000
    warmup_transitions: int = 256        # no update before the replay holds this many transitions
    eps_init: float = 1.0
    eps_end: float = 0.25
    eps_anneal_transitions: int = 500_000
    learner: str = "fused"               # "fused" (fast, same maths) or "torchrl" (DQNLoss + Adam)
    remote: bool = False                 # run the simulator in its own process (shared memory + FIFOs)
    torch_threads: int = 1               # torch intra-op threads (0: torch's default); one is fastest for a
                                         # 64-wide MLP on a small CPU shared with the simulator's threads
    # learning levers (docs/results/levers.md); the defaults leave the memorandum's protocol as it is
    train_mix: str = "paper"             # "paper": train_side of the paper family; "mixed": + stress families;
                                         # "mixed-late": + late-detection encounters (rl/pools.py)
    pool_scenarios: int = 0              # > train_scenarios: a training pool; each epoch flies its next slice
    demo_scenarios: int = 0              # pool scenarios flown by the exhaustive search as demonstrations
    demo_fraction: float = 0.25          # share of every mini-batch drawn from the demonstrations
    demo_margin: float = 0.8             # DQfD large-margin loss: margin of the expert action
    demo_weight: float = 1.0             # ... and its weight
    pretrain_updates: int = 0            # updates on demonstrations alone before the first epoch
    dagger_states: int = 0               # states the agent visits per epoch labelled by the exhaustive search
    label_fraction: float = 0.25         # share of every mini-batch drawn from those labels (margin loss only)
    n_step: int = 1                      # n-step returns (rl/nstep.py): bootstrap gamma^k Q(s_t+k), k <= n
    dueling: bool = False                # dueling head: Q = V + A - mean(A) (rl/policy.py)
    shield: bool = False                 # act through the geometric shield (baselines/shield.py) when collecting,
                                         # validating and, by default, when the checkpoint flies
    shield_horizon_s: float | None = None  # the shield's horizon (None: the simulator's look-ahead)
    # simulator and reward (docs/spec.md §2-4)
    sim: SimConfig = field(default_factory=lambda: SimConfig(reward=RewardConfig.named("paper")))
    # outputs
    validate_with_flyout: bool = True    # validation also flies out, measuring post-resolution separation
    log_tracks: bool = True              # write runs/<name>/val_tracks.mcap: the final validation's tracks

    def __post_init__(self):
        if self.preset not in PRESETS:
            _bad("preset", self.preset, f"one of {sorted(PRESETS)}")
        ints = {"seed": 0, "train_scenarios": 1, "train_seed": 0, "val_scenarios": 1, "val_seed": 0, "num_envs": 0,
                "epochs": 1, "batch_size": 1, "updates_per_step": 0, "replay_size": 1, "warmup_transitions": 1,
                "eps_anneal_transitions": 1, "torch_threads": 0, "pool_scenarios": 0, "demo_scenarios": 0,
                "pretrain_updates": 0}
        for k, lo in ints.items():
            v = getattr(self, k)
            hi = _INT_CAPS.get(k)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo or (hi is not None and v > hi):
                _bad(k, v, f"an int >= {lo}" if hi is None else f"an int in {lo}..{hi:,}")
        if self.device not in ("cpu", "cuda", "auto"):
            _bad("device", self.device, "'cpu', 'cuda' or 'auto'")
        for k in ("train_side", "val_side"):
            if getattr(self, k) not in ("right", "left", "both"):
                _bad(k, getattr(self, k), "'right', 'left' or 'both'")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            _bad("lr", self.lr, "a finite number > 0")
        for k in ("gamma", "soft_update_zeta"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and 0 <= v <= 1):
                _bad(k, v, "in [0, 1]")
        for k in ("eps_init", "eps_end"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and 0 <= v <= 1):
                _bad(k, v, "in [0, 1]")
        if self.eps_end > self.eps_init:
            _bad("eps_end", self.eps_end, f"<= eps_init ({self.eps_init})")
        if self.learner not in ("fused", "torchrl"):
            _bad("learner", self.learner, "'fused' or 'torchrl'")
        if self.train_mix not in ("paper", "mixed", "mixed-late"):
            _bad("train_mix", self.train_mix, "'paper', 'mixed' or 'mixed-late'")
        if self.demo_scenarios > max(self.pool_scenarios, self.train_scenarios):
            _bad("demo_scenarios", self.demo_scenarios, "<= the training scenarios (pool_scenarios or train_scenarios)")
        if not (isinstance(self.demo_fraction, (int, float)) and 0 <= self.demo_fraction < 1):
            _bad("demo_fraction", self.demo_fraction, "in [0, 1)")
        for k in ("demo_margin", "demo_weight"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                _bad(k, v, "a finite number >= 0")
        if (self.demo_scenarios or self.pretrain_updates) and self.learner != "fused":
            _bad("learner", self.learner, "'fused' when demonstrations are used (demo_scenarios > 0)")
        if not isinstance(self.dagger_states, int) or isinstance(self.dagger_states, bool) or self.dagger_states < 0:
            _bad("dagger_states", self.dagger_states, "an int >= 0")
        if self.dagger_states and not self.demo_scenarios:
            _bad("dagger_states", self.dagger_states, "0 unless demo_scenarios > 0")
        if not (isinstance(self.label_fraction, (int, float)) and 0 <= self.label_fraction < 1
                and self.label_fraction + self.demo_fraction < 1):
            _bad("label_fraction", self.label_fraction, "in [0, 1) with label_fraction + demo_fraction < 1")
        if self.pretrain_updates and not self.demo_scenarios:
            _bad("pretrain_updates", self.pretrain_updates, "0 unless demo_scenarios > 0")
        if not isinstance(self.n_step, int) or isinstance(self.n_step, bool) or not 1 <= self.n_step <= 64:
            _bad("n_step", self.n_step, "an int in 1..64")
        if not isinstance(self.dueling, bool):
            _bad("dueling", self.dueling, "true or false")
        if not isinstance(self.shield, bool):
            _bad("shield", self.shield, "true or false")
        h = self.shield_horizon_s
        if h is not None and (not isinstance(h, (int, float)) or isinstance(h, bool) or not math.isfinite(h)
                              or not 0 < h <= 3600):
            _bad("shield_horizon_s", h, "null (the look-ahead) or a number of seconds in (0, 3600]")
        if h is not None and not self.shield:
            _bad("shield_horizon_s", h, "null unless shield is true")
        if self.activation not in ("leaky_relu", "relu", "tanh"):
            _bad("activation", self.activation, "'leaky_relu', 'relu' or 'tanh'")
        hidden = tuple(self.hidden) if isinstance(self.hidden, (list, tuple)) else self.hidden
        if (not isinstance(hidden, tuple) or not 1 <= len(hidden) <= MAX_LAYERS
                or not all(isinstance(h, int) and not isinstance(h, bool) and 0 < h <= MAX_WIDTH for h in hidden)):
            _bad("hidden", self.hidden, f"a list of 1..{MAX_LAYERS} layer widths, each an int in 1..{MAX_WIDTH:,}")
        object.__setattr__(self, "hidden", hidden)
        if self.batch_size > self.replay_size:
            _bad("batch_size", self.batch_size, f"<= replay_size ({self.replay_size})")
        if not isinstance(self.sim, SimConfig):
            _bad("sim", self.sim, "a SimConfig")
        if not isinstance(self.name, str) or os.path.isabs(self.name) or ".." in Path(self.name).parts:
            _bad("name", self.name, "a relative path inside the runs folder (no leading '/', no '..')")
        if self.num_envs > 65536 * 16:
            _bad("num_envs", self.num_envs, "<= 1,048,576")
        self._check_family()

    def _check_family(self):
        from fe3lite.scenarios import MultiParams, ScenarioError

        k = self.sim.n_intruders
        if self.generator not in ("paper", "multi"):
            _bad("generator", self.generator, "'paper' or 'multi'")
        if self.generator == "paper" and k > 1:
            _bad("generator", self.generator, f"'multi' when sim.n_intruders > 1 (it is {k})")
        if not isinstance(self.generator_params, dict):
            _bad("generator_params", self.generator_params, "an object of MultiParams fields")
        if self.generator == "paper" and self.generator_params:
            _bad("generator_params", self.generator_params, "{} with generator='paper' (train_side / val_side set "
                 "the paper family)")
        # JSON form (lists), so that the config compares equal to itself read back from config.json
        object.__setattr__(self, "generator_params", {name: list(v) if isinstance(v, tuple) else v
                                                      for name, v in self.generator_params.items()})
        if self.generator == "multi":
            for key in ("n_intruders", "paper"):
                if key in self.generator_params:
                    _bad("generator_params", self.generator_params, f"without {key!r} (set by "
                         + ("sim.n_intruders)" if key == "n_intruders" else "train_side / val_side)"))
            try:
                MultiParams.from_dict({**self.generator_params, "n_intruders": k})
            except ScenarioError as e:
                raise ConfigError(f"TrainConfig.generator_params: {e}") from None
            if self.demo_scenarios:
                _bad("demo_scenarios", self.demo_scenarios, "0 with generator='multi' (the exhaustive search's "
                     "demonstrations are pairwise)")

    @property
    def run_name(self) -> str:
        return self.name or f"{self.preset}-seed{self.seed}"

    @property
    def envs(self) -> int:
        return self.num_envs or self.train_scenarios

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        d["sim"] = to_dict(self.sim)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        d = dict(d)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"TrainConfig: unknown field(s) {unknown}")
        if "sim" in d and isinstance(d["sim"], dict):
            d["sim"] = from_dict(SimConfig, d["sim"])
        if "hidden" in d and isinstance(d["hidden"], list):
            d["hidden"] = tuple(d["hidden"])
        return cls(**d)


def _quick_sim():
    # the quick and large presets use the paper-km reward: the progress term in km and an NMAC
    # penalty (docs/rewards.md). With distance in m the progress reward, 0.02 per step at 20 m/s,
    # adds up over an episode to more than the terminal reward, so holding the route into the
    # NMAC returns more than resolving (docs/spec.md §4.4; docs/rewards.md).
    return SimConfig(reward=RewardConfig.named("paper-km"))


PRESETS = {
    "paper": dict(sim=SimConfig(reward=RewardConfig.named("paper"))),
    "quick": dict(epochs=30, updates_per_step=32, lr=3e-5, eps_end=0.25, eps_anneal_transitions=100_000,
                  replay_size=100_000, sim=_quick_sim()),
    "large": dict(train_scenarios=8192, val_scenarios=1000, epochs=30, updates_per_step=4, lr=3e-4, batch_size=1024,
                  eps_end=0.05, eps_anneal_transitions=2_000_000, replay_size=1_000_000, soft_update_zeta=0.95,
                  device="auto", sim=_quick_sim()),
    # the shipped model (models/default.pt): the energy reward, a 100k mixed training pool, DQfD-style
    # demonstrations from the exhaustive search (pretraining + a quarter of every batch), DAgger labels
    # (the exhaustive search from 4096 visited states per epoch, half of every batch), then Double DQN;
    # the ownship's block in the observation, and acting through the geometric shield
    "default": dict(train_mix="mixed-late", pool_scenarios=100_000, train_scenarios=256, val_seed=3, val_side="both",
                    epochs=10, updates_per_step=8, lr=1e-4, eps_init=0.2, eps_end=0.02,
                    eps_anneal_transitions=200_000, replay_size=200_000, demo_scenarios=2000, demo_fraction=0.25,
                    demo_margin=0.1, demo_weight=10.0, pretrain_updates=20_000, dagger_states=4096,
                    label_fraction=0.5, shield=True, sim=SimConfig(obs_ownship=True)),
    "tiny": dict(train_scenarios=8, val_scenarios=4, epochs=2, updates_per_step=2, batch_size=32, replay_size=4096,
                 warmup_transitions=32, eps_anneal_transitions=1000, lr=1e-3, sim=SimConfig()),
    "multi-quick": dict(generator="multi", train_scenarios=256, train_side="both", val_scenarios=100, val_side="both",
                        epochs=3, updates_per_step=8, lr=1e-4, batch_size=256, eps_end=0.1,
                        eps_anneal_transitions=100_000, replay_size=200_000,
                        sim=SimConfig(n_intruders=4, obs_intruders=2)),
}


def preset(preset_name: str, **overrides) -> TrainConfig:
    if preset_name not in PRESETS:
        raise ConfigError(f"preset={preset_name!r} is unknown; available: {sorted(PRESETS)}")
    return TrainConfig(**{**PRESETS[preset_name], **overrides, "preset": preset_name})


def _parse_value(field_type, text: str):
    """Parse a command-line override by the field's type (JSON for structured values)."""
    if field_type is bool:
        if text.lower() in ("1", "true", "yes"):
            return True
        if text.lower() in ("0", "false", "no"):
            return False
        raise ConfigError(f"expected true/false, got {text!r}")
    if field_type is int:
        try:
            return int(text)
        except ValueError:
            raise ConfigError(f"expected an int, got {text!r}") from None
    if field_type is float:
        try:
            return float(text)
        except ValueError:
            raise ConfigError(f"expected a number, got {text!r}") from None
    if field_type is str:
        return text
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        raise ConfigError(f"expected JSON, got {text!r}") from None


def apply_overrides(cfg: TrainConfig, pairs) -> TrainConfig:
    """Apply ``key=value`` overrides; nested simulator fields as ``sim.reward.w_nmac=-1``."""
    d = cfg.to_dict()
    for pair in pairs:
        if "=" not in pair:
            raise ConfigError(f"override {pair!r} is invalid: must be key=value")
        key, text = pair.split("=", 1)
        parts = key.split(".")
        target, cls = d, TrainConfig
        for p in parts[:-1]:
            sub = {"sim": SimConfig}.get(p) if cls is TrainConfig else None
            if sub is None and cls is SimConfig:
                from fe3lite.config import PowerConfig
                sub = {"power": PowerConfig, "reward": RewardConfig}.get(p)
            if sub is None or p not in target:
                raise ConfigError(f"override {key!r}: {p!r} is not a nested config of {cls.__name__}")
            target, cls = target[p], sub
        name = parts[-1]
        fields = {f.name: f for f in dataclasses.fields(cls)}
        if name not in fields:
            raise ConfigError(f"override {key!r}: {cls.__name__} has no field {name!r}; fields: {sorted(fields)}")
        if cls is SimConfig and name == "reward":          # a named reward: sim.reward=energy
            try:
                target[name] = to_dict(RewardConfig.named(text))
            except ConfigError as e:
                raise ConfigError(f"override {key!r}: {e}") from None
            continue
        default = getattr(cls(), name) if cls is not TrainConfig else getattr(TrainConfig(), name)
        try:
            target[name] = _parse_value(type(default), text)
        except ConfigError as e:
            raise ConfigError(f"override {key!r}: {e}") from None
    return TrainConfig.from_dict(d)
