"""Trajectory logs: MCAP files of every scenario's tracks, readable by Foxglove and ``viewer/``.

The writer is a hook for ``rollout.run``::

    from fe3lite import rollout, tracklog
    with tracklog.TrackLogger("runs/x/eval.mcap", metadata={"checkpoint": "..."}) as log:
        rollout.run(sim, scenarios, policy, flyout=True, on_event=log)

or, in one call, ``tracklog.log_rollout(sim, scenarios, policy, path, metadata, origin=(lat, lon))``.

What a file holds (schemas in ``foxglove_schemas``; all JSON-encoded)

| topic | schema | when |
|---|---|---|
| ``/run/scenarios`` | fe3lite.ScenarioInfo | each scenario, when loaded |
| ``/run/outcomes`` | fe3lite.Outcome | each scenario, when its batch is over |
| ``/scenarios/NNNN/track`` | fe3lite.TrackSegment | the samples (one per decision step) since the last segment, as columns |
| ``/scenarios/NNNN/intruders`` | fe3lite.IntruderSegment | K > 1 only: every intruder over the same samples, and the primary |
| ``/scenarios/NNNN/events`` | fe3lite.Event | connected, resolved, nmac, truncated, ... |
| ``/scenarios/NNNN/scene`` | foxglove.SceneUpdate | routes, origins/destinations, the vehicles (locked to their frames), track stretches, event markers, the closest approach |
| ``/scenarios/NNNN/tf`` | foxglove.FrameTransforms | frames ``sNNNN/ownship`` and ``sNNNN/intruder`` at the samples a linear interpolation needs (turns, ends of straight legs) |
| ``/scenarios/NNNN/ownship/fix``, ``.../intruder/fix`` | foxglove.LocationFix | at the same samples |

plus an MCAP metadata record ``fe3lite.run`` (format, simulator config, seed and scenario
set, versions, geodetic origin, log epoch, the caller's metadata).

Multi-intruder runs (a ``MultiSimulator`` with K > 1): the TrackSegment's ``intr_*`` and
detection columns are the pairwise view (``sim.state``: the primary, most urgent, intruder at
each sample); ``/scenarios/NNNN/intruders`` adds every intruder's position, heading, arrival
and detection, and which one is the primary, over the same samples; ScenarioInfo adds
``n_intruders`` and every intruder's route. A pairwise run writes exactly the messages of
format version 2 (version 3 only adds those channels and fields).

Time: log time = ``log_epoch_unix_s`` (when the logger was created, so Foxglove shows the
run's date) + the batch's time base + scenario time. The scenarios of one simulator batch run
side by side and share a time base; the next batch starts after the previous one ended. Every
channel is monotone in log time. The simulator flies the approach (before the agent connects)
inside ``reset``; it is straight route following at constant speed, so its samples are
interpolated exactly on the route legs and flagged ``interpolated``.

Cost: each simulator call copies the batch's state to the host once and appends the logged
rows to array buffers; the messages are built per scenario from arrays when a segment is
written, so a log costs a few messages per scenario and segment, not several per sample.

Streaming: the pending samples are written as segments, the MCAP chunk closed and the file
flushed at least every ``flush_interval_s`` of wall-clock time and after every batch, so a
killed run leaves a readable file up to its last flushed chunk (no summary: read it with a
streaming reader). ``flush_interval_s=0`` writes after every simulator call (live mode).

This is for evaluation and logged validation passes, not the training hot loop.
"""

import json
import math
import os
import time

import msgspec
import numpy as np

from . import foxglove_schemas as fs
from . import runtime, units
from .layout import F, I, Phase, S

FORMAT = "fe3lite.tracklog"
VERSION = 3                                  # 3: + multi-intruder channel and fields; 2: columns
DEFAULT_ORIGIN = (37.4152, -122.0647, 0.0)   # NASA Ames Research Center, Moffett Field (lat, lon deg, alt m)
FRAME = "world"

OWN_RGBA = (0.12, 0.38, 0.85, 1.0)          # blue
OWN_CONNECTED_RGBA = (0.0, 0.75, 1.0, 1.0)  # bright blue: agent in control
INTR_RGBA = (1.0, 0.55, 0.05, 1.0)          # orange
ROUTE_RGBA = (0.6, 0.6, 0.6, 0.8)
CONFLICT_RGBA = (0.85, 0.1, 0.1, 1.0)
NMAC_RGBA = (0.85, 0.1, 0.1, 0.25)

_WGS84_A = 6378137.0
_WGS84_E2 = 6.69437999014e-3


class TrackLogError(ValueError):
    """A bad argument to the trajectory logger; the message names it."""


# ------------------------------------------------------------------ geodesy ----------
def check_origin(origin):
    """(lat, lon) or (lat, lon, alt) in degrees / metres -> validated 3-tuple of floats."""
    if not isinstance(origin, (tuple, list)) or len(origin) not in (2, 3):
        raise TrackLogError(f"origin={origin!r} is invalid: must be (latitude_deg, longitude_deg[, altitude_m])")
    vals = tuple(float(v) for v in origin) + ((0.0,) if len(origin) == 2 else ())
    lat, lon, alt = vals
    if not all(math.isfinite(v) for v in vals) or not -89.0 <= lat <= 89.0 or not -180.0 <= lon <= 180.0:
        raise TrackLogError(f"origin={origin!r} is invalid: latitude must be in [-89, 89] deg, longitude in "
                            "[-180, 180] deg, all finite")
    return vals


def enu_to_geodetic(x, y, z, origin):
    """Local flat-earth east/north/up metres -> (latitude deg, longitude deg, altitude m).

    Tangent plane at the origin with the WGS-84 meridian and prime-vertical radii: exact to
    well under a metre over the 10 km of a scenario."""
    lat0, lon0, alt0 = origin
    phi = math.radians(lat0)
    s2 = math.sin(phi) ** 2
    r_n = _WGS84_A / math.sqrt(1.0 - _WGS84_E2 * s2)
    r_m = _WGS84_A * (1.0 - _WGS84_E2) / (1.0 - _WGS84_E2 * s2) ** 1.5
    lat = lat0 + np.degrees(np.asarray(y, dtype=np.float64) / r_m)
    lon = lon0 + np.degrees(np.asarray(x, dtype=np.float64) / (r_n * math.cos(phi)))
    return lat, lon, alt0 + np.asarray(z, dtype=np.float64)


# ------------------------------------------------------------------ message helpers --
def _stamp(ns: int) -> dict:
    return {"sec": int(ns // 1_000_000_000), "nsec": int(ns % 1_000_000_000)}


def _num(v):
    """float32 value -> shortest float that round-trips it; None when not finite (JSON has no inf)."""
    v = np.float32(v)
    return float(str(v)) if np.isfinite(v) else None


def _c(rgba):
    return {"r": rgba[0], "g": rgba[1], "b": rgba[2], "a": rgba[3]}


def _v(x, y, z):
    return {"x": round(float(x), 2), "y": round(float(y), 2), "z": round(float(z), 2)}


def _yaw_quat(heading_deg):
    """Orientation whose +x axis points along a heading (deg clockwise from north), ENU frame."""
    yaw = math.pi / 2.0 - math.radians(heading_deg)
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2.0), "w": math.cos(yaw / 2.0)}


