"""Scenario generators and scenario-set files.

A scenario is one row of ``layout.SCENARIO`` (SI, world frame: x east, y north). Generators
are deterministic per (seed, scenario index): every random draw is a counter-based hash of
(seed, index, draw number), so scenario j is the same whether 1 or 10,000 are generated, in
any order, on any machine.

Scenario sets are JSON files (language-neutral, exact: floats are written in their shortest
round-trip form), versioned, carrying the generator, its parameters and the seed::

    {"format": "fe3lite.scenarios", "version": 1, "generator": "paper", "params": {...},
     "seed": 0, "first_index": 0, "count": N, "columns": [...16 names...],
     "scenarios": {"own_x0": [...], ...}, "labels": {"relative_heading_deg": [...], ...}}
"""

import dataclasses
import json
import math
import os
from dataclasses import dataclass

import numpy as np

from . import atomic, units
from .config import is_finite_number, is_number
from .layout import MAX_INTRUDERS, SCENARIO, n_intruders_of, scenario_layout

FORMAT = "fe3lite.scenarios"
VERSION = 1
LABELS = ("relative_heading_deg", "side", "crossing_time_offset_s")


class ScenarioError(ValueError):
    """A scenario set that is malformed or out of range; the message names the field."""


# ------------------------------------------------------------------ randomness ------
_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _mix64(x):
    """splitmix64 finaliser on uint64 arrays (wrapping arithmetic)."""
    with np.errstate(over="ignore"):
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return x ^ (x >> np.uint64(31))


def uniform(seed: int, index, draw: int) -> np.ndarray:
    """Uniform [0, 1) float64 for each scenario index, a pure function of (seed, index, draw)."""
    index = np.asarray(index, dtype=np.uint64)
    with np.errstate(over="ignore"):
        key = _mix64(np.uint64(seed) + np.uint64(0x9E3779B97F4A7C15))
        x = _mix64(key ^ _mix64(index * np.uint64(64) + np.uint64(draw) + np.uint64(1)))
    return (x >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


# ------------------------------------------------------------------ generator -------
def _range(name, value, lo, hi):
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or not all(is_finite_number(v) for v in value)):
        raise ScenarioError(f"params.{name}={value!r} is invalid: must be a pair [low, high] of finite numbers")
    a, b = float(value[0]), float(value[1])
    if not (lo <= a <= b <= hi):
        raise ScenarioError(f"params.{name}={value!r} is invalid: must satisfy {lo} <= low <= high <= {hi}")
    return (a, b)


class _Params:
    """A generator's parameters: a frozen dataclass, written to and read from scenario files."""

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict):
        if not isinstance(d, dict):
            raise ScenarioError(f"params must be an object, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ScenarioError(f"params has unknown field(s) {unknown}; known: {sorted(known)}")
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})


