"""The evaluation sets: one definition, shared by training-time validation (``rl/``) and the
resolver comparison (``experiments/compare.py``).

Every set is a fixed generated scenario set (generator, parameters and seed below) plus the
simulator configuration it is flown with. The seeds are reserved for evaluation: training
scenarios must be drawn from other seeds (2 and 1001-1099 are never used for training; the
validation seed 2 is the one ``rl.config`` validates with by default, train seed 1).

| name                  | count  | seed | scenarios                                            | simulator         |
|-----------------------|--------|------|------------------------------------------------------|-------------------|
| ``paper_validation``  | 100    | 2    | paper family, intruder from the right (memorandum)   | default           |
| ``test_10k``          | 10,000 | 1002 | paper family, both sides                             | default           |
| ``stress_offset``     | 1,000  | 1003 | both sides, crossing-time offset U[-7, 7] s (d_cpa != 0, still < R_nmac) | default |
| ``stress_speed``      | 1,000  | 1004 | both sides, ownship and intruder airspeed U[10, 20] m/s | default        |
| ``stress_wind``       | 1,000  | 1005 | both sides, constant wind U[0, 10] m/s, direction U[0, 360) | default    |
| ``stress_late``       | 1,000  | 1006 | both sides, paper family                             | look-ahead 90 s   |
| ``multi_k2``          | 1,000  | 1012 | ``multi`` family, 2 intruders (intruder 0: paper family, both sides) | ``n_intruders=2`` |
| ``multi_k4``          | 1,000  | 1014 | ``multi`` family, 4 intruders                        | ``n_intruders=4`` |
| ``multi_k8``          | 1,000  | 1018 | ``multi`` family, 8 intruders                        | ``n_intruders=8`` |

``NAMES`` are the pairwise sets (the memorandum's family and its stress variants);
``MULTI_NAMES`` the multi-intruder ones (docs/spec.md §7: intruder 0 and the ownship are a
paper-family encounter, further intruders cross the ownship's route at random points and
times; K = 1 of that family is the paper family, i.e. ``test_10k``'s). They are flown with the
pairwise observation (``obs_intruders=0``), so a pairwise-trained policy can fly them.

Why +-7 s for the offset set: with equal speeds V and relative heading dpsi the original miss
distance is V |dt| cos(dpsi / 2), at most 20 * 7 * cos(10 deg) = 138 m < 152.4 m, so every
scenario is still a real conflict, now with d_cpa != 0.
"""

from dataclasses import dataclass

from .config import SimConfig
from .scenarios import ScenarioSet, generate

VALIDATION_SEED = 2
TEST_SEED = 1002
STRESS_SEEDS = {"stress_offset": 1003, "stress_speed": 1004, "stress_wind": 1005, "stress_late": 1006}
MULTI_SEEDS = {"multi_k2": 1012, "multi_k4": 1014, "multi_k8": 1018}
RESERVED_SEEDS = (VALIDATION_SEED, *range(1001, 1100))

LATE_LOOKAHEAD_S = 90.0


@dataclass(frozen=True)
class EvalSet:
    """A named scenario set and the simulator configuration it is evaluated with."""

    name: str
    description: str
    scenarios: ScenarioSet
    sim_config: SimConfig

    def __len__(self):
        return len(self.scenarios)

    def describe(self) -> dict:
        """Provenance of the set, JSON-able (for result files)."""
        return {"name": self.name, "description": self.description, "count": len(self.scenarios),
                "generator": self.scenarios.generator, "seed": self.scenarios.seed,
                "params": self.scenarios.params, "lookahead_s": self.sim_config.lookahead_s,
                "n_intruders": self.sim_config.n_intruders}


def _count(name, count, default):
    count = default if count is None else count
    if not isinstance(count, int) or isinstance(count, bool) or count < 1:
        raise ValueError(f"{name}: count={count!r} is invalid: must be an int >= 1")
    return count


def _base(config):
    if config is None:
        return SimConfig()
    if not isinstance(config, SimConfig):
        raise TypeError(f"config: expected a SimConfig, got {type(config).__name__}")
    return config


def paper_validation(count: int | None = None, config: SimConfig | None = None) -> EvalSet:
    """The memorandum's 100 fixed validation scenarios: paper family, right side (as trained)."""
    n = _count("paper_validation", count, 100)
    sc = generate("paper", n, seed=VALIDATION_SEED, params={"side": "right"})
    return EvalSet("paper_validation", "paper family, intruder from the right", sc, _base(config))


