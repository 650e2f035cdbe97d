"""Read an fe3lite trajectory log (MCAP) into per-scenario NumPy tracks.

Reads the raw JSON channels only (``/run/scenarios``, ``/run/outcomes``,
``/scenarios/NNNN/track`` — the samples as columns, one message per stretch of flight —,
``/scenarios/NNNN/events`` and, in multi-intruder logs (format 3, K > 1),
``/scenarios/NNNN/intruders``; also the one-message-per-sample ``/scenarios/NNNN/state`` of
format version 1); the Foxglove channels in the same file are for Foxglove. Versions 1 to
``FORMAT_VERSION`` are read; a newer one is refused. Reads sequentially (no summary needed), so a file whose writer was
killed (no summary, a cut-off last chunk) still yields everything up to its last complete
chunk, and ``TrackLog.truncated`` says so. Anything that is not a readable log raises
``LogError`` with a one-line message naming the file and the problem.

This module must not import the simulator: the viewer reads files only.
"""

import json
import os
import struct
from dataclasses import dataclass, field

import numpy as np

MCAP_MAGIC = b"\x89MCAP0\r\n"
FORMAT = "fe3lite.tracklog"
FORMAT_VERSION = 3          # the newest format this reader knows (1: a message per sample; 2: columns; 3: + K > 1)
STATE_TOPIC_PREFIX = "/scenarios/"
CONNECTED = "CONNECTED"

# sample fields kept as float arrays (None in the file -> NaN)
FLOAT_FIELDS = ("time_s", "own_x", "own_y", "own_alt", "intr_x", "intr_y", "intr_alt", "own_heading_deg",
                "intr_heading_deg", "own_energy_j", "own_path_m", "dist_to_dest_m", "offset_deg", "range_m",
                "t_cpa_s", "d_cpa_m", "time_to_conflict_s", "agent_time_s", "reward")
# per-intruder fields of a multi-intruder log (fe3lite.IntruderSegment), kept as (n, K) arrays
INTRUDER_FLOAT_FIELDS = ("x", "y", "heading_deg", "range_m", "t_cpa_s", "d_cpa_m", "time_to_conflict_s")
INTRUDER_BOOL_FIELDS = ("arrived", "conflict")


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
    intruders: dict | None = None      # K > 1: INTRUDER_*_FIELDS -> (n, K) arrays; None for a pairwise log
    primary: np.ndarray | None = None  # K > 1: (n,) the most urgent intruder at each sample

    def __len__(self):
        return len(self.phase)

    @property
    def n_intruders(self) -> int:
        return 1 if self.intruders is None else self.intruders["x"].shape[1]

    @property
    def intruder_xyz(self) -> np.ndarray:
        """(n, K, 3) every intruder's position (K = 1: the pairwise intruder), metres."""
        if self.intruders is None:
            return self.intr[:, None, :]
        alt = np.array([q["start"][2] for q in self.info["intruders"]], dtype=np.float64)
        c = self.intruders
        return np.stack([c["x"], c["y"], np.broadcast_to(alt, c["x"].shape)], axis=2)

    @property
    def intruder_routes(self) -> list:
        """[(start xyz, destination xyz)] of every intruder (one entry for a pairwise log)."""
        if self.intruders is None:
            return [(self.info["intr_start"], self.info["intr_dest"])]
        return [(q["start"], q["dest"]) for q in self.info["intruders"]]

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


def _kind(topic):
    """Which raw channel a topic is (None for the Foxglove channels, which the viewer skips)."""
    if topic == "/run/scenarios":
        return "info"
    if topic == "/run/outcomes":
        return "outcome"
    if topic.startswith(STATE_TOPIC_PREFIX):
        if topic.endswith("/track"):
            return "track"
        if topic.endswith("/intruders"):
            return "intruders"
        if topic.endswith("/state"):
            return "state"
        if topic.endswith("/events"):
            return "event"
    return None