_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def _pose(x=0.0, y=0.0, z=0.0, q=None):
    return {"position": _v(x, y, z), "orientation": q or _IDENTITY}


def entity(eid: str, stamp: dict, **primitives) -> dict:
    """A foxglove.SceneEntity with every primitive list present (empty when unused)."""
    e = {"timestamp": stamp, "frame_id": FRAME, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
         "frame_locked": False, "metadata": []}
    for k in fs.PRIMITIVE_LISTS:
        e[k] = primitives.pop(k, [])
    if primitives:
        raise TrackLogError(f"unknown primitive list(s) {sorted(primitives)}; known: {fs.PRIMITIVE_LISTS}")
    return e


def line(points, rgba, thickness, *, kind=0, scale_invariant=False) -> dict:
    """A foxglove.LinePrimitive (kind 0 strip, 1 loop, 2 list) through (x, y, z) points."""
    return {"type": kind, "pose": _pose(), "thickness": thickness, "scale_invariant": scale_invariant,
            "points": [_v(*p) for p in points], "color": _c(rgba), "colors": [], "indices": []}


def sphere(x, y, z, diameter, rgba) -> dict:
    return {"pose": _pose(x, y, z), "size": _v(diameter, diameter, diameter), "color": _c(rgba)}


def cube(x, y, z, size, rgba) -> dict:
    return {"pose": _pose(x, y, z), "size": _v(size, size, size), "color": _c(rgba)}


def arrow(x, y, z, heading_deg, length, rgba) -> dict:
    return {"pose": _pose(x, y, z, _yaw_quat(heading_deg)), "shaft_length": 0.7 * length,
            "shaft_diameter": 0.08 * length, "head_length": 0.3 * length, "head_diameter": 0.2 * length,
            "color": _c(rgba)}


def text(x, y, z, s, rgba, font_size=14.0) -> dict:
    return {"pose": _pose(x, y, z), "billboard": True, "font_size": font_size, "scale_invariant": True,
            "color": _c(rgba), "text": s}


def disc(x, y, z, radius, rgba, thickness=2.0) -> dict:
    """A flat translucent cylinder: the horizontal NMAC circle around a vehicle."""
    return {"pose": _pose(x, y, z), "size": _v(2 * radius, 2 * radius, thickness), "bottom_scale": 1.0,
            "top_scale": 1.0, "color": _c(rgba)}


# ------------------------------------------------------------------ the logger -------
# per-sample float columns of a TrackSegment: state columns (layout.STATE) + the two headings, with the
# decimals kept in the file (positions to the centimetre, energies to 0.01 J, ...): shorter JSON, and
# numbers that compress well
SAMPLE_COLUMNS = fs.SAMPLE_STATE_COLUMNS + ("own_heading_deg", "intr_heading_deg")
_DECIMALS = {"time_s": 3, "own_x": 2, "own_y": 2, "own_alt": 2, "intr_x": 2, "intr_y": 2, "intr_alt": 2,
             "own_energy_j": 2, "own_path_m": 2, "dist_to_dest_m": 2, "offset_deg": 3, "range_m": 2, "t_cpa_s": 3,
             "d_cpa_m": 2, "time_to_conflict_s": 3, "agent_time_s": 3, "reward": 6, "step_energy_j": 3,
             "extra_energy_j": 2, "own_heading_deg": 3, "intr_heading_deg": 3}
_STATE_IDX = np.array([getattr(S, k) for k in fs.SAMPLE_STATE_COLUMNS])
_C = {k: i for i, k in enumerate(SAMPLE_COLUMNS)}
INTRUDER_COLUMNS = fs.INTRUDER_SAMPLE_COLUMNS
_IC = {k: i for i, k in enumerate(INTRUDER_COLUMNS)}
_INTR_DECIMALS = {"x": 2, "y": 2, "heading_deg": 3, "range_m": 2, "t_cpa_s": 3, "d_cpa_m": 2, "time_to_conflict_s": 3}

def _intruder_samples(it):
    """(L, K, len(layout.INTRUDER)) intruder buffer rows -> (L, K, C) INTRUDER_COLUMNS samples."""
    out = np.empty(it.shape[:2] + (len(INTRUDER_COLUMNS),))
    for name, j in _IC.items():
        if name == "heading_deg":
            out[..., j] = units.heading_deg(it[..., I.hx], it[..., I.hy])
        else:
            out[..., j] = it[..., getattr(I, name)]
    return out


def _intruder_json(block):
    """(n, K, C) float64 intruder samples -> one dict of columns per intruder (booleans as such,
    values that are not finite as null)."""
    out = []
    for k in range(block.shape[1]):
        d = {}
        for name, j in _IC.items():
            col = block[:, k, j]
            d[name] = (col != 0).tolist() if name in fs.INTRUDER_BOOL_COLUMNS else \
                np.round(col, _INTR_DECIMALS[name]).tolist()
        out.append(d)
    return out

_EVENT_FLAGS = (("resolved", F.resolved), ("nmac", F.nmac), ("truncated", F.truncated), ("los_after", F.los_after),
                ("nmac_after", F.nmac_after), ("arrived", F.own_arrived))
_EDGE_IDX = np.array([c for _, c in _EVENT_FLAGS])
_MARKED_EVENTS = ("connected", "resolved", "nmac", "truncated", "los_after", "nmac_after")
_PHASE_NAMES = np.array(Phase.NAMES, dtype=object)
# compact JSON, NaN and infinities as null; several times faster than the json module on float arrays
_ENCODE = msgspec.json.Encoder().encode


def _json_columns(block):
    """(n, C) float64 block -> C lists of floats rounded to the kept decimals (the encoder writes
    a value that is not finite as null: JSON has no NaN)."""
    return [np.round(block[:, j], _DECIMALS[name]).tolist() for j, name in enumerate(SAMPLE_COLUMNS)]


def _keep_for_playback(t, positions, headings, tol_m=0.5, tol_deg=0.1):
    """Samples a player needs to reproduce the motion by linear interpolation: the first, the last,
    and every sample that is off the straight line through its neighbours (a turn, a stop) for
    any vehicle (positions: (n, 2) arrays, headings: (n,) arrays, one per vehicle). Straight,
    constant-speed legs shrink to their end points."""
    n = len(t)
    keep = np.ones(n, dtype=bool)
    if n < 3:
        return keep
    w = ((t[1:-1] - t[:-2]) / np.maximum(t[2:] - t[:-2], 1e-9))[:, None]
    dev = np.zeros(n - 2)
    for p in positions:
        pred = p[:-2] + (p[2:] - p[:-2]) * w
        dev = np.maximum(dev, np.hypot(*(p[1:-1] - pred).T))
    turn = np.zeros(n - 2)
    for h in headings:
        turn = np.maximum(turn, np.abs((h[2:] - h[:-2] + 180.0) % 360.0 - 180.0))
    keep[1:-1] = (dev > tol_m) | (turn > tol_deg)
    return keep


