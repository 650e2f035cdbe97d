"""The wire format of the process-separated mode, without processes: header bytes, handshake
text, and the shared-buffer table derived from fe3lite.layout (docs/protocol.md)."""

import os
import subprocess

import numpy as np
import pytest

from fe3lite.ipc import channel as C
from fe3lite.ipc import protocol as P
from fe3lite.layout import FLAGS, OBS, SCENARIO, STATE
from fe3lite.params import PARAMS
from proc_helpers import dead_pid


def test_header_is_byte_exact_little_endian():
    # magic 'FE3P', version 1, type STEP (5), seq 7, arg FLAG_VALIDATE, no body
    raw = P.encode(P.MsgType.STEP, 7, P.FLAG_VALIDATE)
    assert raw == bytes.fromhex("46453350" "0100" "0500" "07000000" "01000000" "00000000")
    assert P.HEADER_SIZE == 20
    assert P.decode_header(raw) == (1, P.MsgType.STEP, 7, 1, 0)


def test_bad_magic_and_oversized_body_are_refused():
    raw = bytearray(P.encode(P.MsgType.PING, 1))
    raw[0] = ord("X")
    with pytest.raises(P.ProtocolError, match="bad magic"):
        P.decode_header(bytes(raw))
    big = P.HEADER.pack(P.MAGIC, 1, P.MsgType.HELLO, 1, 0, P.MAX_BODY + 1)
    with pytest.raises(P.ProtocolError, match="body_len"):
        P.decode_header(big)


def test_buffer_table_is_derived_from_the_layout():
    b = 150
    table = {t.name: t for t in P.buffer_table(b)}
    assert list(table) == ["params", "state", "flags", "obs", "action", "scenarios", "mask"]
    assert table["state"].shape == (b, len(STATE)) and table["state"].columns == STATE.names
    assert table["flags"].shape == (b, len(FLAGS)) and table["flags"].columns == FLAGS.names
    assert table["obs"].shape == (b, len(OBS)) and table["obs"].columns == OBS.names
    assert table["scenarios"].columns == SCENARIO.names
    assert table["params"].columns == PARAMS.names
    assert (table["action"].dtype, table["mask"].dtype) == ("int64", "uint8")
    # aligned, in order, non-overlapping, inside the page-rounded total
    ordered = P.buffer_table(b)
    for a, nxt in zip(ordered, ordered[1:]):
        assert a.offset % P.ALIGN == 0 and a.offset + a.nbytes <= nxt.offset
    total = P.total_bytes(ordered)
    assert total % P.PAGE == 0 and ordered[-1].offset + ordered[-1].nbytes <= total


def test_hello_text_round_trips_and_layout_differences_name_the_field():
    fields = P.hello_fields(client_pid=123, batch_size=4, device="cpu", config={"a": 1})
    body = P.encode_fields(fields)
    assert body.endswith(b"\nend\n")
    parsed = P.parse_fields(body)
    assert P.single_int(parsed, "batch_size", "HELLO") == 4
    assert "buffer state float32 " in body.decode()
    assert f"column state {STATE.index('own_x')} own_x\n" in body.decode()
    ours = P.parse_layout(parsed, "server")
    assert P.layout_differences(ours, ours) == []
    changed = [(k, v.replace(" own_x", " own_east") if k == "column" and v.startswith("state ") else v)
               for k, v in parsed]
    diffs = P.layout_differences(P.parse_layout(changed, "client"), ours)
    assert any(f"column state[{STATE.index('own_x')}]: client 'own_east', server 'own_x'" in d for d in diffs)
    other = P.parse_layout(P.layout_fields(P.buffer_table(5)), "client")
    assert any("buffer 'state': " in d and "shape 5x" in d for d in P.layout_differences(other, ours))


def test_handshake_text_needs_its_end_line_and_unique_fields():
    with pytest.raises(P.ProtocolError, match="end"):
        P.parse_fields(b"batch_size 3\n")
    with pytest.raises(P.ProtocolError, match="exactly once"):
        P.single(P.parse_fields(b"a 1\na 2\nend\n"), "a", "HELLO")
    with pytest.raises(P.ProtocolError, match="not an integer"):
        P.single_int(P.parse_fields(b"batch_size x\nend\n"), "batch_size", "HELLO")


def test_recover_dir_removes_a_stale_run_and_refuses_a_live_one(tmp_path):
    d = str(tmp_path)
    os.mkfifo(tmp_path / P.TO_SIM)
    os.mkfifo(tmp_path / P.TO_AGENT)
    dead = dead_pid()
    name = f"{P.SHM_PREFIX}{dead}-stale"
    C.create_segment(name, 4096).close()
    C.write_info(d, {"pid": dead, "protocol": 1, "shm_name": name})
    removed = C.recover_dir(d)
    assert any(name in r for r in removed) and any("FIFO" in r for r in removed)
    assert not os.path.exists("/dev/shm" + name) and os.listdir(d) == []
    os.mkfifo(tmp_path / P.TO_SIM)
    fd = C.open_read(os.path.join(d, P.TO_SIM))
    live = subprocess.Popen(["sleep", "60"], stdin=fd)             # a live simulator holds to_sim.fifo open
    os.close(fd)
    try:
        C.write_info(d, {"pid": live.pid, "protocol": 1})
        with pytest.raises(P.IPCError, match=f"in use by a running simulator \\(pid {live.pid}\\)"):
            C.recover_dir(d)
    finally:
        live.kill()
        live.wait()


def test_protocol_doc_matches_the_code():
    """docs/protocol.md is the contract a foreign simulator is written from: its message table,
    header example and buffer table must say what protocol.py does."""
    import pathlib
    import re

    doc = (pathlib.Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    rows = dict(re.findall(r"^\| (\d+) \| ([A-Z]+) \| (?:agent|sim|either)", doc, re.M))
    assert {int(k): v for k, v in rows.items()} == P.MsgType.NAMES
    assert P.encode(P.MsgType.STEP, 7, P.FLAG_VALIDATE).hex(" ") in doc
    assert f"`{P.MAGIC:#010x}`" in doc and f"version {P.VERSION})" in doc
    buffers = re.findall(r"^\| \d \| `(\w+)` \| (\w+) \|", doc, re.M)
    assert buffers == [(b.name, b.dtype) for b in P.buffer_table(1)]
    assert f"multiple of **{P.ALIGN} bytes**" in doc and f"multiple of **{P.PAGE}**" in doc
    # the shapes and the worked B = 150 offsets
    table = P.buffer_table(150)
    shapes = re.findall(r"^\| \d \| `\w+` \| \w+ \| \(([^)]*)\) \|", doc, re.M)
    assert shapes[0] == f"{table[0].shape[0]},"
    for b in table:
        size = int(np.prod(b.shape)) * np.dtype(b.dtype).itemsize
        at = f"{b.name} {b.offset} ({size} bytes)" if b.name == "params" else f"{b.name} {b.offset} ({size})"
        assert at in " ".join(doc.split()), at
    end = table[-1].offset + int(np.prod(table[-1].shape))
    assert f"`total_bytes` {-(-end // P.PAGE) * P.PAGE}." in " ".join(doc.split())
