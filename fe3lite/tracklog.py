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
| ``/scenarios/NNNN/state`` | fe3lite.TrackSample | each decision step (raw numbers) |
| ``/scenarios/NNNN/events`` | fe3lite.Event | connected, resolved, nmac, truncated, ... |
| ``/scenarios/NNNN/scene`` | foxglove.SceneUpdate | routes, origin/destination, tracks, vehicles, NMAC circle |
| ``/scenarios/NNNN/ownship/fix``, ``.../intruder/fix`` | foxglove.LocationFix | each decision step |

plus an MCAP metadata record ``fe3lite.run`` (format, simulator config, seed and scenario
set, versions, geodetic origin, the caller's metadata).

Time: the scenarios of one simulator batch run side by side, so they share a time base and
log time = base + scenario time; the next batch starts after the previous one ended. Every
channel is monotone in log time. The simulator flies the approach (before the agent connects)
inside ``reset``; it is straight route following at constant speed, so its samples are
interpolated exactly on the route legs and flagged ``interpolated``.

Streaming: MCAP chunks are closed and flushed to the file at least every
``flush_interval_s`` of wall-clock time and after every batch, so a killed run leaves a
readable file up to its last flushed chunk (no summary: read it with a streaming reader).

Reading the state costs one host copy of ``sim.state``/``sim.flags`` per event: this is for
evaluation and logged validation passes, not the training hot loop.
"""

import json
import math
import os
import time

import numpy as np

from . import foxglove_schemas as fs
from . import runtime, units
from .layout import F, Phase, S

FORMAT = "fe3lite.tracklog"
VERSION = 1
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


# ------------------------------------------------------------------ the recorder -----
class TrackRecorder:
    """In-memory copy of the track samples a ``TrackLogger`` writes (the same samples, from the
    same code): pass ``recorder=TrackRecorder()`` to a logger, or use a logger with ``path=None``
    to record without writing a file. ``tracks(sid)`` gives one scenario's samples as arrays."""

    def __init__(self):
        self._samples = {}      # scenario index -> list of (time_s, own_x, own_y, intr_x, intr_y, offset, phase, interp)
        self._info = {}         # scenario index -> start / destination points

    def start(self, sid, s):
        self._info[sid] = {"own_start": np.array([s[S.own_x0], s[S.own_y0]], dtype=np.float64),
                           "own_dest": np.array([s[S.own_xd], s[S.own_yd]], dtype=np.float64),
                           "intr_start": np.array([s[S.intr_x0], s[S.intr_y0]], dtype=np.float64),
                           "intr_dest": np.array([s[S.intr_xd], s[S.intr_yd]], dtype=np.float64)}
        self._samples[sid] = []

    def add(self, sid, vals, phase, interpolated):
        self._samples[sid].append((vals["time_s"], vals["own_x"], vals["own_y"], vals["intr_x"], vals["intr_y"],
                                   vals["offset_deg"], phase, interpolated))

    @property
    def scenarios(self):
        return sorted(self._samples)

    def tracks(self, sid) -> dict:
        """time_s, own_xy, intr_xy, offset_deg, phase, interpolated (samples in time order),
        connected (the agent was in command: phase CONNECTED, or ENDED at the episode's last
        step) and the scenario's start and destination points."""
        if sid not in self._samples:
            raise TrackLogError(f"scenario {sid} was not recorded; recorded: {self.scenarios}")
        a = np.array([r[:6] for r in self._samples[sid]], dtype=np.float64).reshape(-1, 6)
        phase = np.array([r[6] for r in self._samples[sid]], dtype=np.int64)
        return {"time_s": a[:, 0], "own_xy": a[:, 1:3], "intr_xy": a[:, 3:5], "offset_deg": a[:, 5],
                "phase": phase, "interpolated": np.array([r[7] for r in self._samples[sid]], dtype=bool),
                "connected": (phase == Phase.CONNECTED) | (phase == Phase.ENDED), **self._info[sid]}


# ------------------------------------------------------------------ the logger -------
class TrackLogger:
    """Streaming MCAP writer of scenario tracks; an ``on_event`` hook for ``rollout.run``.

    path: the .mcap file (parent folders are created; an existing file is replaced); None
        writes no file (record into ``recorder`` only).
    recorder: a ``TrackRecorder`` that keeps every sample in memory (with ``path=None`` one is
        made); ``self.recorder``.
    metadata: str -> JSON-able values saved in the ``fe3lite.run`` metadata record
        (e.g. run name, checkpoint, epoch, seed).
    origin: geodetic origin (lat deg, lon deg[, alt m]) of the scenario frame, for LocationFix.
    scenarios: the ScenarioSet being run (optional): its provenance goes in the metadata and
        its labels in ``/run/scenarios``.
    max_scenarios: log only the first N scenarios of the run (None: all).
    first_index: scenario index given to the first row of the first batch (e.g. the index in
        the full set when a one-scenario ``select`` is run); rows count up from it.
    scene / location: write the Foxglove SceneUpdate / LocationFix channels (the raw JSON
        channels are always written; the viewer needs only those).
    scene_every: write scene and fix messages every k-th sample (raw samples: every one).
    flush_interval_s: close the MCAP chunk and flush the file at least this often (wall clock).
    """

    def __init__(self, path, *, metadata: dict | None = None, origin=DEFAULT_ORIGIN, scenarios=None,
                 max_scenarios: int | None = None, first_index: int = 0, scene: bool = True,
                 location: bool = True, scene_every: int = 1, flush_interval_s: float = 1.0,
                 chunk_size: int = 256 * 1024, recorder: TrackRecorder | None = None):
        from mcap.writer import Writer

        if recorder is not None and not isinstance(recorder, TrackRecorder):
            raise TrackLogError(f"recorder: expected a TrackRecorder or None, got {type(recorder).__name__}")
        self.recorder = TrackRecorder() if recorder is None and path is None else recorder
        self.origin = check_origin(origin)
        if metadata is not None and not isinstance(metadata, dict):
            raise TrackLogError(f"metadata: expected a dict, got {type(metadata).__name__}")
        if max_scenarios is not None and (not isinstance(max_scenarios, int) or max_scenarios < 0):
            raise TrackLogError(f"max_scenarios={max_scenarios!r} is invalid: must be an int >= 0 or None")
        if not isinstance(first_index, int) or isinstance(first_index, bool) or first_index < 0:
            raise TrackLogError(f"first_index={first_index!r} is invalid: must be an int >= 0")
        if not isinstance(scene_every, int) or scene_every < 1:
            raise TrackLogError(f"scene_every={scene_every!r} is invalid: must be an int >= 1")
        if not (isinstance(flush_interval_s, (int, float)) and flush_interval_s >= 0):
            raise TrackLogError(f"flush_interval_s={flush_interval_s!r} is invalid: must be a number >= 0")
        self.path = None if path is None else os.fspath(path)
        self.user_metadata = dict(metadata or {})
        try:
            json.dumps(self.user_metadata)
        except (TypeError, ValueError) as e:
            raise TrackLogError(f"metadata must be JSON-serialisable: {e}") from None
        self.scenario_set = scenarios
        self.max_scenarios = max_scenarios
        self.scene, self.location, self.scene_every = bool(scene), bool(location), scene_every
        self.flush_interval_s = float(flush_interval_s)
        self._file = self._writer = None
        if self.path is None:
            self.scene = self.location = False     # nothing to draw into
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
        self._end_s = None          # log time (s) at which the last batch ended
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
        self._writer.add_message(cid, ns, json.dumps(msg, separators=(",", ":"), allow_nan=False).encode(), ns)

    def flush(self):
        """Close the current chunk and push everything written so far to the file."""
        if not self._closed and self._writer is not None:
            self._writer.flush()
            self._last_flush = time.monotonic()

    def _maybe_flush(self):
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def _write_run_metadata(self, sim):
        from . import runtime
        from .config import to_dict

        meta_versions = runtime.versions()
        meta = {"format": FORMAT, "format_version": str(VERSION),
                "origin": json.dumps({"latitude_deg": self.origin[0], "longitude_deg": self.origin[1],
                                      "altitude_m": self.origin[2]}),
                "sim_config": json.dumps(to_dict(sim.config)), "versions": json.dumps(meta_versions),
                "backend": runtime.current().backend, "batch_size": str(sim.batch_size),
                "created_unix_s": f"{time.time():.3f}", "user": json.dumps(self.user_metadata)}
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
        if kind in ("step", "flyout") and not self._logged_rows(self._rows):
            return                  # nothing of this batch is logged (max_scenarios): skip the host copy
        st = sim.state[:rows].detach().cpu().numpy()
        fl = sim.flags[:rows].detach().cpu().numpy()
        if kind == "reset":
            self._on_reset(st, fl, rows)
        elif kind in ("step", "flyout"):
            self._on_advance(st, fl)
        else:
            self._on_end(st, fl)
        self._maybe_flush()

    on_event = __call__

    def _logged_rows(self, rows):
        done = self._next_scenario - self.first_index
        n = rows if self.max_scenarios is None else max(0, min(rows, self.max_scenarios - done))
        return range(n)

    def _ns(self, t_s):
        return int(round((self._base_s + float(t_s)) * 1e9))

    def _on_reset(self, st, fl, rows):
        self._batch += 1
        self._base_s = 0.0 if self._end_s is None else self._end_s + 10.0 * self._dt
        self._rows = rows
        self._ids = self._next_scenario + np.arange(rows)
        self._prev = {}
        for r in self._logged_rows(rows):
            self._start_scenario(r, st[r], fl[r])

    def _labels(self, sid):
        ss, row = self.scenario_set, sid - self.first_index
        if ss is None or not 0 <= row < len(ss):
            return None
        return {k: float(v[row]) for k, v in ss.labels.items()}

    def _start_scenario(self, r, s, f):
        sid = int(self._ids[r])
        t0 = self._ns(0.0)
        labels = self._labels(sid)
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
        self._write("/run/scenarios", "fe3lite.ScenarioInfo", t0, info)
        if self.recorder is not None:
            self.recorder.start(sid, s)
        if self.scene:
            self._static_scene(sid, t0, s)
        # the approach, flown inside reset: straight route legs at constant ground speed
        t_now = float(s[S.time_s])
        own0 = np.array([s[S.own_x0], s[S.own_y0]], dtype=np.float64)
        own1 = np.array([s[S.own_x], s[S.own_y]], dtype=np.float64)
        intr0 = np.array([s[S.intr_x0], s[S.intr_y0]], dtype=np.float64)
        intr1 = np.array([s[S.intr_x], s[S.intr_y]], dtype=np.float64)
        intr_dest = np.array([s[S.intr_xd], s[S.intr_yd]], dtype=np.float64)
        own_dest = np.array([s[S.own_xd], s[S.own_yd]], dtype=np.float64)
        t_own = float(s[S.arrival_time_s]) if f[F.own_arrived] and s[S.arrival_time_s] > 0 else t_now
        t_intr = float(s[S.intr_arrival_time_s]) if f[F.intr_arrived] else t_now
        intr_end = intr_dest if f[F.intr_arrived] else intr1
        n_interp = int(math.ceil(t_now / self._dt - 1e-6)) if t_now > 0 else 0
        self._prev[r] = None
        for k in range(n_interp):
            t = k * self._dt
            a_o = min(t / t_own, 1.0) if t_own > 0 else 1.0
            a_i = min(t / t_intr, 1.0) if t_intr > 0 else 1.0
            po = own0 + (own1 - own0) * a_o
            pi = intr0 + (intr_end - intr0) * a_i
            frac = t / t_now
            sample = {"time_s": t, "own_x": po[0], "own_y": po[1], "own_alt": s[S.own_alt], "intr_x": pi[0],
                      "intr_y": pi[1], "intr_alt": s[S.intr_alt], "own_energy_j": s[S.own_energy_j] * frac,
                      "own_path_m": s[S.own_path_m] * frac, "dist_to_dest_m": np.linalg.norm(own_dest - po),
                      "offset_deg": 0.0, "range_m": np.linalg.norm(pi - po), "t_cpa_s": math.nan,
                      "d_cpa_m": math.nan, "time_to_conflict_s": self._lookahead, "agent_time_s": 0.0,
                      "reward": math.nan, "step_energy_j": math.nan, "extra_energy_j": math.nan}
            self._sample(r, sid, sample, s, f, phase=Phase.APPROACH, action=-1, interpolated=True)
        self._sample(r, sid, {k: s[getattr(S, k)] for k in fs.SAMPLE_STATE_COLUMNS}, s, f,
                     phase=int(f[F.phase]), action=int(f[F.last_action]), interpolated=False)
        self._events(r, sid, s, f, None)

    def _on_advance(self, st, fl):
        for r in self._logged_rows(self._rows):
            prev = self._prev.get(r)
            s, f = st[r], fl[r]
            if prev is None or float(s[S.time_s]) <= prev["time_s"] + 1e-6:
                continue   # this row did not move (ended, waiting for the batch, or arrived)
            sid = int(self._ids[r])
            self._sample(r, sid, {k: s[getattr(S, k)] for k in fs.SAMPLE_STATE_COLUMNS}, s, f,
                         phase=int(f[F.phase]), action=int(f[F.last_action]), interpolated=False)
            self._events(r, sid, s, f, prev["flags"])

    def _sample(self, r, sid, vals, s, f, *, phase, action, interpolated):
        t = float(vals["time_s"])
        ns = self._ns(t)
        oh = float(units.heading_deg(s[S.own_hx], s[S.own_hy]))
        ih = float(units.heading_deg(s[S.intr_hx], s[S.intr_hy]))
        msg = {"timestamp": _stamp(ns), "scenario": sid, "phase": Phase.NAMES[phase], "interpolated": interpolated,
               "action": action, "own_heading_deg": round(oh, 4), "intr_heading_deg": round(ih, 4)}
        msg.update({k: _num(vals[k]) for k in fs.SAMPLE_STATE_COLUMNS})
        self._write(f"/scenarios/{sid:04d}/state", "fe3lite.TrackSample", ns, msg)
        self.samples_written += 1
        if self.recorder is not None:
            self.recorder.add(sid, vals, phase, interpolated)
        prev = self._prev.get(r)
        n = 0 if prev is None else prev["n"] + 1
        pos = (float(vals["own_x"]), float(vals["own_y"]), float(vals["own_alt"]),
               float(vals["intr_x"]), float(vals["intr_y"]), float(vals["intr_alt"]))
        if n % self.scene_every == 0 or prev is None:
            seg_from = prev["drawn_pos"] if prev is not None else None
            seg_connected = prev["drawn_phase"] == Phase.CONNECTED if prev is not None else False
            if self.scene:
                self._dynamic_scene(sid, ns, n, pos, seg_from, seg_connected, oh, ih, msg, s, phase)
            if self.location:
                self._fixes(sid, ns, pos, oh, ih)
            drawn_pos, drawn_phase = pos, phase
        else:
            drawn_pos, drawn_phase = prev["drawn_pos"], prev["drawn_phase"]
        self._prev[r] = {"time_s": t, "n": n, "flags": f.copy(), "drawn_pos": drawn_pos, "drawn_phase": drawn_phase,
                         "phase": phase}

    def _events(self, r, sid, s, f, old):
        def edge(col):
            return bool(f[col]) and (old is None or not old[col])

        names = []
        if old is None and f[F.phase] == Phase.CONNECTED:
            names.append("connected")
        elif old is None and f[F.phase] == Phase.NO_CONFLICT:
            names.append("no_conflict")
        for name, col in (("resolved", F.resolved), ("nmac", F.nmac), ("truncated", F.truncated),
                          ("los_after", F.los_after), ("nmac_after", F.nmac_after), ("arrived", F.own_arrived)):
            if edge(col):
                names.append(name)
        t = float(s[S.time_s])
        ns = self._ns(t)
        for name in names:
            ev = {"timestamp": _stamp(ns), "scenario": sid, "event": name, "time_s": _num(t),
                  "own_x": _num(s[S.own_x]), "own_y": _num(s[S.own_y]), "intr_x": _num(s[S.intr_x]),
                  "intr_y": _num(s[S.intr_y]),
                  "time_to_conflict_s": _num(0.0 if name == "nmac" else s[S.time_to_conflict_s])}
            self._write(f"/scenarios/{sid:04d}/events", "fe3lite.Event", ns, ev)
            if self.scene and name in ("connected", "resolved", "nmac", "truncated", "los_after", "nmac_after"):
                rgba = CONFLICT_RGBA if "nmac" in name or name == "los_after" else (0.1, 0.6, 0.2, 1.0)
                z = float(s[S.own_alt])
                ent = entity(f"event/{name}", _stamp(ns), spheres=[sphere(s[S.own_x], s[S.own_y], z, 90.0, rgba)],
                             texts=[text(s[S.own_x], s[S.own_y], z + 120.0, name.upper(), rgba)])
                self._write(f"/scenarios/{sid:04d}/scene", "foxglove.SceneUpdate", ns,
                            {"deletions": [], "entities": [ent]})

    def _on_end(self, st, fl):
        logged = list(self._logged_rows(self._rows))
        t_end = max([float(st[r, S.time_s]) for r in range(self._rows)] or [0.0])
        ns = self._ns(t_end)
        for r in logged:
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
        self._end_s = self._base_s + t_end
        self._next_scenario += self._rows
        self.flush()

    # -------------------------------------------------------------- Foxglove scene ---
    def _static_scene(self, sid, ns, s):
        st = _stamp(ns)
        zo, zi = float(s[S.own_alt]), float(s[S.intr_alt])
        ents = [
            entity("routes", st, lines=[
                line([(s[S.own_x0], s[S.own_y0], zo), (s[S.own_xd], s[S.own_yd], zo),
                      (s[S.intr_x0], s[S.intr_y0], zi), (s[S.intr_xd], s[S.intr_yd], zi)], ROUTE_RGBA, 2.0,
                     kind=2, scale_invariant=True)]),
            entity("ownship/origin", st, cubes=[cube(s[S.own_x0], s[S.own_y0], zo, 120.0, OWN_RGBA)],
                   texts=[text(s[S.own_x0], s[S.own_y0], zo + 150.0, "O own", OWN_RGBA)]),
            entity("ownship/destination", st, cubes=[cube(s[S.own_xd], s[S.own_yd], zo, 120.0, OWN_RGBA)],
                   texts=[text(s[S.own_xd], s[S.own_yd], zo + 150.0, "D own", OWN_RGBA)]),
            entity("intruder/origin", st, cubes=[cube(s[S.intr_x0], s[S.intr_y0], zi, 120.0, INTR_RGBA)],
                   texts=[text(s[S.intr_x0], s[S.intr_y0], zi + 150.0, "O intruder", INTR_RGBA)]),
            entity("intruder/destination", st, cubes=[cube(s[S.intr_xd], s[S.intr_yd], zi, 120.0, INTR_RGBA)],
                   texts=[text(s[S.intr_xd], s[S.intr_yd], zi + 150.0, "D intruder", INTR_RGBA)]),
            entity("conflict_point", st, spheres=[sphere(s[S.cp_x], s[S.cp_y], zo, 80.0, CONFLICT_RGBA)],
                   texts=[text(s[S.cp_x], s[S.cp_y], zo + 150.0, "conflict point", CONFLICT_RGBA)]),
        ]
        self._write(f"/scenarios/{sid:04d}/scene", "foxglove.SceneUpdate", ns, {"deletions": [], "entities": ents})

    def _dynamic_scene(self, sid, ns, n, pos, seg_from, seg_connected, oh, ih, msg, s, phase):
        st = _stamp(ns)
        ox, oy, oz, ix, iy, iz = pos
        ents = [
            entity("ownship", st, spheres=[sphere(ox, oy, oz, 60.0, OWN_RGBA)],
                   arrows=[arrow(ox, oy, oz, oh, 400.0, OWN_RGBA)]),
            entity("intruder", st, spheres=[sphere(ix, iy, iz, 60.0, INTR_RGBA)],
                   arrows=[arrow(ix, iy, iz, ih, 400.0, INTR_RGBA)]),
            entity("ownship/nmac_zone", st, cylinders=[disc(ox, oy, oz, self._nmac_r, NMAC_RGBA)]),
        ]
        tc, off = msg["time_to_conflict_s"], msg["offset_deg"]
        label = f"t={msg['time_s']:.0f} s  {Phase.NAMES[phase]}"
        if off is not None:
            label += f"  offset {off:+.0f} deg"
        if tc is not None:
            label += f"  t_c {tc:.0f} s"
        ents.append(entity("ownship/label", st, texts=[text(ox, oy, oz + 250.0, label, OWN_RGBA)]))
        deletions = []
        t_cpa = msg["t_cpa_s"]
        if phase == Phase.CONNECTED and tc is not None and tc < self._lookahead and t_cpa is not None:
            vx = float(s[S.own_airspeed] * s[S.own_hx] + s[S.wind_x])
            vy = float(s[S.own_airspeed] * s[S.own_hy] + s[S.wind_y])
            tt = min(max(t_cpa, 0.0), self._lookahead)
            ents.append(entity("predicted_conflict", st,
                               spheres=[sphere(ox + vx * tt, oy + vy * tt, oz, 70.0, CONFLICT_RGBA)]))
        else:
            deletions.append({"timestamp": st, "type": 0, "id": "predicted_conflict"})
        if seg_from is not None:
            rgba, width = (OWN_CONNECTED_RGBA, 5.0) if seg_connected else (OWN_RGBA, 3.0)
            ents.append(entity(f"ownship/track/{n:05d}", st, lines=[
                line([seg_from[:3], pos[:3]], rgba, width, scale_invariant=True)]))
            ents.append(entity(f"intruder/track/{n:05d}", st, lines=[
                line([seg_from[3:], pos[3:]], INTR_RGBA, 3.0, scale_invariant=True)]))
        self._write(f"/scenarios/{sid:04d}/scene", "foxglove.SceneUpdate", ns,
                    {"deletions": deletions, "entities": ents})

    def _fixes(self, sid, ns, pos, oh, ih):
        lat, lon, alt = enu_to_geodetic([pos[0], pos[3]], [pos[1], pos[4]], [pos[2], pos[5]], self.origin)
        for i, (who, hdg, rgba) in enumerate((("ownship", oh, OWN_RGBA), ("intruder", ih, INTR_RGBA))):
            fix = {"timestamp": _stamp(ns), "frame_id": who, "latitude": round(float(lat[i]), 9),
                   "longitude": round(float(lon[i]), 9), "altitude": round(float(alt[i]), 3),
                   "position_covariance": [0.0] * 9, "position_covariance_type": 0,
                   "heading": round(math.radians(hdg), 6), "color": _c(rgba)}
            self._write(f"/scenarios/{sid:04d}/{who}/fix", "foxglove.LocationFix", ns, fix)

    # -------------------------------------------------------------- closing ---
    def close(self):
        """Write the summary and index and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._writer is None:
            return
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
    ``TrackLogger`` (max_scenarios, scene, location, scene_every, flush_interval_s)."""
    from . import rollout
    from .scenarios import ScenarioSet

    meta = dict(metadata or {})
    meta.setdefault("policy", getattr(policy, "__name__", type(policy).__name__))
    ss = scenarios if isinstance(scenarios, ScenarioSet) else None
    with TrackLogger(path, metadata=meta, origin=origin, scenarios=ss, **logger_options) as log:
        return rollout.run(sim, scenarios, policy, flyout=flyout, on_event=log)