def test_10k(count: int | None = None, config: SimConfig | None = None) -> EvalSet:
    """10,000 paper-family scenarios from both sides (left ones are mirrored for the policy)."""
    n = _count("test_10k", count, 10_000)
    sc = generate("paper", n, seed=TEST_SEED, params={"side": "both"})
    return EvalSet("test_10k", "paper family, both sides", sc, _base(config))


def stress_offset(count: int | None = None, config: SimConfig | None = None) -> EvalSet:
    """Crossing-time offset U[-7, 7] s: the original routes miss by 0-138 m (d_cpa != 0)."""
    n = _count("stress_offset", count, 1000)
    sc = generate("paper", n, seed=STRESS_SEEDS["stress_offset"],
                  params={"side": "both", "crossing_time_offset_s": [-7.0, 7.0]})
    return EvalSet("stress_offset", "crossing-time offset U[-7, 7] s (d_cpa != 0)", sc, _base(config))


def stress_speed(count: int | None = None, config: SimConfig | None = None) -> EvalSet:
    """Speed mix: ownship and intruder airspeeds each U[10, 20] m/s."""
    n = _count("stress_speed", count, 1000)
    sc = generate("paper", n, seed=STRESS_SEEDS["stress_speed"],
                  params={"side": "both", "own_speed_m_s": [10.0, 20.0], "intruder_speed_m_s": [10.0, 20.0]})
    return EvalSet("stress_speed", "airspeeds U[10, 20] m/s (both vehicles)", sc, _base(config))


def stress_wind(count: int | None = None, config: SimConfig | None = None) -> EvalSet:
    """Constant wind of speed U[0, 10] m/s from a uniform direction."""
    n = _count("stress_wind", count, 1000)
    sc = generate("paper", n, seed=STRESS_SEEDS["stress_wind"], params={"side": "both", "wind_speed_m_s": [0.0, 10.0]})
    return EvalSet("stress_wind", "constant wind U[0, 10] m/s", sc, _base(config))


def stress_late(count: int | None = None, config: SimConfig | None = None) -> EvalSet:
    """Late detection: the simulator's look-ahead is 90 s instead of 180 s."""
    n = _count("stress_late", count, 1000)
    sc = generate("paper", n, seed=STRESS_SEEDS["stress_late"], params={"side": "both"})
    return EvalSet("stress_late", f"late detection, look-ahead {LATE_LOOKAHEAD_S:g} s", sc,
                   _base(config).replace(lookahead_s=LATE_LOOKAHEAD_S))


def _multi(name, k, count, config):
    n = _count(name, count, 1000)
    sc = generate("multi", n, seed=MULTI_SEEDS[name], params={"n_intruders": k, "paper": {"side": "both"}})
    return EvalSet(name, "multi family: a paper-family encounter and crossing intruders", sc,
                   _base(config).replace(n_intruders=k))


def multi_k2(count: int | None = None, config: SimConfig | None = None) -> EvalSet:
    """Two intruders: a paper-family encounter plus one crossing the ownship's route."""
    return _multi("multi_k2", 2, count, config)


def multi_k4(count: int | None = None, config: SimConfig | None = None) -> EvalSet:
    """Four intruders: a paper-family encounter plus three crossing the ownship's route."""
    return _multi("multi_k4", 4, count, config)


def multi_k8(count: int | None = None, config: SimConfig | None = None) -> EvalSet:
    """Eight intruders: a paper-family encounter plus seven crossing the ownship's route."""
    return _multi("multi_k8", 8, count, config)


_PAIRWISE = (paper_validation, test_10k, stress_offset, stress_speed, stress_wind, stress_late)
_MULTI = (multi_k2, multi_k4, multi_k8)
SETS = {f.__name__: f for f in (*_PAIRWISE, *_MULTI)}
NAMES = tuple(f.__name__ for f in _PAIRWISE)
MULTI_NAMES = tuple(f.__name__ for f in _MULTI)


def get(name: str, count: int | None = None, config: SimConfig | None = None) -> EvalSet:
    """An evaluation set by name (see the module table); count overrides its default size
    (the first ``count`` scenarios of the same seed: a smaller set is a prefix of the full one)."""
    if name not in SETS:
        raise ValueError(f"evaluation set {name!r} is unknown; available: {', '.join(SETS)}")
    return SETS[name](count, config)
