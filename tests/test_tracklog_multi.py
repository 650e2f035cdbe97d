"""Multi-intruder trajectory logs (format 3): every intruder of a K = 3 run round-trips
through the MCAP file and the viewer's reader; older pairwise logs still read; bad or
unknown logs get one-line errors; the viewer's scene builder and server handle K = 3."""

import json
import os
import time

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

import fe3lite
from fe3lite import foxglove_schemas as fs
from fe3lite import tracklog
from fe3lite.layout import I, scenario_layout
from tracklog_helpers import MULTI_K, PARAMS, SEED, mixed_policy, multi_log, rewrite_log
from viewer import scene as sc
from viewer.log import LogError, read_log

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
V2_FIXTURE = os.path.join(ROOT, "tests", "data", "tracklog_v2_pairwise.mcap")


@pytest.fixture(scope="module")
def mrun(tmp_path_factory):
    return multi_log(tmp_path_factory)


def _truth_at(truth, t):
    """The simulator's buffers at scenario time t (the first call that reached it)."""
    for entry in truth:
        if abs(entry[0] - t) < 1e-6:
            return entry
    raise AssertionError(f"no simulator call ended at t = {t}")


# ------------------------------------------------------------------ the writer ---
def test_every_intruder_round_trips_through_the_recorder_and_the_file(mrun):
    path, rec, truth, scen = mrun
    log = read_log(path)
    assert sorted(log.scenarios) == rec.scenarios == [0, 1, 2, 3]
    for sid in rec.scenarios:
        c, it = rec.samples(sid), rec.intruders(sid)
        tr = log.scenarios[sid]
        assert tr.n_intruders == MULTI_K and it["x"].shape == (len(c["time_s"]), MULTI_K)
        assert len(tr) == len(c["time_s"]) > 100
        stepped = np.flatnonzero(~c["interpolated"])
        assert len(stepped) > 10
        for n in stepped:
            t, buf, primary, intr_x, intr_y = _truth_at(truth[sid], c["time_s"][n])
            # the recorder holds the simulator's float32 values exactly
            np.testing.assert_array_equal(it["x"][n], buf[:, I.x])
            np.testing.assert_array_equal(it["y"][n], buf[:, I.y])
            np.testing.assert_array_equal(it["time_to_conflict_s"][n], buf[:, I.time_to_conflict_s])
            np.testing.assert_array_equal(it["arrived"][n], buf[:, I.arrived])
            np.testing.assert_array_equal(it["conflict"][n], buf[:, I.conflict])
            assert it["primary"][n] == primary
            # the file keeps positions to the centimetre, times to the millisecond
            np.testing.assert_allclose(tr.intruders["x"][n], buf[:, I.x], rtol=0, atol=0.006)
            np.testing.assert_allclose(tr.intruders["y"][n], buf[:, I.y], rtol=0, atol=0.006)
            np.testing.assert_allclose(tr.intruders["range_m"][n], buf[:, I.range_m], rtol=0, atol=0.006)
            assert tr.primary[n] == primary
            assert tr.intruders["arrived"][n].tolist() == (buf[:, I.arrived] != 0).tolist()
            assert tr.intruders["conflict"][n].tolist() == (buf[:, I.conflict] != 0).tolist()
            # the pairwise columns are the primary's (the simulator's pairwise view)
            assert (c["intr_x"][n], c["intr_y"][n]) == (intr_x, intr_y) == (buf[primary, I.x], buf[primary, I.y])
        assert set(tr.primary.tolist()) <= set(range(MULTI_K))
    # somewhere in the run the primary changes from one intruder to another
    assert any(len(set(log.scenarios[s].primary[~log.scenarios[s].interpolated].tolist())) > 1 for s in range(4))


