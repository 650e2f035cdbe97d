"""Packing a ``SimConfig`` into the float32 parameter vector the kernels read.

One ndarray argument per launch carries every scalar of the configuration plus the action
table (cosine and sine of each heading offset), so that changing a setting never recompiles
a kernel and a launch marshals as few arguments as possible.
"""

import math

import numpy as np

from .config import ConfigError, SimConfig
from .layout import OBS, Column, Layout

PARAMS = Layout([
    Column(n, "", "") for n in (
        "substep_dt", "n_substeps", "decision_dt", "turn_cos", "turn_sin", "turn_max_rad",
        "nmac_radius", "nmac_height", "broadcast_range", "lookahead", "resolve_radius",
        "agent_time_limit", "sim_time_limit", "n_actions", "center_action", "offset_step_deg",
        # power model
        "mass", "n_rotors", "rotor_radius", "front_plate", "top_plate", "rho", "gravity", "kappa",
        "profile_k", "profile_coef", "tip_speed", "include_profile", "include_turn_load", "projected",
        "eta_e",
        # reward
        "w_energy", "w_progress", "terminal_base", "w_late", "late_threshold", "w_extra_energy",
        "w_nmac", "energy_unit", "distance_unit", "w_energy_to_go",
        # observation
        "obs_ownship",
    )
])
P = PARAMS.idx
POWER_NAMES = PARAMS.names[P.mass:P.eta_e + 1]   # the entries of ``power_values``
OFFSET_TABLE = len(PARAMS)          # cos of offset k at OFFSET_TABLE + 2k, sin at OFFSET_TABLE + 2k + 1
MAX_ACTIONS = 1801       # 45 deg in 0.05 deg steps, each side (the optimal resolver's grid)
OBS_BOUNDS = OFFSET_TABLE + 2 * MAX_ACTIONS   # low of observation column k at OBS_BOUNDS + 2k, high at + 2k + 1
N_PARAMS = OBS_BOUNDS + 2 * len(OBS)

# numerical thresholds shared by the kernels and their NumPy twin (``reference.py``)
EPS_V2 = 1e-6        # |v|^2 below this (m^2/s^2): treated as non-converging / not moving
EPS_DIST_M = 1e-6    # closer than this to its destination (m), a vehicle has no direction to fly
TIME_EPS_S = 1e-3    # slack of the time-limit tests (times are float32 multiples of the substep)


def power_values(pc) -> dict:
    """The power-model entries of the parameter vector, as Python floats."""
    r = pc.rotor_diameter_m / 2
    return {
        "mass": pc.mass_kg, "n_rotors": pc.n_rotors, "rotor_radius": r,
        "front_plate": pc.front_plate_area_m2, "top_plate": pc.top_plate_area_m2,
        "rho": pc.air_density_kg_m3, "gravity": pc.gravity_m_s2, "kappa": pc.kappa,
        "profile_k": pc.profile_mu_factor,
        # P_profile at mu = 0: N * sigma * Cd0 / 8 * rho * A_r * (Omega R)^3
        "profile_coef": pc.n_rotors * pc.solidity * pc.blade_cd0 / 8 * pc.air_density_kg_m3
        * math.pi * r * r * pc.tip_speed_m_s ** 3,
        "tip_speed": pc.tip_speed_m_s, "include_profile": float(pc.include_profile),
        "include_turn_load": float(pc.include_turn_load), "projected": float(pc.drag_mode == "projected"),
        "eta_e": pc.electrical_efficiency,
    }


