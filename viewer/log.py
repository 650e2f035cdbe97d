"""Read an fe3lite trajectory log (MCAP) into per-scenario NumPy tracks.

Reads the raw JSON channels only (``/run/scenarios``, ``/run/outcomes``,
``/scenarios/NNNN/state``, ``/scenarios/NNNN/events``); the Foxglove channels in the same
file are for Foxglove. Uses the mcap package's streaming reader, so a file whose writer was
killed (no summary, a cut-off last chunk) still yields everything up to its last complete
chunk, and ``TrackLog.truncated`` says so. Anything that is not a readable log raises
``LogError`` with a one-line message naming the file and the problem.

This module must not import the simulator: the viewer reads files only.
"""

import json
import os
from dataclasses import dataclass, field

import numpy as np

MCAP_MAGIC = b"\x89MCAP0\r\n"
FORMAT = "fe3lite.tracklog"
STATE_TOPIC_PREFIX = "/scenarios/"
CONNECTED = "CONNECTED"

# sample fields kept as float arrays (None in the file -> NaN)
FLOAT_FIELDS = ("time_s", "own_x", "own_y", "own_alt", "intr_x", "intr_y", "intr_alt", "own_heading_deg",
                "intr_heading_deg", "own_energy_j", "own_path_m", "dist_to_dest_m", "offset_deg", "range_m",
                "t_cpa_s", "d_cpa_m", "time_to_conflict_s", "agent_time_s", "reward")


class LogError(Exception):
    """A file that cannot be read as a trajectory log; the message says which and why."""


@dataclass
class ScenarioTrack:
    """One scenario's samples as arrays of length n (time order) plus its definition and result."""

    index: int
    info: dict
    columns: dict                      # FLOAT_FIELDS -> float64 arrays (n,)
    phase: np.ndarray                  # (n,) str
    action: np.ndarray                 # (n,) int
    interpolated: np.ndarray           # (n,) bool
    events: list = field(default_factory=list)
    outcome: dict | None = None

    def __len__(self):
        return len(self.phase)

    @property
    def t(self):
        return self.columns["time_s"]

    @property
    def own(self):
        c = self.columns
        return np.stack([c["own_x"], c["own_y"], c["own_alt"]], axis=1)

    @property
    def intr(self):
        c = self.columns
        return np.stack([c["intr_x"], c["intr_y"], c["intr_alt"]], axis=1)

    @property
    def connected(self):
        return self.phase == CONNECTED

    @property
    def outcome_name(self):
        if self.outcome is None:
            return "unfinished"
        name = self.outcome["outcome"]
        if name == "resolved" and self.outcome.get("los_after"):
            return "resolved, LoS after"
        return name

    @property
    def extra_energy_kj(self):
        """dE_t in kJ (flown path + direct leg - original route), NaN when not known."""
        v = None if self.outcome is None else self.outcome.get("extra_energy_j")
        return float("nan") if v is None else v / 1000.0


@dataclass
class TrackLog:
    path: str
    metadata: dict                     # metadata record name -> {key: value (JSON decoded where possible)}
    scenarios: dict                    # scenario index -> ScenarioTrack, in index order
    truncated: bool
    warnings: list
    messages: int

    def ordered(self):
        return [self.scenarios[k] for k in sorted(self.scenarios)]


