"""Dense-airspace mode: N drones (10^3 - 10^5) flying their routes through one sector.

Each aircraft flies a straight route from its origin to its destination at its cruise speed,
with a conflict resolver: ``"none"``, ``"mvp"`` (BlueSky's Modified Voltage Potential, the
resolution vectors of all conflicts summed) or ``"policy"`` (a trained policy, a torch
callable on the memorandum's 10-feature observation of the most urgent intruder). Conflict
detection is state-based (``docs/spec.md §3``) over the pairs a uniform spatial grid
returns: cells at least the look-ahead reach wide, counting-sorted every step, so the cost
grows about linearly with N at constant density. Traffic is either continuous
(``TrafficConfig``: slots that spawn at an origin, despawn at the destination, wait on the
ground and spawn the next flight) or an explicit set of flights (``Traffic``, e.g.
``crossing_pairs`` for the BlueSky benchmark). Metrics follow BlueSky's conventions
(``METRICS`` in ``dense_layout``). Modelling choices: docs/dense.md.

    from fe3lite import dense
    sim = dense.DenseSim(dense.DenseConfig(resolver="mvp"), dense.TrafficConfig(n_aircraft=2000))
    sim.step(600)
    print(sim.metrics())

The module knows nothing of the learning code: a policy is any callable
``obs (M, 10) float32 -> actions (M,) int64`` or ``Q-values (M, n_actions)``.
"""

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from . import runtime, units
from .config import ConfigError, PowerConfig, is_finite_number
from .dense_layout import AC, ACF, DPARAMS, LOS_SLOTS, METRICS, OBS_BOUNDS, RESOLVERS, AF, AI, MI
from .power import power_w
from .scenarios import uniform

MAX_AIRCRAFT = 1_000_000
MAX_DENSITY_PER_KM2 = 100.0
MAX_CELLS_PER_AXIS = 4096
POWER_TABLE = 1024           # entries of the level-flight power table over [0, speed_max]
CELL_SLACK = 1.001            # cells a little wider than the reach: float32 rounding never loses a pair


def _check(cond, name, value, allowed):
    if not cond:
        raise ConfigError(f"{name}={value!r} is invalid: must be {allowed}")


def _int(v):
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


@dataclass(frozen=True)
class DenseConfig:
    """Dense-mode simulator settings (SI units; docs/dense.md says why each default).

    dt_s: step; detection runs every step. protected_radius_m / protected_height_m: the
    protected zone (BlueSky's rpz / hpz; default the NMAC cylinder, docs/spec.md §3).
    lookahead_s: detection look-ahead. resolver: "none", "mvp" or "policy". mvp_margin:
    BlueSky's resolution factor on rpz (asas_marh). speed_min_m_s / speed_max_m_s: the speed
    envelope resolutions are capped to (the grid reach uses speed_max_m_s). max_turn_rate_deg_s,
    max_accel_m_s2: how fast a command is followed. arrival_radius_m: despawn distance.
    policy_max_offset_deg / policy_offset_step_deg: the policy's action table (heading offsets
    from the route, as in the pairwise simulator). power: the multirotor power model."""

    dt_s: float = 1.0
    protected_radius_m: float = units.NMAC_RADIUS_M
    protected_height_m: float = units.NMAC_HEIGHT_M
    lookahead_s: float = 300.0
    resolver: str = "none"
    mvp_margin: float = 1.05
    speed_min_m_s: float = 5.0
    speed_max_m_s: float = 25.0
    max_turn_rate_deg_s: float = 30.0
    max_accel_m_s2: float = 2.0
    arrival_radius_m: float = 10.0
    policy_max_offset_deg: int = 45
    policy_offset_step_deg: int = 1
    power: PowerConfig = field(default_factory=PowerConfig)

    def __post_init__(self):
        n = type(self).__name__
        for f in ("dt_s", "protected_radius_m", "protected_height_m", "lookahead_s", "speed_max_m_s",
                  "max_turn_rate_deg_s", "max_accel_m_s2", "arrival_radius_m"):
            v = getattr(self, f)
            _check(is_finite_number(v) and v > 0, f"{n}.{f}", v, "a finite number > 0")
        _check(self.resolver in RESOLVERS, f"{n}.resolver", self.resolver, f"one of {RESOLVERS}")
        _check(is_finite_number(self.mvp_margin) and self.mvp_margin >= 1.0, f"{n}.mvp_margin", self.mvp_margin,
               "a finite number >= 1 (a factor on the protected radius)")
        _check(is_finite_number(self.speed_min_m_s) and 0 <= self.speed_min_m_s <= self.speed_max_m_s,
               f"{n}.speed_min_m_s", self.speed_min_m_s, f"a finite number in [0, speed_max_m_s={self.speed_max_m_s}]")
        for f in ("policy_max_offset_deg", "policy_offset_step_deg"):
            v = getattr(self, f)
            _check(_int(v) and v > 0, f"{n}.{f}", v, "a positive int")
        _check(self.policy_max_offset_deg <= 90 and self.policy_max_offset_deg % self.policy_offset_step_deg == 0,
               f"{n}.policy_max_offset_deg", self.policy_max_offset_deg,
               "<= 90 and a multiple of policy_offset_step_deg")
        _check(isinstance(self.power, PowerConfig), f"{n}.power", self.power, "a PowerConfig")

    @property
    def n_actions(self) -> int:
        return 2 * self.policy_max_offset_deg // self.policy_offset_step_deg + 1

    @property
    def reach_m(self) -> float:
        """Farthest apart two aircraft can be and still be in conflict within the look-ahead."""
        return self.protected_radius_m + 2.0 * self.speed_max_m_s * self.lookahead_s


