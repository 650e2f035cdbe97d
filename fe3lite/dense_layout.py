"""Dense-airspace mode: every per-aircraft column, parameter and metric, declared once.

The dense simulator keeps N aircraft slots in two contiguous torch tensors, read and
written in place by the Taichi kernels of ``_dense_kernels``:

| buffer  | dtype   | shape            | contents                                          |
|---------|---------|------------------|---------------------------------------------------|
| ``ac``  | float32 | (N, len(AC))     | kinematic state, current flight, detection output |
| ``acf`` | int32   | (N, len(ACF))    | airborne flag, flight counter, conflict counts    |
| ``met`` | int64   | (len(METRICS),)  | traffic-wide metrics, fixed point (exact sums)    |

A slot is one aircraft's place in the buffers: when its flight reaches the destination the
aircraft despawns, waits on the ground, and the slot spawns the next flight.
"""

from .layout import Column, Layout

LOS_SLOTS = 4          # simultaneous losses of separation an aircraft can track for severity

AC = Layout([
    Column("x", "m", "position, east"),
    Column("y", "m", "position, north"),
    Column("z", "m", "altitude (held)"),
    Column("vx", "m/s", "ground velocity, east"),
    Column("vy", "m/s", "ground velocity, north"),
    Column("prev_x", "m", "position at the previous step, east"),
    Column("prev_y", "m", "position at the previous step, north"),
    Column("prev_vx", "m/s", "ground velocity at the previous step, east"),
    Column("prev_vy", "m/s", "ground velocity at the previous step, north"),
    Column("orig_x", "m", "origin of the current flight, east"),
    Column("orig_y", "m", "origin of the current flight, north"),
    Column("dest_x", "m", "destination of the current flight, east"),
    Column("dest_y", "m", "destination of the current flight, north"),
    Column("cruise", "m/s", "cruise speed of the current flight"),
    Column("route_m", "m", "direct distance from where the flight started to its destination"),
    Column("path_m", "m", "ground track flown in the current flight"),
    Column("energy_j", "J", "energy used in the current flight (power model)"),
    Column("flight_time_s", "s", "time since the current flight started"),
    Column("ground_s", "s", "time left on the ground before the next flight (while not airborne)"),
    Column("cmd_vx", "m/s", "resolution velocity command, east (while resolving)"),
    Column("cmd_vy", "m/s", "resolution velocity command, north (while resolving)"),
    Column("t_in_s", "s", "predicted entry into the protected zone of the most urgent intruder (inf: none)"),
    Column("t_cpa_s", "s", "time to closest approach with the most urgent intruder"),
    Column("d_cpa_m", "m", "distance at closest approach with the most urgent intruder"),
    Column("min_sep_m", "m", "distance to the nearest aircraft within look-ahead reach (inf: none)"),
    Column("cp_x", "m", "conflict point (own position at CPA when the conflict was first detected), east"),
    Column("cp_y", "m", "conflict point, north"),
    Column("mirror", "-", "+1 first urgent intruder from the right, -1 from the left"),
    *[Column(f"los_dmin{k}", "m", f"closest distance so far in tracked loss of separation {k}")
      for k in range(LOS_SLOTS)],
])

ACF = Layout([
    Column("airborne", "bool", "1 while flying a flight, 0 on the ground"),
    Column("flight", "count", "flights started in this slot (the draw counter of the next spawn)"),
    Column("prev_valid", "bool", "prev_* columns hold the previous step of the same flight"),
    Column("n_conflict", "count", "intruders in predicted conflict (state-based, within look-ahead)"),
    Column("n_los", "count", "intruders inside the protected zone"),
    Column("urgent", "index", "slot of the most urgent intruder (smallest t_in), -1: none"),
    Column("mode", "enum", "0 direct to destination, 1 resolving (command in cmd_v*), 2 policy action"),
    Column("hold", "index", "slot of the intruder a resolution is held for until past CPA, -1: none"),
    Column("action", "index", "policy action index of the last decision"),
    *[Column(f"los_j{k}", "index", f"intruder slot of tracked loss of separation {k}, -1: free")
      for k in range(LOS_SLOTS)],
])

METRICS = Layout([
    Column("steps", "count", "steps simulated"),
    Column("conflicts", "count", "conflict pairs that began (BlueSky confpairs_all: a pair counts once per onset)"),
    Column("losses", "count", "loss-of-separation pairs that began (BlueSky lospairs_all)"),
    Column("conflict_pair_steps", "count", "sum over steps of the pairs in conflict"),
    Column("los_pair_steps", "count", "sum over steps of the pairs in loss of separation (intrusion time / dt)"),
    Column("los_closed", "count", "losses of separation that ended (severity known)"),
    Column("severity_sum_u", "1e-6", "sum of severities (R - d_min) / R of the losses that ended"),
    Column("severity_max_u", "1e-6", "largest severity of a loss that ended"),
    Column("los_untracked", "count", "losses not tracked for severity (more than LOS_SLOTS at once)"),
    Column("spawned", "count", "flights started after reset"),
    Column("despawned", "count", "flights that reached their destination"),
    Column("route_mm", "mm", "direct route length of the completed flights"),
    Column("path_mm", "mm", "ground track flown by the completed flights"),
    Column("route_energy_mj", "mJ", "energy the completed flights would use on their direct route at cruise"),
    Column("energy_mj", "mJ", "energy used by the completed flights"),
    Column("resolving_steps", "count", "aircraft-steps flown on a resolution (MVP or policy) command"),
    Column("pairs_found", "count", "conflict pairs written by the last pair listing (may exceed its capacity)"),
])

# float32 parameter vector of the kernels (one ndarray argument, so a setting never recompiles)
DPARAMS = Layout([Column(n, "", "") for n in (
    "dt", "rpz", "hpz", "lookahead", "resolver", "mvp_margin", "speed_min", "speed_max", "turn_cos", "turn_sin",
    "accel_max", "arrival_radius", "respawn", "sector_x0", "sector_y0", "sector_x1", "sector_y1",
    "route_min", "route_max", "ground_mean", "altitude", "cruise",
    "grid_x0", "grid_y0", "grid_inv_cell", "grid_nx", "grid_ny", "n_actions", "center_action", "offset_step_rad", "power_inv_step", "reach",
)])

RESOLVERS = ("none", "mvp", "policy")
AI, AF, MI, DP = AC.idx, ACF.idx, METRICS.idx, DPARAMS.idx

# the policy observation: the memorandum's 10 features, with the pairwise simulator's bounds
from .layout import OBS  # noqa: E402

OBS_BOUNDS = tuple((c.low, c.high) for c in OBS.columns)
