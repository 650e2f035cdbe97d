"""The search space of a sweep (``experiments/sweep.py SPACE.yaml``): schema, validation, points.

A space file is YAML (docs/sweeps.md has the full schema)::

    name: lr-gamma                  # output folder runs/sweeps/<name>/ (default: the file's stem)
    preset: tiny                    # base TrainConfig preset (rl.config.PRESETS)
    set:                            # fixed overrides of the base, the train.py --set path
      epochs: 3
      log_tracks: false
    seeds: [0, 1, 2]                # TrainConfig.seed; every point runs once per seed
    design: product                 # product | one_at_a_time
    samples: 2                      # draws of the random parameters (product) / Optuna points
    params:                         # swept fields, by --set key, one distribution each
      lr: {loguniform: [1.0e-5, 1.0e-3]}
      gamma: {grid: [0.95, 0.99]}
      n_step: {grid: [1, 3, 5]}     # any TrainConfig field by its --set key
      sim.reward.w_nmac: {choice: [0.0, -1.0]}
    metric: val/deconflicted_pct    # what ASHA (and Optuna) optimise
    mode: max
    scheduler: {asha: {grace_period: 1, reduction_factor: 2}}   # or: none
    test: {set: test_10k, count: 500}                           # held-out evaluation after training

Every value a parameter can take is built into a ``TrainConfig`` when the file is loaded, so a
bad field or value fails before any trial starts, with a one-line ``SpaceError`` naming the
file, the key and what is allowed.
"""

import dataclasses
import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fe3lite.config import ConfigError, is_finite_number

from .config import MAX_SCENARIOS, PRESETS, SEED_LIMIT, TrainConfig, apply_overrides, preset

DISTRIBUTIONS = ("grid", "choice", "uniform", "loguniform")
DESIGNS = ("product", "one_at_a_time")
TOP_KEYS = ("name", "preset", "set", "seeds", "design", "samples", "params", "metric", "mode", "scheduler", "test",
            "search_seed", "description")
# fields a sweep owns itself (seeds, output names) or that must stay fixed for its references to hold
NOT_SWEPT = {"seed": "list seeds under 'seeds:'", "name": "the sweep names its trials",
             "preset": "set the base with 'preset:'", "epochs": "set it under 'set:' (ASHA's max_t)",
             "val_seed": "the validation set is shared by all trials", "val_scenarios": "see val_seed",
             "val_side": "see val_seed"}
TEST_SETS = ("paper_validation", "test_10k", "stress_offset", "stress_speed", "stress_wind", "stress_late")
METRIC_PREFIXES = ("val/", "eval/", "train/", "losses/")


class SpaceError(ValueError):
    """A malformed space file: the message names the file, the key and what is allowed."""