@dataclass(frozen=True)
class PaperParams(_Params):
    """The memorandum's pairwise family (docs/spec.md §1); the defaults reproduce it exactly.

    Ranges are [low, high] pairs drawn uniformly per scenario; equal ends give a constant.
    """

    relative_heading_deg: tuple = (20.0, 160.0)
    side: str = "right"                       # "right", "left" or "both" (each side with prob. 1/2)
    distance_to_conflict_m: float = 4000.0    # start to original conflict point, each vehicle
    distance_past_conflict_m: float = 4000.0  # conflict point to destination, each vehicle
    own_speed_m_s: tuple = (20.0, 20.0)       # airspeeds
    intruder_speed_m_s: tuple = (20.0, 20.0)
    crossing_time_offset_s: tuple = (0.0, 0.0)   # intruder reaches the conflict point this much later
    altitude_offset_m: tuple = (0.0, 0.0)        # intruder altitude minus ownship altitude
    wind_speed_m_s: tuple = (0.0, 0.0)           # constant wind, direction uniform in [0, 360)
    cruise_alt_m: float = units.CRUISE_ALT_M

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (frozen dataclass normalisation)
        set_("relative_heading_deg", _range("relative_heading_deg", self.relative_heading_deg, 0.0, 180.0))
        set_("own_speed_m_s", _range("own_speed_m_s", self.own_speed_m_s, 1.0, 60.0))
        set_("intruder_speed_m_s", _range("intruder_speed_m_s", self.intruder_speed_m_s, 1.0, 60.0))
        set_("crossing_time_offset_s", _range("crossing_time_offset_s", self.crossing_time_offset_s, -150.0, 150.0))
        set_("altitude_offset_m", _range("altitude_offset_m", self.altitude_offset_m, -1000.0, 1000.0))
        set_("wind_speed_m_s", _range("wind_speed_m_s", self.wind_speed_m_s, 0.0, 30.0))
        if self.side not in ("right", "left", "both"):
            raise ScenarioError(f"params.side={self.side!r} is invalid: must be 'right', 'left' or 'both'")
        for k in ("distance_to_conflict_m", "distance_past_conflict_m"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 100.0 <= v <= 50000.0):
                raise ScenarioError(f"params.{k}={v!r} is invalid: must be in [100, 50000] m")
        if not (is_number(self.cruise_alt_m) and 0.0 <= self.cruise_alt_m <= 5000.0):
            raise ScenarioError(f"params.cruise_alt_m={self.cruise_alt_m!r} is invalid: must be in [0, 5000] m")
        if self.wind_speed_m_s[1] >= 0.9 * min(self.own_speed_m_s[0], self.intruder_speed_m_s[0]):
            raise ScenarioError(f"params.wind_speed_m_s={list(self.wind_speed_m_s)} is invalid: the wind must stay "
                                "below 0.9 x the lowest airspeed")



def _ground_speed(airspeed, course_u, wind):
    """Ground speed along the unit course u when crabbing into the wind (arrays, last dim 2)."""
    n = np.stack([course_u[..., 1], -course_u[..., 0]], axis=-1)
    s = -np.sum(wind * n, axis=-1) / airspeed
    return airspeed * np.sqrt(1.0 - s * s) + np.sum(wind * course_u, axis=-1)


def _drawer(seed, index):
    """draw(k, (low, high)): the k-th uniform draw of each scenario index, scaled to [low, high)."""
    def draw(k, lohi):
        lo, hi = lohi
        return lo + (hi - lo) * uniform(seed, index, k)
    return draw


def _side(mode: str, u: np.ndarray) -> np.ndarray:
    """+1 (from the right) / -1 (from the left) per scenario; 'both' picks each with prob. 1/2 from u."""
    return {"right": np.ones(len(u)), "left": -np.ones(len(u)), "both": np.where(u < 0.5, 1.0, -1.0)}[mode]


def generate_paper(count: int, seed: int = 0, params: PaperParams | None = None, first_index: int = 0):
    """Generate scenarios first_index .. first_index+count-1 of the 'paper' family."""
    params = params or PaperParams()
    _check_count_seed(count, seed, first_index)
    j = np.arange(first_index, first_index + count, dtype=np.uint64)
    draw = _drawer(seed, j)
    dpsi = draw(0, params.relative_heading_deg)
    side = _side(params.side, uniform(seed, j, 1))
    offset = draw(2, params.crossing_time_offset_s)
    va_o = draw(3, params.own_speed_m_s)
    va_i = draw(4, params.intruder_speed_m_s)
    dalt = draw(5, params.altitude_offset_m)
    wspeed = draw(6, params.wind_speed_m_s)
    wdir = 2 * np.pi * uniform(seed, j, 7)
    wind = np.stack([wspeed * np.sin(wdir), wspeed * np.cos(wdir)], axis=-1)

    d_to, d_past = params.distance_to_conflict_m, params.distance_past_conflict_m
    u_o = np.broadcast_to(np.array([0.0, 1.0]), (count, 2))
    course_i = -np.radians(dpsi)          # intruder from the right: course -dpsi (mod 360)
    u_i = np.stack([np.sin(course_i), np.cos(course_i)], axis=-1)
    t_own = d_to / _ground_speed(va_o, u_o, wind)
    d_intr = _ground_speed(va_i, u_i, wind) * (t_own + offset)
    if np.any(d_intr <= 0):
        bad = int(np.argmax(d_intr <= 0))
        raise ScenarioError(f"params.crossing_time_offset_s={list(params.crossing_time_offset_s)} puts the intruder "
                            f"start behind the conflict point (scenario {first_index + bad})")
    t = np.zeros((count, len(SCENARIO)))
    c = SCENARIO.idx
    t[:, c.own_x0], t[:, c.own_y0] = 0.0, -d_to
    t[:, c.own_xd], t[:, c.own_yd] = 0.0, d_past
    t[:, c.own_airspeed], t[:, c.own_alt] = va_o, params.cruise_alt_m
    t[:, c.intr_x0], t[:, c.intr_y0] = -u_i[:, 0] * d_intr, -u_i[:, 1] * d_intr
    t[:, c.intr_xd], t[:, c.intr_yd] = u_i[:, 0] * d_past, u_i[:, 1] * d_past
    t[:, c.intr_airspeed], t[:, c.intr_alt] = va_i, params.cruise_alt_m + dalt
    t[:, c.wind_x], t[:, c.wind_y] = wind[:, 0], wind[:, 1]
    # left encounters are exact mirror images (x -> -x) of the right one with the same draws
    for col in (c.own_x0, c.own_xd, c.intr_x0, c.intr_xd, c.wind_x, c.cp_x):
        t[:, col] = np.where(side < 0, -t[:, col], t[:, col])
    t = t + 0.0   # normalise -0.0 to 0.0 so files and tensors are canonical
    labels = {"relative_heading_deg": dpsi, "side": side, "crossing_time_offset_s": offset}
    return ScenarioSet(t, labels, "paper", params.to_dict(), seed, first_index)


