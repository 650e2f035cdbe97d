"""MVP resolver on hand-checkable geometries (turn direction, magnitude, mirroring, holding,
clamping, head-on conventions) and on a small paper set."""

import math

import pytest
import torch

import fe3lite
from baselines import make
from baselines.mvp import MVP, MVPConfig
from fe3lite import evalsets, rollout
from fe3lite.config import ConfigError
from fe3lite.layout import S


def _sim(params, config=None):
    sc = fe3lite.generate("paper", 1, seed=0, params=params)
    sim = fe3lite.Simulator(1, config)
    sim.reset(sc)
    return sim


def test_90deg_crossing_turns_right_by_the_hand_computed_angle():
    # Intruder from the right at 90 deg, both 20 m/s, meeting at the conflict point at t = 200 s.
    # Detection: t_in = (200 - t) - 152.4 / (20 sqrt 2) <= 180 s first holds at the decision
    # step t = 15 s: ownship at (0, -3700), intruder at (3700, 0), r = (3700, 3700),
    # v = (-20, -20), t_cpa = 185 s, d_cpa = 0 -> head-on rule, miss direction perpendicular to r.
    sim = _sim({"relative_heading_deg": [90.0, 90.0]})
    st = sim.state[0]
    assert float(st[S.time_s]) == pytest.approx(15.0)
    assert float(st[S.t_cpa_s]) == pytest.approx(185.0, abs=1e-3)
    r_m = 152.4 * 1.05                                     # resolution zone, margin 1.05
    dist = math.hypot(3700.0, 3700.0)
    erratum = math.cos(math.asin(r_m / dist) - math.asin(10.0 / dist))
    dv = (r_m / erratum - 10.0) / 185.0                    # 0.8113 m/s, towards the south-east (turn right)
    expected = math.degrees(math.atan2(dv / math.sqrt(2), 20.0 - dv / math.sqrt(2)))
    assert expected == pytest.approx(1.6914, abs=1e-3)

    mvp = MVP()
    offset, conflict = mvp.desired_offset_deg(sim)
    assert bool(conflict[0])
    assert float(offset[0]) == pytest.approx(expected, abs=1e-3)
    action = mvp(sim)
    assert int(action[0]) == 47                            # +2 deg, the next action outwards
    sim.step(action)
    assert float(sim.state[0, S.offset_deg]) == 2.0        # executed: 2 deg to the right


def test_left_encounter_is_the_mirror_image():
    sim = _sim({"relative_heading_deg": [90.0, 90.0], "side": "left"})
    mvp = MVP()
    offset, _ = mvp.desired_offset_deg(sim)
    assert float(offset[0]) == pytest.approx(-1.6914, abs=1e-3)   # world: a left turn
    action = mvp(sim)
    assert int(action[0]) == 47                            # route frame: the same +2 deg action
    sim.step(action)
    assert float(sim.state[0, S.offset_deg]) == -2.0       # the simulator mirrors it back


@pytest.mark.parametrize("crossing_offset_s, sign", [(-5.0, +1), (5.0, -1)])
def test_turn_direction_follows_the_miss_vector(crossing_offset_s, sign):
    # the intruder reaching the crossing first (offset < 0): the ownship passes behind it by
    # turning right; the ownship first (offset > 0): it turns left, away from the intruder
    sim = _sim({"relative_heading_deg": [90.0, 90.0], "crossing_time_offset_s": [crossing_offset_s] * 2})
    d_cpa = float(sim.state[0, S.d_cpa_m])
    assert d_cpa == pytest.approx(20.0 * 5.0 * math.cos(math.radians(45.0)), abs=0.01)  # 70.7 m
    offset, conflict = MVP().desired_offset_deg(sim)
    assert bool(conflict[0])
    # push the 70.7 m miss out to 160 m within t_cpa; about half the head-on angle
    assert sign * float(offset[0]) == pytest.approx(1.0, abs=0.1)
    assert int(MVP()(sim)[0]) == 45 + sign