def pack(cfg: SimConfig) -> np.ndarray:
    """float64 parameter vector (cast to float32 for the kernels)."""
    if cfg.n_actions > MAX_ACTIONS:
        raise ValueError(f"SimConfig gives {cfg.n_actions} actions; at most {MAX_ACTIONS} are supported")
    turn = math.radians(cfg.max_heading_rate_deg_s) * cfg.substep_dt_s
    rc = cfg.reward
    values = {
        "substep_dt": cfg.substep_dt_s, "n_substeps": cfg.n_substeps, "decision_dt": cfg.decision_dt_s,
        "turn_cos": math.cos(turn), "turn_sin": math.sin(turn), "turn_max_rad": turn,
        "nmac_radius": cfg.nmac_radius_m, "nmac_height": cfg.nmac_height_m,
        "broadcast_range": cfg.broadcast_range_m, "lookahead": cfg.lookahead_s,
        "resolve_radius": cfg.nmac_radius_m * (1 + cfg.resolution_margin),
        "agent_time_limit": cfg.agent_time_limit_s, "sim_time_limit": cfg.sim_time_limit_s,
        "n_actions": cfg.n_actions, "center_action": cfg.center_action,
        "offset_step_deg": cfg.offset_step_deg,
        **power_values(cfg.power),
        "w_energy": rc.w_energy, "w_progress": rc.w_progress, "terminal_base": rc.terminal_base,
        "w_late": rc.w_late, "late_threshold": rc.late_threshold_s, "w_extra_energy": rc.w_extra_energy,
        "w_nmac": rc.w_nmac, "energy_unit": rc.energy_unit_j, "distance_unit": rc.distance_unit_m,
        "w_energy_to_go": rc.w_energy_to_go,
        "obs_ownship": float(cfg.obs_ownship),
    }
    out = np.zeros(N_PARAMS, dtype=np.float64)
    for name, v in values.items():
        out[PARAMS.index(name)] = v
    # offsets symmetric by construction: the table for -k is the exact mirror of +k
    half = cfg.center_action
    for k in range(cfg.n_actions):
        off = math.radians(abs(k - half) * cfg.offset_step_deg)
        out[OFFSET_TABLE + 2 * k] = math.cos(off)
        out[OFFSET_TABLE + 2 * k + 1] = math.copysign(math.sin(off), k - half) if k != half else 0.0
    for k, (lo, hi) in enumerate(cfg.observation_bounds()):
        out[OBS_BOUNDS + 2 * k] = lo
        out[OBS_BOUNDS + 2 * k + 1] = hi
    _check_float32(values, cfg.observation_bounds())
    return out


F32 = np.finfo(np.float32)
# where each entry of the parameter vector comes from, for the error of a value float32 cannot hold
_SOURCES = {
    "substep_dt": "SimConfig.substep_dt_s", "decision_dt": "SimConfig.decision_dt_s",
    "turn_max_rad": "SimConfig.max_heading_rate_deg_s x substep_dt_s", "nmac_radius": "SimConfig.nmac_radius_m",
    "nmac_height": "SimConfig.nmac_height_m", "broadcast_range": "SimConfig.broadcast_range_m",
    "lookahead": "SimConfig.lookahead_s", "resolve_radius": "SimConfig.nmac_radius_m x (1 + resolution_margin)",
    "agent_time_limit": "SimConfig.agent_time_limit_s", "sim_time_limit": "SimConfig.sim_time_limit_s",
    "offset_step_deg": "SimConfig.offset_step_deg", "mass": "PowerConfig.mass_kg",
    "rotor_radius": "PowerConfig.rotor_diameter_m / 2", "front_plate": "PowerConfig.front_plate_area_m2",
    "top_plate": "PowerConfig.top_plate_area_m2", "rho": "PowerConfig.air_density_kg_m3",
    "gravity": "PowerConfig.gravity_m_s2", "kappa": "PowerConfig.kappa", "profile_k": "PowerConfig.profile_mu_factor",
    "profile_coef": "the profile power at hover (PowerConfig n_rotors x solidity x blade_cd0 / 8 x air_density_kg_m3 "
                    "x rotor disc area x tip_speed_m_s^3)",
    "tip_speed": "PowerConfig.tip_speed_m_s", "eta_e": "PowerConfig.electrical_efficiency",
    "late_threshold": "RewardConfig.late_threshold_s", "energy_unit": "RewardConfig.energy_unit_j",
    "distance_unit": "RewardConfig.distance_unit_m",
}


def _check_float32(values: dict, bounds):
    """Every value the kernels read must survive the cast to float32: 0, or a normal float32
    (an underflow to 0 or a subnormal divides into inf, an overflow is inf), and each
    observation column's high - low must be a positive finite float32."""
    for name, v in values.items():
        v = float(v)
        if math.isfinite(v) and v != 0.0 and not F32.tiny <= abs(v) <= F32.max:
            where = _SOURCES.get(name, f"RewardConfig.{name}" if name.startswith("w_") or name == "terminal_base"
                                 else name)
            raise ConfigError(f"{where}={v!r} is invalid: the kernels compute in float32, so its magnitude must be "
                              f"0 or in [{F32.tiny:.4g}, {F32.max:.4g}]")
    for col, (lo, hi) in zip(OBS.columns, bounds):
        with np.errstate(over="ignore"):
            width = np.float32(hi) - np.float32(lo) if max(abs(lo), abs(hi)) <= F32.max else np.float32("inf")
        if not (np.isfinite(width) and width > 0):
            raise ConfigError(f"SimConfig.obs_bounds[{col.name!r}]=({lo!r}, {hi!r}) is invalid: high - low must be a "
                              "positive finite float32 (the kernels scale the observation in float32)")