@dataclass(frozen=True)
class MultiParams(_Params):
    """Random K-intruder encounters converging on the ownship's route (docs/spec.md §7.1).

    Intruder 0 and the ownship are the memorandum's pairwise encounter (``paper``: the fields
    of ``PaperParams`` are its parameters and draws), so that ``n_intruders=1`` is exactly the
    ``paper`` family. Each further intruder j crosses the ownship's original route at a point
    ``crossing_distance_m`` from the ownship's start, reaching it ``time_offset_s`` after the
    ownship would, at a relative heading drawn from ``relative_heading_deg`` on a side drawn
    from ``intruder_side``, with ``intruder_speed_m_s`` and ``altitude_offset_m`` as intruder 0.
    """

    n_intruders: int = 4
    crossing_distance_m: tuple = (2000.0, 6000.0)
    time_offset_s: tuple = (-20.0, 20.0)
    intruder_side: str = "both"
    paper: dict = dataclasses.field(default_factory=lambda: {"side": "both"})

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (frozen dataclass normalisation)
        k = self.n_intruders
        if not (isinstance(k, int) and not isinstance(k, bool) and 1 <= k <= MAX_INTRUDERS):
            raise ScenarioError(f"params.n_intruders={k!r} is invalid: must be an int in 1..{MAX_INTRUDERS}")
        if self.intruder_side not in ("right", "left", "both"):
            raise ScenarioError(f"params.intruder_side={self.intruder_side!r} is invalid: must be 'right', 'left' or "
                                "'both'")
        set_("time_offset_s", _range("time_offset_s", self.time_offset_s, -150.0, 150.0))
        if not isinstance(self.paper, dict):
            raise ScenarioError(f"params.paper={self.paper!r} is invalid: must be an object of PaperParams fields")
        try:
            pp = PaperParams.from_dict(self.paper)
        except ScenarioError as e:
            raise ScenarioError(f"params.paper: {e}") from None
        route = pp.distance_to_conflict_m + pp.distance_past_conflict_m
        set_("crossing_distance_m", _range("crossing_distance_m", self.crossing_distance_m, 0.0, route))
        set_("paper", pp.to_dict())

    @property
    def pairwise(self) -> PaperParams:
        return PaperParams.from_dict(self.paper)


def _intruder_seed(seed: int, j: int) -> int:
    """The seed of further intruder j's draws: a hash of (seed, j), disjoint from the pairwise draws."""
    with np.errstate(over="ignore"):
        return int(_mix64(np.uint64(seed) ^ _mix64(np.uint64(j) * np.uint64(0xD1B54A32D192ED03))) >> np.uint64(1))


