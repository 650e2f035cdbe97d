"""The viewer: scene building on arrays, reading logs, bad input, the server over HTTP/websocket."""

import json
import math
import os
import shutil
import subprocess
import sys
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

from tracklog_helpers import short_log
from viewer import scene as sc
from viewer.log import LogError, ScenarioTrack, read_log

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def log_path(tmp_path_factory):
    return short_log(tmp_path_factory)[0]


# ------------------------------------------------------------------ scene on arrays ---
def _track(n=11, connected=(3, 7), index=0, outcome="resolved"):
    t = np.arange(n, dtype=np.float64)
    cols = {k: np.zeros(n) for k in ("time_s", "own_x", "own_y", "own_alt", "intr_x", "intr_y", "intr_alt",
                                       "own_heading_deg", "intr_heading_deg", "own_energy_j", "own_path_m",
                                       "dist_to_dest_m", "offset_deg", "range_m", "t_cpa_s", "d_cpa_m",
                                       "time_to_conflict_s", "agent_time_s", "reward")}
    cols["time_s"] = t
    cols["own_y"] = 100.0 * t
    cols["intr_x"] = 1000.0 - 100.0 * t
    cols["time_to_conflict_s"] = np.full(n, 180.0)
    phase = np.array(["APPROACH"] * n, dtype=object)
    phase[connected[0]:connected[1]] = "CONNECTED"
    phase[connected[1]] = "ENDED"
    phase[connected[1] + 1:] = "FLYOUT"
    info = {"own_start": [0, 0, 0], "own_dest": [0, 1000, 0], "intr_start": [1000, 0, 0], "intr_dest": [0, 0, 0],
            "conflict_point": [0, 500, 0], "wind": [0, 0], "own_airspeed": 20.0, "lookahead_s": 180.0,
            "nmac_radius_m": 152.4}
    out = {"outcome": outcome, "extra_energy_j": 330.0, "min_sep_connected_m": 400.0, "los_after": False}
    return ScenarioTrack(index, info, cols, phase, np.full(n, 75), np.zeros(n, bool), [], out)


def test_polyline_and_split_track_shapes():
    p = np.arange(15, dtype=np.float32).reshape(5, 3)
    seg = sc.polyline_segments(p)
    assert seg.shape == (4, 2, 3) and np.array_equal(seg[1, 0], p[1]) and np.array_equal(seg[1, 1], p[2])
    assert sc.polyline_segments(p[:1]).shape == (0, 2, 3)
    tr = _track()
    pts = sc.to_scene(tr.own)
    normal, conn = sc.split_track(tr.t, pts, tr.connected, 10.0)
    # samples 3..6 are connected: segments 3->4 .. 6->7 are the highlighted ones
    assert len(conn) == 4 and len(normal) == 6
    assert np.allclose(conn[0, 0], pts[3]) and np.allclose(conn[-1, 1], pts[7])
    # part-way through a step the track ends at the interpolated position
    normal, conn = sc.split_track(tr.t, pts, tr.connected, 4.5)
    assert len(conn) == 2 and len(normal) == 3
    assert conn[-1, 1] == pytest.approx([0.0, 0.45, 0.0], abs=1e-6)
    normal, conn = sc.split_track(tr.t, pts, tr.connected, 0.0)
    assert len(normal) == len(conn) == 0
    assert sc.index_at(tr.t, -5.0) == 0 and sc.index_at(tr.t, 4.99) == 4 and sc.index_at(tr.t, 99.0) == 10


def test_markers_and_colours():
    c = sc.circle_segments((1.0, 2.0, 0.5), 0.1524, n=64)
    ends = c.reshape(-1, 3)
    assert c.shape == (64, 2, 3)
    assert np.allclose(np.hypot(ends[:, 0] - 1.0, ends[:, 1] - 2.0), 0.1524, atol=1e-6)
    assert np.allclose(ends[:, 2], 0.5)
    a = sc.arrow_segments((0.0, 0.0, 0.0), 90.0, 1.0)      # heading east
    assert a.shape == (3, 2, 3) and a[0, 1] == pytest.approx([1.0, 0.0, 0.0], abs=1e-6)
    a = sc.arrow_segments((0.0, 0.0, 0.0), 0.0, 1.0)       # north
    assert a[0, 1] == pytest.approx([0.0, 1.0, 0.0], abs=1e-6)
    assert sc.cross_segments((0, 0, 0), 1.0).shape == (2, 2, 3)
    lin = sc.srgb_to_linear(np.array([0, 13, 140, 255], np.uint8))
    assert list(lin) == [0, 1, 67, 255]
    assert sc.colors_for(3, sc.OWN_RGB).shape == (3, 2, 3)