def _decode_meta(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        try:
            out[k] = json.loads(v)
        except (TypeError, ValueError):
            out[k] = v
    return out


def check_file(path) -> str:
    """The problems every command-line entry refuses before reading: missing, empty, not MCAP."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise LogError(f"{path}: no such file")
    if os.path.isdir(path):
        raise LogError(f"{path}: is a directory, not an MCAP log (give runs/<name>/eval.mcap)")
    size = os.path.getsize(path)
    if size == 0:
        raise LogError(f"{path}: file is empty (0 bytes); the run wrote nothing")
    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as e:
        raise LogError(f"{path}: cannot be read ({e.strerror})") from None
    if head != MCAP_MAGIC[:len(head)] or len(head) < len(MCAP_MAGIC):
        if len(head) < len(MCAP_MAGIC) and head == MCAP_MAGIC[:len(head)]:
            raise LogError(f"{path}: truncated before the end of the MCAP header ({size} bytes)")
        raise LogError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")
    return path


def read_log(path) -> TrackLog:
    """Read a trajectory log; raises LogError for anything that is not one."""
    from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    path = check_file(path)
    size = os.path.getsize(path)
    schemas, channels, metadata, warnings = {}, {}, {}, []
    infos, outcomes, samples, events = {}, {}, {}, {}
    complete, header_seen, cut, count, bad_json = False, False, None, 0, 0
    with open(path, "rb") as f:
        # a record longer than the whole file can only be a cut-off one: stop there, allocate nothing
        reader = StreamReader(f, skip_magic=False, record_size_limit=max(size, 4096))
        try:
            for rec in reader.records:
                if isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None:
                        continue
                    topic = ch.topic
                    if topic == "/run/scenarios":
                        kind = "info"
                    elif topic == "/run/outcomes":
                        kind = "outcome"
                    elif topic.startswith(STATE_TOPIC_PREFIX) and topic.endswith("/state"):
                        kind = "state"
                    elif topic.startswith(STATE_TOPIC_PREFIX) and topic.endswith("/events"):
                        kind = "event"
                    else:
                        continue
                    count += 1
                    try:
                        msg = json.loads(rec.data)
                        sid = int(msg["scenario"])
                    except (ValueError, KeyError, TypeError):
                        bad_json += 1
                        continue
                    if kind == "info":
                        infos[sid] = msg
                    elif kind == "outcome":
                        outcomes[sid] = msg
                    elif kind == "state":
                        samples.setdefault(sid, []).append(msg)
                    else:
                        events.setdefault(sid, []).append(msg)
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Metadata):
                    metadata[rec.name] = _decode_meta(rec.metadata)
                elif isinstance(rec, Header):
                    header_seen = True
                elif isinstance(rec, Footer):
                    complete = True
        except Exception as e:  # noqa: BLE001 - the mcap reader raises many types on a cut-off or corrupt file
            if not header_seen:
                raise LogError(f"{path}: not a readable MCAP file ({type(e).__name__}: {e})") from None
            cut = e
            warnings.append(f"the file ends early or is damaged after {count} messages ({type(e).__name__}); "
                            "showing what was written before (was the run killed?)")
    if not complete and not warnings:
        warnings.append("the file has no MCAP footer (was the run killed?); showing everything it contains")
    if bad_json:
        warnings.append(f"{bad_json} messages were not valid JSON track messages and were skipped")
    run = metadata.get("fe3lite.run")
    if run is not None and run.get("format") != FORMAT:
        raise LogError(f"{path}: metadata format is {run.get('format')!r}, expected {FORMAT!r}")
    if not infos:
        if cut is not None or not complete:
            raise LogError(f"{path}: the log ends before its first complete scenario (the run stopped, or has not "
                           "yet flushed, before its first chunk); no complete scenario to show")
        if run is None:
            raise LogError(f"{path}: an MCAP file, but not an fe3lite trajectory log (no /run/scenarios messages)")
        raise LogError(f"{path}: an fe3lite trajectory log with no scenarios in it")
    scenarios = {}
    for sid in sorted(infos):
        scenarios[sid] = _track(sid, infos[sid], samples.get(sid, []), events.get(sid, []), outcomes.get(sid))
    return TrackLog(path, metadata, scenarios, truncated=not complete, warnings=warnings, messages=count)


def _track(sid, info, rows, evs, outcome) -> ScenarioTrack:
    rows = sorted(rows, key=lambda m: (m.get("time_s") or 0.0))
    cols = {k: np.array([np.nan if m.get(k) is None else m[k] for m in rows], dtype=np.float64)
            for k in FLOAT_FIELDS}
    phase = np.array([str(m.get("phase", "")) for m in rows], dtype=object)
    action = np.array([int(m.get("action", -1)) for m in rows], dtype=np.int64)
    interp = np.array([bool(m.get("interpolated", False)) for m in rows], dtype=bool)
    return ScenarioTrack(sid, info, cols, phase, action, interp, sorted(evs, key=lambda e: e.get("time_s", 0.0)),
                         outcome)