def test_scenario_info_lists_every_intruder_as_the_scenario_row_does(mrun):
    path, _, _, scen = mrun
    lay = scenario_layout(MULTI_K)
    log = read_log(path)
    for sid, tr in log.scenarios.items():
        row = scen.table[sid]
        info = tr.info
        assert info["n_intruders"] == MULTI_K and len(info["intruders"]) == MULTI_K
        for j, q in enumerate(info["intruders"]):
            pre = "intr_" if j == 0 else f"intr{j}_"
            want = [row[lay.index(pre + c)] for c in ("x0", "y0", "alt")]
            np.testing.assert_allclose(q["start"], want, atol=1e-3)
            np.testing.assert_allclose(q["dest"][:2], [row[lay.index(pre + "xd")], row[lay.index(pre + "yd")]],
                                       atol=1e-3)
            assert q["airspeed"] == pytest.approx(row[lay.index(pre + "airspeed")]) and q["side"] in (-1, 1)
        # the pairwise fields describe intruder 0, as the scenario row's intr_* columns do
        assert info["intr_start"] == info["intruders"][0]["start"]


def test_approach_samples_fly_each_intruder_straight_at_constant_speed(mrun):
    """The approach is interpolated, not simulated: every intruder's samples must lie on its
    route leg, with the distance from its origin growing linearly in time."""
    path = mrun[0]
    log = read_log(path)
    checked = 0
    for tr in log.ordered():
        ap = np.flatnonzero(tr.interpolated)
        if len(ap) < 3:
            continue
        for j, q in enumerate(tr.info["intruders"]):
            p = np.c_[tr.intruders["x"][ap, j], tr.intruders["y"][ap, j]]
            o, d = np.array(q["start"][:2]), np.array(q["dest"][:2])
            u = (d - o) / np.linalg.norm(d - o)
            off_route = np.abs((p - o) @ np.array([-u[1], u[0]]))
            assert off_route.max() < 0.05, (tr.index, j)
            along = (p - o) @ u
            t = tr.t[ap]
            speed = np.diff(along) / np.diff(t)
            assert np.ptp(speed) < 1e-3 * max(1.0, abs(speed).max()), (tr.index, j)
            checked += 1
    assert checked >= 3


def test_multi_log_messages_conform_and_foxglove_gets_every_intruder(mrun):
    path = mrun[0]
    validators = {n: jsonschema.Draft202012Validator(s) for n, s in fs.SCHEMAS.items()}
    seen, frames, tfs = {}, set(), []
    with open(path, "rb") as f:
        r = make_reader(f)
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        for schema, channel, msg in r.iter_messages():
            data = json.loads(msg.data)
            validators[schema.name].validate(data)
            seen[schema.name] = seen.get(schema.name, 0) + 1
            if schema.name == "fe3lite.Event":
                assert 0 <= data["primary"] < MULTI_K
            if channel.topic == "/scenarios/0001/tf":
                frames |= {x["child_frame_id"] for x in data["transforms"]}
                tfs.append(data)
    assert meta["fe3lite.run"]["format_version"] == str(tracklog.VERSION) == "3"
    assert meta["fe3lite.run"]["n_intruders"] == str(MULTI_K)
    assert set(seen) == set(fs.SCHEMAS) and seen["fe3lite.IntruderSegment"] == seen["fe3lite.TrackSegment"]
    assert frames == {"s0001/ownship", "s0001/intruder"} | {f"s0001/intruder{j}" for j in range(MULTI_K)}
    # the playback transforms reproduce every intruder's logged samples by linear interpolation
    tr = read_log(path).scenarios[1]
    t_tf = np.array([x["transforms"][0]["timestamp"]["sec"] + x["transforms"][0]["timestamp"]["nsec"] * 1e-9
                     for x in tfs])
    t_tf = t_tf - t_tf[0] + tr.t[0]
    for j in range(MULTI_K):
        k = [x["child_frame_id"] for x in tfs[0]["transforms"]].index(f"s0001/intruder{j}")
        for axis in ("x", "y"):
            got = np.interp(tr.t, t_tf, [x["transforms"][k]["translation"][axis] for x in tfs])
            np.testing.assert_allclose(got, tr.intruders[axis][:, j], atol=1.0)