class TrackRecorder:
    """In-memory copy of the track samples a ``TrackLogger`` writes (the same samples, from the
    same code, at full precision): pass ``recorder=TrackRecorder()`` to a logger, or use a logger
    with ``path=None`` to record without writing a file. ``samples(sid)`` / ``tracks(sid)`` give
    one scenario's samples as arrays, in time order."""

    def __init__(self):
        self._blocks = {}       # scenario index -> [(cols (k, C) SAMPLE_COLUMNS, phase (k,), interpolated (k,))]
        self._ends = {}         # scenario index -> start / destination points
        self._intr = {}         # scenario index -> [(samples (k, K, C) INTRUDER_COLUMNS, primary (k,))], K > 1

    def start(self, sid, s, intruders=None):
        """s: the scenario's state row; intruders: its (K, len(layout.INTRUDER)) rows when K > 1
        (intr_start / intr_dest then describe intruder 0, as in the scenario row)."""
        i0 = (s[S.intr_x0], s[S.intr_y0], s[S.intr_xd], s[S.intr_yd]) if intruders is None else \
            (intruders[0, I.x0], intruders[0, I.y0], intruders[0, I.xd], intruders[0, I.yd])
        self._ends[sid] = {"own_start": np.array([s[S.own_x0], s[S.own_y0]], dtype=np.float64),
                           "own_dest": np.array([s[S.own_xd], s[S.own_yd]], dtype=np.float64),
                           "intr_start": np.array(i0[:2], dtype=np.float64),
                           "intr_dest": np.array(i0[2:], dtype=np.float64)}
        self._blocks[sid] = []
        if intruders is not None:
            self._intr[sid] = []

    def add(self, sid, block, phase, interpolated, intruders=None, primary=None):
        self._blocks[sid].append((np.array(block, dtype=np.float64), np.array(phase, dtype=np.int64),
                                  np.array(interpolated, dtype=bool)))
        if intruders is not None:
            self._intr[sid].append((np.array(intruders, dtype=np.float64), np.array(primary, dtype=np.int64)))

    @property
    def scenarios(self):
        return sorted(self._blocks)

    def samples(self, sid) -> dict:
        """Every ``SAMPLE_COLUMNS`` column of scenario ``sid``, plus phase and interpolated."""
        if sid not in self._blocks:
            raise TrackLogError(f"scenario {sid} was not recorded; recorded: {self.scenarios}")
        b = self._blocks[sid]
        cols = np.concatenate([x[0] for x in b]) if b else np.zeros((0, len(SAMPLE_COLUMNS)))
        out = {k: cols[:, j] for j, k in enumerate(SAMPLE_COLUMNS)}
        out["phase"] = np.concatenate([x[1] for x in b]) if b else np.zeros(0, np.int64)
        out["interpolated"] = np.concatenate([x[2] for x in b]) if b else np.zeros(0, bool)
        return out

    def intruders(self, sid) -> dict:
        """Every intruder of scenario ``sid`` (K > 1 runs): ``INTRUDER_COLUMNS`` as (n, K) arrays
        and ``primary`` (n,), the samples of ``samples(sid)``; {} for a pairwise run."""
        if sid not in self._blocks:
            raise TrackLogError(f"scenario {sid} was not recorded; recorded: {self.scenarios}")
        b = self._intr.get(sid)
        if not b:
            return {}
        cols = np.concatenate([x[0] for x in b])
        out = {k: cols[:, :, j] for j, k in enumerate(INTRUDER_COLUMNS)}
        out["primary"] = np.concatenate([x[1] for x in b])
        return out

    def tracks(self, sid) -> dict:
        """time_s, own_xy, intr_xy, offset_deg, phase, interpolated, connected (the agent was in
        command: phase CONNECTED, or ENDED at the episode's last step) and the scenario's start
        and destination points (the Fig 9 tracks)."""
        c = self.samples(sid)
        ph = c["phase"]
        return {"time_s": c["time_s"], "own_xy": np.stack([c["own_x"], c["own_y"]], axis=1),
                "intr_xy": np.stack([c["intr_x"], c["intr_y"]], axis=1), "offset_deg": c["offset_deg"],
                "phase": ph, "interpolated": c["interpolated"],
                "connected": (ph == Phase.CONNECTED) | (ph == Phase.ENDED), **self._ends[sid]}