def generate_multi(count: int, seed: int = 0, params: MultiParams | None = None, first_index: int = 0):
    """Generate scenarios first_index .. first_index+count-1 of the 'multi' family."""
    params = params or MultiParams()
    pp = params.pairwise
    base = generate_paper(count, seed, pp, first_index)
    j_idx = np.arange(first_index, first_index + count, dtype=np.uint64)
    c = SCENARIO.idx
    t0 = base.table
    wind = t0[:, [c.wind_x, c.wind_y]]
    start = t0[:, [c.own_x0, c.own_y0]]
    route = t0[:, [c.own_xd, c.own_yd]] - start
    u_o = route / np.linalg.norm(route, axis=1, keepdims=True)
    gs_o = _ground_speed(t0[:, c.own_airspeed], u_o, wind)
    cols = [t0]
    for j in range(1, params.n_intruders):
        sj = _intruder_seed(seed, j)
        draw = _drawer(sj, j_idx)
        dpsi = draw(0, pp.relative_heading_deg)
        side = _side(params.intruder_side, uniform(sj, j_idx, 1))
        along = draw(2, params.crossing_distance_m)
        offset = draw(3, params.time_offset_s)
        va_i = draw(4, pp.intruder_speed_m_s)
        dalt = draw(5, pp.altitude_offset_m)
        # the intruder's course: relative heading dpsi from the route, from the right (side +1) or left
        n_o = np.stack([u_o[:, 1], -u_o[:, 0]], axis=-1)          # right of the route
        course = np.radians(dpsi)[:, None]
        u_i = -np.sin(course) * side[:, None] * n_o + np.cos(course) * u_o
        cross = start + along[:, None] * u_o
        t_own = along / gs_o
        d_intr = _ground_speed(va_i, u_i, wind) * (t_own + offset)
        if np.any(d_intr <= 0):
            bad = int(np.argmax(d_intr <= 0))
            raise ScenarioError(f"params.time_offset_s={list(params.time_offset_s)} puts intruder {j}'s start behind "
                                f"its crossing point (scenario {first_index + bad})")
        x0 = cross - u_i * d_intr[:, None]
        xd = cross + u_i * pp.distance_past_conflict_m
        cols.append(np.stack([x0[:, 0], x0[:, 1], xd[:, 0], xd[:, 1], va_i,
                              t0[:, c.own_alt] + dalt], axis=1))
    table = np.concatenate(cols, axis=1) + 0.0
    return ScenarioSet(table, base.labels, "multi", params.to_dict(), seed, first_index)


GENERATORS = {"paper": (generate_paper, PaperParams), "multi": (generate_multi, MultiParams)}


def generate(generator: str, count: int, seed: int = 0, params: dict | None = None, first_index: int = 0):
    """Generate a scenario set by generator name; params as a dict of the generator's fields."""
    if generator not in GENERATORS:
        raise ScenarioError(f"generator={generator!r} is unknown; available: {sorted(GENERATORS)}")
    fn, cls = GENERATORS[generator]
    return fn(count, seed, cls.from_dict(params or {}), first_index)


def _check_count_seed(count, seed, first_index):
    if not isinstance(count, int) or isinstance(count, bool) or not 1 <= count <= 10_000_000:
        raise ScenarioError(f"count={count!r} is invalid: must be an int in 1..10,000,000")
    if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2 ** 63:
        raise ScenarioError(f"seed={seed!r} is invalid: must be an int in [0, 2**63)")
    if not isinstance(first_index, int) or isinstance(first_index, bool) or not 0 <= first_index < 2 ** 40:
        raise ScenarioError(f"first_index={first_index!r} is invalid: must be an int in [0, 2**40)")


