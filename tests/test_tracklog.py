"""Trajectory logs (fe3lite.tracklog): MCAP written by a short run, read with the mcap reader."""

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import Message, Metadata

import fe3lite
from fe3lite import foxglove_schemas as fs
from fe3lite import tracklog
from fe3lite.config import to_dict
from fe3lite.layout import Phase

from tracklog_helpers import ORIGIN, SEED, short_log

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return short_log(tmp_path_factory)


def _messages(path, log_time_order=True):
    with open(path, "rb") as f:
        r = make_reader(f)
        return [(s, c, m) for s, c, m in r.iter_messages(log_time_order=log_time_order)]


def _samples(msgs, i):
    """Scenario i's samples as dicts, from its TrackSegment messages (columns)."""
    out = []
    for _, c, m in msgs:
        if c.topic == f"/scenarios/{i:04d}/track":
            seg = json.loads(m.data)
            cols = {k: v for k, v in seg.items() if isinstance(v, list)}
            assert all(len(v) == seg["samples"] for v in cols.values())
            out += [{k: v[j] for k, v in cols.items()} for j in range(seg["samples"])]
    return out


def _validators():
    return {name: jsonschema.Draft202012Validator(schema) for name, schema in fs.SCHEMAS.items()}


def test_log_reads_back_with_the_official_reader(run):
    path, out, sim, scen = run
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        msgs = list(r.iter_messages())
    assert summary.statistics.message_count == len(msgs) > 50
    names = {s.name for s in summary.schemas.values()}
    assert names == set(fs.SCHEMAS)
    topics = {c.topic for c in summary.channels.values()}
    for i in range(len(scen)):
        for t in ("track", "events", "scene", "tf", "ownship/fix", "intruder/fix"):
            assert f"/scenarios/{i:04d}/{t}" in topics
    assert {"/run/scenarios", "/run/outcomes"} <= topics
    run_meta = meta["fe3lite.run"]
    assert run_meta["format"] == "fe3lite.tracklog" and run_meta["format_version"] == "3"
    assert run_meta["n_intruders"] == "1"
    assert json.loads(run_meta["sim_config"]) == json.loads(json.dumps(to_dict(sim.config)))   # tuples as lists
    assert run_meta["seed"] == str(SEED)
    assert json.loads(run_meta["scenario_set"])["params"]["distance_past_conflict_m"] == 1000.0
    versions = json.loads(run_meta["versions"])
    assert versions["taichi"] == "1.7.4" and "mcap" in versions and "torch" in versions
    assert json.loads(run_meta["user"]) == {"run": "test", "seed": SEED, "policy": "mixed_policy"}
    assert json.loads(run_meta["origin"]) == {"latitude_deg": 52.0, "longitude_deg": 4.5, "altitude_m": 10.0}
    # log times carry a real date: the logger's epoch (today), not 1970
    epoch = float(run_meta["log_epoch_unix_s"])
    assert abs(epoch - time.time()) < 3600 and min(m.log_time for _, _, m in msgs) >= epoch * 1e9


def test_every_message_conforms_to_the_schema_it_claims(run):
    path = run[0]
    validators = _validators()
    with open(path, "rb") as f:
        r = make_reader(f)
        registered = {s.name: json.loads(s.data) for s in r.get_summary().schemas.values()}
        checked = {}
        for schema, channel, msg in r.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            data = json.loads(msg.data)
            validators[schema.name].validate(data)   # raises with the failing field
            checked[schema.name] = checked.get(schema.name, 0) + 1
    assert registered == fs.SCHEMAS     # the file carries exactly the schemas we validate against
    assert set(checked) == set(fs.SCHEMAS) - {"fe3lite.IntruderSegment"}     # written with K > 1 only
    assert checked["foxglove.SceneUpdate"] >= 8 and checked["foxglove.LocationFix"] >= 16
    assert checked["fe3lite.TrackSegment"] >= 4 and checked["foxglove.FrameTransforms"] >= 8


