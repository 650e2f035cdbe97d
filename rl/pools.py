"""Training scenario pools and demonstrations (docs/results/levers.md).

- ``training_pool``: the training scenarios of a run. ``train_mix="paper"`` is the memorandum's
  set (paper family, ``train_side``); ``"mixed"`` draws equal parts of the paper family (both
  sides) and of the stress families' parameter ranges (crossing-time offset U[-7, 7] s,
  airspeeds U[10, 20] m/s, wind U[0, 10] m/s), each part from its own seed derived from
  ``train_seed``; ``"mixed-late"`` adds a fifth part, encounters starting 1,900 m from the
  conflict point (found 70-95 s before it: late detection by geometry). No seed reserved for evaluation (``fe3lite.evalsets.RESERVED_SEEDS``) is used.
  With ``generator="multi"`` (K > 1 intruders, docs/spec.md §7) every part is the multi family
  whose intruder 0 and ownship are that part's paper family (``family_params``).
- ``family_params``: the ``fe3lite.generate`` params of a run's scenario family.
- ``exhaustive_demos``: the transitions of the exhaustive search's episodes on a set of
  scenarios, (s, a, r, s', terminated), for demonstration losses and pretraining.
"""

import numpy as np
import torch

import fe3lite
from fe3lite.config import ConfigError
from fe3lite.evalsets import RESERVED_SEEDS
from fe3lite.layout import F
from fe3lite.scenarios import ScenarioSet

MIXED_PARTS = (
    {"side": "both"},
    {"side": "both", "crossing_time_offset_s": [-7.0, 7.0]},
    {"side": "both", "own_speed_m_s": [10.0, 20.0], "intruder_speed_m_s": [10.0, 20.0]},
    {"side": "both", "wind_speed_m_s": [0.0, 10.0]},
)


# "mixed-late" adds encounters that start 1900 m from the conflict point, so that the conflict is
# found 70-95 s before it (at the start, t_in = (1900 m - R / (2 sin(dpsi / 2))) / 20 m/s): the late
# detections of the stress_late set's 90 s look-ahead, by geometry, with the 180 s look-ahead
LATE_PART = {"side": "both", "distance_to_conflict_m": 1900.0}
MIXES = {"mixed": MIXED_PARTS, "mixed-late": MIXED_PARTS + (LATE_PART,)}


def part_seeds(train_seed: int, mix: str = "mixed") -> list:
    """Seeds of the mixed pool's parts: 10,000 + 10 x train_seed + part (clear of the evaluation seeds)."""
    return [10_000 + 10 * train_seed + k for k in range(len(MIXES[mix]))]


def family_params(generator: str, paper: dict, generator_params=None, n_intruders: int = 1) -> dict:
    """``fe3lite.generate(generator, ..., params=...)`` params: the paper family's ``paper`` fields
    as they are, or the multi family of ``n_intruders`` with them as its pairwise part (plus
    ``generator_params``: further ``MultiParams`` fields)."""
    if generator == "paper":
        return dict(paper)
    return {**dict(generator_params or {}), "n_intruders": n_intruders, "paper": dict(paper)}


def training_pool(count: int, seed: int, mix: str, side: str, generator: str = "paper", generator_params=None,
                  n_intruders: int = 1) -> ScenarioSet:
    family = lambda paper: family_params(generator, paper, generator_params, n_intruders)  # noqa: E731
    if mix == "paper":
        if seed in RESERVED_SEEDS:
            raise ConfigError(f"TrainConfig.train_seed={seed} is invalid: it is reserved for evaluation sets")
        return fe3lite.generate(generator, count, seed=seed, params=family({"side": side}))
    if mix not in MIXES:
        raise ConfigError(f"TrainConfig.train_mix={mix!r} is invalid: must be 'paper', 'mixed' or 'mixed-late'")
    mixed = MIXES[mix]
    sizes = [count // len(mixed) + (k < count % len(mixed)) for k in range(len(mixed))]
    parts = [fe3lite.generate(generator, n, seed=s, params=family(p))
             for n, s, p in zip(sizes, part_seeds(seed, mix), mixed) if n > 0]
    table = np.concatenate([p.table for p in parts])
    labels = {k: np.concatenate([p.labels[k] for p in parts]) for k in parts[0].labels}
    # interleave the parts so that any slice of the pool mixes them
    order = np.argsort(np.concatenate([np.arange(len(p.table)) * len(parts) + j for j, p in enumerate(parts)]),
                       kind="stable")
    return ScenarioSet(table[order], {k: v[order] for k, v in labels.items()}, generator,
                       {"mixed": [family(p) for p in mixed]}, seed)


@torch.no_grad()
def exhaustive_demos(scenarios: ScenarioSet, sim_config, device, batch_size: int = 2048) -> dict:
    """Transitions of the exhaustive search's episodes: obs, action, reward, next_obs, terminated."""
    from baselines.exhaustive import Exhaustive

    out = {k: [] for k in ("obs", "action", "reward", "next_obs", "terminated")}
    n = len(scenarios)
    for lo in range(0, n, batch_size):
        chunk = scenarios.select(np.arange(lo, min(n, lo + batch_size)))
        sim = fe3lite.Simulator(len(chunk), sim_config, device=device)
        sim.reset(chunk)
        resolver = Exhaustive()
        while bool(sim.connected.any()):
            valid = sim.connected.clone()
            obs = sim.obs[valid].clone()
            act = resolver(sim)
            sim.step(act, check=False)
            out["obs"].append(obs)
            out["action"].append(act[valid])
            out["reward"].append(sim.reward[valid].clone())
            out["next_obs"].append(sim.obs[valid].clone())
            out["terminated"].append((sim.flags[valid, F.terminated] != 0).float())
    return {k: torch.cat(v) for k, v in out.items()}