# ------------------------------------------------------------------ validation ------
def validate_table(table: np.ndarray, where: str = "scenarios", n_intruders: int | None = None):
    """Refuse a scenario table that is not finite or physically out of range: (N, 16) for
    pairwise scenarios, (N, 16 + 6 (K - 1)) with K intruders (``layout.scenario_layout``).
    n_intruders: the K the table must have (None: any K its width gives)."""
    shape = getattr(table, "shape", type(table).__name__)
    if not isinstance(table, np.ndarray) or table.ndim != 2:
        raise ScenarioError(f"{where}: expected an array of shape (N, {len(SCENARIO)} + 6 (K - 1)), got {shape}")
    if n_intruders is not None and table.shape[1] != len(SCENARIO) + 6 * (n_intruders - 1):
        want = len(SCENARIO) + 6 * (n_intruders - 1)
        raise ScenarioError(f"{where}: expected an array of shape (N, {want}) for n_intruders={n_intruders} "
                            f"(16 + 6 per further intruder), got {shape}")
    try:
        k = n_intruders_of(table.shape[1])
    except ValueError as e:
        raise ScenarioError(f"{where}: {e}") from None
    names = scenario_layout(k).names
    c = SCENARIO.idx
    bad = ~np.isfinite(table)
    if bad.any():
        r, col = np.argwhere(bad)[0]
        raise ScenarioError(f"{where}.{names[col]}[{r}] = {table[r, col]}: must be finite")

    def refuse(mask, col, allowed):
        if mask.any():
            r = int(np.argmax(mask))
            raise ScenarioError(f"{where}.{col}[{r}] = {float(table[r, names.index(col)])!r} is out of range: "
                                f"{allowed}")

    vehicles = ["own", "intr"] + [f"intr{j}" for j in range(1, k)]
    for v in vehicles:
        for col in ("x0", "y0", "xd", "yd"):
            refuse(np.abs(table[:, names.index(f"{v}_{col}")]) > 1e5, f"{v}_{col}", "|value| <= 100,000 m")
    for col in ("cp_x", "cp_y"):
        refuse(np.abs(table[:, names.index(col)]) > 1e5, col, "|value| <= 100,000 m")
    for v in vehicles:
        a = table[:, names.index(f"{v}_airspeed")]
        refuse((a < 1.0) | (a > 60.0), f"{v}_airspeed", "1 <= airspeed <= 60 m/s")
        a = table[:, names.index(f"{v}_alt")]
        refuse((a < -500.0) | (a > 10000.0), f"{v}_alt", "-500 <= altitude <= 10,000 m")
        d = np.hypot(table[:, names.index(f"{v}_xd")] - table[:, names.index(f"{v}_x0")],
                     table[:, names.index(f"{v}_yd")] - table[:, names.index(f"{v}_y0")])
        refuse(d < 1.0, f"{v}_xd", "destination must be at least 1 m from the start")
    wind = np.hypot(table[:, c.wind_x], table[:, c.wind_y])
    slow = np.min(np.stack([table[:, names.index(f"{v}_airspeed")] for v in vehicles]), axis=0)
    refuse(wind >= 0.9 * slow, "wind_x", "wind speed must stay below 0.9 x the lowest airspeed")
    return k


def _validate_labels(labels: dict, n: int, where: str):
    for k in LABELS:
        if k not in labels:
            raise ScenarioError(f"{where}.labels.{k} is missing")
        v = labels[k]
        if v.shape != (n,) or not np.all(np.isfinite(v)):
            raise ScenarioError(f"{where}.labels.{k}: must be {n} finite numbers")
    if not np.all(np.isin(labels["side"], (-1.0, 1.0))):
        raise ScenarioError(f"{where}.labels.side: every value must be 1 (right) or -1 (left)")
    rh = labels["relative_heading_deg"]
    if np.any((rh < 0) | (rh > 180)):
        raise ScenarioError(f"{where}.labels.relative_heading_deg: must be in [0, 180] deg")