def test_schemas_reject_what_foxglove_would_not_read():
    """Negative controls: the schemas are strict about required fields and types."""
    v = _validators()
    st = tracklog._stamp(1_500_000_000)
    ent = tracklog.entity("x", st, spheres=[tracklog.sphere(1, 2, 3, 10.0, (1, 0, 0, 1))])
    v["foxglove.SceneUpdate"].validate({"deletions": [], "entities": [ent]})
    broken = dict(ent)
    del broken["lines"]
    with pytest.raises(jsonschema.ValidationError, match="lines"):
        v["foxglove.SceneUpdate"].validate({"deletions": [], "entities": [broken]})
    bad_type = dict(ent, frame_locked="no")
    with pytest.raises(jsonschema.ValidationError):
        v["foxglove.SceneUpdate"].validate({"deletions": [], "entities": [bad_type]})
    with pytest.raises(jsonschema.ValidationError, match="nsec"):
        v["foxglove.SceneUpdate"].validate({"deletions": [], "entities": [dict(ent, timestamp={"sec": 1,
                                                                                              "nsec": 2e9})]})
    fix = {"timestamp": st, "frame_id": "ownship", "latitude": 1.0, "longitude": 2.0, "altitude": 3.0,
           "position_covariance": [0.0] * 9, "position_covariance_type": 0}
    v["foxglove.LocationFix"].validate(fix)
    with pytest.raises(jsonschema.ValidationError):
        v["foxglove.LocationFix"].validate(dict(fix, position_covariance=[0.0] * 3))
    with pytest.raises(jsonschema.ValidationError):
        v["foxglove.LocationFix"].validate(dict(fix, position_covariance_type=7))
    with pytest.raises(tracklog.TrackLogError, match="unknown primitive"):
        tracklog.entity("x", st, boxes=[])


def test_timestamps_are_monotone(run):
    path = run[0]
    # file order, per channel: every channel's log times never go back
    last = {}
    for schema, channel, msg in _messages(path, log_time_order=False):
        assert msg.log_time >= last.get(channel.topic, 0), channel.topic
        last[channel.topic] = msg.log_time
        assert msg.publish_time == msg.log_time
        data = json.loads(msg.data)
        stamp = data.get("timestamp")
        if stamp is not None:
            assert stamp["sec"] * 1_000_000_000 + stamp["nsec"] == msg.log_time
        for e in data.get("entities", []):
            assert e["timestamp"]["sec"] * 1_000_000_000 + e["timestamp"]["nsec"] == msg.log_time
    # the reader's log-time order is monotone, and the second batch starts after the first ended
    times = [m.log_time for _, _, m in _messages(path)]
    assert times == sorted(times)
    infos = [json.loads(m.data) for _, c, m in _messages(path) if c.topic == "/run/scenarios"]
    assert [i["batch"] for i in infos] == [0, 0, 0, 1]
    batch0_end = max(m.log_time for _, c, m in _messages(path) if c.topic in
                     {f"/scenarios/{k:04d}/tf" for k in range(3)})
    run_meta = {m.name: m.metadata for m in make_reader(open(path, "rb")).iter_metadata()}["fe3lite.run"]
    assert (float(run_meta["log_epoch_unix_s"]) + infos[3]["time_base_s"]) * 1e9 > batch0_end


