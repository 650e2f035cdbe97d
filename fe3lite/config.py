"""Typed, frozen configuration of the simulator: vehicle power model, detection, reward.

Every field is SI and carries its unit in its name or doc; each dataclass validates itself
when built and raises ``ConfigError`` naming the field and the allowed values. Degrees,
feet and kJ appear only at the edges (``units.py``).
"""

import dataclasses
import math
from dataclasses import dataclass, field

from . import units
from .layout import INTRUDER_SCENARIO, MAX_INTRUDERS, OBS, OBS_DIM, OBS_NEIGHBOUR, OBS_OWN, SCENARIO


class ConfigError(ValueError):
    """An invalid configuration value: the message names the field and what is allowed."""


def is_number(v) -> bool:
    """v is a real number given as an int or a float; a bool is not a number here."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def is_finite_number(v) -> bool:
    return is_number(v) and math.isfinite(v)


def _check(cond: bool, name: str, value, allowed: str):
    if not cond:
        raise ConfigError(f"{name}={value!r} is invalid: must be {allowed}")


def _finite_positive(obj, *names):
    for n in names:
        v = getattr(obj, n)
        _check(is_finite_number(v) and v > 0, f"{type(obj).__name__}.{n}", v, "a finite number > 0")


def _finite(obj, *names):
    for n in names:
        v = getattr(obj, n)
        _check(is_finite_number(v), f"{type(obj).__name__}.{n}", v, "a finite number")


@dataclass(frozen=True)
class PowerConfig:
    """Multirotor power model (docs/spec.md §6); defaults: DJI Phantom 4 (memorandum Table 1)."""

    mass_kg: float = 1.41
    n_rotors: int = 4
    rotor_diameter_m: float = 0.24
    front_plate_area_m2: float = 0.012   # F_x, equivalent flat plate seen by horizontal airflow
    top_plate_area_m2: float = 0.030     # F_h, equivalent flat plate seen by vertical airflow
    air_density_kg_m3: float = 1.225
    gravity_m_s2: float = 9.81
    kappa: float = 1.15                  # induced power factor (1 = ideal momentum theory)
    profile_mu_factor: float = 4.65      # K in (1 + K mu^2)
    solidity: float = 0.10               # sigma [assumed, docs/spec.md §6.3]
    blade_cd0: float = 0.012             # [assumed]
    tip_speed_m_s: float = 72.0          # Omega R [derived]
    include_profile: bool = True
    include_turn_load: bool = False      # add the centripetal force m V psi_dot to the thrust
    drag_mode: str = "front_top"         # or "projected" (plates projected by the tilt angle)
    electrical_efficiency: float = 1.0   # eta_e; 1 reports mechanical shaft power

    def __post_init__(self):
        _finite_positive(self, "mass_kg", "rotor_diameter_m", "air_density_kg_m3", "gravity_m_s2",
                         "kappa", "tip_speed_m_s")
        _finite(self, "front_plate_area_m2", "top_plate_area_m2", "profile_mu_factor", "solidity", "blade_cd0")
        for n in ("front_plate_area_m2", "top_plate_area_m2", "profile_mu_factor", "solidity", "blade_cd0"):
            _check(getattr(self, n) >= 0, f"PowerConfig.{n}", getattr(self, n), ">= 0")
        _check(isinstance(self.n_rotors, int) and not isinstance(self.n_rotors, bool) and 1 <= self.n_rotors <= 16,
               "PowerConfig.n_rotors", self.n_rotors, "an int in 1..16")
        _check(self.drag_mode in ("front_top", "projected"), "PowerConfig.drag_mode", self.drag_mode,
               "'front_top' or 'projected'")
        _check(is_number(self.electrical_efficiency) and 0 < self.electrical_efficiency <= 1,
               "PowerConfig.electrical_efficiency", self.electrical_efficiency, "in (0, 1]")
        for n in ("include_profile", "include_turn_load"):
            _check(isinstance(getattr(self, n), bool), f"PowerConfig.{n}", getattr(self, n), "True or False")


@dataclass(frozen=True)
class RewardConfig:
    """The reward (docs/spec.md §4.4; every named reward and its derivation: docs/rewards.md).

    Step: ``w_energy * dE_s/energy_unit_j + w_progress * dd_OD/distance_unit_m
    + w_energy_to_go * d(E_to_go)/energy_unit_j``, where ``E_to_go`` is the energy of the straight
    direct leg from where the ownship is (cruise power x time to the destination).
    Terminal: ``terminal_base + w_late * [t_c < late_threshold_s] + w_extra_energy * dE_t/energy_unit_j
    + w_nmac * [NMAC]``.

    ``name`` labels the weights: ``RewardConfig.named(NAME)`` (or ``--set sim.reward=NAME``) fills
    every weight from ``REWARDS[NAME]``. The default is ``energy``: the step terms telescope to
    ``-dE_t / energy_unit_j`` over an episode and an NMAC costs more than any manoeuvre, so the
    best policy is the safe manoeuvre of least whole-flight energy.
    """

    name: str = "energy"
    w_energy: float = -1.0
    w_progress: float = 0.0
    terminal_base: float = 0.0
    w_late: float = 0.0
    late_threshold_s: float = 60.0
    w_extra_energy: float = 0.0
    w_nmac: float = -50.0
    energy_unit_j: float = 100.0
    distance_unit_m: float = 1.0
    w_energy_to_go: float = -1.0

    def __post_init__(self):
        _check(isinstance(self.name, str) and (self.name in REWARDS or self.name == "custom"), "RewardConfig.name",
               self.name, f"one of {sorted(REWARDS)} or 'custom'")
        _finite(self, "w_energy", "w_progress", "terminal_base", "w_late", "w_extra_energy", "w_nmac",
                "w_energy_to_go")
        _finite_positive(self, "late_threshold_s", "energy_unit_j", "distance_unit_m")

    @classmethod
    def named(cls, name: str, **overrides) -> "RewardConfig":
        """The named reward's weights (``REWARDS``), with optional field overrides."""
        if name not in REWARDS:
            raise ConfigError(f"reward {name!r} is unknown; available: {sorted(REWARDS)}")
        return cls(**{**REWARDS[name], "name": name, **overrides})

    def matches_name(self) -> bool:
        """True when every weight is the named reward's (False once a weight is overridden)."""
        if self.name not in REWARDS:
            return False
        return dataclasses.asdict(self) == dataclasses.asdict(RewardConfig.named(self.name))


