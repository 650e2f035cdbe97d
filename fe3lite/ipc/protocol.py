"""The simulator <-> agent wire protocol (docs/protocol.md), declared once.

Everything both peers must agree on lives here and nowhere else: the FIFO and info file
names, the 20-byte message header, the message types, the text encoding of the handshake,
and the shared-buffer table, which is *derived* from ``fe3lite.layout`` (and the parameter
vector of ``fe3lite.params``) so that it cannot drift from the in-process simulator.

Nothing here touches a pipe or a segment: ``channel.py`` moves bytes, ``server.py`` and
``client.py`` run the two sides.
"""

import json
import math
import struct
from dataclasses import dataclass

from ..layout import FLAGS, OBS, SCENARIO, STATE
from ..params import N_PARAMS, OBS_BOUNDS, OFFSET_TABLE, PARAMS

VERSION = 1
MAGIC = 0x50334546                      # bytes 'F' 'E' '3' 'P' on the (little-endian) wire
HEADER = struct.Struct("<IHHIII")       # magic, version, type, seq, arg, body_len
HEADER_SIZE = HEADER.size               # 20
MAX_BODY = 1 << 20                      # bytes; larger bodies are a protocol error

# file names inside the FIFO directory
TO_SIM = "to_sim.fifo"                  # agent writes, simulator reads
TO_AGENT = "to_agent.fifo"              # simulator writes, agent reads
INFO = "server.info"                    # written by the simulator once it listens
INFO_TMP = "server.info.tmp"
LOG = "server.log"                      # stderr of a server spawned by RemoteSim
KNOWN_FILES = (TO_SIM, TO_AGENT, INFO, INFO_TMP, LOG)

SHM_PREFIX = "/fe3lite-"                # POSIX shared-memory names: /fe3lite-<pid>-<hex>
ALIGN = 256                             # every buffer starts at a multiple of this (CUDA's alignment)
PAGE = 4096                             # total size rounded up to this


class MsgType:
    """Values of the header's ``type`` field (docs/protocol.md, 'Messages')."""

    HELLO = 1       # agent -> sim, body: handshake text
    WELCOME = 2     # sim -> agent, body: handshake text
    REFUSE = 3      # either way during the handshake, body: reason; the session ends
    RESET = 4       # agent -> sim, arg: FLAG_VALIDATE or 0
    STEP = 5        # agent -> sim, arg: FLAG_VALIDATE or 0
    FLYOUT = 6      # agent -> sim, arg: max decision steps (0: to arrival)
    PING = 7        # agent -> sim
    SHUTDOWN = 8    # agent -> sim
    DONE = 9        # sim -> agent, arg: type of the request answered
    ERROR = 10      # sim -> agent, body: "<ErrorClass>: <message>"; buffers untouched, session goes on

    NAMES = {1: "HELLO", 2: "WELCOME", 3: "REFUSE", 4: "RESET", 5: "STEP", 6: "FLYOUT", 7: "PING",
             8: "SHUTDOWN", 9: "DONE", 10: "ERROR"}
    REQUESTS = (RESET, STEP, FLYOUT, PING, SHUTDOWN)


FLAG_VALIDATE = 1   # RESET/STEP arg bit 0: validate scenarios/actions first, answer ERROR if bad


# --------------------------------------------------------------------- errors -------
class IPCError(RuntimeError):
    """Base class of the process-separated mode's errors."""


class PeerDied(IPCError):
    """The other process ended or closed its pipe."""


class PeerTimeout(IPCError, TimeoutError):
    """The other process is alive but did not answer in time."""


class HandshakeRefused(IPCError):
    """One side refused the handshake (protocol version, layout, batch size, device, config)."""


class ProtocolError(IPCError):
    """A malformed or unexpected message."""


class RemoteError(IPCError):
    """The simulator failed a request with an error that has no local class."""


# --------------------------------------------------------------------- header -------
@dataclass(frozen=True)
class Message:
    type: int
    seq: int
    arg: int = 0
    body: bytes = b""
    version: int = VERSION

    @property
    def name(self) -> str:
        return MsgType.NAMES.get(self.type, f"type {self.type}")

    def text(self) -> str:
        return self.body.decode("utf-8", errors="replace")


def encode(msg_type: int, seq: int, arg: int = 0, body: bytes = b"", version: int | None = None) -> bytes:
    version = VERSION if version is None else version
    if len(body) > MAX_BODY:
        raise ProtocolError(f"message body of {len(body)} bytes exceeds the limit of {MAX_BODY}")
    return HEADER.pack(MAGIC, version, msg_type, seq & 0xFFFFFFFF, arg & 0xFFFFFFFF, len(body)) + body