def test_log_content_matches_the_simulator(run):
    path, out, sim, scen = run
    msgs = _messages(path)
    outcomes = {json.loads(m.data)["scenario"]: json.loads(m.data) for _, c, m in msgs if c.topic == "/run/outcomes"}
    assert sorted(outcomes) == [0, 1, 2, 3]
    dt = sim.config.decision_dt_s
    for i in range(4):
        o = outcomes[i]
        want = "nmac" if out["nmac"][i] else "resolved" if out["resolved"][i] else "truncated"
        assert o["outcome"] == want
        holds_route = (i % 3) % 2 == 0          # batch rows 0 and 2 hold the route, row 1 turns 30 deg
        assert want == ("nmac" if holds_route else "resolved")
        assert o["extra_energy_j"] == pytest.approx(out["extra_energy_j"][i], rel=1e-6)
        assert o["steps"] == out["steps"][i]
        samples = _samples(msgs, i)
        t = np.array([s["time_s"] for s in samples])
        # one sample per decision step; an NMAC or the arrival may end a step early
        steps = np.diff(t)
        assert t[0] == 0.0 and np.all(steps > 0) and np.all(steps <= dt + 1e-4)
        assert np.mean(np.isclose(steps, dt)) > 0.97
        first = samples[0]
        row = scen.table[i]
        assert (first["own_x"], first["own_y"]) == pytest.approx((row[0], row[1]), abs=1e-3)
        assert (first["intr_x"], first["intr_y"]) == pytest.approx((row[6], row[7]), abs=1e-2)
        interp = [s for s in samples if s["interpolated"]]
        assert interp and all(s["phase"] == "APPROACH" and abs(s["own_x"]) < 1e-3 for s in interp)
        conn = samples[len(interp)]
        assert conn["phase"] == "CONNECTED" and not conn["interpolated"]
        assert conn["time_s"] == pytest.approx(out["connect_time_s"][i])
        assert conn["time_to_conflict_s"] < sim.config.lookahead_s
        assert all(s["time_to_conflict_s"] == sim.config.lookahead_s for s in interp)
        assert samples[-1]["dist_to_dest_m"] < 25.0      # flown out to the destination
        actions = {s["action"] for s in samples if s["phase"] in ("CONNECTED", "ENDED") and s["action"] >= 0}
        assert actions == {45 if holds_route else 75}
        events = [json.loads(m.data)["event"] for _, c, m in msgs if c.topic == f"/scenarios/{i:04d}/events"]
        assert events[0] == "connected" and want in events and events[-1] == "arrived"
        fixes = [json.loads(m.data) for _, c, m in msgs if c.topic == f"/scenarios/{i:04d}/ownship/fix"]
        lat, lon, alt = tracklog.enu_to_geodetic(row[0], row[1], row[5], ORIGIN)
        assert (fixes[0]["latitude"], fixes[0]["longitude"]) == pytest.approx((float(lat), float(lon)), abs=1e-8)
        assert fixes[0]["altitude"] == pytest.approx(ORIGIN[2] + row[5], abs=1e-3)
    assert Phase.NAMES[Phase.CONNECTED] == "CONNECTED"


def test_geodetic_origin_is_honoured():
    origin = (37.4152, -122.0647, 5.0)
    lat, lon, alt = tracklog.enu_to_geodetic([0.0, 1000.0, 0.0], [0.0, 0.0, 1000.0], [0.0, 0.0, 100.0], origin)
    assert (lat[0], lon[0], alt[0]) == (origin[0], origin[1], 5.0)

    def haversine(la1, lo1, la2, lo2, r=6371008.8):
        p1, p2 = math.radians(la1), math.radians(la2)
        a = (math.sin((p2 - p1) / 2) ** 2
             + math.cos(p1) * math.cos(p2) * math.sin(math.radians(lo2 - lo1) / 2) ** 2)
        return 2 * r * math.asin(math.sqrt(a))

    for k in (1, 2):
        assert haversine(lat[0], lon[0], lat[k], lon[k]) == pytest.approx(1000.0, abs=5.0)
    assert lat[1] == origin[0] and lon[1] > origin[1]       # east: same latitude, larger longitude
    assert lon[2] == origin[1] and lat[2] > origin[0]       # north
    assert alt[2] == 105.0
    with pytest.raises(tracklog.TrackLogError, match="origin"):
        tracklog.check_origin((95.0, 0.0))
    with pytest.raises(tracklog.TrackLogError, match="origin"):
        tracklog.check_origin("37,-122")