def test_head_on_conventions():
    sim = _sim({"relative_heading_deg": [180.0, 180.0]})
    right, _ = MVP(MVPConfig(head_on_turn="right")).desired_offset_deg(sim)
    left, _ = MVP(MVPConfig(head_on_turn="left")).desired_offset_deg(sim)
    bluesky, _ = MVP(MVPConfig(head_on_turn="bluesky")).desired_offset_deg(sim)
    assert float(right[0]) > 1.0
    assert float(left[0]) == pytest.approx(-float(right[0]), abs=1e-9)
    # BlueSky's fixed perpendicular (r_y, -r_x) moves the ownship to the left of the line of sight
    assert float(bluesky[0]) == pytest.approx(float(left[0]), abs=1e-9)


def test_holds_the_current_offset_without_a_conflict_in_its_lookahead():
    sim = _sim({"relative_heading_deg": [90.0, 90.0]})
    mvp = MVP(MVPConfig(lookahead_s=60.0))                 # t_in is ~180 s: nothing to resolve yet
    offset, conflict = mvp.desired_offset_deg(sim)
    assert not bool(conflict[0]) and math.isnan(float(offset[0]))
    assert int(mvp(sim)[0]) == 45                          # before any step: fly the route
    sim.step(torch.tensor([52]))
    assert int(mvp(sim)[0]) == 52                          # afterwards: hold what was flown


def test_large_requests_are_clamped_to_45_deg():
    sim = _sim({"relative_heading_deg": [90.0, 90.0]})
    mvp = MVP(MVPConfig(margin=40.0))                      # a 6 km zone: ~100 deg requested
    offset, _ = mvp.desired_offset_deg(sim)
    assert float(offset[0]) > 45.0
    assert int(mvp(sim)[0]) == 90


def test_nearest_quantiser_stalls_inside_the_zone_outward_does_not():
    # 60 deg crossing, intruder 3 s early: after 46 and 47 the miss distance is still < R and
    # MVP asks for ~2.36 deg; "nearest" rounds that back to the 2 deg it flies (no change, the
    # conflict stays), "outward" takes the next step out
    sim = _sim({"relative_heading_deg": [60.0, 60.0], "crossing_time_offset_s": [-3.0, -3.0]})
    nearest, outward = MVP(MVPConfig(quantise="nearest")), MVP()
    for expected in (46, 47, 47):
        action = nearest(sim)
        assert int(action[0]) == expected
        sim.step(action)
    off, conflict = outward.desired_offset_deg(sim)
    assert bool(conflict[0]) and 2.0 < float(off[0]) < 2.5
    assert float(sim.state[0, S.d_cpa_m]) < 152.4
    assert int(nearest(sim)[0]) == 47
    assert int(outward(sim)[0]) == 48


def test_resolves_a_small_paper_set_without_nmac():
    es = evalsets.paper_validation(12)
    sim = fe3lite.Simulator(len(es))
    o = rollout.run(sim, es.scenarios, MVP())
    assert (o["resolved"] == 1).all() and (o["nmac"] == 0).all() and (o["los_after"] == 0).all()


def test_config_errors_name_the_field_and_allowed_values():
    with pytest.raises(ConfigError, match=r"MVPConfig.margin=0.5 .* >= 1"):
        MVPConfig(margin=0.5)
    with pytest.raises(ConfigError, match=r"MVPConfig.head_on_turn='up' .*'right', 'left', 'bluesky'"):
        MVPConfig(head_on_turn="up")
    with pytest.raises(ConfigError, match=r"MVPConfig.lookahead_s"):
        MVPConfig(lookahead_s=-1.0)
    with pytest.raises(ValueError, match=r"'foo=1' is invalid: .*margin"):
        make("mvp:foo=1")
    with pytest.raises(ValueError, match=r"unknown; available: none, mvp, exhaustive, optimal, shield, ddqn"):
        make("vo")
    assert make("mvp:margin=1.2,quantise=nearest,lookahead_s=90").config == MVPConfig(
        margin=1.2, quantise="nearest", lookahead_s=90.0)
