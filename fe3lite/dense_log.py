"""MCAP logs of dense-airspace traffic: a sample of the aircraft, every k-th step.

    from fe3lite import dense, dense_log
    sim = dense.DenseSim(dense.DenseConfig(resolver="mvp"), dense.TrafficConfig(n_aircraft=5000))
    with dense_log.DenseLogger("runs/dense/traffic.mcap", sim, sample=500, every=5) as log:
        for _ in range(120):
            sim.step(5)
            log.write()

| topic | schema | contents |
|---|---|---|
| ``/dense/frame`` | fe3lite.DenseFrame | positions, headings and conflict state of the sampled slots |
| ``/dense/metrics`` | fe3lite.DenseMetrics | the traffic-wide metrics (``DenseSim.metrics``) |
| ``/dense/scene`` | foxglove.SceneUpdate | one sphere per sampled airborne aircraft, coloured by state |

plus an MCAP metadata record ``fe3lite.run`` (format ``fe3lite.dense``, the simulator and
traffic configuration, versions). The viewer (``python -m viewer FILE``) reads the frame
and metrics channels; Foxglove shows the scene. Conflict state of an aircraft: 0 clear,
1 in predicted conflict, 2 in loss of separation. Writing costs one host copy of the
sampled rows per frame: log a sample, not all 10^5 aircraft, every few steps.
"""

import dataclasses
import json
import os
import time

import numpy as np
import torch

from . import foxglove_schemas as fs
from . import runtime, tracklog
from .config import to_dict
from .dense import Traffic
from .dense_layout import AF, AI

FORMAT = "fe3lite.dense"
VERSION = 1
STATE_RGBA = ((0.15, 0.65, 0.25, 1.0), (1.0, 0.6, 0.0, 1.0), (0.85, 0.1, 0.1, 1.0))


def _array(items, description):
    return {"type": "array", "items": items, "description": description}


_NUMS = {"type": ["number", "null"]}
FRAME_SCHEMA = {
    "title": "fe3lite.DenseFrame", "type": "object",
    "description": "Sampled aircraft of a dense-airspace simulation at one step (SI units, x east, y north, z up; "
                   "arrays are aligned with 'slot'; null where the slot's aircraft is on the ground)",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "time_s": {"type": "number", "description": "simulated time, s"},
        "slot": _array({"type": "integer"}, "aircraft slot index"),
        "flight": _array({"type": "integer"}, "flight counter of the slot (changes at every new flight)"),
        "x": _array(_NUMS, "position east, m"), "y": _array(_NUMS, "position north, m"),
        "z": _array(_NUMS, "altitude, m"), "heading_deg": _array(_NUMS, "course, deg clockwise from north"),
        "state": _array({"type": "integer", "enum": [-1, 0, 1, 2]},
                        "-1 on the ground, 0 clear, 1 predicted conflict, 2 loss of separation"),
        "resolving": _array({"type": "boolean"}, "flying a resolution command"),
    },
    "required": ["timestamp", "time_s", "slot", "x", "y", "state"],
}
METRICS_SCHEMA = {
    "title": "fe3lite.DenseMetrics", "type": "object",
    "description": "Traffic-wide metrics since reset (fe3lite.dense.DenseSim.metrics)",
    "properties": {"timestamp": {"type": "object"}, "time_s": {"type": "number"}},
    "additionalProperties": True,
}