def override_text(value) -> str:
    """A YAML value as the text ``apply_overrides`` parses (JSON for lists and mappings)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return value
    if isinstance(value, (int, float)):
        return repr(value)
    return json.dumps(value)


@dataclass(frozen=True)
class Param:
    key: str                  # the --set key, e.g. "sim.reward.w_nmac"
    kind: str                 # one of DISTRIBUTIONS
    values: tuple             # grid/choice: the values; uniform/loguniform: (low, high)

    @property
    def discrete(self) -> bool:
        return self.kind in ("grid", "choice")


@dataclass(frozen=True)
class Space:
    path: str
    name: str
    preset: str
    fixed: tuple              # "key=value" overrides applied to the preset
    seeds: tuple
    design: str
    samples: int
    params: tuple             # of Param
    metric: str
    mode: str
    scheduler: dict           # {} (none) or {"asha": {...}}
    test_set: str
    test_count: int
    search_seed: int
    description: str = ""

    # --------------------------------------------------------------- configs -
    def base(self, seed: int | None = None) -> TrainConfig:
        cfg = apply_overrides(preset(self.preset), list(self.fixed))
        return cfg if seed is None else dataclasses.replace(cfg, seed=seed)

    def config(self, params: dict, seed: int, name: str = "") -> TrainConfig:
        """The TrainConfig of one trial: the base, the point's values, the seed.

        Values are applied parents first (``sim.reward=energy`` before ``sim.reward.w_nmac``);
        in a one-at-a-time design only the values that differ from the base are applied, so a
        point that switches to another named reward keeps that reward's own weights."""
        items = sorted(params.items(), key=lambda kv: kv[0].count("."))
        if self.design == "one_at_a_time":
            items = [(k, v) for k, v in items if self.changes(k, v)]
        pairs = list(self.fixed) + [f"{k}={override_text(v)}" for k, v in items]
        pairs += [f"seed={seed}", f"name={name}"]
        return apply_overrides(preset(self.preset), pairs)

    def base_value(self, key: str):
        """The base config's value of a --set key (a nested config by its name, e.g. the reward's)."""
        return value_in(self.base(), key)

    def changes(self, key: str, value) -> bool:
        """Whether setting ``key`` to ``value`` changes the base config."""
        base = self.base()
        return apply_overrides(base, [f"{key}={override_text(value)}"]).to_dict() != base.to_dict()

    # ---------------------------------------------------------------- points -
    def points(self) -> list:
        """The points of the basic (non-Optuna) search: dicts with ``point`` (index),
        ``varied`` (the parameter a one-at-a-time point moves; None for the base and for product
        points) and ``params`` ({key: value} for every swept parameter)."""
        if self.design == "one_at_a_time":
            # a listed value that leaves the base config as it is stands for the base (e.g. {} for obs_bounds)
            base = {p.key: next((v for v in p.values if not self.changes(p.key, v)), self.base_value(p.key))
                    for p in self.params}
            pts = [(None, dict(base))]
            for p in self.params:
                for v in p.values:
                    if self.changes(p.key, v):
                        # the other keys as the trial's config has them (another named reward
                        # brings its own weights)
                        cfg = apply_overrides(self.base(), [f"{p.key}={override_text(v)}"])
                        pts.append((p.key, {**{k: (value_in(cfg, k) if self.changes(k, value_in(cfg, k)) else base[k])
                                                for k in base}, p.key: v}))
        else:
            rng = np.random.default_rng(self.search_seed)
            grid = [p for p in self.params if p.kind == "grid"]
            rand = [p for p in self.params if p.kind != "grid"]
            combos = list(itertools.product(*[p.values for p in grid])) or [()]
            pts = []
            for _ in range(self.samples if rand else 1):
                draw = {p.key: _sample(p, rng) for p in rand}
                for combo in combos:
                    pts.append((None, {**{p.key: v for p, v in zip(grid, combo)}, **draw}))
        return [{"point": i, "varied": varied, "params": params} for i, (varied, params) in enumerate(pts)]

    def trials(self) -> list:
        """Every (point, seed) of the basic search, in order."""
        return [{**pt, "seed": s} for pt in self.points() for s in self.seeds]


def value_in(cfg: TrainConfig, key: str):
    """A config's value of a --set key (a nested config by its name, e.g. the reward's)."""
    d = cfg.to_dict()
    for p in key.split("."):
        d = d[p]
    if isinstance(d, dict) and "name" in d:
        return d["name"]
    return d


def _sample(p: Param, rng):
    if p.kind == "choice":
        return p.values[int(rng.integers(len(p.values)))]
    lo, hi = p.values
    if p.kind == "uniform":
        return float(rng.uniform(lo, hi))
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


# ------------------------------------------------------------------ loading -
def load(path) -> Space:
    """Read and validate a space file; raises SpaceError with a one-line message."""
    import yaml

    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise SpaceError(f"{path}: cannot read the space file ({e.strerror})") from None
    except UnicodeDecodeError:
        raise SpaceError(f"{path}: not a text (UTF-8) file; a space file is YAML") from None
    try:
        data = yaml.safe_load(text)
    except RecursionError:
        raise SpaceError(f"{path}: nested too deeply to be a space file") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise SpaceError(f"{path}: not valid YAML{where}: {getattr(e, 'problem', e)}") from None
    return from_dict(data, str(path), default_name=path.stem)