# ------------------------------------------------------------------ old and bad logs ---
def test_a_format_2_pairwise_log_still_reads_and_a_pairwise_run_writes_the_same_messages(tmp_path):
    """tests/data holds a log written by the format-2 writer (2 'paper' scenarios, seed 7,
    raw channels only, epoch 1.7e9). The reader opens it, and today's writer, on the same run,
    writes message for message the same content: a pairwise log only changed its version."""
    old = read_log(V2_FIXTURE)
    assert old.metadata["fe3lite.run"]["format_version"] == 2 and not old.truncated and not old.warnings
    assert sorted(old.scenarios) == [0, 1]
    assert [tr.outcome_name for tr in old.ordered()] == ["nmac", "resolved"]
    for tr in old.ordered():
        assert tr.n_intruders == 1 and tr.intruders is None and tr.intruder_xyz.shape == (len(tr), 1, 3)
        assert len(sc.route_segments(tr.info)) == 2 and "intruders:" not in sc.status_markdown(tr, 50.0)
    scen = fe3lite.generate("paper", 2, seed=SEED, params=PARAMS)
    new_path = tmp_path / "new.mcap"
    tracklog.log_rollout(fe3lite.Simulator(2), scen, mixed_policy, new_path, {"run": "format-2 fixture"},
                         scene=False, location=False, log_epoch_unix_s=1.7e9)

    def content(p):
        """topic -> its messages in file order; a track's segments joined into one set of columns
        (where the writer cut segments depends on the wall clock: flush_interval_s)."""
        out = {}
        with open(p, "rb") as f:
            for _, c, m in make_reader(f).iter_messages(log_time_order=False):
                out.setdefault(c.topic, []).append(json.loads(m.data))
        for topic, msgs in out.items():
            if topic.endswith("/track"):
                msgs.sort(key=lambda d: d["segment"])
                out[topic] = {k: [v for d in msgs for v in d[k]] for k, v in msgs[0].items() if isinstance(v, list)}
        return out

    want, got = content(V2_FIXTURE), content(new_path)
    assert sorted(got) == sorted(want) and len(want["/scenarios/0001/track"]["time_s"]) > 100
    for topic in want:
        assert got[topic] == want[topic], topic
    new = read_log(new_path)
    for k, tr in old.scenarios.items():
        assert all(np.array_equal(tr.columns[c], new.scenarios[k].columns[c], equal_nan=True) for c in tr.columns)


def test_unknown_versions_and_broken_intruder_segments_get_one_line_errors(mrun, tmp_path, capsys):
    from viewer.__main__ import main

    path = mrun[0]
    newer = rewrite_log(path, tmp_path / "v4.mcap", meta={"format_version": "4"})
    garbage = rewrite_log(path, tmp_path / "vx.mcap", meta={"format_version": "three"})

    def drop_one(topic, d):
        if topic == "/scenarios/0002/intruders":
            d["intruders"] = d["intruders"][:1]
        return d

    def bad_primary(topic, d):
        if topic == "/scenarios/0000/intruders":
            d["primary"] = [7] * d["samples"]
        return d

    def short_column(topic, d):
        if topic == "/scenarios/0001/intruders":
            d["intruders"][1]["x"] = d["intruders"][1]["x"][:-1]
        return d

    cases = [(newer, "format version 4 is not supported: this viewer reads versions 1..3"),
             (garbage, "format_version='three' is invalid"),
             (rewrite_log(path, tmp_path / "k.mcap", message=drop_one), "scenario 2: intruder segment 0 does not hold 3"),
             (rewrite_log(path, tmp_path / "p.mcap", message=bad_primary), "primary intruder index is outside 0..2"),
             (rewrite_log(path, tmp_path / "c.mcap", message=short_column), "field 'x' is missing or not")]
    for p, phrase in cases:
        with pytest.raises(LogError, match="^" + str(p)):
            read_log(p)
        assert main([str(p), "--list"]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"viewer: error: {p}") and phrase in err and err.count("\n") == 1, err