class DenseLogger:
    """Streaming MCAP writer of a dense simulation's sampled traffic.

    sample: how many slots to log (evenly spaced over 0..N-1; None: all). every: only
    ``write`` calls whose step count is a multiple of this write a frame. scene: also write
    the Foxglove scene. metadata: JSON-able values saved with the run record."""

    def __init__(self, path, sim, *, sample: int | None = 500, every: int = 1, scene: bool = True,
                 metadata: dict | None = None, flush_interval_s: float = 1.0):
        from mcap.writer import Writer

        if sample is not None and (not isinstance(sample, int) or isinstance(sample, bool) or sample < 1):
            raise tracklog.TrackLogError(f"sample={sample!r} is invalid: must be an int >= 1 or None")
        if not isinstance(every, int) or isinstance(every, bool) or every < 1:
            raise tracklog.TrackLogError(f"every={every!r} is invalid: must be an int >= 1")
        if metadata is not None and not isinstance(metadata, dict):
            raise tracklog.TrackLogError(f"metadata: expected a dict, got {type(metadata).__name__}")
        try:
            json.dumps(metadata or {})
        except (TypeError, ValueError) as e:
            raise tracklog.TrackLogError(f"metadata must be JSON-serialisable: {e}") from None
        self.sim = sim
        k = sim.n if sample is None else min(sample, sim.n)
        self.slots = np.unique(np.linspace(0, sim.n - 1, k).round().astype(np.int64))
        self._rows = torch.as_tensor(self.slots, device=sim.device)
        self.every, self.scene = every, bool(scene)
        self.path = os.fspath(path)
        self.flush_interval_s = float(flush_interval_s)
        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file)
        self._writer.start(profile="", library=f"{FORMAT}/{VERSION}")
        ids = {}
        for name, schema in (("fe3lite.DenseFrame", FRAME_SCHEMA), ("fe3lite.DenseMetrics", METRICS_SCHEMA),
                             ("foxglove.SceneUpdate", fs.SCENE_UPDATE)):
            ids[name] = self._writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
        self._ch = {
            "frame": self._writer.register_channel("/dense/frame", "json", ids["fe3lite.DenseFrame"]),
            "metrics": self._writer.register_channel("/dense/metrics", "json", ids["fe3lite.DenseMetrics"]),
            "scene": self._writer.register_channel("/dense/scene", "json", ids["foxglove.SceneUpdate"]),
        }
        traffic = sim.traffic
        traffic_meta = (dict(traffic.source) if isinstance(traffic, Traffic)
                        else dataclasses.asdict(traffic))
        cfg = sim.config
        self._writer.add_metadata("fe3lite.run", {
            "format": FORMAT, "format_version": str(VERSION), "dense_config": json.dumps(to_dict(cfg)),
            "traffic": json.dumps(traffic_meta), "n_aircraft": str(sim.n), "sampled": str(len(self.slots)),
            "sector_m": json.dumps(list(sim.sector)), "protected_radius_m": str(cfg.protected_radius_m),
            "versions": json.dumps(runtime.versions()), "backend": sim.runtime.backend,
            "created_unix_s": f"{time.time():.3f}", "user": json.dumps(metadata or {})})
        self._last_flush = time.monotonic()
        self._closed = False
        self.frames_written = 0

    def write(self):
        """Write the current state as one frame (if the step count is a multiple of ``every``)."""
        if self._closed:
            raise tracklog.TrackLogError(f"{self.path}: the logger is closed")
        m = self.sim.metrics()
        if m["steps"] % self.every:
            return
        ac = self.sim.ac[self._rows].cpu().numpy()
        acf = self.sim.acf[self._rows].cpu().numpy()
        t = float(m["time_s"])
        ns = int(round(t * 1e9))
        stamp = {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}
        air = acf[:, AF.airborne] == 1
        state = np.where(acf[:, AF.n_los] > 0, 2, np.where(acf[:, AF.n_conflict] > 0, 1, 0))
        state = np.where(air, state, -1)
        hdg = np.degrees(np.arctan2(ac[:, AI.vx], ac[:, AI.vy])) % 360.0

        def col(a):
            return [round(float(v), 2) if ok else None for v, ok in zip(a, air)]

        frame = {"timestamp": stamp, "time_s": t, "slot": self.slots.tolist(), "flight": acf[:, AF.flight].tolist(),
                 "x": col(ac[:, AI.x]), "y": col(ac[:, AI.y]), "z": col(ac[:, AI.z]), "heading_deg": col(hdg),
                 "state": state.tolist(), "resolving": (acf[:, AF.mode] != 0).tolist()}
        self._add("frame", ns, frame)
        self._add("metrics", ns, {"timestamp": stamp, **{k: v for k, v in m.items()}})
        if self.scene:
            spheres = [tracklog.sphere(ac[k, AI.x], ac[k, AI.y], ac[k, AI.z], 60.0, STATE_RGBA[state[k]])
                       for k in np.flatnonzero(air)]
            ent = tracklog.entity("traffic", stamp, spheres=spheres)
            self._add("scene", ns, {"deletions": [], "entities": [ent]})
        self.frames_written += 1
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self._writer.flush()
            self._last_flush = time.monotonic()

    def _add(self, ch, ns, msg):
        self._writer.add_message(self._ch[ch], ns, json.dumps(msg, separators=(",", ":"), allow_nan=False).encode(),
                                 ns)

    def close(self):
        if not self._closed:
            self._writer.finish()
            self._file.close()
            self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
