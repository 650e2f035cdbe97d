"""The per-scenario data layout: every column of every simulator buffer, declared once.

The simulator keeps B scenarios in a handful of contiguous torch tensors with a leading
batch dimension, so that one Taichi kernel launch touches them all with no copy:

| buffer     | dtype   | shape          | contents                                         |
|------------|---------|----------------|--------------------------------------------------|
| ``state``  | float32 | (B, len(STATE))| scenario definition, dynamic state, step outputs |
| ``flags``  | int32   | (B, len(FLAGS))| phase, termination flags, counters               |
| ``obs``    | float32 | (B, 10)        | the Table-2 observation, scaled to [-1, 1]       |
| ``action`` | int64   | (B,)           | action index, 0..90 (offset = index - 45 deg)    |

The kernels, the NumPy twin, the README table, the TorchRL specs, the trajectory logs and the
process-separated protocol all read their column indices, names and units from here.
"""

from dataclasses import dataclass
from types import SimpleNamespace


@dataclass(frozen=True)
class Column:
    name: str
    unit: str
    doc: str


@dataclass(frozen=True)
class ObsColumn:
    name: str
    unit: str
    low: float
    high: float
    doc: str


class Layout:
    """An ordered set of named columns; ``layout.idx.<name>`` is the column index.

    ``idx`` is a plain namespace of ints, which Taichi kernels read as compile-time constants.
    """

    def __init__(self, columns):
        self.columns = tuple(columns)
        names = [c.name for c in self.columns]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate column names in layout: {names}")
        self.names = tuple(names)
        self.idx = SimpleNamespace(**{n: i for i, n in enumerate(names)})

    def __len__(self):
        return len(self.columns)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"unknown column {name!r}; known columns: {', '.join(self.names)}") from None

    def markdown(self) -> str:
        lines = ["| # | name | unit | meaning |", "|---|---|---|---|"]
        for i, c in enumerate(self.columns):
            lines.append(f"| {i} | `{c.name}` | {c.unit} | {c.doc} |")
        return "\n".join(lines)


# --- scenario definition: what a scenario file carries, and the first columns of ``state`` ---
SCENARIO = Layout([
    Column("own_x0", "m", "ownship start, east"),
    Column("own_y0", "m", "ownship start, north"),
    Column("own_xd", "m", "ownship destination, east"),
    Column("own_yd", "m", "ownship destination, north"),
    Column("own_airspeed", "m/s", "ownship commanded airspeed"),
    Column("own_alt", "m", "ownship altitude (held)"),
    Column("intr_x0", "m", "intruder start, east"),
    Column("intr_y0", "m", "intruder start, north"),
    Column("intr_xd", "m", "intruder destination, east"),
    Column("intr_yd", "m", "intruder destination, north"),
    Column("intr_airspeed", "m/s", "intruder commanded airspeed"),
    Column("intr_alt", "m", "intruder altitude (held)"),
    Column("wind_x", "m/s", "constant wind towards east"),
    Column("wind_y", "m/s", "constant wind towards north"),
    Column("cp_x", "m", "original conflict point (route-frame origin), east"),
    Column("cp_y", "m", "original conflict point (route-frame origin), north"),
])