def from_dict(data, path: str = "<space>", default_name: str = "sweep") -> Space:
    def bad(key, msg):
        raise SpaceError(f"{path}: {key}: {msg}")

    if not isinstance(data, dict):
        raise SpaceError(f"{path}: expected a mapping at the top level (name, preset, params, ...), "
                         f"got {type(data).__name__}")
    unknown = sorted(set(data) - set(TOP_KEYS))
    if unknown:
        bad(unknown[0], f"unknown key; allowed: {', '.join(TOP_KEYS)}")

    name = data.get("name", default_name)
    if not isinstance(name, str) or not name or not all(c.isalnum() or c in "-_." for c in name) or name[0] == ".":
        bad("name", f"{name!r} is invalid: must be a non-empty folder name of letters, digits, '-', '_', '.'")
    pre = data.get("preset", "tiny")
    if pre not in PRESETS:
        bad("preset", f"{pre!r} is unknown; available: {', '.join(sorted(PRESETS))}")

    fixed_in = data.get("set", {}) or {}
    if not isinstance(fixed_in, dict):
        bad("set", "must be a mapping of config keys to values, e.g. {epochs: 3}")
    fixed = []
    for k, v in fixed_in.items():
        if not isinstance(k, str):
            bad("set", f"key {k!r} must be a string")
        if k in ("seed", "name", "preset"):
            bad(f"set.{k}", NOT_SWEPT[k])
        fixed.append(f"{k}={override_text(v)}")
    try:
        base = apply_overrides(preset(pre), fixed)
    except ConfigError as e:
        bad("set", str(e))

    seeds = data.get("seeds", [0])
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        seeds = [seeds]
    if (not isinstance(seeds, list) or not seeds
            or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= SEED_LIMIT for s in seeds)):
        bad("seeds", f"{seeds!r} is invalid: must be a non-empty list of ints in 0..{SEED_LIMIT}")
    if len(set(seeds)) != len(seeds):
        bad("seeds", f"{seeds!r} repeats a seed")

    design = data.get("design", "product")
    if design not in DESIGNS:
        bad("design", f"{design!r} is unknown; allowed: {', '.join(DESIGNS)}")
    samples = data.get("samples", 1)
    if not isinstance(samples, int) or isinstance(samples, bool) or samples < 1:
        bad("samples", f"{samples!r} is invalid: must be an int >= 1")
    search_seed = data.get("search_seed", 0)
    if not isinstance(search_seed, int) or isinstance(search_seed, bool) or search_seed < 0:
        bad("search_seed", f"{search_seed!r} is invalid: must be an int >= 0")

    params_in = data.get("params")
    if not isinstance(params_in, dict) or not params_in:
        bad("params", "must be a non-empty mapping of config keys to distributions, e.g. lr: {loguniform: [1e-5, 1e-3]}")
    params = tuple(_param(k, v, base, design, bad) for k, v in params_in.items())

    metric = data.get("metric", "val/deconflicted_pct")
    if not isinstance(metric, str) or not metric.startswith(METRIC_PREFIXES):
        bad("metric", f"{metric!r} is invalid: must be a reported metric starting with {', '.join(METRIC_PREFIXES)} "
                      "(e.g. val/deconflicted_pct, val/delta_e_ratio_to_exhaustive)")
    mode = data.get("mode", "max")
    if mode not in ("max", "min"):
        bad("mode", f"{mode!r} is invalid: must be 'max' or 'min'")

    sched = data.get("scheduler", {"asha": {}})
    if sched in (None, "none"):
        sched = {}
    elif sched == "asha":
        sched = {"asha": {}}
    if not isinstance(sched, dict) or set(sched) - {"asha"}:
        bad("scheduler", f"{sched!r} is invalid: must be 'none', 'asha' or {{asha: {{grace_period, reduction_factor}}}}")
    if sched:
        opts = sched["asha"] or {}
        if not isinstance(opts, dict) or set(opts) - {"grace_period", "reduction_factor"}:
            bad("scheduler.asha", "allowed keys: grace_period (epochs, int >= 1), reduction_factor (number > 1)")
        gp, rf = opts.get("grace_period", 1), opts.get("reduction_factor", 2)
        if not isinstance(gp, int) or isinstance(gp, bool) or not 1 <= gp <= base.epochs:
            bad("scheduler.asha.grace_period", f"{gp!r} is invalid: must be an int in 1..epochs ({base.epochs})")
        if not isinstance(rf, (int, float)) or isinstance(rf, bool) or not rf > 1:
            bad("scheduler.asha.reduction_factor", f"{rf!r} is invalid: must be a number > 1")
        sched = {"asha": {"grace_period": gp, "reduction_factor": float(rf)}}

    test = data.get("test", {}) or {}
    if not isinstance(test, dict) or set(test) - {"set", "count"}:
        bad("test", "must be a mapping with 'set' (an evaluation set) and 'count' (scenarios)")
    test_set = test.get("set", "test_10k")
    if test_set not in TEST_SETS:
        bad("test.set", f"{test_set!r} is unknown; available: {', '.join(TEST_SETS)}")
    if test_set == "paper_validation":
        bad("test.set", "paper_validation is the validation set the sweep selects on; test on another set")
    test_count = test.get("count", 1000)
    if not isinstance(test_count, int) or isinstance(test_count, bool) or not 1 <= test_count <= MAX_SCENARIOS:
        bad("test.count", f"{test_count!r} is invalid: must be an int in 1..{MAX_SCENARIOS:,}")
    description = data.get("description", "")
    if not isinstance(description, str):
        bad("description", "must be a string")

    space = Space(path, name, pre, tuple(fixed), tuple(seeds), design, samples, params, metric, mode, sched,
                  test_set, test_count, search_seed, description)
    if design == "one_at_a_time" and len(space.points()) < 2:
        bad("params", "one_at_a_time needs at least one value that differs from the base config")
    return space