# The named rewards (docs/rewards.md). Each entry lists every weight.
_PAPER = dict(w_energy=-0.002, w_progress=0.001, terminal_base=0.75, w_late=-0.5, late_threshold_s=60.0,
              w_extra_energy=-0.001, w_nmac=0.0, energy_unit_j=units.J_PER_KJ, distance_unit_m=1.0,
              w_energy_to_go=0.0)
REWARDS = {
    # memorandum Eq. 6, 7 and Table 3 exactly: energy in kJ, distance in m, no NMAC penalty
    "paper": _PAPER,
    # the memorandum's weights with the progress term in km and an NMAC penalty of -1
    "paper-km": {**_PAPER, "w_nmac": -1.0, "distance_unit_m": 1000.0},
    # exact energy accounting: -(dE_s + d(E_to_go)) / 100 J per step, -50 for an NMAC
    "energy": dict(w_energy=-1.0, w_progress=0.0, terminal_base=0.0, w_late=0.0, late_threshold_s=60.0,
                   w_extra_energy=0.0, w_nmac=-50.0, energy_unit_j=100.0, distance_unit_m=1.0,
                   w_energy_to_go=-1.0),
}


@dataclass(frozen=True)
class SimConfig:
    """Simulator configuration (docs/spec.md §2-4). Defaults reproduce the memorandum except the
    reward: the default is the ``energy`` reward, ``RewardConfig.named("paper")`` the memorandum's."""

    decision_dt_s: float = 1.0
    substep_dt_s: float = 0.1
    max_heading_rate_deg_s: float = 150.0
    nmac_radius_m: float = units.NMAC_RADIUS_M
    nmac_height_m: float = units.NMAC_HEIGHT_M
    broadcast_range_m: float = 6000.0
    lookahead_s: float = 180.0
    resolution_margin: float = 0.0       # resolved when the direct leg clears R_nmac * (1 + margin)
    agent_time_limit_s: float = 300.0
    sim_time_limit_s: float = 4100.0
    max_offset_deg: int = 45
    offset_step_deg: float = 1           # an int, or a fraction of a degree (finer actions, max 181)
    power: PowerConfig = field(default_factory=PowerConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    # observation scaling: {column: [low, high]} replaces layout.OBS bounds (docs/simulator.md), e.g.
    # {"rel_x": [-6000, 6000], "rel_y": [-6000, 6000]} to cover the 6000 m broadcast range
    obs_bounds: tuple = ()
    # multi-intruder encounters (docs/spec.md §7): intruders per scenario, and how many of the
    # nearest other intruders the observation carries besides the most urgent one
    n_intruders: int = 1
    obs_intruders: int = 0
    # the ownship's own block after the Table-2 features (layout.OBS_OWN, docs/spec.md §4.1): the
    # heading offset it holds and the direct leg's miss distance; off in the memorandum's observation
    obs_ownship: bool = False

    def __post_init__(self):
        object.__setattr__(self, "obs_bounds", _obs_bounds(self.obs_bounds))
        v = self.n_intruders
        _check(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= MAX_INTRUDERS, "SimConfig.n_intruders",
               v, f"an int in 1..{MAX_INTRUDERS}")
        v = self.obs_intruders
        _check(isinstance(v, int) and not isinstance(v, bool) and 0 <= v < MAX_INTRUDERS,
               "SimConfig.obs_intruders", v, f"an int in 0..{MAX_INTRUDERS - 1} (blocks beyond the other "
               "intruders present are marked absent)")
        _check(isinstance(self.obs_ownship, bool), "SimConfig.obs_ownship", self.obs_ownship, "true or false")
        _finite_positive(self, "decision_dt_s", "substep_dt_s", "max_heading_rate_deg_s", "nmac_radius_m",
                         "nmac_height_m", "broadcast_range_m", "lookahead_s", "agent_time_limit_s",
                         "sim_time_limit_s")
        _check(1e-3 <= self.decision_dt_s <= 3600.0, "SimConfig.decision_dt_s", self.decision_dt_s,
               "in [0.001, 3600] s")
        _check(self.substep_dt_s <= self.decision_dt_s, "SimConfig.substep_dt_s", self.substep_dt_s,
               f"<= decision_dt_s ({self.decision_dt_s})")
        for name in ("agent_time_limit_s", "sim_time_limit_s"):     # decision steps must count in int32
            v = getattr(self, name)
            _check(v / self.decision_dt_s <= 1e8, f"SimConfig.{name}", v,
                   f"at most 1e8 decision steps of decision_dt_s ({self.decision_dt_s} s)")
        n = self.decision_dt_s / self.substep_dt_s
        _check(abs(n - round(n)) < 1e-6 and round(n) <= 1000, "SimConfig.substep_dt_s", self.substep_dt_s,
               f"a divisor of decision_dt_s ({self.decision_dt_s}) giving at most 1000 substeps")
        _check(is_number(self.resolution_margin) and 0 <= self.resolution_margin <= 10,
               "SimConfig.resolution_margin", self.resolution_margin, "in [0, 10]")
        v = self.max_offset_deg
        _check(isinstance(v, int) and not isinstance(v, bool) and v > 0, "SimConfig.max_offset_deg", v, "a positive int")
        v = self.offset_step_deg
        _check(is_finite_number(v) and v > 0, "SimConfig.offset_step_deg", v, "a number > 0")
        half = self.max_offset_deg / self.offset_step_deg
        _check(self.max_offset_deg <= 90 and abs(half - round(half)) < 1e-9, "SimConfig.max_offset_deg",
               self.max_offset_deg, "<= 90 and a multiple of offset_step_deg")
        _check(isinstance(self.power, PowerConfig), "SimConfig.power", self.power, "a PowerConfig")
        _check(isinstance(self.reward, RewardConfig), "SimConfig.reward", self.reward, "a RewardConfig")

    @property
    def n_substeps(self) -> int:
        return round(self.decision_dt_s / self.substep_dt_s)

    @property
    def center_action(self) -> int:
        """Index of the zero offset (fly the route heading)."""
        return round(self.max_offset_deg / self.offset_step_deg)

    @property
    def n_actions(self) -> int:
        return 2 * self.center_action + 1

    def offset_deg(self, action_index):
        """Heading offset (deg, positive = right/clockwise) of an action index."""
        return (action_index - self.center_action) * self.offset_step_deg

    @property
    def multi(self) -> bool:
        """True when the scenarios carry more than one intruder or the observation more than one
        (the multi-intruder kernels run; ``fe3lite.Simulator`` builds a ``MultiSimulator``)."""
        return self.n_intruders > 1 or self.obs_intruders > 0

    @property
    def obs_dim(self) -> int:
        """Observation width: the 10 Table-2 features of the most urgent intruder, the ownship's
        ``len(layout.OBS_OWN)`` with ``obs_ownship``, plus ``len(layout.OBS_NEIGHBOUR)`` per
        observed neighbour."""
        return OBS_DIM + self.obs_ownship * len(OBS_OWN) + self.obs_intruders * len(OBS_NEIGHBOUR)

    @property
    def scenario_columns(self) -> int:
        """Width of a scenario table row: the pairwise 16 columns (intruder 0) plus 6 per further intruder."""
        return len(SCENARIO) + (self.n_intruders - 1) * len(INTRUDER_SCENARIO)

    def observation_bounds(self) -> list:
        """(low, high) of every observation column, layout.OBS order, with obs_bounds applied."""
        over = dict(self.obs_bounds)
        return [over.get(c.name, (c.low, c.high)) for c in OBS.columns]

    def replace(self, **changes) -> "SimConfig":
        return dataclasses.replace(self, **changes)


def _obs_bounds(value) -> tuple:
    """obs_bounds as a sorted tuple of (column, (low, high)); accepts a mapping or pairs."""
    name = "SimConfig.obs_bounds"
    allowed = "a mapping of observation columns to [low, high], e.g. {'rel_y': [-6000, 6000]}"
    if isinstance(value, dict):
        items = list(value.items())
    elif isinstance(value, (list, tuple)) and all(isinstance(x, (list, tuple)) and len(x) == 2 for x in value):
        items = [tuple(x) for x in value]
    else:
        raise ConfigError(f"{name}={value!r} is invalid: must be {allowed}")
    out = {}
    for col, pair in items:
        if col not in OBS.names:
            raise ConfigError(f"{name}: {col!r} is not an observation column; columns: {list(OBS.names)}")
        ok = (isinstance(pair, (list, tuple)) and len(pair) == 2
              and all(is_finite_number(v) for v in pair))
        if not ok or not pair[0] < pair[1]:
            raise ConfigError(f"{name}[{col!r}]={pair!r} is invalid: must be [low, high], finite, low < high")
        if col in out:
            raise ConfigError(f"{name}: {col!r} is given twice")
        out[col] = (float(pair[0]), float(pair[1]))
    return tuple(sorted(out.items()))


def to_dict(cfg) -> dict:
    """A JSON-able dict of a (nested) config dataclass."""
    return dataclasses.asdict(cfg)


def from_dict(cls, data: dict):
    """Build a config dataclass from ``to_dict`` output; unknown keys are refused by name."""
    if not isinstance(data, dict):
        raise ConfigError(f"{cls.__name__}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{cls.__name__}: unknown field(s) {unknown}; known: {sorted(fields)}")
    if cls is RewardConfig and "name" not in data:
        # written before rewards had names: weights as given, and no energy-to-go term
        data = {"name": "custom", "w_energy_to_go": 0.0, **data}
    kwargs = {}
    for k, v in data.items():
        sub = {"power": PowerConfig, "reward": RewardConfig}.get(k) if cls is SimConfig else None
        kwargs[k] = from_dict(sub, v) if sub is not None else v
    return cls(**kwargs)
