"""TrackRecorder: the in-memory tracks are the samples the MCAP logger writes, and Fig 9's
tracks (rl.train.first_scenario_tracks) come from the same recording."""

import json
import os

import numpy as np
import pytest
from mcap.reader import make_reader

import fe3lite
from fe3lite import rollout, tracklog
from fe3lite.layout import Phase

from tracklog_helpers import PARAMS, SEED, mixed_policy


def _segments(path):
    """scenario -> its TrackSegment columns concatenated, as the file holds them."""
    out = {}
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(log_time_order=False):
            if ch.topic.endswith("/track"):
                d = json.loads(m.data)
                out.setdefault(d["scenario"], []).append(d)
    return {sid: {k: [v for d in sorted(segs, key=lambda d: d["segment"]) for v in d[k]]
                  for k in ("time_s", "own_x", "own_y", "intr_x", "intr_y", "offset_deg", "phase", "interpolated")}
            for sid, segs in out.items()}


def test_recorder_holds_the_samples_the_log_writes(tmp_path):
    scen = fe3lite.generate("paper", 4, seed=SEED, params=PARAMS)
    rec = tracklog.TrackRecorder()
    path = os.path.join(tmp_path, "t.mcap")
    with tracklog.TrackLogger(path, scenarios=scen, recorder=rec, flush_interval_s=0) as log:
        rollout.run(fe3lite.Simulator(3), scen, mixed_policy, flyout=True, on_event=log)
    written = _segments(path)
    assert rec.scenarios == sorted(written) == [0, 1, 2, 3]
    for sid, cols in written.items():
        tr, c = rec.tracks(sid), rec.samples(sid)
        assert len(tr["time_s"]) == len(cols["time_s"]) > 10
        for key in ("time_s", "own_x", "own_y", "intr_x", "intr_y", "offset_deg"):
            # the file keeps positions to the centimetre and times to the millisecond
            np.testing.assert_allclose(c[key], cols[key], rtol=0, atol=0.006, err_msg=f"{sid} {key}")
        np.testing.assert_array_equal(tr["own_xy"][:, 0], c["own_x"])
        assert [Phase.NAMES[p] for p in tr["phase"]] == cols["phase"]
        assert tr["interpolated"].tolist() == cols["interpolated"]
        assert tr["connected"].any() and not tr["connected"][tr["interpolated"]].any()
        np.testing.assert_allclose(tr["own_start"], tr["own_xy"][0], atol=1e-3)


def test_logger_without_a_path_records_only(tmp_path):
    scen = fe3lite.generate("paper", 2, seed=SEED, params=PARAMS)
    with tracklog.TrackLogger(None, scenarios=scen) as log:
        rollout.run(fe3lite.Simulator(2), scen, mixed_policy, flyout=True, on_event=log)
    assert log.recorder.scenarios == [0, 1] and not os.listdir(tmp_path)
    with pytest.raises(tracklog.TrackLogError, match="scenario 5 was not recorded"):
        log.recorder.tracks(5)
    with pytest.raises(tracklog.TrackLogError, match="recorder"):
        tracklog.TrackLogger(None, recorder={})


def test_fig9_tracks_are_the_recorded_tracks():
    from rl.config import TrainConfig
    from rl.train import first_scenario_tracks

    cfg = TrainConfig()
    val = fe3lite.generate("paper", 3, seed=SEED, params=PARAMS)
    tr = first_scenario_tracks(val, cfg, mixed_policy, "cpu")
    with tracklog.TrackLogger(None, scenarios=val.select([0])) as log:
        rollout.run(fe3lite.Simulator(1, cfg.sim), val.select([0]), mixed_policy, flyout=True, on_event=log)
    ref = log.recorder.tracks(0)
    assert set(tr) == set(ref)
    for k in ref:
        np.testing.assert_array_equal(tr[k], ref[k], err_msg=k)