_DYNAMIC = [
    # derived once at reset
    Column("route_ux", "-", "ownship original route direction, east component"),
    Column("route_uy", "-", "ownship original route direction, north component"),
    Column("mirror", "-", "+1 intruder from the right, -1 from the left (observation and action mirrored)"),
    Column("own_power_w", "W", "ownship power required in straight level flight at its airspeed"),
    Column("route_energy_j", "J", "ownship energy of the original route, origin to destination"),
    Column("intr_arrival_time_s", "s", "time at which the intruder reaches its destination and leaves"),
    # dynamic state
    Column("own_x", "m", "ownship position, east"),
    Column("own_y", "m", "ownship position, north"),
    Column("own_hx", "-", "ownship heading unit vector, east component (heading = atan2(hx, hy))"),
    Column("own_hy", "-", "ownship heading unit vector, north component"),
    Column("intr_x", "m", "intruder position, east"),
    Column("intr_y", "m", "intruder position, north"),
    Column("intr_hx", "-", "intruder heading unit vector, east component"),
    Column("intr_hy", "-", "intruder heading unit vector, north component"),
    Column("time_s", "s", "simulated time since scenario start"),
    Column("agent_time_s", "s", "time since the agent connected"),
    Column("own_energy_j", "J", "ownship energy used since scenario start"),
    Column("dist_to_dest_m", "m", "ownship distance to its destination"),
    Column("own_path_m", "m", "ownship ground track length flown since scenario start"),
    Column("offset_deg", "deg", "heading offset executed in the last step (after mirroring)"),
    # conflict detection at the current time (docs/spec.md §3)
    Column("range_m", "m", "horizontal ownship-intruder distance"),
    Column("t_cpa_s", "s", "time to closest point of approach"),
    Column("d_cpa_m", "m", "horizontal distance at closest point of approach"),
    Column("t_in_s", "s", "predicted entry into the NMAC volume (inf: none)"),
    Column("t_out_s", "s", "predicted exit from the NMAC volume (-inf: none)"),
    Column("time_to_conflict_s", "s", "max(t_in, 0) while a conflict is predicted, else the look-ahead"),
    # episode statistics
    Column("connect_time_s", "s", "simulated time at which the conflict was first detected"),
    Column("connect_tc_s", "s", "time to conflict when the agent connected"),
    Column("min_sep_connected_m", "m", "closest horizontal distance while connected"),
    Column("min_sep_after_m", "m", "closest horizontal distance after the episode ended (fly-out)"),
    Column("end_time_s", "s", "simulated time at which the episode ended"),
    Column("end_tc_s", "s", "time to conflict at termination (0 on NMAC)"),
    Column("arrival_time_s", "s", "simulated time at which the ownship reached its destination"),
    # outputs of the last step (reward ingredients, docs/spec.md §4.4)
    Column("step_energy_j", "J", "ownship energy used during the last step (dE_s)"),
    Column("step_progress_m", "m", "reduction of the ownship's distance to destination during the step (dd_OD)"),
    Column("extra_energy_j", "J", "energy of flown path + direct leg to destination - original route energy (dE_t)"),
    Column("reward", "-", "reward of the last step (docs/spec.md §4.4, weights from RewardConfig)"),
    # low-order parts of the positions: the substep displacements are summed with compensation
    # (Kahan), so float32 positions do not drift from the exact sum over thousands of substeps
    Column("own_x_lo", "m", "ownship position, east, low-order part (position = own_x + own_x_lo)"),
    Column("own_y_lo", "m", "ownship position, north, low-order part"),
    Column("intr_x_lo", "m", "intruder position, east, low-order part"),
    Column("intr_y_lo", "m", "intruder position, north, low-order part"),
]
STATE = Layout(list(SCENARIO.columns) + _DYNAMIC)

FLAGS = Layout([
    Column("phase", "enum", "Phase value: EMPTY, APPROACH, CONNECTED, ENDED, FLYOUT, FLYOUT_DONE, NO_CONFLICT"),
    Column("terminated", "bool", "the episode ended in a terminal state (resolved or NMAC)"),
    Column("truncated", "bool", "the episode hit the agent or simulation time limit"),
    Column("resolved", "bool", "the ownship had a clear line of sight to its destination"),
    Column("nmac", "bool", "a near mid-air collision happened while connected"),
    Column("own_arrived", "bool", "the ownship reached its destination"),
    Column("intr_arrived", "bool", "the intruder reached its destination and left the airspace"),
    Column("steps", "count", "decision steps taken while connected in this episode"),
    Column("substeps", "count", "substeps simulated since scenario start (time_s = substeps * substep_dt)"),
    Column("last_action", "index", "action index of the last step"),
    Column("los_after", "bool", "after the episode ended, horizontal distance fell below R_nmac (1 + resolution "
           "margin) with vertical overlap"),
    Column("nmac_after", "bool", "an NMAC (horizontal and vertical) happened after the episode ended"),
    Column("decisions_total", "count", "decision steps taken in this row since the simulator was built"),
])


def buffer_column(name: str):
    """("state", index) or ("flags", index) of a column by its name; KeyError listing all names."""
    if name in STATE.names:
        return "state", STATE.names.index(name)
    if name in FLAGS.names:
        return "flags", FLAGS.names.index(name)
    raise KeyError(f"unknown column {name!r}; state: {', '.join(STATE.names)}; flags: {', '.join(FLAGS.names)}")


class Phase:
    """Values of ``flags[:, phase]``; ``DOCS[value]`` says what each means."""

    EMPTY = 0
    APPROACH = 1
    CONNECTED = 2
    ENDED = 3
    FLYOUT = 4
    FLYOUT_DONE = 5
    NO_CONFLICT = 6

    NAMES = ("EMPTY", "APPROACH", "CONNECTED", "ENDED", "FLYOUT", "FLYOUT_DONE", "NO_CONFLICT")
    DOCS = (
        "no scenario loaded",
        "flying the routes, conflict not yet detected (only inside reset)",
        "the agent commands the ownship heading offset",
        "episode over (terminated or truncated), frozen until fly-out or reset",
        "flying direct to the destination after the episode",
        "fly-out finished: the ownship reached its destination or the simulated-time limit (own_arrived says which)",
        "the scenario reached its end without any detected conflict (never connected)",
    )