def test_a_log_cut_between_a_track_and_its_intruder_segment_still_reads(mrun, tmp_path):
    """Killed writer: the last track segment may lack its intruder segment; the reader keeps the
    samples it has both for, and every column stays the same length."""
    path = mrun[0]
    with open(path, "rb") as f:
        msgs = list(make_reader(f).iter_messages(log_time_order=False))
    last = max(json.loads(m.data)["segment"] for _, c, m in msgs if c.topic == "/scenarios/0000/intruders")
    assert last >= 1                   # a segment per simulator call (tracklog_helpers.multi_log)

    def without(name, drop):
        def keep(topic, d):
            return None if topic == "/scenarios/0000/intruders" and drop(d["segment"]) else d

        return read_log(rewrite_log(path, tmp_path / name, message=keep)).scenarios[0]

    full, cut = read_log(path).scenarios[0], without("cut.mcap", lambda seg: seg == last)
    assert 0 < len(cut) < len(full) and cut.intruders["x"].shape == (len(cut), MULTI_K) == cut.intruder_xyz.shape[:2]
    assert len(cut.primary) == len(cut) and np.array_equal(cut.t, full.t[:len(cut)])
    # with every intruder segment lost the scenario keeps its K and no samples, not a pairwise view
    none = without("none.mcap", lambda seg: True)
    assert len(none) == 0 and none.n_intruders == MULTI_K and none.intruder_xyz.shape == (0, MULTI_K, 3)


# ------------------------------------------------------------------ the viewer ---
def test_scene_builder_draws_every_intruder_and_names_the_primary(mrun):
    tr = read_log(mrun[0]).scenarios[1]
    assert sc.route_segments(tr.info).shape == (1 + MULTI_K, 2, 3)
    k = int(np.flatnonzero(tr.connected)[0])
    t_now = float(tr.t[k])
    pos, head, gone, p = sc.intruder_states(tr, t_now)
    assert pos.shape == (MULTI_K, 3) and p == tr.primary[k] and not gone.any()
    np.testing.assert_allclose(pos[:, :2], sc.to_scene(tr.intruder_xyz[k])[:, :2], atol=1e-6)
    cap = len(tr) + 1
    segs, p2 = sc.intruder_track_segments(tr, t_now, cap)
    assert segs.shape == (MULTI_K * cap, 2, 3) and p2 == p
    for j in range(MULTI_K):            # each intruder's block ends where that intruder is now
        np.testing.assert_allclose(segs[(j + 1) * cap - 1, 1], pos[j], atol=1e-5)
    md = sc.status_markdown(tr, t_now)
    assert f"{MULTI_K} intruders" in md and f"**primary** intruder {p}" in md
    assert md.count("intruder ") >= MULTI_K + 1
    tc = tr.intruders["time_to_conflict_s"][k, p]
    assert f"{tc:.1f} s" in md
    # the closest approach is the minimum over every intruder still in the airspace
    kk, j, d = sc.closest_approach(tr)
    rng = np.where(tr.intruders["arrived"], np.inf, tr.intruders["range_m"])
    assert d == rng.min() == rng[kk, j]
    # the camera frames every intruder's track
    centre, ext = sc.bounds([tr])
    allp = sc.to_scene(tr.intruder_xyz.reshape(-1, 3))
    assert np.all(np.abs(allp[:, :2] - centre[:2]) <= ext + 1e-4)