def _param(key, spec, base: TrainConfig, design: str, bad) -> Param:
    where = f"params.{key}"
    if not isinstance(key, str):
        bad("params", f"key {key!r} must be a string (a config key such as sim.reward.w_nmac)")
    if key in NOT_SWEPT:
        bad(where, f"cannot be swept: {NOT_SWEPT[key]}")
    if not isinstance(spec, dict) or len(spec) != 1:
        bad(where, f"must be one distribution, e.g. {{grid: [a, b]}}; allowed: {', '.join(DISTRIBUTIONS)}")
    (kind, values), = spec.items()
    if kind not in DISTRIBUTIONS:
        bad(where, f"unknown distribution {kind!r}; allowed: {', '.join(DISTRIBUTIONS)}")
    if design == "one_at_a_time" and kind not in ("grid", "choice"):
        bad(where, f"{kind} is not allowed with design one_at_a_time: list the values with grid")
    if not isinstance(values, list) or not values:
        bad(f"{where}.{kind}", "must be a non-empty list")

    def build(v, label):
        try:
            return apply_overrides(base, [f"{key}={override_text(v)}"])
        except ConfigError as e:
            bad(label, str(e))

    if kind in ("grid", "choice"):
        for i, v in enumerate(values):
            build(v, f"{where}.{kind}[{i}]")
        if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
            bad(f"{where}.{kind}", f"{values!r} repeats a value")
        return Param(key, kind, tuple(_freeze(v) for v in values))
    if len(values) != 2 or not all(is_finite_number(v) for v in values):
        bad(f"{where}.{kind}", f"{values!r} is invalid: must be [low, high], two finite numbers")
    lo, hi = float(values[0]), float(values[1])
    if not lo < hi:
        bad(f"{where}.{kind}", f"low ({lo:g}) must be < high ({hi:g})")
    if kind == "loguniform" and lo <= 0:
        bad(f"{where}.{kind}", f"low ({lo:g}) must be > 0 for a log-uniform distribution")
    cfg = build(lo, f"{where}.{kind}[0]")
    build(hi, f"{where}.{kind}[1]")
    leaf = cfg.to_dict()
    for p in key.split("."):
        leaf = leaf[p]
    if not isinstance(leaf, float):
        bad(where, f"is not a real-valued field: list its values with grid or choice instead of {kind}")
    return Param(key, kind, (lo, hi))


def _freeze(v):
    """YAML lists inside a value (e.g. an observation bound pair) become tuples, so points hash."""
    if isinstance(v, list):
        return tuple(_freeze(x) for x in v)
    if isinstance(v, dict):
        return {k: _freeze(x) for k, x in v.items()}
    return v