_OP_CHANNEL, _OP_MESSAGE = 0x04, 0x05
_MESSAGE_HEADER = 2 + 4 + 8 + 8      # channel id, sequence, log time, publish time


def _chunk_payload(chunk) -> bytes:
    if chunk.compression == "zstd":
        import zstandard

        return zstandard.decompress(chunk.data, chunk.uncompressed_size)
    if chunk.compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(chunk.data)
    if chunk.compression == "":
        return chunk.data
    raise ValueError(f"unsupported chunk compression {chunk.compression!r}")


def _scan_chunk(data: bytes, kinds: dict):
    """(kind, payload) of the raw-channel messages in one decompressed chunk, in file order.

    The mcap package parses every record of a chunk into Python objects; a log is mostly
    Foxglove scene and fix messages the viewer does not need, so this walks the records by
    their length prefixes and slices out only the raw channels' payloads (several times
    faster on large logs). Channel records inside the chunk update ``kinds``."""
    pos, n = 0, len(data)
    unpack = struct.unpack_from
    while pos + 9 <= n:
        op = data[pos]
        (length,) = unpack("<Q", data, pos + 1)
        body, end = pos + 9, pos + 9 + length
        if end > n:
            raise ValueError("a record runs past the end of its chunk")
        if op == _OP_MESSAGE:
            (cid,) = unpack("<H", data, body)
            kind = kinds.get(cid)
            if kind is not None:
                yield kind, data[body + _MESSAGE_HEADER:end]
        elif op == _OP_CHANNEL:
            cid, _schema, tlen = unpack("<HHI", data, body)
            kinds[cid] = _kind(data[body + 8:body + 8 + tlen].decode("utf-8", "replace"))
        pos = end


_OP_HEADER, _OP_FOOTER, _OP_CHUNK, _OP_METADATA = 0x01, 0x02, 0x06, 0x0C