class TrackLogger:
    """Streaming MCAP writer of scenario tracks; an ``on_event`` hook for ``rollout.run``.

    path: the .mcap file (parent folders are created; an existing file is replaced); None
        writes no file and records into ``recorder`` only.
    recorder: a ``TrackRecorder`` that keeps every sample in memory (``self.recorder``; with
        ``path=None`` one is made).
    metadata: str -> JSON-able values saved in the ``fe3lite.run`` metadata record
        (e.g. run name, checkpoint, epoch, seed).
    origin: geodetic origin (lat deg, lon deg[, alt m]) of the scenario frame, for LocationFix.
    scenarios: the ScenarioSet being run (optional): its provenance goes in the metadata and
        its labels in ``/run/scenarios``.
    max_scenarios: log only the first N scenarios of the run (None: all).
    first_index: scenario index given to the first row of the first batch (e.g. the index in
        the full set when a one-scenario ``select`` is run); rows count up from it.
    scene / location: write the Foxglove SceneUpdate + FrameTransforms / LocationFix channels
        (the raw JSON channels are always written; the viewer needs only those).
    flush_interval_s: write the pending samples as segments, close the MCAP chunk and flush
        the file at least this often (wall clock); 0 writes after every simulator call (live).
    log_epoch_unix_s: log time of the first batch's t = 0, Unix seconds (default: when the
        logger is created, whole seconds), so that Foxglove shows the run's real date.

    Each event copies the batch's state once to the host and appends the logged rows' samples
    to array buffers; messages are built per scenario from those arrays when a segment is
    written (after every batch, and at each flush), not per sample.
    """

    def __init__(self, path, *, metadata: dict | None = None, origin=DEFAULT_ORIGIN, scenarios=None,
                 max_scenarios: int | None = None, first_index: int = 0, scene: bool = True,
                 location: bool = True, flush_interval_s: float = 1.0, chunk_size: int = 1024 * 1024,
                 log_epoch_unix_s: float | None = None, recorder: TrackRecorder | None = None):
        from mcap.writer import Writer

        if recorder is not None and not isinstance(recorder, TrackRecorder):
            raise TrackLogError(f"recorder: expected a TrackRecorder or None, got {type(recorder).__name__}")
        self.recorder = TrackRecorder() if recorder is None and path is None else recorder
        self.origin = check_origin(origin)
        if metadata is not None and not isinstance(metadata, dict):
            raise TrackLogError(f"metadata: expected a dict, got {type(metadata).__name__}")
        if max_scenarios is not None and (not isinstance(max_scenarios, int) or isinstance(max_scenarios, bool)
                                          or max_scenarios < 0):
            raise TrackLogError(f"max_scenarios={max_scenarios!r} is invalid: must be an int >= 0 or None")
        if not isinstance(first_index, int) or isinstance(first_index, bool) or first_index < 0:
            raise TrackLogError(f"first_index={first_index!r} is invalid: must be an int >= 0")
        if not (isinstance(flush_interval_s, (int, float)) and flush_interval_s >= 0):
            raise TrackLogError(f"flush_interval_s={flush_interval_s!r} is invalid: must be a number >= 0")
        if log_epoch_unix_s is None:
            log_epoch_unix_s = float(int(time.time()))
        if not (isinstance(log_epoch_unix_s, (int, float)) and math.isfinite(log_epoch_unix_s)
                and 0 <= log_epoch_unix_s < 2 ** 33):
            raise TrackLogError(f"log_epoch_unix_s={log_epoch_unix_s!r} is invalid: must be Unix seconds >= 0")
        self.path = None if path is None else os.fspath(path)
        self.user_metadata = dict(metadata or {})
        try:
            json.dumps(self.user_metadata)
        except (TypeError, ValueError) as e:
            raise TrackLogError(f"metadata must be JSON-serialisable: {e}") from None
        self.scenario_set = scenarios
        self.max_scenarios = max_scenarios
        self.scene, self.location = bool(scene), bool(location)
        self.flush_interval_s = float(flush_interval_s)
        self.log_epoch_unix_s = float(log_epoch_unix_s)
        self._file = self._writer = None
        if self.path is None:
            self.scene = self.location = False      # no file to draw into
        else:
            os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
            self._file = open(self.path, "wb")
            self._writer = Writer(self._file, chunk_size=chunk_size)
            self._writer.start(profile="", library=f"{FORMAT}/{VERSION}")
            self._schema_ids = {name: self._writer.register_schema(name, "jsonschema", json.dumps(s).encode())
                                for name, s in fs.SCHEMAS.items()}
        self._channels = {}
        self._metadata_written = False
        self._closed = False
        self.first_index = first_index
        self._next_scenario = first_index   # scenario index of the first row of the next batch
        self._batch = -1
        self._end_s = None          # log time (s, from the epoch) at which the last batch ended
        self._last_flush = time.monotonic()
        self.samples_written = 0

    # -------------------------------------------------------------- plumbing ---
    def _channel(self, topic, schema):
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._writer.register_channel(topic, "json", self._schema_ids[schema])
            self._channels[topic] = cid
        return cid

    def _write(self, topic, schema, ns, msg):
        if self._writer is None:
            return
        cid = self._channel(topic, schema)
        self._writer.add_message(cid, ns, _ENCODE(msg), ns)

    def flush(self):
        """Write the pending samples, close the current chunk and push everything to the file."""
        if not self._closed:
            if self._batch >= 0:
                self._write_segments(final=False)
            if self._writer is not None:
                self._writer.flush()
            self._last_flush = time.monotonic()

    def _write_run_metadata(self, sim):
        from . import runtime
        from .config import to_dict

        meta_versions = runtime.versions()
        meta = {"format": FORMAT, "format_version": str(VERSION),
                "origin": json.dumps({"latitude_deg": self.origin[0], "longitude_deg": self.origin[1],
                                      "altitude_m": self.origin[2]}),
                "sim_config": json.dumps(to_dict(sim.config)), "versions": json.dumps(meta_versions),
                "backend": runtime.current().backend, "batch_size": str(sim.batch_size),
                "n_intruders": str(sim.config.n_intruders),
                "created_unix_s": f"{time.time():.3f}", "log_epoch_unix_s": f"{self.log_epoch_unix_s:.3f}",
                "user": json.dumps(self.user_metadata)}
        ss = self.scenario_set
        if ss is not None:
            meta["scenario_set"] = json.dumps({"generator": ss.generator, "params": ss.params, "seed": ss.seed,
                                               "first_index": ss.first_index, "count": len(ss)})
            meta["seed"] = str(ss.seed)
        if "seed" in self.user_metadata:
            meta["seed"] = str(self.user_metadata["seed"])
        if self._writer is not None:
            self._writer.add_metadata("fe3lite.run", meta)
        self._metadata_written = True
        cfg = sim.config
        self._nmac_r, self._nmac_h, self._lookahead = cfg.nmac_radius_m, cfg.nmac_height_m, cfg.lookahead_s
        self._dt = cfg.decision_dt_s
        # every intruder is logged when there are several (a MultiSimulator's intruders buffer)
        self._k = cfg.n_intruders if getattr(sim, "intruders", None) is not None else 1

    # -------------------------------------------------------------- the hook ---
    def __call__(self, kind, sim, rows):
        """``rollout.run`` hook: kind in reset/step/flyout/end, rows = valid rows of the batch."""
        if self._closed:
            raise TrackLogError(f"{self.path}: the logger is closed")
        if not self._metadata_written:
            self._write_run_metadata(sim)
        if kind not in ("reset", "step", "flyout", "end"):
            raise TrackLogError(f"event kind {kind!r} is unknown: expected reset, step, flyout or end")
        if kind != "reset" and self._batch < 0:
            raise TrackLogError(f"got a {kind!r} event before any 'reset': pass the logger to rollout.run as "
                                "on_event, or call it after every simulator call starting with reset")
        if kind == "reset":
            n = self._n_logged(rows)
        else:
            n = self._L
        if kind in ("step", "flyout") and n == 0:
            return                  # nothing of this batch is logged (max_scenarios): skip the host copy
        st = sim.state[:max(n, 1) if kind != "end" else rows].detach().cpu().numpy()
        fl = sim.flags[:max(n, 1) if kind != "end" else rows].detach().cpu().numpy()
        it = pr = None
        if self._k > 1 and kind != "end":
            it = sim.intruders[:max(n, 1)].detach().cpu().numpy()
            pr = sim.primary[:max(n, 1)].detach().cpu().numpy().astype(np.int64)
        if kind == "reset":
            self._on_reset(st[:n], fl[:n], rows, n, None if it is None else it[:n], None if pr is None else pr[:n])
        elif kind in ("step", "flyout"):
            self._on_advance(st, fl, it, pr)
        else:
            self._on_end(st, fl)
            return
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()

    on_event = __call__

    def _n_logged(self, rows):
        done = self._next_scenario - self.first_index
        return rows if self.max_scenarios is None else max(0, min(rows, self.max_scenarios - done))

    def _ns(self, t_s):
        return int(round((self.log_epoch_unix_s + self._base_s + float(t_s)) * 1e9))

    def _labels(self, sid):
        ss, row = self.scenario_set, sid - self.first_index
        if ss is None or not 0 <= row < len(ss):
            return None
        return {k: float(v[row]) for k, v in ss.labels.items()}

    # -------------------------------------------------------------- sampling ---
    def _samples_from_state(self, st):
        """(L, C) sample columns of the current state of the logged rows."""
        out = np.empty((len(st), len(SAMPLE_COLUMNS)))
        out[:, :len(_STATE_IDX)] = st[:, _STATE_IDX]
        out[:, _C["own_heading_deg"]] = units.heading_deg(st[:, S.own_hx], st[:, S.own_hy])
        out[:, _C["intr_heading_deg"]] = units.heading_deg(st[:, S.intr_hx], st[:, S.intr_hy])
        return out

    def _append(self, cols, phase, action, interpolated, valid, intr=None, primary=None):
        self._pend.append((cols, phase, action, interpolated, valid, intr, primary))
        self.samples_written += int(valid.sum())

    def _on_reset(self, st, fl, rows, n, it=None, pr=None):
        if self._batch >= 0 and self._pend:
            self._write_segments(final=False)
        self._batch += 1
        self._base_s = 0.0 if self._end_s is None else self._end_s + 10.0 * self._dt
        self._rows, self._L = rows, n
        self._ids = self._next_scenario + np.arange(rows)
        self._pend, self._segment = [], np.zeros(n, dtype=np.int64)
        self._last_t = np.full(n, -np.inf)
        self._prev_flags = fl.copy()
        self._markers = [[] for _ in range(n)]
        self._last_drawn = [None] * n                    # ([xyz of each drawn vehicle], connected) last drawn
        self._intr_alt = None if it is None else it[:, :, I.alt].astype(np.float64)
        self._closest = np.full(n, np.inf), np.zeros((n, 6))
        if n == 0:
            return
        for r in range(n):
            self._scenario_info(r, st[r], None if it is None else it[r])
        self._approach(st, fl, it, pr)
        cur = self._samples_from_state(st)
        self._append(cur, fl[:, F.phase].copy(), fl[:, F.last_action].astype(np.int64), np.zeros(n, bool),
                     np.ones(n, bool), None if it is None else _intruder_samples(it), pr)
        self._last_t = st[:, S.time_s].astype(np.float64)
        for r in range(n):
            ph = fl[r, F.phase]
            names = ["connected"] if ph == Phase.CONNECTED else ["no_conflict"] if ph == Phase.NO_CONFLICT else []
            names += [name for name, col in _EVENT_FLAGS if fl[r, col]]
            self._events(r, st[r], names, None if pr is None else pr[r])

    def _scenario_info(self, r, s, it=None):
        """ScenarioInfo of row r (state row s; with K > 1 intruders, it: its intruder rows, and the
        intr_* fields describe intruder 0, as the scenario row's do, not the primary at the load)."""
        sid = int(self._ids[r])
        t0 = self._ns(0.0)
        labels = self._labels(sid)
        if it is not None:
            s = s.copy()
            for name in ("x0", "y0", "xd", "yd", "airspeed", "alt"):
                s[getattr(S, f"intr_{name}")] = it[0, getattr(I, name)]
            s[S.mirror] = it[0, I.mirror]
        u = np.array([s[S.own_xd] - s[S.own_x0], s[S.own_yd] - s[S.own_y0]])
        ui = np.array([s[S.intr_xd] - s[S.intr_x0], s[S.intr_yd] - s[S.intr_y0]])
        rel = math.degrees(math.acos(float(np.clip(u @ ui / (np.linalg.norm(u) * np.linalg.norm(ui)), -1, 1))))
        info = {"timestamp": _stamp(t0), "scenario": sid, "batch": self._batch, "time_base_s": self._base_s,
                "own_start": [_num(s[S.own_x0]), _num(s[S.own_y0]), _num(s[S.own_alt])],
                "own_dest": [_num(s[S.own_xd]), _num(s[S.own_yd]), _num(s[S.own_alt])],
                "intr_start": [_num(s[S.intr_x0]), _num(s[S.intr_y0]), _num(s[S.intr_alt])],
                "intr_dest": [_num(s[S.intr_xd]), _num(s[S.intr_yd]), _num(s[S.intr_alt])],
                "conflict_point": [_num(s[S.cp_x]), _num(s[S.cp_y]), _num(s[S.own_alt])],
                "wind": [_num(s[S.wind_x]), _num(s[S.wind_y])],
                "own_airspeed": _num(s[S.own_airspeed]), "intr_airspeed": _num(s[S.intr_airspeed]),
                "side": int(round(float(s[S.mirror]))),
                "relative_heading_deg": labels["relative_heading_deg"] if labels else round(rel, 6),
                "nmac_radius_m": self._nmac_r, "nmac_height_m": self._nmac_h, "lookahead_s": self._lookahead}
        if it is not None:
            info["n_intruders"] = len(it)
            info["intruders"] = [{"start": [_num(q[I.x0]), _num(q[I.y0]), _num(q[I.alt])],
                                  "dest": [_num(q[I.xd]), _num(q[I.yd]), _num(q[I.alt])],
                                  "airspeed": _num(q[I.airspeed]), "side": int(round(float(q[I.mirror]))),
                                  "arrival_time_s": _num(q[I.arrival_time_s])} for q in it]
        self._write("/run/scenarios", "fe3lite.ScenarioInfo", t0, info)
        if self.recorder is not None:
            self.recorder.start(sid, s, it)
        if self.scene:
            self._write(f"/scenarios/{sid:04d}/scene", "foxglove.SceneUpdate", t0,
                        {"deletions": [], "entities": self._static_entities(sid, _stamp(t0), s, it)})

    def _approach(self, st, fl, it=None, pr=None):
        """The approach, flown inside reset: straight route legs at constant ground speed,
        sampled at the decision rate (all logged rows at once) and flagged interpolated."""
        t_now = st[:, S.time_s].astype(np.float64)
        n_interp = np.where(t_now > 0, np.ceil(t_now / self._dt - 1e-6), 0).astype(np.int64)
        m = int(n_interp.max(initial=0))
        if m == 0:
            return
        own_arr = fl[:, F.own_arrived].astype(bool) & (st[:, S.arrival_time_s] > 0)
        t_own = np.where(own_arr, st[:, S.arrival_time_s], t_now)
        intr_arr = fl[:, F.intr_arrived].astype(bool)
        t_intr = np.where(intr_arr, st[:, S.intr_arrival_time_s], t_now)
        own0, own1 = st[:, [S.own_x0, S.own_y0]].astype(np.float64), st[:, [S.own_x, S.own_y]].astype(np.float64)
        intr0 = st[:, [S.intr_x0, S.intr_y0]].astype(np.float64)
        intr1 = np.where(intr_arr[:, None], st[:, [S.intr_xd, S.intr_yd]], st[:, [S.intr_x, S.intr_y]])
        own_dest = st[:, [S.own_xd, S.own_yd]].astype(np.float64)
        n = len(st)
        head = self._samples_from_state(st)
        if it is not None:      # every intruder flies its route leg straight, until it arrives
            arr_k = it[:, :, I.arrived] != 0
            t_k = np.where(arr_k, it[:, :, I.arrival_time_s], t_now[:, None])
            p0_k = it[:, :, [I.x0, I.y0]].astype(np.float64)
            p1_k = np.where(arr_k[..., None], it[:, :, [I.xd, I.yd]], it[:, :, [I.x, I.y]]).astype(np.float64)
            cur_k = _intruder_samples(it)
        for k in range(m):
            t = k * self._dt
            a_o = np.where(t_own > 0, np.minimum(t / np.where(t_own > 0, t_own, 1.0), 1.0), 1.0)[:, None]
            a_i = np.where(t_intr > 0, np.minimum(t / np.where(t_intr > 0, t_intr, 1.0), 1.0), 1.0)[:, None]
            po = own0 + (own1 - own0) * a_o
            pi = intr0 + (intr1 - intr0) * a_i
            frac = t / np.where(t_now > 0, t_now, 1.0)
            c = np.full((n, len(SAMPLE_COLUMNS)), np.nan)
            c[:, _C["time_s"]] = t
            c[:, _C["own_x"]], c[:, _C["own_y"]], c[:, _C["own_alt"]] = po[:, 0], po[:, 1], st[:, S.own_alt]
            c[:, _C["intr_x"]], c[:, _C["intr_y"]], c[:, _C["intr_alt"]] = pi[:, 0], pi[:, 1], st[:, S.intr_alt]
            c[:, _C["own_energy_j"]] = st[:, S.own_energy_j] * frac
            c[:, _C["own_path_m"]] = st[:, S.own_path_m] * frac
            c[:, _C["dist_to_dest_m"]] = np.hypot(*(own_dest - po).T)
            c[:, _C["offset_deg"]] = 0.0
            c[:, _C["range_m"]] = np.hypot(*(pi - po).T)
            c[:, _C["time_to_conflict_s"]] = self._lookahead
            c[:, _C["agent_time_s"]] = 0.0
            c[:, _C["own_heading_deg"]] = head[:, _C["own_heading_deg"]]
            c[:, _C["intr_heading_deg"]] = head[:, _C["intr_heading_deg"]]
            ik = None
            if it is not None:
                a_k = np.where(t_k > 0, np.minimum(t / np.where(t_k > 0, t_k, 1.0), 1.0), 1.0)[..., None]
                pk = p0_k + (p1_k - p0_k) * a_k
                ik = np.full(cur_k.shape, np.nan)
                ik[..., _IC["x"]], ik[..., _IC["y"]] = pk[..., 0], pk[..., 1]
                ik[..., _IC["heading_deg"]] = cur_k[..., _IC["heading_deg"]]
                ik[..., _IC["arrived"]] = arr_k & (t >= t_k)
                ik[..., _IC["range_m"]] = np.hypot(*np.moveaxis(pk - po[:, None], -1, 0))
                ik[..., _IC["time_to_conflict_s"]] = self._lookahead
                ik[..., _IC["conflict"]] = 0.0
            self._append(c, np.full(n, Phase.APPROACH), np.full(n, -1, np.int64), np.ones(n, bool), k < n_interp,
                         ik, pr)

    def _on_advance(self, st, fl, it=None, pr=None):
        n = self._L
        st, fl = st[:n], fl[:n]
        t = st[:, S.time_s].astype(np.float64)
        moved = t > self._last_t + 1e-6       # rows that ended, wait for the batch or arrived do not move
        if not moved.any():
            return
        self._append(self._samples_from_state(st), fl[:, F.phase].copy(), fl[:, F.last_action].astype(np.int64),
                     np.zeros(n, bool), moved, None if it is None else _intruder_samples(it[:n]),
                     None if pr is None else pr[:n])
        self._last_t = np.where(moved, t, self._last_t)
        edges = (fl[:, _EDGE_IDX] != 0) & (self._prev_flags[:, _EDGE_IDX] == 0) & moved[:, None]
        self._prev_flags = np.where(moved[:, None], fl, self._prev_flags)
        for r in np.flatnonzero(edges.any(axis=1)):
            self._events(r, st[r], [_EVENT_FLAGS[j][0] for j in np.flatnonzero(edges[r])],
                         None if pr is None else pr[r])

    def _events(self, r, s, names, primary=None):
        """Event messages of row r (state row s); with K > 1, primary: the intruder whose
        position the event's intr_x / intr_y are."""
        if not names:
            return
        sid = int(self._ids[r])
        t = float(s[S.time_s])
        ns = self._ns(t)
        for name in names:
            ev = {"timestamp": _stamp(ns), "scenario": sid, "event": name, "time_s": _num(t),
                  "own_x": _num(s[S.own_x]), "own_y": _num(s[S.own_y]), "intr_x": _num(s[S.intr_x]),
                  "intr_y": _num(s[S.intr_y]),
                  "time_to_conflict_s": _num(0.0 if name == "nmac" else s[S.time_to_conflict_s])}
            if primary is not None:
                ev["primary"] = int(primary)
            self._write(f"/scenarios/{sid:04d}/events", "fe3lite.Event", ns, ev)
            if self.scene and name in _MARKED_EVENTS:
                self._markers[r].append((name, float(s[S.own_x]), float(s[S.own_y]), float(s[S.own_alt])))

    # -------------------------------------------------------------- segments ---
    def _write_segments(self, final):
        """Write every logged row's pending samples: one TrackSegment, one SceneUpdate, the
        playback transforms and fixes per scenario."""
        pend, self._pend = self._pend, []
        if not pend or self._L == 0:
            return
        cols = np.stack([p[0] for p in pend])            # (E, L, C)
        phase = np.stack([p[1] for p in pend])           # (E, L)
        action = np.stack([p[2] for p in pend])
        interp = np.stack([p[3] for p in pend])
        valid = np.stack([p[4] for p in pend])
        multi = pend[0][5] is not None
        if multi:
            intr = np.stack([p[5] for p in pend])        # (E, L, K, C)
            prim = np.stack([p[6] for p in pend])        # (E, L)
        for r in range(self._L):
            sel = valid[:, r]
            if not sel.any():
                continue
            block = cols[sel, r]
            iblock, pblock = (intr[sel, r], prim[sel, r]) if multi else (None, None)
            if self.recorder is not None:
                self.recorder.add(int(self._ids[r]), block, phase[sel, r], interp[sel, r], iblock, pblock)
            if self._writer is not None:
                self._segment_messages(r, block, phase[sel, r], action[sel, r], interp[sel, r], iblock, pblock)
            self._segment[r] += 1

    def _segment_messages(self, r, block, phase, action, interp, iblock=None, pblock=None):
        sid = int(self._ids[r])
        t = block[:, _C["time_s"]]
        ns0 = self._ns(t[0])
        msg = {"timestamp": _stamp(ns0), "scenario": sid, "segment": int(self._segment[r]), "samples": len(t),
               "phase": _PHASE_NAMES[phase].tolist(), "interpolated": interp.tolist(), "action": action.tolist()}
        msg.update(zip(SAMPLE_COLUMNS, _json_columns(block)))
        self._write(f"/scenarios/{sid:04d}/track", "fe3lite.TrackSegment", ns0, msg)
        if iblock is not None:
            self._write(f"/scenarios/{sid:04d}/intruders", "fe3lite.IntruderSegment", ns0,
                        {"timestamp": _stamp(ns0), "scenario": sid, "segment": int(self._segment[r]),
                         "samples": len(t), "primary": pblock.tolist(), "intruders": _intruder_json(iblock)})
        self._note_closest(r, block, iblock)
        if not (self.scene or self.location):
            return
        # the vehicles: ownship, the pairwise intruder (with K > 1 the primary, switching between
        # intruders), and with K > 1 every intruder j as "intruder<j>"
        vehicles = [("ownship", block[:, [_C["own_x"], _C["own_y"], _C["own_alt"]]], block[:, _C["own_heading_deg"]],
                     OWN_RGBA),
                    ("intruder", block[:, [_C["intr_x"], _C["intr_y"], _C["intr_alt"]]],
                     block[:, _C["intr_heading_deg"]], INTR_RGBA)]
        if iblock is not None:
            for j in range(iblock.shape[1]):
                pj = np.c_[iblock[:, j, _IC["x"]], iblock[:, j, _IC["y"]], np.full(len(t), self._intr_alt[r][j])]
                vehicles.append((f"intruder{j}", pj, iblock[:, j, _IC["heading_deg"]], INTR_RGBA))
        connected = phase == Phase.CONNECTED
        keep = _keep_for_playback(t, [v[1][:, :2] for v in vehicles], [v[2] for v in vehicles])
        keep[1:] |= connected[1:] != connected[:-1]      # where the track's colour changes
        keep = np.flatnonzero(keep)
        if self.scene:
            drawn = vehicles[:2] if iblock is None else [vehicles[0], *vehicles[2:]]
            self._scene_segment(r, sid, ns0, [(who, p[keep]) for who, p, _, _ in drawn], connected[keep])
            for k in keep:
                ns = self._ns(t[k])
                st = _stamp(ns)
                tfs = [{"timestamp": st, "parent_frame_id": FRAME, "child_frame_id": f"s{sid:04d}/{who}",
                        "translation": _v(*p[k]), "rotation": _yaw_quat(h[k])} for who, p, h, _ in vehicles]
                self._write(f"/scenarios/{sid:04d}/tf", "foxglove.FrameTransforms", ns, {"transforms": tfs})
        if self.location:
            m = len(keep)
            lat, lon, alt = enu_to_geodetic(*(np.concatenate([p[keep, c] for _, p, _, _ in vehicles]) for c in range(3)),
                                            self.origin)
            for v, (who, _p, h, rgba) in enumerate(vehicles):
                topic = f"/scenarios/{sid:04d}/{who}/fix"
                off = v * m
                for j, k in enumerate(keep):
                    ns = self._ns(t[k])
                    self._write(topic, "foxglove.LocationFix", ns, {
                        "timestamp": _stamp(ns), "frame_id": who, "latitude": round(float(lat[off + j]), 9),
                        "longitude": round(float(lon[off + j]), 9), "altitude": round(float(alt[off + j]), 3),
                        "position_covariance": [0.0] * 9, "position_covariance_type": 0,
                        "heading": round(math.radians(h[k]), 6), "color": _c(rgba)})

    def _note_closest(self, r, block, iblock):
        """Keep the closest approach so far (to any intruder still in the airspace when K > 1)."""
        if iblock is None:
            rng = block[:, _C["range_m"]]
            if not np.isfinite(rng).any():
                return
            k = int(np.nanargmin(rng))
            p_intr = block[k, [_C["intr_x"], _C["intr_y"], _C["intr_alt"]]]
            d = rng[k]
        else:
            rng = np.where(iblock[..., _IC["arrived"]] != 0, np.nan, iblock[..., _IC["range_m"]])
            if not np.isfinite(rng).any():
                return
            k, j = np.unravel_index(int(np.nanargmin(rng)), rng.shape)
            d = rng[k, j]
            p_intr = np.array([iblock[k, j, _IC["x"]], iblock[k, j, _IC["y"]], self._intr_alt[r][j]])
        if d < self._closest[0][r]:
            self._closest[0][r] = d
            self._closest[1][r] = np.r_[block[k, [_C["own_x"], _C["own_y"], _C["own_alt"]]], p_intr]

    # -------------------------------------------------------------- Foxglove scene ---
    def _static_entities(self, sid, st, s, it=None):
        """Routes, origins, destinations, the conflict point, and the vehicles locked to their
        playback frames (``sNNNN/ownship``, ``sNNNN/intruder``, moved by ``/scenarios/NNNN/tf``).
        With K > 1 intruders (``it``: their rows) every intruder j has its route, ends and a
        vehicle on frame ``sNNNN/intruder<j>``, and ``sNNNN/intruder`` is the primary's."""
        zo, zi = float(s[S.own_alt]), float(s[S.intr_alt])
        legs = [(s[S.own_x0], s[S.own_y0], zo), (s[S.own_xd], s[S.own_yd], zo)]
        ends = [("ownship", "ownship", (s[S.own_x0], s[S.own_y0]), (s[S.own_xd], s[S.own_yd]), zo, OWN_RGBA)]
        if it is None:
            ends.append(("intruder", "intruder", (s[S.intr_x0], s[S.intr_y0]), (s[S.intr_xd], s[S.intr_yd]), zi,
                         INTR_RGBA))
        else:
            ends += [(f"intruder{j}", f"intruder {j}", (q[I.x0], q[I.y0]), (q[I.xd], q[I.yd]), float(q[I.alt]),
                      INTR_RGBA) for j, q in enumerate(it)]
        for _, _, o, d, z, _ in ends[1:]:
            legs += [(*o, z), (*d, z)]
        ents = [
            entity("routes", st, lines=[line(legs, ROUTE_RGBA, 2.0, kind=2, scale_invariant=True)]),
            entity("conflict_point", st, spheres=[sphere(s[S.cp_x], s[S.cp_y], zo, 80.0, CONFLICT_RGBA)],
                   texts=[text(s[S.cp_x], s[S.cp_y], zo + 150.0, "conflict point", CONFLICT_RGBA)]),
        ]
        for who, name, o, d, z, rgba in ends:
            for end, (x, y), label in (("origin", o, "O"), ("destination", d, "D")):
                ents.append(entity(f"{who}/{end}", st, cubes=[cube(x, y, z, 120.0, rgba)],
                                   texts=[text(x, y, z + 150.0, f"{label} {name}", rgba)]))
        faded = (INTR_RGBA[0], INTR_RGBA[1], INTR_RGBA[2], 0.5)
        vehicles = [("ownship", OWN_RGBA, None), ("intruder", INTR_RGBA, NMAC_RGBA)]
        if it is not None:
            vehicles += [(f"intruder{j}", faded, (NMAC_RGBA[0], NMAC_RGBA[1], NMAC_RGBA[2], 0.1))
                         for j in range(len(it))]
        for who, rgba, zone in vehicles:
            prims = {"spheres": [sphere(0, 0, 0, 60.0, rgba)], "arrows": [arrow(0, 0, 0, 90.0, 400.0, rgba)]}
            if zone is not None:   # an intruder's protected zone: the NMAC cylinder the ownship must stay out of
                prims["cylinders"] = [disc(0, 0, 0, self._nmac_r, zone)]
            e = entity(who, st, **prims)
            e["frame_id"], e["frame_locked"] = f"s{sid:04d}/{who}", True
            ents.append(e)
        return ents

    def _scene_segment(self, r, sid, ns, tracks, connected):
        """The segment's stretch of every track (``tracks``: (name, kept points), the ownship
        first) joined to the previous stretch, the ownship's agent-controlled part brighter,
        and markers of its events."""
        st = _stamp(ns)
        prev = self._last_drawn[r]
        if prev is not None:
            tracks = [(who, np.vstack([last, p])) for (who, p), last in zip(tracks, prev[0])]
            connected = np.r_[prev[1], connected]
        self._last_drawn[r] = ([p[-1] for _, p in tracks], connected[-1])
        seg = int(self._segment[r])
        ents = []
        own = tracks[0][1]
        if len(own) >= 2:
            own_l = line(own, OWN_RGBA, 3.0, scale_invariant=True)
            own_l["colors"] = [_c(OWN_CONNECTED_RGBA if c else OWN_RGBA) for c in connected]
            ents.append(entity(f"ownship/track/{seg:05d}", st, lines=[own_l]))
            for who, p in tracks[1:]:
                ents.append(entity(f"{who}/track/{seg:05d}", st, lines=[line(p, INTR_RGBA, 3.0,
                                                                             scale_invariant=True)]))
        for name, x, y, z in self._markers[r]:
            rgba = CONFLICT_RGBA if "nmac" in name or name == "los_after" else (0.1, 0.6, 0.2, 1.0)
            ents.append(entity(f"event/{name}", st, spheres=[sphere(x, y, z, 90.0, rgba)],
                               texts=[text(x, y, z + 120.0, name.upper(), rgba)]))
        self._markers[r] = []
        if ents:
            self._write(f"/scenarios/{sid:04d}/scene", "foxglove.SceneUpdate", ns, {"deletions": [], "entities": ents})

    def _on_end(self, st, fl):
        self._write_segments(final=True)
        t_end = float(st[:self._rows, S.time_s].max()) if self._rows else 0.0
        ns = self._ns(t_end)
        for r in range(self._L):
            s, f = st[r], fl[r]
            sid = int(self._ids[r])
            ph = int(f[F.phase])
            outcome = ("no_conflict" if ph == Phase.NO_CONFLICT else "nmac" if f[F.nmac] else "resolved"
                       if f[F.resolved] else "truncated" if f[F.truncated] else "unfinished")
            msg = {"timestamp": _stamp(ns), "scenario": sid, "outcome": outcome,
                   "success": bool(f[F.resolved]) and not bool(f[F.los_after]),
                   "los_after": bool(f[F.los_after]), "nmac_after": bool(f[F.nmac_after]), "steps": int(f[F.steps])}
            for k in ("connect_time_s", "connect_tc_s", "end_time_s", "end_tc_s", "min_sep_connected_m",
                      "min_sep_after_m", "extra_energy_j", "route_energy_j", "own_energy_j", "own_path_m",
                      "arrival_time_s"):
                msg[k] = _num(s[getattr(S, k)])
            if ph == Phase.NO_CONFLICT:
                for k in ("connect_time_s", "connect_tc_s", "end_time_s", "end_tc_s", "min_sep_connected_m",
                          "extra_energy_j"):
                    msg[k] = None
            self._write("/run/outcomes", "fe3lite.Outcome", ns, msg)
            d, p = self._closest[0][r], self._closest[1][r]
            if self.scene and math.isfinite(d):
                rgba = CONFLICT_RGBA if d < self._nmac_r else (0.3, 0.3, 0.3, 1.0)
                mid = (p[:3] + p[3:]) / 2
                ent = entity("closest_approach", _stamp(ns), lines=[line([p[:3], p[3:]], rgba, 2.0,
                                                                           scale_invariant=True)],
                             texts=[text(mid[0], mid[1], mid[2] + 120.0, f"closest {d:.0f} m", rgba)])
                self._write(f"/scenarios/{sid:04d}/scene", "foxglove.SceneUpdate", ns,
                            {"deletions": [], "entities": [ent]})
        self._end_s = self._base_s + t_end
        self._next_scenario += self._rows
        if self._writer is not None:
            self._writer.flush()
        self._last_flush = time.monotonic()

    # -------------------------------------------------------------- closing ---
    def close(self):
        """Write the pending samples, the summary and index, and close the file (idempotent)."""
        if self._closed:
            return
        try:
            if self._batch >= 0:
                self._write_segments(final=False)
        finally:
            self._closed = True
            if self._writer is not None:
                try:
                    self._writer.finish()
                finally:
                    self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def log_rollout(sim, scenarios, policy, path, metadata: dict | None = None, *, origin=DEFAULT_ORIGIN,
                flyout: bool = True, **logger_options):
    """Run ``policy`` on ``scenarios`` with ``rollout.run`` and write the tracks to ``path``.

    Returns the ``rollout.Outcomes``, exactly as ``rollout.run`` would. logger_options go to
    ``TrackLogger`` (max_scenarios, scene, location, flush_interval_s, log_epoch_unix_s)."""
    from . import rollout
    from .scenarios import ScenarioSet

    meta = dict(metadata or {})
    meta.setdefault("policy", getattr(policy, "__name__", type(policy).__name__))
    ss = scenarios if isinstance(scenarios, ScenarioSet) else None
    with TrackLogger(path, metadata=meta, origin=origin, scenarios=ss, **logger_options) as log:
        return rollout.run(sim, scenarios, policy, flyout=flyout, on_event=log)
