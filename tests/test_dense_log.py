"""Dense-mode MCAP logs: written by the simulator, opened by the viewer (files only)."""

import json
import os
import subprocess
import sys
import urllib.request

import numpy as np
import pytest

from viewer import dense as vd
from viewer.log import LogError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def dense_mcap(tmp_path_factory):
    path = tmp_path_factory.mktemp("dense") / "traffic.mcap"
    out = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "dense_traffic.py"), "--n", "300",
                          "--density", "3", "--resolver", "none", "--minutes", "4", "--log", str(path),
                          "--log-sample", "120", "--log-every", "2"],
                         capture_output=True, text=True, timeout=600, env={**os.environ, "FE3LITE_ARCH": "cpu"})
    assert out.returncode == 0, out.stderr[-2000:]
    record = json.loads(out.stdout.strip().splitlines()[-1])
    return path, record


def test_dense_log_has_sampled_tracks_with_conflict_states(dense_mcap):
    path, record = dense_mcap
    assert vd.is_dense_log(path)
    log = vd.read_dense_log(path)
    assert not log.truncated and len(log.slots) == 120 and len(log.t) == 121
    assert np.all(np.diff(log.t) == 2.0)
    assert log.x.shape == (121, 120) and set(np.unique(log.state)) <= {-1, 0, 1, 2}
    assert (log.state == 1).any()                      # the traffic had conflicts
    assert log.metrics[-1]["conflicts"] == record["metrics"]["conflicts"]
    assert log.metadata["n_aircraft"] == "300"
    seg, rgb = vd.trail_segments(log, len(log.t) - 1, 60.0)
    assert seg.shape[1:] == (2, 3) and len(seg) == len(rgb) > 0
    pts, prgb = vd.points_at(log, 10)
    assert len(pts) == int((log.state[10] >= 0).sum())


def test_viewer_lists_plots_and_serves_a_dense_log(dense_mcap, tmp_path):
    path, _ = dense_mcap
    run = lambda *a: subprocess.run([sys.executable, "-m", "viewer", str(path), *a], capture_output=True,  # noqa: E731
                                    text=True, timeout=600, cwd=ROOT)
    out = run("--list")
    assert out.returncode == 0 and "dense traffic, 121 frames" in out.stdout and "120 of 300 aircraft" in out.stdout
    png = tmp_path / "dense.png"
    out = run("--png", str(png))
    assert out.returncode == 0 and png.stat().st_size > 10_000
    v = vd.serve_dense(path, port=0)
    try:
        with urllib.request.urlopen(v.url, timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read().lower()
        v.draw(30.0)
        assert v.frame == 15 and v.h_points.visible
    finally:
        v.stop()


def test_pairwise_logs_are_not_taken_for_dense_ones_and_bad_files_are_refused(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert not vd.is_dense_log(empty)
    with pytest.raises(LogError, match="file is empty"):
        vd.read_dense_log(empty)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 40)
    assert not vd.is_dense_log(junk)
    with pytest.raises(LogError, match="not a dense-airspace log"):
        vd.read_dense_log(junk)


def test_dense_traffic_flies_a_checkpointed_policy(tmp_path):
    from rl.policy import build_qnet, save_checkpoint

    net = {"obs_dim": 10, "n_actions": 91, "hidden": [16, 16], "activation": "leaky_relu"}
    ck = tmp_path / "q.pt"
    save_checkpoint(ck, build_qnet(10, 91, (16, 16), "leaky_relu"), net)
    out = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "dense_traffic.py"), "--n", "200",
                          "--density", "4", "--resolver", "policy", "--checkpoint", str(ck), "--minutes", "1"],
                         capture_output=True, text=True, timeout=600, env={**os.environ, "FE3LITE_ARCH": "cpu"})
    assert out.returncode == 0, out.stderr[-2000:]
    m = json.loads(out.stdout.strip().splitlines()[-1])["metrics"]
    assert m["resolving_aircraft_steps"] > 0 and m["steps"] == 60
    bad = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "dense_traffic.py"), "--n", "0"],
                         capture_output=True, text=True, timeout=600)
    assert bad.returncode != 0 and "TrafficConfig.n_aircraft=0 is invalid" in bad.stderr