# ------------------------------------------------------------------ the set ---------
class ScenarioSet:
    """A table of scenarios (float64, (N, 16 + 6 (K - 1)), columns ``layout.scenario_layout(K)``:
    ``layout.SCENARIO`` for pairwise ones) with provenance."""

    def __init__(self, table, labels, generator, params, seed, first_index=0):
        self.table = np.ascontiguousarray(table, dtype=np.float64)
        self.n_intruders = validate_table(self.table)
        self.layout = scenario_layout(self.n_intruders)
        self.labels = {k: np.asarray(labels[k], dtype=np.float64) for k in LABELS if k in labels}
        _validate_labels(self.labels, len(self.table), "scenarios")
        self.generator, self.params, self.seed, self.first_index = generator, dict(params), int(seed), int(first_index)

    def __len__(self):
        return len(self.table)

    def __repr__(self):
        return f"ScenarioSet({len(self)} x {self.generator!r}, seed={self.seed}, first_index={self.first_index})"

    def column(self, name):
        return self.table[:, self.layout.index(name)]

    def tensor(self, device="cpu"):
        """The table as a contiguous float32 torch tensor on device (what the simulator loads)."""
        import torch

        return torch.tensor(self.table, dtype=torch.float32, device=device)

    def select(self, rows) -> "ScenarioSet":
        """The scenarios at ``rows`` (a non-empty sequence or array of ints in 0..len-1, or a
        bool mask of len entries with at least one True), in that order."""
        n = len(self)
        raw = rows
        if isinstance(rows, slice):
            rows = np.arange(n)[rows]
        rows = np.asarray(rows)
        if rows.dtype == bool:
            if rows.shape != (n,):
                raise ScenarioError(f"rows: a bool mask must have {n} entries, got shape {rows.shape}")
            rows = np.flatnonzero(rows)
        if rows.ndim != 1 or rows.size == 0 or not np.issubdtype(rows.dtype, np.integer):
            raise ScenarioError(f"rows={raw!r} is invalid: must be a non-empty list of int indices in 0..{n - 1} "
                                "(or a bool mask of the set's length)")
        if rows.min() < -n or rows.max() >= n:
            raise ScenarioError(f"rows: index {int(rows.max() if rows.max() >= n else rows.min())} is out of range "
                                f"for a set of {n} scenarios")
        s = ScenarioSet(self.table[rows], {k: v[rows] for k, v in self.labels.items()}, self.generator,
                        self.params, self.seed, self.first_index)
        return s

    def equals(self, other) -> bool:
        """Bit-identical tables, labels and provenance."""
        return (self.generator == other.generator and self.params == other.params and self.seed == other.seed
                and self.first_index == other.first_index and self.table.shape == other.table.shape
                and self.table.tobytes() == other.table.tobytes()
                and all(self.labels[k].tobytes() == other.labels[k].tobytes() for k in LABELS))

    def to_json(self) -> dict:
        return {
            "format": FORMAT, "version": VERSION, "generator": self.generator, "params": self.params,
            "seed": self.seed, "first_index": self.first_index, "count": len(self),
            "columns": list(self.layout.names),
            "scenarios": {n: self.table[:, i].tolist() for i, n in enumerate(self.layout.names)},
            "labels": {k: v.tolist() for k, v in self.labels.items()},
        }

    def save(self, path):
        """Write atomically (temporary file + rename): a crash never leaves a half-written set."""
        atomic.write_json(path, self.to_json())

    @classmethod
    def load(cls, path) -> "ScenarioSet":
        path = os.fspath(path)
        if os.path.exists(path) and not os.path.isdir(path) and not os.path.isfile(path):
            raise ScenarioError(f"{path}: not a regular file (a device, FIFO or socket), not a scenario file")
        try:
            with open(path, "rb") as f:
                raw = f.read()
        except FileNotFoundError:
            raise ScenarioError(f"{path}: no such scenario file") from None
        except IsADirectoryError:
            raise ScenarioError(f"{path}: is a directory, not a scenario file") from None
        try:
            text = raw.decode("utf-8")
            doc = json.loads(text, parse_constant=_refuse_constant)
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ScenarioError(f"{path}: not a JSON scenario file ({e})") from None
        except _NonFinite as e:
            field, value = _first_non_finite(json.loads(text))
            raise ScenarioError(f"{path}: {field} = {value}: every value must be a finite number "
                                f"({e.literal} is not allowed)") from None
        except RecursionError:
            raise ScenarioError(f"{path}: not a scenario file: its JSON is nested too deeply to read") from None
        try:
            return cls.from_json(doc, where=path)
        except RecursionError:
            raise ScenarioError(f"{path}: not a scenario file: its JSON is nested too deeply") from None

    @classmethod
    def from_json(cls, doc, where="scenario set") -> "ScenarioSet":
        if not isinstance(doc, dict):
            raise ScenarioError(f"{where}: top level must be an object, got {type(doc).__name__}")
        if doc.get("format") != FORMAT:
            raise ScenarioError(f"{where}: format={doc.get('format')!r}, expected {FORMAT!r}")
        if doc.get("version") != VERSION:
            raise ScenarioError(f"{where}: version={doc.get('version')!r} is not supported (this fe3lite reads "
                                f"version {VERSION})")
        for key in _REQUIRED:
            if key not in doc:
                raise ScenarioError(f"{where}: field {key!r} is missing")
        unknown = sorted(set(doc) - set(_REQUIRED) - {"format", "version", "first_index"})
        if unknown:   # e.g. a misspelt optional field, which would otherwise be silently ignored
            raise ScenarioError(f"{where}: unknown field(s) {unknown}; known: "
                                f"{sorted(_REQUIRED + ('format', 'version', 'first_index'))}")
        gen = doc["generator"]
        if gen not in GENERATORS and gen != "custom":
            raise ScenarioError(f"{where}: generator={gen!r} is unknown; expected one of "
                                f"{sorted(GENERATORS) + ['custom']}")
        if gen in GENERATORS:
            try:
                GENERATORS[gen][1].from_dict(doc["params"])
            except ScenarioError as e:
                raise ScenarioError(f"{where}: {e}") from None
        elif not isinstance(doc["params"], dict):
            raise ScenarioError(f"{where}: params must be an object")
        seed, count, first = doc["seed"], doc["count"], doc.get("first_index", 0)
        try:
            _check_count_seed(count, seed, first)
        except ScenarioError as e:
            raise ScenarioError(f"{where}: {e}") from None
        cols = doc["columns"]
        try:
            layout = scenario_layout(n_intruders_of(len(cols))) if isinstance(cols, list) else SCENARIO
        except ValueError:
            layout = SCENARIO
        if cols != list(layout.names):
            raise ScenarioError(f"{where}: columns={cols!r}, expected exactly {list(layout.names)}")
        data, labels = doc["scenarios"], doc["labels"]
        if not isinstance(data, dict) or not isinstance(labels, dict):
            raise ScenarioError(f"{where}: 'scenarios' and 'labels' must be objects of columns")
        table = np.zeros((count, len(layout)))
        for i, name in enumerate(layout.names):
            table[:, i] = _column(data, name, count, f"{where}: scenarios")
        unknown = sorted(set(data) - set(layout.names))
        if unknown:
            raise ScenarioError(f"{where}: scenarios has unknown column(s) {unknown}")
        labs = {k: _column(labels, k, count, f"{where}: labels") for k in LABELS}
        unknown = sorted(set(labels) - set(LABELS))
        if unknown:
            raise ScenarioError(f"{where}: labels has unknown column(s) {unknown}; known: {list(LABELS)}")
        try:
            return cls(table, labs, gen, doc["params"], seed, first)
        except ScenarioError as e:
            raise ScenarioError(f"{where}: {e}") from None


class _NonFinite(ValueError):
    def __init__(self, literal):
        super().__init__(literal)
        self.literal = literal


_REQUIRED = ("generator", "params", "seed", "count", "columns", "scenarios", "labels")


def _refuse_constant(name):
    raise _NonFinite(name)


def _first_non_finite(obj, where=""):
    """(path, value) of the first NaN/Infinity in a parsed JSON document, e.g. 'scenarios.own_x0[3]'."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return where, obj
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for k, v in items:
        found = _first_non_finite(v, f"{where}[{k}]" if isinstance(k, int) else f"{where}.{k}" if where else k)
        if found:
            return found
    return None


def _column(data, name, count, where):
    if name not in data:
        raise ScenarioError(f"{where}.{name} is missing")
    col = data[name]
    if not isinstance(col, list) or len(col) != count:
        raise ScenarioError(f"{where}.{name}: must be a list of count={count} numbers, got "
                            f"{len(col) if isinstance(col, list) else type(col).__name__}")
    for r, v in enumerate(col):
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            raise ScenarioError(f"{where}.{name}[{r}] = {v!r}: must be a number")
    return np.asarray(col, dtype=np.float64)