@dataclass(frozen=True)
class TrafficConfig:
    """Continuous traffic in a square sector centred on the origin.

    n_aircraft: aircraft slots (each flies flight after flight). density_per_km2: slots per
    km^2, which sets the sector side sqrt(n_aircraft / density). route_min_m / route_max_m:
    route length range. cruise_speed_m_s, altitude_m: every flight's. mean_ground_time_s:
    mean wait between a despawn and the next spawn of the slot (uniform in [0, 2x mean]).
    seed: every draw is a pure function of (seed, slot, flight, draw)."""

    n_aircraft: int = 1000
    density_per_km2: float = 1.0
    route_min_m: float = 2000.0
    route_max_m: float = 10000.0
    cruise_speed_m_s: float = 20.0
    altitude_m: float = units.CRUISE_ALT_M
    mean_ground_time_s: float = 30.0
    seed: int = 0

    def __post_init__(self):
        n = type(self).__name__
        _check(_int(self.n_aircraft) and 1 <= self.n_aircraft <= MAX_AIRCRAFT, f"{n}.n_aircraft", self.n_aircraft,
               f"an int in 1..{MAX_AIRCRAFT}")
        _check(is_finite_number(self.density_per_km2) and 0 < self.density_per_km2 <= MAX_DENSITY_PER_KM2,
               f"{n}.density_per_km2", self.density_per_km2,
               f"a finite number in (0, {MAX_DENSITY_PER_KM2:g}] aircraft per km^2")
        for f in ("route_min_m", "route_max_m", "cruise_speed_m_s"):
            v = getattr(self, f)
            _check(is_finite_number(v) and v > 0, f"{n}.{f}", v, "a finite number > 0")
        _check(self.route_max_m >= self.route_min_m, f"{n}.route_max_m", self.route_max_m,
               f">= route_min_m ({self.route_min_m})")
        _check(self.route_min_m < self.sector_side_m, f"{n}.route_min_m", self.route_min_m,
               f"< the sector side ({self.sector_side_m:.0f} m at {self.n_aircraft} aircraft and "
               f"{self.density_per_km2:g} per km^2)")
        _check(is_finite_number(self.altitude_m), f"{n}.altitude_m", self.altitude_m, "a finite number")
        _check(is_finite_number(self.mean_ground_time_s) and self.mean_ground_time_s >= 0, f"{n}.mean_ground_time_s",
               self.mean_ground_time_s, "a finite number >= 0")
        _check(_int(self.seed) and 0 <= self.seed < 2 ** 31, f"{n}.seed", self.seed, "an int in [0, 2^31)")

    @property
    def sector_side_m(self) -> float:
        return math.sqrt(self.n_aircraft / self.density_per_km2) * 1000.0