def decode_header(raw: bytes) -> tuple:
    """(version, type, seq, arg, body_len) of a 20-byte header; refuses a wrong magic or size."""
    magic, version, msg_type, seq, arg, body_len = HEADER.unpack(raw)
    if magic != MAGIC:
        raise ProtocolError(f"bad magic 0x{magic:08x} in message header: expected 0x{MAGIC:08x} "
                            "('FE3P'); the peer does not speak this protocol")
    if body_len > MAX_BODY:
        raise ProtocolError(f"message body_len={body_len} exceeds the limit of {MAX_BODY}")
    return version, msg_type, seq, arg, body_len


# ------------------------------------------------------------------ text bodies -------
def encode_fields(fields) -> bytes:
    """Handshake text: one ``key value`` line per field, '\\n'-terminated, then ``end``."""
    lines = []
    for key, value in fields:
        value = str(value)
        if " " in key or "\n" in key or "\n" in value:
            raise ProtocolError(f"handshake field {key!r} cannot be encoded (no spaces in keys, no newlines)")
        lines.append(f"{key} {value}")
    lines.append("end")
    return ("\n".join(lines) + "\n").encode("utf-8")


def parse_fields(body: bytes) -> list:
    """[(key, value)] of a handshake text body, in order; refuses a body without ``end``."""
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ProtocolError(f"handshake body is not UTF-8: {e}") from None
    out = []
    for line in text.split("\n"):
        if line == "end":
            return out
        if not line:
            continue
        key, _, value = line.partition(" ")
        out.append((key, value))
    raise ProtocolError("handshake body has no final 'end' line")


def single(fields, key: str, where: str) -> str:
    vals = [v for k, v in fields if k == key]
    if len(vals) != 1:
        raise ProtocolError(f"{where}: field {key!r} must appear exactly once, found {len(vals)}")
    return vals[0]


def single_int(fields, key: str, where: str, low: int = 0) -> int:
    v = single(fields, key, where)
    try:
        n = int(v)
    except ValueError:
        raise ProtocolError(f"{where}: field {key}={v!r} is not an integer") from None
    if n < low:
        raise ProtocolError(f"{where}: field {key}={n} must be >= {low}")
    return n


# ---------------------------------------------------------------- buffer table -------
DTYPES = {"float32": 4, "int32": 4, "int64": 8, "uint8": 1}


@dataclass(frozen=True)
class Buffer:
    """One shared buffer: a C-contiguous array at ``offset`` bytes into the shared block."""

    name: str
    dtype: str
    shape: tuple
    offset: int
    columns: tuple = ()     # names of the last axis' entries (all of them, or a prefix for params)
    doc: str = ""

    @property
    def nbytes(self) -> int:
        return math.prod(self.shape) * DTYPES[self.dtype]

    @property
    def shape_text(self) -> str:
        return "x".join(str(d) for d in self.shape)

    def line(self) -> str:
        return f"{self.name} {self.dtype} {self.offset} {self.nbytes} {self.shape_text}"


def _round_up(n: int, k: int) -> int:
    return (n + k - 1) // k * k


def buffer_table(batch_size: int) -> tuple:
    """The shared buffers of a batch of ``batch_size`` scenarios, in block order, with offsets.

    Every name, dtype, shape and column list comes from ``fe3lite.layout`` / ``fe3lite.params``;
    buffers are laid out back to back in this order, each at the next multiple of ALIGN bytes.
    """
    b = batch_size
    specs = [
        ("params", "float32", (N_PARAMS,), PARAMS.names,
         f"simulator parameter vector (fe3lite.params; entries {OFFSET_TABLE}.. are the cos/sin "
         f"table of the heading offsets, {OBS_BOUNDS}.. the observation bounds); written by the simulator"),
        ("state", "float32", (b, len(STATE)), STATE.names, "per-scenario state (layout.STATE)"),
        ("flags", "int32", (b, len(FLAGS)), FLAGS.names, "per-scenario flags (layout.FLAGS)"),
        ("obs", "float32", (b, len(OBS)), OBS.names, "observation, scaled to [-1, 1] (layout.OBS)"),
        ("action", "int64", (b,), (), "action index per scenario, written by the agent before STEP"),
        ("scenarios", "float32", (b, len(SCENARIO)), SCENARIO.names,
         "scenario rows (layout.SCENARIO), written by the agent before RESET"),
        ("mask", "uint8", (b,), (), "row mask (0 or 1), written by the agent before RESET and FLYOUT"),
    ]
    out, offset = [], 0
    for name, dtype, shape, columns, doc in specs:
        buf = Buffer(name, dtype, shape, offset, tuple(columns), doc)
        out.append(buf)
        offset = _round_up(offset + buf.nbytes, ALIGN)
    return tuple(out)