# --- observation, memorandum Table 2 / docs/spec.md §4.1, route frame, mirrored for left encounters ---
OBS = Layout([
    ObsColumn("sim_time", "s", 0.0, 4100.0, "simulation time"),
    ObsColumn("time_to_conflict", "s", 0.0, 180.0, "time to conflict t_c"),
    ObsColumn("own_x", "m", -4000.0, 4000.0, "ownship position, route frame x (right of route)"),
    ObsColumn("own_y", "m", -4000.0, 4000.0, "ownship position, route frame y (along route)"),
    ObsColumn("conflict_x", "m", -4200.0, 4200.0, "ownship predicted position at CPA, route frame x"),
    ObsColumn("conflict_y", "m", -4200.0, 4200.0, "ownship predicted position at CPA, route frame y"),
    ObsColumn("rel_x", "m", -4200.0, 4200.0, "intruder - ownship position, route frame x"),
    ObsColumn("rel_y", "m", -4200.0, 4200.0, "intruder - ownship position, route frame y"),
    ObsColumn("rel_vx", "m/s", -40.0, 40.0, "intruder - ownship ground velocity, route frame x"),
    ObsColumn("rel_vy", "m/s", -40.0, 40.0, "intruder - ownship ground velocity, route frame y"),
])
OBS_DIM = len(OBS)

# the ownship's own block, after the Table-2 features when ``SimConfig.obs_ownship`` is set
# (docs/spec.md §4.1): what the Table-2 features leave out, the heading it holds and how far
# the direct leg to its destination is from clearing the intruder (the resolution test, §3)
OBS_OWN = Layout([
    ObsColumn("own_offset", "deg", -45.0, 45.0, "course offset from the route commanded at the last decision (0 before the first), mirrored"),
    ObsColumn("direct_miss", "m", 0.0, 1000.0, "predicted minimum horizontal distance to the intruder flying direct to the destination from here"),
])


def obs_markdown(layout=None) -> str:
    layout = OBS if layout is None else layout
    first = 0 if layout is OBS else OBS_DIM
    lines = ["| # | name | unit | bound | meaning |", "|---|---|---|---|---|"]
    for i, c in enumerate(layout.columns, start=first):
        lines.append(f"| {i} | `{c.name}` | {c.unit} | [{c.low:g}, {c.high:g}] | {c.doc} |")
    return "\n".join(lines)


def phase_markdown() -> str:
    lines = ["| value | phase | meaning |", "|---|---|---|"]
    for v, (name, doc) in enumerate(zip(Phase.NAMES, Phase.DOCS)):
        lines.append(f"| {v} | `{name}` | {doc} |")
    return "\n".join(lines)


def tables_markdown() -> str:
    """The layout tables of docs/simulator.md, generated from the declarations above
    (``experiments/print_layout.py --write docs/simulator.md`` refreshes the doc)."""
    return "\n\n".join([
        f"#### `state`: float32, (B, {len(STATE)})\n\nThe first {len(SCENARIO)} columns are the scenario "
        "definition (`layout.SCENARIO`, the columns of a scenario file), copied in at reset.\n\n" + STATE.markdown(),
        f"#### `flags`: int32, (B, {len(FLAGS)})\n\n" + FLAGS.markdown(),
        "#### Phases (`flags[:, phase]`, `layout.Phase`)\n\n" + phase_markdown(),
        f"#### `obs`: float32, (B, {OBS_DIM}), each scaled to [-1, 1] by its bound and clipped\n\n" + obs_markdown(),
        f"#### The ownship's block (`SimConfig.obs_ownship`): `obs` columns {OBS_DIM}..{OBS_DIM + len(OBS_OWN) - 1}, "
        "fixed bounds\n\n" + obs_markdown(OBS_OWN),
        _multi_tables_markdown(),
    ])


# --- multi-intruder encounters (docs/spec.md §7) ---
MAX_INTRUDERS = 64

# a scenario with K intruders is a row of len(SCENARIO) + 6 (K - 1) columns: the pairwise
# columns (whose intr_* describe intruder 0), then these six for each further intruder j
INTRUDER_SCENARIO = Layout([
    Column("x0", "m", "intruder start, east"),
    Column("y0", "m", "intruder start, north"),
    Column("xd", "m", "intruder destination, east"),
    Column("yd", "m", "intruder destination, north"),
    Column("airspeed", "m/s", "intruder commanded airspeed"),
    Column("alt", "m", "intruder altitude (held)"),
])

