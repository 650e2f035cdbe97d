"""Conflict detection (docs/spec.md §3) on geometries that can be checked by hand, for the Taichi
detector (fe3lite.detect) and its NumPy twin (fe3lite.reference.detect_np) alike."""

import math

import numpy as np
import pytest
import torch

import fe3lite
from fe3lite.layout import Phase, S
from fe3lite.reference import detect_np

R = fe3lite.units.NMAC_RADIUS_M        # 152.4 m
H = fe3lite.units.NMAC_HEIGHT_M        # 30.48 m


def run_taichi(op, ov, ip, iv, **kw):
    t = lambda x: torch.tensor([x], dtype=torch.float32)  # noqa: E731
    vert = {k: t(kw.pop(k)) for k in ("own_alt", "intruder_alt", "own_vs", "intruder_vs") if k in kw}
    out = fe3lite.detect(t(op), t(ov), t(ip), t(iv), **kw, **vert)
    return {k: (bool(v[0]) if k == "in_conflict" else float(v[0])) for k, v in out.items()}


def run_numpy(op, ov, ip, iv, **kw):
    vert = {k: np.array([kw.pop(k)]) for k in ("own_alt", "intruder_alt", "own_vs", "intruder_vs") if k in kw}
    out = detect_np(np.array([op]), np.array([ov]), np.array([ip]), np.array([iv]), **kw, **vert)
    return {k: (bool(v[0]) if k == "in_conflict" else float(v[0])) for k, v in out.items()}


IMPLEMENTATIONS = {"taichi": run_taichi, "numpy": run_numpy}
KW = dict(radius_m=R, lookahead_s=180.0, broadcast_range_m=6000.0, vertical_m=H)


@pytest.fixture(params=sorted(IMPLEMENTATIONS))
def detect(request):
    return lambda *a, **kw: IMPLEMENTATIONS[request.param](*a, **{**KW, **kw})


def approx(x, tol=1e-3):
    return pytest.approx(x, abs=tol)


def test_head_on(detect):
    d = detect((0, 0), (0, 20), (0, 4000), (0, -20))
    assert d["t_cpa"] == approx(100.0) and d["d_cpa"] == approx(0.0, 1e-2)
    assert d["t_in"] == approx(100.0 - R / 40.0) and d["t_out"] == approx(100.0 + R / 40.0)
    assert d["in_conflict"]
    # the same encounter beyond the look-ahead: t_in = 96.19 s > 90 s
    assert not detect((0, 0), (0, 20), (0, 4000), (0, -20), lookahead_s=90.0)["in_conflict"]


def test_ninety_degree_crossing(detect):
    d = detect((0, -2000), (0, 20), (-2000, 0), (20, 0))
    assert d["t_cpa"] == approx(100.0) and d["d_cpa"] == approx(0.0, 1e-2)
    assert d["t_in"] == approx(100.0 - R / math.sqrt(800.0)) and d["in_conflict"]
    # intruder 100 m further north: closest approach 50*sqrt(2) m at t = 102.5 s
    d = detect((0, -2000), (0, 20), (-2000, 100), (20, 0))
    assert d["t_cpa"] == approx(102.5) and d["d_cpa"] == approx(50 * math.sqrt(2), 1e-2)
    assert d["t_in"] == approx(102.5 - math.sqrt(R * R - 5000.0) / math.sqrt(800.0)) and d["in_conflict"]
    # 250 m further north: misses the NMAC circle (d_cpa = 125 sqrt 2 = 176.8 m > R)
    d = detect((0, -2000), (0, 20), (-2000, 250), (20, 0))
    assert d["d_cpa"] == approx(125 * math.sqrt(2), 1e-2)
    assert not d["in_conflict"] and d["t_in"] == math.inf and d["t_out"] == -math.inf


def test_diverging(detect):
    # intruder ahead and faster on the same track: the closest point was 100 s ago
    d = detect((0, 0), (0, 20), (0, 1000), (0, 30))
    assert d["t_cpa"] == approx(-100.0) and d["d_cpa"] == approx(0.0, 1e-2)
    assert d["t_out"] == approx(-100.0 + R / 10.0) and d["t_out"] < 0
    assert not d["in_conflict"]


def test_parallel_tracks(detect):
    # same velocity, 500 m abreast: never closer, never in conflict
    d = detect((0, 0), (0, 20), (500, 0), (0, 20))
    assert d["t_cpa"] == 0.0 and d["d_cpa"] == approx(500.0)
    assert not d["in_conflict"] and d["t_in"] == math.inf
    # overtaking on a parallel track 100 m to the side: CPA abeam after 100 s
    d = detect((0, 0), (0, 20), (100, 1000), (0, 10))
    assert d["t_cpa"] == approx(100.0) and d["d_cpa"] == approx(100.0, 1e-2)
    assert d["t_in"] == approx(100.0 - math.sqrt(R * R - 1e4) / 10.0) and d["in_conflict"]