def test_labels_and_status_text():
    tr = _track(index=7)
    assert sc.scenario_label(tr) == "#0007 resolved  \u0394E_t +0.33 kJ"
    tr.columns["offset_deg"][:] = 30.0
    tr.columns["time_to_conflict_s"][4] = 42.0
    md = sc.status_markdown(tr, 4.2)
    assert "+30 deg" in md and "42.0 s" in md and "CONNECTED" in md and "t = 4.2 s" in md
    assert "following its route" in sc.status_markdown(tr, 1.0)
    assert "direct to destination" in sc.status_markdown(tr, 9.0)
    assert "none predicted" in sc.status_markdown(tr, 5.0)
    nm = _track(outcome="nmac")
    nm.outcome["extra_energy_j"] = None
    assert sc.scenario_label(nm) == "#0000 nmac"
    # predicted conflict point: ownship flying north at 20 m/s, CPA in 10 s -> 200 m ahead
    tr.columns["t_cpa_s"][4] = 10.0
    assert sc.predicted_conflict(tr, 4) == pytest.approx([0.0, 0.6, 0.0], abs=1e-6)
    assert sc.predicted_conflict(tr, 1) is None


def test_many_scenarios_make_one_batched_object_quickly():
    tracks = [_track(n=400, index=i, outcome=("resolved", "nmac")[i % 2]) for i in range(300)]
    t0 = time.perf_counter()
    seg, col = sc.overview_segments(tracks)
    elapsed = time.perf_counter() - t0
    assert seg.shape == (300 * 399, 2, 3) and col.shape == seg.shape and col.dtype == np.uint8
    assert elapsed < 1.0
    assert tuple(col[0, 0]) == sc.OUTCOME_RGB["resolved"] and tuple(col[399, 0]) == sc.OUTCOME_RGB["nmac"]
    centre, ext = sc.bounds(tracks[:3])
    assert ext > 0.4 and np.all(np.isfinite(centre))


# ------------------------------------------------------------------ reading logs ---
def test_read_log_gives_per_scenario_tracks(log_path):
    log = read_log(log_path)
    assert not log.truncated and not log.warnings
    assert sorted(log.scenarios) == [0, 1, 2, 3]
    for tr in log.ordered():
        assert len(tr) > 200 and np.all(np.diff(tr.t) > 0)
        assert tr.connected.any() and tr.interpolated[0] and not tr.interpolated[-1]
        assert tr.outcome_name in ("resolved", "nmac")
        assert tr.own.shape == (len(tr), 3)
        assert tr.events[0]["event"] == "connected"
    assert log.scenarios[1].outcome_name == "resolved" and log.scenarios[0].outcome_name == "nmac"
    assert log.metadata["fe3lite.run"]["user"]["run"] == "test"