def test_heading_orientation_points_the_arrow_along_the_course():
    def rotate_x(q):   # image of +x under quaternion q (z-rotation only)
        yaw = 2 * math.atan2(q["z"], q["w"])
        return math.cos(yaw), math.sin(yaw)

    for hdg, want in ((0.0, (0.0, 1.0)), (90.0, (1.0, 0.0)), (225.0, (-math.sqrt(0.5), -math.sqrt(0.5)))):
        assert rotate_x(tracklog._yaw_quat(hdg)) == pytest.approx(want, abs=1e-9)
    assert fe3lite.units.heading_deg(1.0, 0.0) == pytest.approx(90.0)


def test_bad_arguments_are_refused_by_name(tmp_path):
    with pytest.raises(tracklog.TrackLogError, match="metadata must be JSON"):
        tracklog.TrackLogger(tmp_path / "a.mcap", metadata={"x": object()})
    with pytest.raises(tracklog.TrackLogError, match="max_scenarios"):
        tracklog.TrackLogger(tmp_path / "b.mcap", max_scenarios=-1)
    with pytest.raises(tracklog.TrackLogError, match="log_epoch_unix_s"):
        tracklog.TrackLogger(tmp_path / "c.mcap", log_epoch_unix_s=float("nan"))
    sim = fe3lite.Simulator(2)
    with tracklog.TrackLogger(tmp_path / "d.mcap") as log:
        with pytest.raises(tracklog.TrackLogError, match="event kind 'jump'"):
            log("jump", sim, 2)
        with pytest.raises(tracklog.TrackLogError, match="before any 'reset'"):
            log("step", sim, 2)
    with pytest.raises(tracklog.TrackLogError, match="closed"):
        log("reset", sim, 2)


def test_max_scenarios_first_index_and_raw_only(tmp_path):
    from tracklog_helpers import PARAMS, mixed_policy

    scen = fe3lite.generate("paper", 3, seed=1, params=PARAMS)
    sim = fe3lite.Simulator(2)        # the second batch is not logged at all
    path = tmp_path / "sel.mcap"
    tracklog.log_rollout(sim, scen, mixed_policy, path, origin=(0.0, 0.0), max_scenarios=2, first_index=10,
                         scene=False, location=False)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.topic for c in summary.channels.values()}
    assert topics == {"/run/scenarios", "/run/outcomes", "/scenarios/0010/track", "/scenarios/0010/events",
                      "/scenarios/0011/track", "/scenarios/0011/events"}
    infos = [json.loads(m.data) for _, c, m in _messages(path) if c.topic == "/run/scenarios"]
    assert [i["scenario"] for i in infos] == [10, 11]
    assert infos[1]["relative_heading_deg"] == pytest.approx(scen.labels["relative_heading_deg"][1])


_KILLED_WRITER = textwrap.dedent("""
    import sys, time, torch
    import fe3lite
    from fe3lite import rollout, tracklog
    fe3lite.runtime.init("cpu")
    torch.set_num_threads(1)
    scen = fe3lite.generate("paper", 40, seed=3, params={"side": "both", "distance_past_conflict_m": 1000.0})
    sim = fe3lite.Simulator(2)
    log = tracklog.TrackLogger(sys.argv[1], metadata={"run": "killed"}, flush_interval_s=0.0)
    batches = [0]
    def hook(kind, s, rows):
        log(kind, s, rows)
        if kind == "end":
            batches[0] += 1
            print("BATCH", batches[0], flush=True)
        time.sleep(0.002)
    policy = lambda s: torch.full((s.batch_size,), 75, dtype=torch.int64)
    rollout.run(sim, scen, policy, flyout=True, on_event=hook)
    log.close()
    print("FINISHED", flush=True)
""")