# ``intruders``: float32 (B, K, len(INTRUDER)), every intruder of every scenario
INTRUDER = Layout(list(INTRUDER_SCENARIO.columns) + [
    Column("mirror", "-", "+1 this intruder comes from the right of the ownship's route, -1 from the left"),
    Column("arrival_time_s", "s", "time at which the intruder reaches its destination and leaves"),
    Column("x", "m", "position, east"),
    Column("y", "m", "position, north"),
    Column("hx", "-", "heading unit vector, east component"),
    Column("hy", "-", "heading unit vector, north component"),
    Column("x_lo", "m", "position, east, low-order part (Kahan)"),
    Column("y_lo", "m", "position, north, low-order part"),
    Column("arrived", "bool", "1: reached its destination and left the airspace (0/1 as float)"),
    Column("range_m", "m", "horizontal distance to the ownship"),
    Column("t_cpa_s", "s", "time to closest point of approach"),
    Column("d_cpa_m", "m", "horizontal distance at closest point of approach"),
    Column("t_in_s", "s", "predicted entry into the NMAC volume (inf: none)"),
    Column("t_out_s", "s", "predicted exit from the NMAC volume (-inf: none)"),
    Column("time_to_conflict_s", "s", "max(t_in, 0) while a conflict is predicted, else the look-ahead"),
    Column("conflict", "bool", "1: a conflict with the ownship is predicted (0/1 as float)"),
])

# the observation block of each observed neighbour (the nearest intruders other than the most
# urgent one), after the 10 Table-2 features; same frame, mirroring and bounds as those
OBS_NEIGHBOUR = Layout([
    ObsColumn("present", "bool", 0.0, 1.0, "1: a neighbour fills this block (-1 scaled: none left)"),
    ObsColumn("time_to_conflict", "s", 0.0, 180.0, "its time to conflict (bound of OBS time_to_conflict)"),
    ObsColumn("conflict_x", "m", -4200.0, 4200.0, "ownship predicted position at this pair's CPA, route frame x"),
    ObsColumn("conflict_y", "m", -4200.0, 4200.0, "the same, route frame y"),
    ObsColumn("rel_x", "m", -4200.0, 4200.0, "neighbour - ownship position, route frame x"),
    ObsColumn("rel_y", "m", -4200.0, 4200.0, "neighbour - ownship position, route frame y"),
    ObsColumn("rel_vx", "m/s", -40.0, 40.0, "neighbour - ownship ground velocity, route frame x"),
    ObsColumn("rel_vy", "m/s", -40.0, 40.0, "neighbour - ownship ground velocity, route frame y"),
])
# OBS column whose (configurable) bound each neighbour column uses; "present" is fixed [0, 1]
NEIGHBOUR_BOUND_OF = ("", "time_to_conflict", "conflict_x", "conflict_y", "rel_x", "rel_y", "rel_vx", "rel_vy")


def scenario_layout(n_intruders: int) -> Layout:
    """Columns of a scenario row with n_intruders intruders (further intruders named intr<j>_<col>)."""
    extra = [Column(f"intr{j}_{c.name}", c.unit, f"intruder {j}: {c.doc.removeprefix('intruder ')}")
             for j in range(1, n_intruders) for c in INTRUDER_SCENARIO.columns]
    return Layout(list(SCENARIO.columns) + extra)


def _multi_tables_markdown() -> str:
    lines = ["| # | name | unit | bound | meaning |", "|---|---|---|---|---|"]
    for i, c in enumerate(OBS_NEIGHBOUR.columns):
        lines.append(f"| {OBS_DIM} + 8 s + {i} | `{c.name}` | {c.unit} | "
                     f"{'[0, 1]' if not NEIGHBOUR_BOUND_OF[i] else 'as `' + NEIGHBOUR_BOUND_OF[i] + '`'} | {c.doc} |")
    return "\n\n".join([
        f"#### `intruders` (multi-intruder simulator): float32, (B, K, {len(INTRUDER)})\n\nThe first "
        f"{len(INTRUDER_SCENARIO)} columns are the intruder's scenario columns, copied in at reset.\n\n"
        + INTRUDER.markdown(),
        "#### `obs` of the multi-intruder simulator: (B, 10 + 8 k), neighbour block s = 0..k-1 after the 10 "
        "features above\n\n" + "\n".join(lines),
    ])


def n_intruders_of(columns: int) -> int:
    """Intruders in a scenario row of ``columns`` columns; ValueError if no K fits."""
    k, rem = divmod(columns - len(SCENARIO), len(INTRUDER_SCENARIO))
    if columns < len(SCENARIO) or rem or k + 1 > MAX_INTRUDERS:
        raise ValueError(f"a scenario row has {columns} columns: expected {len(SCENARIO)} + 6 (K - 1) "
                         f"for K = 1..{MAX_INTRUDERS} intruders")
    return k + 1


S = STATE.idx
F = FLAGS.idx
O = OBS.idx
I = INTRUDER.idx       # noqa: E741  (intruder columns, as S for state)
N = OBS_NEIGHBOUR.idx