def test_zero_relative_velocity(detect):
    # non-converging: outside the NMAC circle it stays outside ...
    d = detect((0, 0), (0, 0), (1000, 0), (0, 0))
    assert d["t_cpa"] == 0.0 and d["d_cpa"] == approx(1000.0) and not d["in_conflict"]
    # ... and inside it stays inside (an NMAC already in progress, for ever)
    d = detect((0, 0), (3, 4), (100, 0), (3, 4))
    assert d["d_cpa"] == approx(100.0) and d["t_in"] == -math.inf and d["t_out"] == math.inf
    assert d["in_conflict"]


def test_vertical_separation(detect):
    head_on = ((0, 0), (0, 20), (0, 4000), (0, -20))
    # level flight: overlapping when |dz| < H, for ever; separated when |dz| >= H, for ever
    assert detect(*head_on, own_alt=100.0, intruder_alt=100.0 + H - 0.5)["in_conflict"]
    d = detect(*head_on, own_alt=0.0, intruder_alt=H)
    assert not d["in_conflict"] and d["t_in"] == math.inf
    d = detect(*head_on, own_alt=100.0, intruder_alt=100.0 - 200.0)
    assert not d["in_conflict"]
    # intruder 100 m above, descending at 1 m/s: vertical overlap during [69.5, 130.5] s contains
    # the horizontal window [96.2, 103.8] s
    d = detect(*head_on, own_alt=100.0, intruder_alt=200.0, intruder_vs=-1.0)
    assert d["in_conflict"] and d["t_in"] == approx(100.0 - R / 40.0)
    # descending at 0.5 m/s: it reaches the ownship's level only after 139 s, too late
    d = detect(*head_on, own_alt=100.0, intruder_alt=200.0, intruder_vs=-0.5)
    assert not d["in_conflict"] and d["t_in"] == approx((100.0 - H) / 0.5, 1e-2)


def test_broadcast_range(detect):
    # head-on from 7000 m: t_in = 171.2 s is within the look-ahead, but the intruder is out of range
    far = ((0, 0), (0, 20), (0, 7000), (0, -20))
    assert not detect(*far)["in_conflict"]
    assert detect(*far, broadcast_range_m=7000.0)["in_conflict"]
    assert detect(*far, broadcast_range_m=math.inf)["t_in"] == approx(175.0 - R / 40.0)


def test_simulator_connects_at_first_detection():
    """A head-on pair is connected at the first decision step with range <= 6000 m (here the
    range, not the look-ahead, is the binding condition), and the detection columns are those of
    the public detector."""
    table = fe3lite.generate("paper", 1, seed=0, params={"relative_heading_deg": [180.0, 180.0]}).table
    sim = fe3lite.Simulator(1)
    sim.reset(table)
    assert sim.flags[0, 0] == Phase.CONNECTED
    # closing at 40 m/s from 8000 m: range 6000 m after 50 s
    assert float(sim.state[0, S.connect_time_s]) == pytest.approx(50.0, abs=1e-4)
    assert float(sim.state[0, S.range_m]) == pytest.approx(6000.0, abs=0.05)
    st = sim.state
    d = fe3lite.detect(st[:, [S.own_x, S.own_y]].contiguous(), (20 * st[:, [S.own_hx, S.own_hy]]).contiguous(),
                       st[:, [S.intr_x, S.intr_y]].contiguous(), (20 * st[:, [S.intr_hx, S.intr_hy]]).contiguous(),
                       radius_m=R, lookahead_s=180.0, broadcast_range_m=6000.0 + 0.05)
    assert bool(d["in_conflict"][0])
    for k, col in (("t_cpa", S.t_cpa_s), ("d_cpa", S.d_cpa_m), ("t_in", S.t_in_s), ("t_out", S.t_out_s)):
        assert float(d[k][0]) == pytest.approx(float(st[0, col]), abs=1e-3)


def test_fe3lite_detect_stays_the_function_after_its_module_is_imported():
    """``fe3lite.detect`` is the function even once a resolver imported the detection module."""
    import fe3lite.detection
    import baselines.mvp  # noqa: F401  (imports the detection module)

    assert fe3lite.detect is fe3lite.detection.detect and callable(fe3lite.detect)