def test_fast_reader_agrees_with_the_official_reader_in_every_file_layout(log_path, tmp_path):
    """The viewer walks records itself; it must see what mcap's reader sees, chunked (zstd,
    lz4, none) or not."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with open(log_path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        msgs = list(r.iter_messages(log_time_order=False))
        meta = [(m.name, m.metadata) for m in r.iter_metadata()]
    want = read_log(log_path)
    segments = [json.loads(m.data) for _, c, m in msgs if c.topic == "/scenarios/0002/track"]
    own_x = [x for s in segments for x in s["own_x"]]
    assert len(segments) >= 1 and len(want.scenarios[2]) == len(own_x) == sum(s["samples"] for s in segments)
    assert np.array_equal(want.scenarios[2].columns["own_x"], own_x)
    layouts = {"lz4": dict(compression=CompressionType.LZ4), "none": dict(compression=CompressionType.NONE),
               "unchunked": dict(use_chunking=False)}
    for name, kw in layouts.items():
        path = tmp_path / f"{name}.mcap"
        with open(path, "wb") as f:
            w = Writer(f, chunk_size=64 * 1024, **kw)
            w.start()
            sids = {k: w.register_schema(s.name, s.encoding, s.data) for k, s in summary.schemas.items()}
            cids = {k: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id])
                    for k, c in summary.channels.items()}
            for mname, md in meta:
                w.add_metadata(mname, md)
            for _, c, m in msgs:
                w.add_message(cids[c.id], m.log_time, m.data, m.publish_time)
            w.finish()
        got = read_log(path)
        assert sorted(got.scenarios) == sorted(want.scenarios) and not got.truncated, name
        for k, tr in want.scenarios.items():
            assert np.array_equal(got.scenarios[k].t, tr.t), name
            assert got.scenarios[k].outcome == tr.outcome and got.scenarios[k].events == tr.events, name
        assert got.metadata == want.metadata


def test_viewer_never_imports_the_simulator(log_path, tmp_path):
    code = (
        "import sys\n"
        "from viewer.__main__ import main\n"
        "from viewer import app, log, plot, scene\n"
        f"assert main([{str(log_path)!r}, '--png', {str(tmp_path / 'p.png')!r}]) == 0\n"
        f"v = app.serve({str(log_path)!r}, port=0)\n"
        "v.stop()\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('fe3lite', 'taichi', 'torch', 'rl'))\n"
        "print('IMPORTED', bad)\n"
        "assert not bad, bad\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "IMPORTED []" in r.stdout


def _cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "viewer", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def test_bad_files_give_a_clear_message_and_no_traceback(log_path, tmp_path, capsys):
    data = open(log_path, "rb").read()
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    text = tmp_path / "notes.mcap"
    text.write_text("this is not a log\n")
    png = tmp_path / "picture.mcap"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 100)
    stub = tmp_path / "stub.mcap"
    stub.write_bytes(data[:5])
    head_only = tmp_path / "head.mcap"
    head_only.write_bytes(data[:300])
    other = tmp_path / "other.mcap"
    from mcap.writer import Writer

    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/foo", "json", sid)
        w.add_message(cid, 1, b"{}", 1)
        w.finish()
    cases = [(tmp_path / "missing.mcap", "no such file"), (empty, "empty"), (tmp_path, "is a directory"),
             (text, "not an MCAP file"), (png, "not an MCAP file"), (stub, "truncated before the end of the MCAP"),
             (head_only, "no complete scenario"), (other, "not an fe3lite trajectory log")]
    from viewer.__main__ import main

    for i, (path, phrase) in enumerate(cases):
        # every case through the command line's main (an exception would fail the test) ...
        for extra in (["--list"], ["--png", tmp_path / "out.png"], ["--port", "0", "--exit-after", "0"]):
            assert main([str(path), *map(str, extra)]) == 2, (path, extra)
            err = capsys.readouterr().err
            assert err.startswith(f"viewer: error: {path}") and phrase in err, (phrase, err)
        # ... and two as real processes: exit status 2, one line, no traceback
        if i in (3, 6):
            r = _cli(path, "--port", "0", "--exit-after", "0")
            assert r.returncode == 2 and "Traceback" not in r.stderr and phrase in r.stderr, r.stderr
            assert r.stderr.strip().count("\n") == 0
    # a log cut in the middle (killed writer) still opens, with a warning
    half = tmp_path / "half.mcap"
    half.write_bytes(data[:len(data) // 2])
    assert main([str(half), "--list"]) == 0
    out = capsys.readouterr()
    assert "warning" in out.err and "#0000" in out.out
    assert main([str(log_path), "--png", str(tmp_path / "x.png"), "--scenario", "99"]) == 2
    assert "scenario 99 is not in the log" in capsys.readouterr().err
    assert main([str(log_path), "--port", "70000"]) == 2
    assert "--port 70000 is invalid" in capsys.readouterr().err


def test_plot_writes_a_png_of_the_tracks(log_path, tmp_path):
    from PIL import Image

    from viewer.__main__ import main

    out = tmp_path / "fig9.png"
    assert main([str(log_path), "--png", str(out), "--scenario", "1"]) == 0
    img = np.asarray(Image.open(out).convert("RGB")).astype(int)
    assert img.shape[0] > 500 and img.shape[1] > 500

    def near(rgb, tol=40):
        return int((np.abs(img - np.array(rgb)).sum(axis=2) < tol).sum())

    assert near(sc.OWN_RGB) > 300 and near(sc.INTR_RGB) > 300 and near(sc.OWN_CONNECTED_RGB) > 100


# ------------------------------------------------------------------ the server ---
def _decode_frames(frames):
    """viser wire frames -> list of message dicts (binary buffers resolved to their byte lengths)."""
    import msgspec
    import zstandard

    out = []
    for m in frames:
        n, c = int.from_bytes(m[:8], "little"), int.from_bytes(m[8:16], "little")
        d = msgspec.msgpack.decode(zstandard.ZstdDecompressor().decompress(m[16:16 + c], max_output_size=n))
        lengths = d["binaryBufferLengths"]
        for msg in d["messages"]:
            msg["_lengths"] = lengths
            out.append(msg)
    return out


def _points_bytes(msg):
    props = msg.get("props") or msg.get("updates") or {}
    p = props.get("points")
    return None if p is None else msg["_lengths"][p["__binary_index"]]


class _Tab:
    """A headless browser tab: a websocket client that announces its camera (viser counts a
    client as connected from its first camera message) and collects what the server sends."""

    def __init__(self, port):
        import threading

        import msgspec
        import viser
        from websockets.sync.client import connect

        self.ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None,
                          open_timeout=10, close_timeout=1)
        self.ws.send(msgspec.msgpack.encode({
            "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.0, -3.0, 10.0],
            "fov": 1.0, "near": 0.01, "far": 1000.0, "image_height": 600, "image_width": 800,
            "look_at": [0.0, 0.0, 0.0], "up_direction": [0.0, 0.0, 1.0]}))
        self.msgs, self._stop = [], False
        self._lock = threading.Lock()
        self._th = threading.Thread(target=self._read, daemon=True)
        self._th.start()

    def _read(self):
        while not self._stop:
            try:
                frames = [self.ws.recv(timeout=0.2)]
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - closed
                return
            with self._lock:
                self.msgs += _decode_frames(frames)

    def take(self):
        with self._lock:
            out, self.msgs = self.msgs, []
        return out

    def close(self):
        self._stop = True
        self.ws.close()
        self._th.join(5)


def _listen_addresses(port):
    addrs = []
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not os.path.exists(name):
            continue
        for line in open(name).read().splitlines()[1:]:
            f = line.split()
            local, state = f[1], f[3]
            host, p = local.split(":")
            if int(p, 16) == port and state == "0A":
                addrs.append(host)
    return addrs


def test_server_answers_http_and_streams_the_scene(log_path):
    import viser
    from websockets.sync.client import connect

    from viewer.app import serve

    v = serve(log_path, port=0)
    try:
        base = v.url
        assert v.host == "127.0.0.1"
        if os.path.exists("/proc/net/tcp"):
            assert _listen_addresses(v.port) == ["0100007F"]        # 127.0.0.1 only
        with urllib.request.urlopen(base, timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read(2000).lower()
        # no file browsing: the log and anything outside the client bundle are not served
        for p in (os.path.basename(log_path), "..%2f..%2fpyproject.toml", "%2e%2e/%2e%2e/etc/passwd", "tmp/",
                  log_path.lstrip("/")):
            with pytest.raises(urllib.error.HTTPError) as e:
                urllib.request.urlopen(base + p, timeout=10)
            assert e.value.code == 404
        tab = _Tab(v.port)
        try:
            msgs = []
            deadline = time.monotonic() + 20

            def have_scene():
                return (any("Time [s]" in str(m) for m in msgs)
                        and any(m.get("name") == "/ownship/track" and _points_bytes(m) for m in msgs))

            while time.monotonic() < deadline and not have_scene():
                msgs += tab.take()
                time.sleep(0.2)
            names = {m.get("name") for m in msgs if m.get("type") == "LineSegmentsMessage"}
            assert {"/ownship/track", "/ownship/connected", "/intruder/track", "/intruder/protected_zone",
                    "/closest_approach", "/routes", "/conflict_point"} <= names
            md = " ".join(str(m) for m in msgs if "Gui" in str(m.get("type")))
            assert "#0000 nmac" in md and "#0001 resolved" in md and "Time [s]" in md
            assert "0.5 km cells" in md                        # the grid's scale is stated
            assert sum("GuiUplot" in str(m.get("type")) for m in msgs) >= 4
            s = v.session()
            tr = s.current
            # it opens when the agent connected, not at the end of the flight
            assert s.g_time.value == math.floor(tr.t[tr.connected][0]) < s.g_time.max
            seg, conn = sc.split_track(tr.t, sc.to_scene(tr.own), tr.connected, s.g_time.value)
            time.sleep(0.5)
            msgs += tab.take()
            sent = [_points_bytes(m) for m in msgs if m.get("name") == "/ownship/track" and _points_bytes(m)]
            # the whole track as one object of a fixed size (every sample's segment), the part not
            # yet flown collapsed onto the current position
            cap = (len(tr) + 1) * 2 * 3 * 4
            assert sent[-1] == cap
            pts = np.asarray(s.h_own.points)
            assert np.allclose(pts[:len(seg)], seg) and np.allclose(pts[len(seg):], seg[-1, 1])
            # moving the slider sends a shorter ownship track
            s.g_time.value = 20.0
            more = []
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and not any(
                    m.get("name") == "/ownship/track" and _points_bytes(m) for m in more):
                more += tab.take()
                time.sleep(0.1)
            upd = [_points_bytes(m) for m in more if m.get("name") == "/ownship/track" and _points_bytes(m)]
            seg20, _ = sc.split_track(tr.t, sc.to_scene(tr.own), tr.connected, 20.0)
            assert upd and upd[-1] == cap and len(seg20) < len(seg)
            assert np.allclose(np.asarray(s.h_own.points)[:len(seg20)], seg20)
        finally:
            tab.close()
    finally:
        v.stop()


def test_follow_mode_picks_up_a_growing_file(log_path, tmp_path):
    from viewer.app import Viewer

    data = open(log_path, "rb").read()
    live = tmp_path / "live.mcap"
    # a prefix that holds the first batch only (cut where the second batch's data begins)
    full = read_log(log_path)
    assert len(full.scenarios) == 4
    lo, hi = 1000, len(data)
    cut = None
    for size in range(lo, hi, max(1, (hi - lo) // 60)):
        live.write_bytes(data[:size])
        try:
            n = len(read_log(live).scenarios)
        except LogError:
            continue
        if 0 < n < 4:
            cut = size
            break
    assert cut is not None
    v = Viewer(read_log(live), port=0, follow=True)
    tab = _Tab(v.port)
    try:
        s = v.session()
        first = len(v.log.scenarios)
        assert v.log.truncated and first < 4
        shutil.copyfile(log_path, live)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and len(v.log.scenarios) < 4:
            time.sleep(0.2)
        assert len(v.log.scenarios) == 4 and not v.log.truncated
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and len(s.g_scenario.options) < 4:
            time.sleep(0.1)
        assert len(s.g_scenario.options) == 4
        assert s.g_time.value == s.g_time.max        # live mode shows the newest samples
    finally:
        tab.close()
        v.stop()


def test_play_advances_the_time_slider_and_tabs_keep_their_own_state(log_path):
    from viewer.app import Viewer

    v = Viewer(read_log(log_path), port=0)
    tab1 = _Tab(v.port)
    try:
        a = v.session()
        a.g_speed.value = "50x"
        a.g_time.value = 0.0
        a.g_overview.value = True
        a.g_play.value = True
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and a.g_time.value < 20.0:
            time.sleep(0.1)
        assert a.g_time.value >= 20.0
        a.g_play.value = False
        t = a.g_time.value
        time.sleep(0.4)
        assert a.g_time.value == t and not math.isnan(t)
        # picking another scenario redraws it and fits the slider to its flight
        label = next(k for k, i in a._labels.items() if i == 2)
        a.g_scenario.value = label
        assert a.current.index == 2 and a.g_time.max == math.ceil(a.current.t[-1])
        assert json.dumps(a.g_status.content)
        # a second tab starts fresh: first scenario, at its connection, overview off
        tab2 = _Tab(v.port)
        try:
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and len(v.sessions) < 2:
                time.sleep(0.1)
            b = v.session()
            assert b is not a and len(v.sessions) == 2
            assert b.current.index == 0 and not b.g_overview.value and not b.playing
            assert b.g_time.value == math.floor(b.current.t[b.current.connected][0])
            b.g_time.value = 5.0
            assert a.current.index == 2 and a.g_time.value != 5.0 and a.g_overview.value
        finally:
            tab2.close()
    finally:
        tab1.close()
        v.stop()