def read_log(path) -> TrackLog:
    """Read a trajectory log; raises LogError for anything that is not one.

    Walks the file's records by their length prefixes and parses, with the mcap package's
    record classes, only those the viewer needs (header, channels, chunks, metadata, footer):
    a log has one message-index record per channel per chunk, and skipping them unparsed
    (and the Foxglove messages inside the chunks) is what makes a large log open quickly:
    100 scenarios, 19 MB, in about 2 s on 2 cores instead of 6 s with the generic reader. A
    record that runs past the end of the file is a cut-off one: reading stops there and the
    log is marked truncated."""
    import io
    import mmap

    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Chunk, Message, Metadata

    path = check_file(path)
    kinds, metadata, warnings = {}, {}, []
    infos, outcomes, samples, segments, events, isegments = {}, {}, {}, {}, {}, {}
    complete, cut, count, bad_json = False, None, 0, 0

    def take(kind, payload):
        nonlocal count, bad_json
        count += 1
        try:
            msg = json.loads(payload)
            sid = int(msg["scenario"])
        except (ValueError, KeyError, TypeError):
            bad_json += 1
            return
        if kind == "info":
            infos[sid] = msg
        elif kind == "outcome":
            outcomes[sid] = msg
        elif kind == "track":
            segments.setdefault(sid, []).append(msg)
        elif kind == "intruders":
            isegments.setdefault(sid, []).append(msg)
        elif kind == "state":
            samples.setdefault(sid, []).append(msg)
        else:
            events.setdefault(sid, []).append(msg)

    def parse(cls, body):
        stream = ReadDataStream(io.BytesIO(body))
        return cls.read(stream, len(body)) if cls is Message else cls.read(stream)

    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
        n, pos = len(data), len(MCAP_MAGIC)
        try:
            if n < pos + 9 or data[pos] != _OP_HEADER:
                raise ValueError("the MCAP magic is not followed by a header record")
            while pos < n:
                if pos + 9 > n:
                    raise EOFError(f"a record header is cut off at byte {pos}")
                op = data[pos]
                (length,) = struct.unpack_from("<Q", data, pos + 1)
                body, end = pos + 9, pos + 9 + length
                if end > n:
                    raise EOFError(f"a record of {length} bytes at byte {pos} runs past the end of the file")
                if op == _OP_CHUNK:
                    for kind, payload in _scan_chunk(_chunk_payload(parse(Chunk, data[body:end])), kinds):
                        take(kind, payload)
                elif op == _OP_MESSAGE:                      # unchunked files
                    kind = kinds.get(struct.unpack_from("<H", data, body)[0])
                    if kind is not None:
                        take(kind, data[body + _MESSAGE_HEADER:end])
                elif op == _OP_CHANNEL:
                    ch = parse(Channel, data[body:end])
                    kinds[ch.id] = _kind(ch.topic)
                elif op == _OP_METADATA:
                    md = parse(Metadata, data[body:end])
                    metadata[md.name] = _decode_meta(md.metadata)
                elif op == _OP_FOOTER:
                    complete = True
                    break
                pos = end
        except Exception as e:  # noqa: BLE001 - a cut-off or corrupt file fails in many ways
            if pos == len(MCAP_MAGIC):
                raise LogError(f"{path}: not a readable MCAP file ({type(e).__name__}: {e})") from None
            cut = e
            warnings.append(f"the file ends early or is damaged after {count} messages ({e}); showing what was "
                            "written before (is it still being written, or was the run killed?)")
    if not complete and not warnings:
        warnings.append("the file has no MCAP footer (it is still being written, or the run was killed); "
                        "showing everything it contains")
    if bad_json:
        warnings.append(f"{bad_json} messages were not valid JSON track messages and were skipped")
    run = metadata.get("fe3lite.run")
    if run is not None and run.get("format") != FORMAT:
        raise LogError(f"{path}: metadata format is {run.get('format')!r}, expected {FORMAT!r}")
    if run is not None:
        _check_version(path, run.get("format_version", 1))
    if not infos:
        if cut is not None or not complete:
            raise LogError(f"{path}: the log ends before its first complete scenario (the run stopped, or has not "
                           "yet flushed, before its first chunk); no complete scenario to show")
        if run is None:
            raise LogError(f"{path}: an MCAP file, but not an fe3lite trajectory log (no /run/scenarios messages)")
        raise LogError(f"{path}: an fe3lite trajectory log with no scenarios in it")
    scenarios = {}
    for sid in sorted(infos):
        if sid in segments:
            scenarios[sid] = _track_from_segments(path, sid, infos[sid], segments[sid], events.get(sid, []),
                                                  outcomes.get(sid), isegments.get(sid))
        else:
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


def _check_version(path, v):
    """Refuse a format version this reader does not know (a newer fe3lite wrote it, or it is garbage)."""
    try:
        version = int(v)
    except (TypeError, ValueError):
        raise LogError(f"{path}: metadata format_version={v!r} is invalid: must be an integer "
                       f"1..{FORMAT_VERSION}") from None
    if not 1 <= version <= FORMAT_VERSION:
        raise LogError(f"{path}: format version {version} is not supported: this viewer reads versions "
                       f"1..{FORMAT_VERSION} (a newer fe3lite wrote it? update this one)")