def test_a_killed_writer_leaves_a_readable_prefix(tmp_path):
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, FE3LITE_ARCH="cpu", PYTHONPATH=ROOT)
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=env, cwd=ROOT)
    try:
        deadline = time.monotonic() + 60
        seen = 0
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if line.startswith("BATCH"):
                seen = int(line.split()[1])
                if seen >= 2:
                    break
            if not line and proc.poll() is not None:
                break
        assert seen >= 2, "the writer did not finish two batches in time"
        time.sleep(0.3)                       # let it get into the middle of batch 3
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    # the official streaming reader yields every complete chunk, then stops at the cut
    records, error = [], None
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f).records:
                records.append(rec)
        except Exception as e:  # noqa: BLE001 - whatever the cut-off record raises
            error = e
    assert error is not None, "a killed writer cannot have written the footer"
    assert any(isinstance(r, Metadata) and r.name == "fe3lite.run" for r in records)
    msgs = [r for r in records if isinstance(r, Message)]
    assert len(msgs) > 100
    for m in msgs:
        json.loads(m.data)                    # every message that came back is whole
    # the viewer's reader shows the prefix and says the file is truncated
    from viewer.log import read_log

    log = read_log(path)
    assert log.truncated and log.warnings
    finished = [tr for tr in log.ordered() if tr.outcome is not None]
    assert len(finished) >= 4 and all(tr.outcome_name == "resolved" for tr in finished)
    assert len(log.scenarios) < 40


def _log_tracks_main():
    import importlib.util

    spec = importlib.util.spec_from_file_location("log_tracks", os.path.join(ROOT, "experiments", "log_tracks.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def test_live_entry_point_writes_the_chosen_scenario(tmp_path, capsys):
    main = _log_tracks_main()
    out = tmp_path / "live.mcap"
    assert main(["live", "--policy", "offset:30", "--count", "4", "--scenario-index", "2", "--realtime", "0",
                 "--arch", "cpu", "--out", str(out)]) == 0
    assert "python -m viewer" in capsys.readouterr().out
    from viewer.log import read_log

    log = read_log(out)
    assert list(log.scenarios) == [2] and not log.truncated
    assert log.scenarios[2].outcome_name == "resolved"
    assert main(["live", "--count", "4", "--scenario-index", "9", "--arch", "cpu",
                 "--out", str(tmp_path / "x.mcap")]) == 2
    assert "out of range" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="offset:x"):
        main(["eval", "--policy", "offset:x", "--count", "2", "--arch", "cpu", "--out", str(tmp_path / "y.mcap")])


def test_playback_transforms_reproduce_the_tracks_by_interpolation(run):
    """Foxglove moves the vehicles by interpolating the /tf transforms linearly: the few samples
    kept must give every logged sample's position back to within a metre."""
    path = run[0]
    msgs = _messages(path)
    for i in range(4):
        samples = _samples(msgs, i)
        t = np.array([s["time_s"] for s in samples])
        tf = [json.loads(m.data)["transforms"] for _, c, m in msgs if c.topic == f"/scenarios/{i:04d}/tf"]
        assert 2 <= len(tf) < len(samples) / 3           # far fewer than one per sample
        t_tf = np.array([(x[0]["timestamp"]["sec"] * 1e9 + x[0]["timestamp"]["nsec"]) for x in tf])
        t_tf = (t_tf - t_tf[0]) / 1e9 + t[0]
        for j, who in enumerate(("own", "intr")):
            assert tf[0][j]["child_frame_id"] == f"s{i:04d}/{'ownship' if j == 0 else 'intruder'}"
            for axis in ("x", "y"):
                key = {"x": f"{who}_x", "y": f"{who}_y"}[axis]
                want = np.array([s[key] for s in samples])
                got = np.interp(t, t_tf, [x[j]["translation"][axis] for x in tf])
                assert np.max(np.abs(got - want)) < 1.0, (i, who, axis)