@dataclass(frozen=True)
class Traffic:
    """An explicit set of flights, one per aircraft (float arrays of shape (N,), SI units,
    x east, y north): start position and altitude, ground velocity, destination."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    dest_x: np.ndarray
    dest_y: np.ndarray
    source: dict = field(default_factory=dict)      # how it was made (generator and parameters)

    FIELDS = ("x", "y", "z", "vx", "vy", "dest_x", "dest_y")

    def __len__(self):
        return len(self.x)


def crossing_pairs(n_aircraft: int, *, spacing_m: float = 10_000.0, speed_m_s: float = 20.0,
                   lookahead_s: float = 300.0, radius_m: float = units.NMAC_RADIUS_M,
                   altitude_m: float = units.CRUISE_ALT_M, rows: int | None = 16, seed: int = 0) -> Traffic:
    """N/2 crossing pairs, one per cell of a grid with ``spacing_m`` between cell centres.

    Pair k (a pure function of (seed, k)): a crossing point within ±spacing/10 of its cell
    centre; the first aircraft on a uniform course, the second crossing it at 30..150 deg;
    both ``speed_m_s``; the first at 0.2..1.3 look-aheads of flight from the crossing point,
    the second timed so that the predicted miss distance is uniform in [0, 2 radius_m] (about
    half the pairs in conflict). Destinations lie far beyond the crossing (nobody arrives in
    a benchmark). ``rows``: grid rows (None: square); a few rows keep the grid near one
    latitude, so that a peer simulator on a spherical earth sees the same local geometry."""
    _check(_int(n_aircraft) and 2 <= n_aircraft <= MAX_AIRCRAFT and n_aircraft % 2 == 0, "n_aircraft", n_aircraft,
           f"an even int in 2..{MAX_AIRCRAFT}")
    for name, v in (("spacing_m", spacing_m), ("speed_m_s", speed_m_s), ("lookahead_s", lookahead_s),
                    ("radius_m", radius_m)):
        _check(is_finite_number(v) and v > 0, name, v, "a finite number > 0")
    _check(rows is None or (_int(rows) and rows >= 1), "rows", rows, "an int >= 1 or None")
    _check(_int(seed) and 0 <= seed < 2 ** 63, "seed", seed, "an int >= 0")
    n_pairs = n_aircraft // 2
    k = np.arange(n_pairs, dtype=np.uint64)
    n_rows = min(rows, n_pairs) if rows is not None else int(math.ceil(math.sqrt(n_pairs)))
    cols = int(math.ceil(n_pairs / n_rows))
    ix, iy = (k % np.uint64(cols)).astype(np.float64), (k // np.uint64(cols)).astype(np.float64)
    u = [uniform(seed, k, d) for d in range(5)]
    cx = (ix - (cols - 1) / 2) * spacing_m + (u[0] - 0.5) * 0.2 * spacing_m
    cy = (iy - (n_rows - 1) / 2) * spacing_m + (u[1] - 0.5) * 0.2 * spacing_m
    course_a = 2 * math.pi * u[2]
    course_b = course_a + np.radians(30.0 + 120.0 * u[3]) * np.where(u[4] < 0.5, 1.0, -1.0)
    ua = np.stack([np.sin(course_a), np.cos(course_a)], 1)
    ub = np.stack([np.sin(course_b), np.cos(course_b)], 1)
    t_a = lookahead_s * (0.2 + 1.1 * uniform(seed, k, 5))
    miss = 2.0 * radius_m * uniform(seed, k, 6)
    # with A at cp - ua*v*t_a and B at cp - ub*v*t_b the miss distance is v |t_a - t_b| sin(angle):
    # shift B's timing to get the drawn miss distance (the sign alternates which one passes first)
    sin_x = np.abs(ua[:, 0] * ub[:, 1] - ua[:, 1] * ub[:, 0])
    shift = miss / (speed_m_s * np.maximum(sin_x, 1e-3)) * np.where(uniform(seed, k, 7) < 0.5, 1.0, -1.0)
    t_b = t_a + shift
    cp = np.stack([cx, cy], 1)
    pa = cp - ua * speed_m_s * t_a[:, None]
    pb = cp - ub * speed_m_s * t_b[:, None]
    far = 10.0 * speed_m_s * lookahead_s
    pos = np.empty((n_aircraft, 2))
    vel = np.empty((n_aircraft, 2))
    dest = np.empty((n_aircraft, 2))
    pos[0::2], pos[1::2] = pa, pb
    vel[0::2], vel[1::2] = ua * speed_m_s, ub * speed_m_s
    dest[0::2], dest[1::2] = cp + ua * far, cp + ub * far
    return Traffic(pos[:, 0], pos[:, 1], np.full(n_aircraft, float(altitude_m)), vel[:, 0], vel[:, 1],
                   dest[:, 0], dest[:, 1],
                   source={"generator": "crossing_pairs", "n_aircraft": n_aircraft, "spacing_m": spacing_m,
                           "speed_m_s": speed_m_s, "lookahead_s": lookahead_s, "radius_m": radius_m,
                           "rows": n_rows, "seed": seed})


class PolicyError(ValueError):
    """A policy returned something that is not one valid action per aircraft."""


class DenseSim:
    """N aircraft in one sector: ``step``, ``metrics``, ``conflict_pairs``, ``column``.

    Buffers (``dense_layout``): ``ac`` float32 (N, len(AC)), ``acf`` int32 (N, len(ACF)),
    ``met`` int64 metrics, all torch tensors on the Taichi backend's device."""

    def __init__(self, config: DenseConfig | None = None, traffic: "TrafficConfig | Traffic | None" = None, *,
                 arch: str = "auto"):
        self.config = config if config is not None else DenseConfig()
        if not isinstance(self.config, DenseConfig):
            raise ConfigError(f"config: expected a DenseConfig, got {type(self.config).__name__}")
        self.traffic = traffic if traffic is not None else TrafficConfig()
        if not isinstance(self.traffic, (TrafficConfig, Traffic)):
            raise ConfigError(f"traffic: expected a TrafficConfig or a Traffic, got {type(self.traffic).__name__}")
        self.runtime = runtime.init(arch)
        from . import _dense_kernels as DK

        self._dk = DK
        dev = self.runtime.device
        self.device = dev
        cfg = self.config
        if isinstance(self.traffic, Traffic):
            self._check_traffic(self.traffic)
            n = len(self.traffic)
            self.seed = int(self.traffic.source.get("seed", 0)) % (2 ** 31)
            t = self.traffic
            sector = (t.x.min(), t.y.min(), t.x.max(), t.y.max())     # the grid covers the start positions
        else:
            tc = self.traffic
            n = tc.n_aircraft
            self.seed = tc.seed
            _check(tc.cruise_speed_m_s <= cfg.speed_max_m_s, "TrafficConfig.cruise_speed_m_s", tc.cruise_speed_m_s,
                   f"<= DenseConfig.speed_max_m_s ({cfg.speed_max_m_s})")
            half = tc.sector_side_m / 2
            sector = (-half, -half, half, half)
        self.n = n
        self.sector = tuple(float(v) for v in sector)
        self._build_grid()
        self.ac = torch.zeros(n, len(AC), dtype=torch.float32, device=dev)
        self.acf = torch.zeros(n, len(ACF), dtype=torch.int32, device=dev)
        self.met = torch.zeros(len(METRICS), dtype=torch.int64, device=dev)
        self.obs = torch.zeros(n, len(OBS_BOUNDS), dtype=torch.float32, device=dev)
        self.idx = torch.full((n, 2), -1, dtype=torch.int32, device=dev)     # cell of aircraft i, slot k's aircraft
        self.grid = torch.zeros(self.n_cells, 2, dtype=torch.int32, device=dev)  # cell start (after sort), count
        self.srt = torch.zeros(n, 5, dtype=torch.float32, device=dev)
        self._no_pairs = torch.zeros(1, 2, dtype=torch.int32, device=dev)
        self.prm = torch.tensor(self._pack(), dtype=torch.float32, device=dev)
        speeds = np.linspace(0.0, cfg.speed_max_m_s, POWER_TABLE)
        self.ptab = torch.tensor(power_w(speeds, config=cfg.power), dtype=torch.float32, device=dev)
        self.reset()

    # -------------------------------------------------------------- setup ---
    def _check_traffic(self, t: Traffic):
        cfg = self.config
        n = len(t.x)
        _check(1 <= n <= MAX_AIRCRAFT, "Traffic: number of aircraft", n, f"in 1..{MAX_AIRCRAFT}")
        for f in Traffic.FIELDS:
            a = getattr(t, f)
            if not isinstance(a, np.ndarray) or a.shape != (n,) or a.dtype.kind != "f":
                raise ConfigError(f"Traffic.{f}: expected a float array of shape ({n},), got "
                                  f"{getattr(a, 'dtype', type(a).__name__)} {getattr(a, 'shape', '')}")
            if not np.isfinite(a).all():
                raise ConfigError(f"Traffic.{f}: contains NaN or inf at aircraft {int(np.argmin(np.isfinite(a)))}")
        speed = np.hypot(t.vx, t.vy)
        bad = np.flatnonzero((speed > cfg.speed_max_m_s * (1 + 1e-6)) | (speed <= 0))
        if bad.size:
            raise ConfigError(f"Traffic: speed of aircraft {int(bad[0])} is {speed[bad[0]]:.3f} m/s; every speed must "
                              f"be in (0, DenseConfig.speed_max_m_s={cfg.speed_max_m_s}] m/s")

    def _build_grid(self):
        x0, y0, x1, y1 = self.sector
        span = max(x1 - x0, y1 - y0, 1.0)
        cell = self.config.reach_m * CELL_SLACK + 1.0
        cell = max(cell, span / MAX_CELLS_PER_AXIS)      # bigger cells stay exact, only slower
        self.cell_m = cell
        self.grid_origin = (x0, y0)
        self.nx = max(1, int(math.ceil((x1 - x0) / cell)) or 1)
        self.ny = max(1, int(math.ceil((y1 - y0) / cell)) or 1)
        self.n_cells = self.nx * self.ny

    def _pack(self) -> np.ndarray:
        cfg = self.config
        tc = self.traffic if isinstance(self.traffic, TrafficConfig) else None
        v = {
            "dt": cfg.dt_s, "rpz": cfg.protected_radius_m, "hpz": cfg.protected_height_m, "lookahead": cfg.lookahead_s,
            "resolver": RESOLVERS.index(cfg.resolver), "mvp_margin": cfg.mvp_margin,
            "speed_min": cfg.speed_min_m_s, "speed_max": cfg.speed_max_m_s,
            "turn_cos": math.cos(min(math.radians(cfg.max_turn_rate_deg_s) * cfg.dt_s, math.pi)),
            "turn_sin": math.sin(min(math.radians(cfg.max_turn_rate_deg_s) * cfg.dt_s, math.pi)),
            "accel_max": cfg.max_accel_m_s2, "power_inv_step": (POWER_TABLE - 1) / cfg.speed_max_m_s,
            "reach": cfg.reach_m * CELL_SLACK + 1.0,
            "arrival_radius": cfg.arrival_radius_m, "respawn": 1.0 if tc is not None else 0.0,
            "sector_x0": self.sector[0], "sector_y0": self.sector[1], "sector_x1": self.sector[2],
            "sector_y1": self.sector[3],
            "route_min": tc.route_min_m if tc else 0.0, "route_max": tc.route_max_m if tc else 0.0,
            "ground_mean": tc.mean_ground_time_s if tc else 0.0, "altitude": tc.altitude_m if tc else 0.0,
            "cruise": tc.cruise_speed_m_s if tc else 0.0,
            "grid_x0": self.grid_origin[0], "grid_y0": self.grid_origin[1], "grid_inv_cell": 1.0 / self.cell_m,
            "grid_nx": self.nx, "grid_ny": self.ny, "n_actions": cfg.n_actions,
            "center_action": cfg.n_actions // 2, "offset_step_rad": math.radians(cfg.policy_offset_step_deg),
        }
        out = np.zeros(len(DPARAMS), dtype=np.float64)
        for k, val in v.items():
            out[DPARAMS.index(k)] = val
        return out

    def reset(self):
        """Back to the initial traffic; metrics zeroed."""
        self.ac.zero_()
        self.acf.zero_()
        self.met.zero_()
        self.acf[:, AF.hold] = -1
        self.acf[:, AF.urgent] = -1
        self.acf[:, AF.los_j0:AF.los_j0 + LOS_SLOTS] = -1
        self.ac[:, AI.t_in_s] = math.inf
        self.ac[:, AI.min_sep_m] = math.inf
        self.ac[:, AI.mirror] = 1.0
        if isinstance(self.traffic, Traffic):
            t = self.traffic
            cols = {"x": t.x, "y": t.y, "z": t.z, "vx": t.vx, "vy": t.vy, "dest_x": t.dest_x, "dest_y": t.dest_y,
                    "orig_x": t.x, "orig_y": t.y, "cruise": np.hypot(t.vx, t.vy),
                    "route_m": np.hypot(t.dest_x - t.x, t.dest_y - t.y)}
            for k, a in cols.items():
                self.ac[:, AC.index(k)] = torch.as_tensor(np.asarray(a, np.float32), device=self.device)
            self.acf[:, AF.airborne] = 1
            self.acf[:, AF.flight] = 1
        else:
            runtime.launch(self._dk.fill_kernel, self.prm, self.ptab, self.ac, self.acf, self.seed, device=self.device)
        self.acf[:, AF.action] = self.config.n_actions // 2
        runtime.launch(self._dk.bin_kernel, self.prm, self.ac, self.acf, self.idx, self.grid, device=self.device)

    # -------------------------------------------------------------- stepping ---
    def _launch(self, ac, acf, met, pairs, *, detect, advance, record=False):
        runtime.launch(self._dk.step_kernel, self.prm, self.ptab, ac, acf, self.idx, self.grid, self.srt, met,
                       self.obs, pairs, self.seed, detect, advance, record, device=self.device)

    def step(self, steps: int = 1, policy=None):
        """Advance ``steps`` steps: sort into cells, detect (and resolve), fly."""
        if not _int(steps) or steps < 0:
            raise ValueError(f"steps={steps!r} is invalid: must be an int >= 0")
        if self.config.resolver == "policy" and policy is None:
            raise ValueError("policy: DenseConfig.resolver is 'policy', so step() needs policy=<callable on (M, 10) "
                             "observations>")
        ac, acf, met, none = self.ac, self.acf, self.met, self._no_pairs
        for _ in range(steps):
            if self.config.resolver == "policy":
                self._launch(ac, acf, met, none, detect=True, advance=False)
                self._decide(policy)
                self._launch(ac, acf, met, none, detect=False, advance=True)
            else:
                self._launch(ac, acf, met, none, detect=True, advance=True)

    @torch.no_grad()
    def _decide(self, policy):
        rows = torch.nonzero(self.acf[:, AF.mode] == 2).squeeze(1)
        if rows.numel() == 0:
            return
        out = policy(self.obs[rows])
        if not isinstance(out, torch.Tensor):
            raise PolicyError(f"policy output: expected a torch tensor, got {type(out).__name__}")
        m, na = rows.numel(), self.config.n_actions
        if out.shape == (m, na) and out.dtype.is_floating_point:
            if bool(torch.isnan(out).any()):
                raise PolicyError(f"policy output: the ({m}, {na}) Q-values contain NaN; every value must be a "
                                  "number (argmax would pick an arbitrary action)")
            out = out.argmax(1)
        if out.shape != (m,) or out.dtype not in (torch.int64, torch.int32):
            raise PolicyError(f"policy output: expected ({m},) int64 action indices or ({m}, {na}) float Q-values, "
                              f"got {out.dtype} {tuple(out.shape)}")
        if bool(((out < 0) | (out >= na)).any()):
            raise PolicyError(f"policy output: action indices must be in 0..{na - 1}, got "
                              f"{int(out.min())}..{int(out.max())}")
        self.acf[rows, AF.action] = out.to(device=self.device, dtype=torch.int32)

    # -------------------------------------------------------------- reading ---
    def conflict_pairs(self) -> np.ndarray:
        """(P, 2) int array of the pairs (i < j) in conflict in the current state, sorted.

        Runs the detection of the next step without changing the state or the metrics."""
        ac, acf, met = self.ac.clone(), self.acf.clone(), self.met.clone()
        cap = 1024
        while True:
            pairs = torch.zeros(cap, 2, dtype=torch.int32, device=self.device)
            met[MI.pairs_found] = 0
            self._launch(ac, acf, met, pairs, detect=True, advance=False, record=True)
            found = int(met[MI.pairs_found])
            if found <= cap:
                break
            cap = found
            ac, acf = self.ac.clone(), self.acf.clone()
        p = pairs[:found].cpu().numpy().astype(np.int64)
        return p[np.lexsort((p[:, 1], p[:, 0]))] if found else p.reshape(0, 2)

    def column(self, name: str) -> torch.Tensor:
        """A per-aircraft column by its name in ``dense_layout.AC`` or ``ACF`` (a view)."""
        if name in AC.names:
            return self.ac[:, AC.index(name)]
        if name in ACF.names:
            return self.acf[:, ACF.index(name)]
        raise KeyError(f"unknown column {name!r}; ac: {', '.join(AC.names)}; acf: {', '.join(ACF.names)}")

    def metrics(self) -> dict:
        """Traffic-wide metrics since reset (BlueSky's conventions; one host copy)."""
        m = self.met.cpu().numpy()
        dt = self.config.dt_s
        g = {name: int(m[i]) for i, name in enumerate(METRICS.names)}
        airborne = int(self.acf[:, AF.airborne].sum())
        done = g["despawned"]
        route_m, path_m = g["route_mm"] / 1e3, g["path_mm"] / 1e3
        e_route, e_used = g["route_energy_mj"] / 1e3, g["energy_mj"] / 1e3
        return {
            "n_aircraft": self.n, "airborne": airborne, "on_ground": self.n - airborne, "steps": g["steps"],
            "time_s": g["steps"] * dt,
            "conflicts": g["conflicts"], "losses_of_separation": g["losses"],
            "conflict_pairs_now": int(self.acf[:, AF.n_conflict].sum()) // 2,
            "los_pairs_now": int(self.acf[:, AF.n_los].sum()) // 2,
            "conflict_time_s": g["conflict_pair_steps"] * dt, "intrusion_time_s": g["los_pair_steps"] * dt,
            "los_closed": g["los_closed"],
            "severity_mean": g["severity_sum_u"] / 1e6 / g["los_closed"] if g["los_closed"] else None,
            "severity_max": g["severity_max_u"] / 1e6 if g["los_closed"] else None,
            "los_untracked": g["los_untracked"],
            "spawned": g["spawned"], "despawned": done, "flights_completed": done,
            "extra_path_m": path_m - route_m,
            "extra_path_pct": 100.0 * (path_m / route_m - 1) if done and route_m > 0 else None,
            "extra_energy_j": e_used - e_route,
            "extra_energy_pct": 100.0 * (e_used / e_route - 1) if done and e_route > 0 else None,
            "resolving_aircraft_steps": g["resolving_steps"],
        }