def _intruder_columns(path, sid, info, segs, isegs):
    """The track segments that have their intruder segment (a file cut between the two loses the
    last one; a scenario cut before its first intruder segment keeps no samples), and the
    intruders' (n, K) columns and primary over those segments."""
    k = info.get("n_intruders")
    routes = info.get("intruders")
    where = f"{path}: scenario {sid}"
    if not isinstance(k, int) or isinstance(k, bool) or k < 2 or not isinstance(routes, list) or len(routes) != k:
        raise LogError(f"{where}: its ScenarioInfo n_intruders={k!r} / intruders do not describe K >= 2 "
                       "intruders (and it has intruder segments, or claims K > 1)")
    by_seg = {m.get("segment"): m for m in isegs}
    segs = [m for m in segs if m.get("segment") in by_seg]
    cols = {name: [] for name in (*INTRUDER_FLOAT_FIELDS, *INTRUDER_BOOL_FIELDS)}
    primary = []
    for m in segs:
        im = by_seg[m.get("segment")]
        n = len(m.get("time_s", ()))
        tracks, prim = im.get("intruders"), im.get("primary")
        if not isinstance(tracks, list) or len(tracks) != k or not isinstance(prim, list) or len(prim) != n:
            raise LogError(f"{where}: intruder segment {m.get('segment')} does not hold {k} intruders and "
                           f"{n} samples (as its track segment)")
        for name in cols:
            try:
                block = [[np.nan if v is None else v for v in tr[name]] for tr in tracks]
                if any(len(b) != n for b in block):
                    raise ValueError(name)
                cols[name].append(np.array(block, dtype=np.float64).T.reshape(n, k))
            except (KeyError, TypeError, ValueError):
                raise LogError(f"{where}: intruder segment {m.get('segment')}: field {name!r} is missing or not "
                               f"{n} numbers per intruder") from None
        try:
            primary.append(np.array(prim, dtype=np.int64))
        except (TypeError, ValueError):
            raise LogError(f"{where}: intruder segment {m.get('segment')}: field 'primary' is not {n} "
                           "intruder indices") from None
    out = {name: (np.concatenate(v) if v else np.zeros((0, k))) for name, v in cols.items()}
    for name in INTRUDER_BOOL_FIELDS:
        out[name] = out[name] != 0
    prim = np.concatenate(primary) if primary else np.zeros(0, np.int64)
    if len(prim) and (prim.min() < 0 or prim.max() >= k):
        raise LogError(f"{where}: a primary intruder index is outside 0..{k - 1}")
    return segs, out, prim


def _track_from_segments(path, sid, info, segs, evs, outcome, isegs=None) -> ScenarioTrack:
    """One scenario's track from its segments; a field of the wrong type or length is a LogError
    naming the file, the scenario and the field."""
    try:
        return _track(path, sid, info, segs, evs, outcome, isegs)
    except (TypeError, ValueError) as e:
        raise LogError(f"{path}: scenario {sid}: a track segment or event has a field of the wrong type "
                       f"({type(e).__name__}: {e})") from None


def _track(path, sid, info, segs, evs, outcome, isegs) -> ScenarioTrack:
    segs = sorted(segs, key=lambda m: m.get("segment", 0))
    intruders = primary = None
    if isegs or info.get("n_intruders", 1) != 1:     # a K > 1 scenario, even if its intruder segments are lost
        segs, intruders, primary = _intruder_columns(path, sid, info, segs, isegs or [])
    cols = {k: np.array([np.nan if v is None else v for m in segs for v in m.get(k, ())], dtype=np.float64)
            for k in FLOAT_FIELDS}
    n = len(cols["time_s"])
    phase = np.array([str(p) for m in segs for p in m.get("phase", ())], dtype=object)
    action = np.array([int(a) for m in segs for a in m.get("action", ())], dtype=np.int64)
    interp = np.array([bool(b) for m in segs for b in m.get("interpolated", ())], dtype=bool)
    if any(len(v) != n for v in (*cols.values(), phase, action, interp)):
        raise LogError(f"{path}: scenario {sid}: track segments have columns of different lengths")
    order = np.argsort(cols["time_s"], kind="stable")
    cols = {k: v[order] for k, v in cols.items()}
    if intruders is not None:
        intruders = {k: v[order] for k, v in intruders.items()}
        primary = primary[order]
    return ScenarioTrack(sid, info, cols, phase[order], action[order], interp[order],
                         sorted(evs, key=lambda e: float(e.get("time_s", 0.0))), outcome, intruders, primary)