def total_bytes(table) -> int:
    return _round_up(max(b.offset + b.nbytes for b in table), PAGE)


def layout_fields(table) -> list:
    """Handshake lines that describe the shared block: buffers, then their named columns."""
    fields = [("buffer", b.line()) for b in table]
    for b in table:
        fields += [("column", f"{b.name} {i} {c}") for i, c in enumerate(b.columns)]
    fields.append(("total_bytes", str(total_bytes(table))))
    return fields


def parse_layout(fields, where: str) -> tuple:
    """({name: (dtype, offset, nbytes, shape_text)}, {(buffer, index): column}, total_bytes)."""
    buffers, columns = {}, {}
    for k, v in fields:
        parts = v.split(" ")
        if k == "buffer":
            if len(parts) != 5:
                raise ProtocolError(f"{where}: malformed line 'buffer {v}': expected "
                                    "'buffer NAME DTYPE OFFSET NBYTES SHAPE'")
            name, dtype, off, nb, shape = parts
            buffers[name] = (dtype, off, nb, shape)
        elif k == "column":
            if len(parts) != 3:
                raise ProtocolError(f"{where}: malformed line 'column {v}': expected 'column BUFFER INDEX NAME'")
            columns[(parts[0], parts[1])] = parts[2]
    return buffers, columns, single(fields, "total_bytes", where)


def layout_differences(theirs, ours, their_name: str = "client", our_name: str = "server") -> list:
    """Human-readable differences between two parsed layouts (empty list: identical)."""
    tb, tc, tt = theirs
    ob, oc, ot = ours
    diffs = []
    for name in list(ob) + [n for n in tb if n not in ob]:
        t, o = tb.get(name), ob.get(name)
        if t is None:
            diffs.append(f"buffer {name!r}: missing on the {their_name}, {our_name} has {' '.join(o)}")
        elif o is None:
            diffs.append(f"buffer {name!r}: unknown to the {our_name}")
        elif t != o:
            what = [f"{f} {a} vs {b}" for f, a, b in zip(("dtype", "offset", "nbytes", "shape"), t, o) if a != b]
            diffs.append(f"buffer {name!r}: " + ", ".join(what) + f" ({their_name} vs {our_name})")
    for key in list(oc) + [k for k in tc if k not in oc]:
        t, o = tc.get(key), oc.get(key)
        if t != o:
            diffs.append(f"column {key[0]}[{key[1]}]: {their_name} {t!r}, {our_name} {o!r}")
    if tt != ot:
        diffs.append(f"total_bytes: {their_name} {tt}, {our_name} {ot}")
    return diffs


# ------------------------------------------------------------------- handshake -------
def hello_fields(*, client_pid: int, batch_size: int, device: str, config: dict) -> list:
    return ([("client_pid", client_pid), ("batch_size", batch_size), ("device", device),
             ("config", json.dumps(config, separators=(",", ":"), allow_nan=False))]
            + layout_fields(buffer_table(batch_size)))


def version_refusal(theirs: int, their_name: str, our_name: str) -> str:
    return (f"protocol version mismatch: the {their_name} speaks version {theirs}, the {our_name} "
            f"speaks version {VERSION}; run both sides from the same fe3lite release")


INFO_INTS = {"pid": 1, "client_pid": 0, "protocol": 0}     # integer keys of server.info: lowest value


def read_info(text: str, where: str = INFO) -> dict:
    """Parse the FIFO directory's ``server.info`` (``key value`` lines; ``pid`` required, the
    integer keys checked). Raises IPCError naming the line for anything else."""
    out = {}
    for n, line in enumerate(text.splitlines(), 1):
        key, _, value = line.partition(" ")
        if not key:
            continue
        low = INFO_INTS.get(key)
        if low is not None and not (value.isascii() and value.isdigit() and int(value) >= low):
            raise IPCError(f"{where} is malformed: line {n} {line[:60]!r}: {key} must be an integer >= {low}")
        out[key] = value
    if "pid" not in out:
        raise IPCError(f"{where} is malformed: it has no 'pid' line")
    return out


def format_info(info: dict) -> str:
    return "".join(f"{k} {v}\n" for k, v in info.items())


def main(argv=None):
    """``python -m fe3lite.ipc.protocol [B]``: print the HELLO body an agent sends for batch
    size B (default 150) with the current layout: the reference for a foreign implementation."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    b = int(args[0]) if args else 150
    if b < 1:
        raise SystemExit(f"batch size {b} is invalid: must be >= 1")
    from ..config import SimConfig, to_dict

    body = encode_fields(hello_fields(client_pid=12345, batch_size=b, device="cpu", config=to_dict(SimConfig())))
    sys.stdout.write(body.decode())


if __name__ == "__main__":
    main()