def test_viewer_session_draws_k_intruders_and_follows_the_primary(mrun):
    from test_viewer import _Tab
    from viewer.app import Viewer

    log = read_log(mrun[0])
    v = Viewer(log, port=0)
    tab = _Tab(v.port)
    try:
        s = v.session()
        tr = s.current
        assert tr.n_intruders == MULTI_K and len(s.h_ilabels) == MULTI_K
        assert np.asarray(s.h_vehicles.points).shape == (1 + MULTI_K, 3)
        assert np.asarray(s.h_arrows.points).shape == (3 * (1 + MULTI_K), 2, 3)
        assert np.asarray(s.h_intrs.points).shape == (MULTI_K * (len(tr) + 1), 2, 3) and s.h_intrs.visible
        assert np.asarray(s.h_ends.points).shape == (2 + 2 * MULTI_K, 3)
        stepped = np.flatnonzero(~tr.interpolated)
        for n in (stepped[0], stepped[len(stepped) // 2], stepped[-1]):
            s.g_time.value = float(tr.t[n])
            p = int(tr.primary[n])
            veh = np.asarray(s.h_vehicles.points, np.float64)      # viser keeps point clouds as float16
            np.testing.assert_allclose(veh[1:, :2], sc.to_scene(tr.intruder_xyz[n])[:, :2], atol=5e-3)
            assert s.h_ilabels[p].text == f"intruder {p} (primary)"
            assert f"**primary** intruder {p}" in s.g_status.content
            # the thick intruder track is the primary's, ending at its position
            pts = np.asarray(s.h_intr.points)
            np.testing.assert_allclose(pts[-1, 1], sc.to_scene(tr.intruder_xyz[n, p]), atol=1e-5)
            colours = np.asarray(s.h_vehicles.colors)
            assert tuple(colours[1 + p]) == sc.INTR_RGB
        other = next(k for k, i in s._labels.items() if i == 2)
        s.g_scenario.value = other
        assert s.current.index == 2 and np.asarray(s.h_vehicles.points).shape == (1 + MULTI_K, 3)
        deadline = time.monotonic() + 10
        names = set()
        while time.monotonic() < deadline and "/intruders/tracks" not in names:
            names |= {m.get("name") for m in tab.take()}
            time.sleep(0.1)
        assert {"/intruders/tracks", "/intruders/protected_zones"} <= names
    finally:
        tab.close()
        v.stop()


def test_log_tracks_writes_a_multi_intruder_log(tmp_path, capsys):
    from test_tracklog import _log_tracks_main

    main = _log_tracks_main()
    out = tmp_path / "m.mcap"
    assert main(["eval", "--generator", "multi", "--intruders", "3", "--count", "2", "--policy", "offset:30",
                 "--arch", "cpu", "--no-scene", "--out", str(out)]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["scenarios"] == 2
    log = read_log(out)
    assert [tr.n_intruders for tr in log.ordered()] == [3, 3]
    assert log.metadata["fe3lite.run"]["scenario_set"]["generator"] == "multi"
    for argv, phrase in ((["--intruders", "3"], "needs --generator multi"),
                         (["--generator", "multi", "--intruders", "0"], "n_intruders=0 is invalid"),
                         (["--generator", "multi", "--intruders", "2", "--obs-intruders", "-1"],
                          "obs_intruders=-1 is invalid")):
        assert main(["eval", *argv, "--count", "2", "--arch", "cpu", "--out", str(tmp_path / "x.mcap")]) == 2
        err = capsys.readouterr().err
        assert phrase in err and err.count("\n") == 1, err


def test_bench_log_runs_with_several_intruders(capsys):
    """Smoke test of the logging benchmark's entry point (a benchmark, so nothing is timed here)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_log", os.path.join(ROOT, "experiments", "bench_log.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    import torch

    threads = torch.get_num_threads()
    try:
        assert mod.main(["--counts", "3", "--repeats", "1", "--intruders", str(MULTI_K)]) == 0
    finally:
        torch.set_num_threads(threads)          # the benchmark pins torch to one thread
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["intruders"] == MULTI_K and out["results"][0]["scenarios"] == 3
    assert out["results"][0]["samples"] > 100 and out["results"][0]["messages"] > 0
