"""Simulator behaviour a user relies on: the paper geometry, heading rate limit, mirroring,
masked reset, batch-size independence, termination, reward and fly-out."""

import numpy as np
import pytest
import torch
from simcheck import VARIED, random_connected

import fe3lite
from fe3lite import reference as ref
from fe3lite.layout import OBS, F, O, Phase, S
from fe3lite.params import OFFSET_TABLE, pack

HOLD = 45          # action index of offset 0: hold the original route


def hold(sim):
    return torch.full((sim.batch_size,), HOLD, dtype=torch.int64)


def angle_between(ax, ay, bx, by):
    return np.degrees(np.arctan2(np.abs(ax * by - ay * bx), ax * bx + ay * by))


# ------------------------------------------------------------------ paper default ----
def test_paper_default_geometry_and_connection():
    """docs/spec.md §1: both reach the conflict point at t = 200 s (d_cpa = 0); the agent connects at the
    first decision step with range <= 6000 m and t_in <= 180 s."""
    n = 24
    scen = fe3lite.generate("paper", n, seed=0)
    tab = scen.table
    c = fe3lite.SCENARIO.idx
    rh = scen.labels["relative_heading_deg"]
    assert (rh >= 20).all() and (rh <= 160).all() and (scen.labels["side"] == 1).all()
    for v in ("own", "intr"):
        start = tab[:, [getattr(c, f"{v}_x0"), getattr(c, f"{v}_y0")]]
        dest = tab[:, [getattr(c, f"{v}_xd"), getattr(c, f"{v}_yd")]]
        cp = tab[:, [c.cp_x, c.cp_y]]
        np.testing.assert_allclose(np.linalg.norm(start - cp, axis=1) / tab[:, getattr(c, f"{v}_airspeed")], 200.0)
        np.testing.assert_allclose(np.linalg.norm(dest - cp, axis=1), 4000.0)
    np.testing.assert_array_equal(tab[:, [c.own_x0, c.own_y0, c.own_xd, c.own_yd]], [[0, -4000, 0, 4000]] * n)
    np.testing.assert_allclose(tab[:, [c.own_alt, c.intr_alt]], 121.92)
    # intruder from the right, course -dpsi
    course = np.degrees(np.arctan2(tab[:, c.intr_xd] - tab[:, c.intr_x0], tab[:, c.intr_yd] - tab[:, c.intr_y0]))
    np.testing.assert_allclose(np.remainder(course, 360), np.remainder(-rh, 360), atol=1e-9)
    # original routes collide: d_cpa = 0 at t_cpa = 200 s from the start
    u_o = np.array([0.0, 20.0])
    u_i = 20.0 * (tab[:, [c.intr_xd, c.intr_yd]] - tab[:, [c.intr_x0, c.intr_y0]]) / 8000.0
    at0 = ref.detect_np(tab[:, [c.own_x0, c.own_y0]], np.broadcast_to(u_o, (n, 2)), tab[:, [c.intr_x0, c.intr_y0]],
                        u_i, radius_m=152.4, lookahead_s=180.0)
    np.testing.assert_allclose(at0["t_cpa"], 200.0, atol=1e-9)
    np.testing.assert_allclose(at0["d_cpa"], 0.0, atol=1e-8)
    sim = fe3lite.Simulator(n)
    sim.reset(scen)
    st = sim.state.double().numpy()
    assert (sim.phase == Phase.CONNECTED).all() and (st[:, S.mirror] == 1).all()
    t_c = st[:, S.connect_time_s]
    assert (st[:, S.range_m] <= 6000.0).all() and (st[:, S.t_in_s] <= 180.0).all()
    # (float32 positions after tens of seconds of 2 m substeps: a few cm, i.e. a few ms at 40 m/s)
    np.testing.assert_allclose(t_c + st[:, S.t_cpa_s], 200.0, atol=5e-3)
    np.testing.assert_allclose(st[:, S.d_cpa_m], 0.0, atol=0.05)
    np.testing.assert_array_equal(t_c, np.round(t_c))      # detection runs at the decision rate
    # the step before, the conflict was not yet detected (out of range or beyond the look-ahead)
    before = ref.detect_np(tab[:, [c.own_x0, c.own_y0]] + (t_c[:, None] - 1) * u_o, np.broadcast_to(u_o, (n, 2)),
                           tab[:, [c.intr_x0, c.intr_y0]] + (t_c[:, None] - 1) * u_i, u_i, radius_m=152.4,
                           lookahead_s=180.0, broadcast_range_m=6000.0)
    assert not before["in_conflict"].any()
    assert set(np.where(st[:, S.range_m] > 5950, "range", "lookahead")) == {"range", "lookahead"}
    # observation (Table 2), by hand: route frame = world frame here, conflict point at the origin
    d = 20.0 * (200.0 - t_c)
    th = np.radians(rh)
    want = np.stack([t_c, st[:, S.time_to_conflict_s], 0 * t_c, -d, 0 * t_c, 0 * t_c, d * np.sin(th),
                     d * (1 - np.cos(th)), -20 * np.sin(th), 20 * (np.cos(th) - 1)], axis=1)
    np.testing.assert_allclose(sim.obs.double().numpy(), ref.scale_observation(want), atol=3e-5)
    assert OBS.names[O.rel_x] == "rel_x"


# ------------------------------------------------------------------ heading ----------
@pytest.mark.parametrize("rate", [150.0, 60.0])
def test_heading_rate_limit_per_substep(rate):
    """With one substep per decision step, the heading turns by at most rate * dt per substep, by
    exactly that much towards a command further away, along the shorter way, and snaps onto a
    command within reach."""
    cfg = fe3lite.SimConfig(decision_dt_s=0.1, substep_dt_s=0.1, max_heading_rate_deg_s=rate)
    b = 64
    sim = fe3lite.Simulator(b, cfg)
    rng = random_connected(sim, seed=5)
    prm = pack(cfg)
    limit = rate * 0.1
    st = sim.state.double().numpy()
    action = rng.integers(0, 91, b)
    cmd = np.zeros((b, 2))
    for i in range(b):
        u = st[i, [S.route_ux, S.route_uy]]
        k = action[i]
        cmd[i] = ref.wind_heading(ref.rotate(u, prm[OFFSET_TABLE + 2 * k], prm[OFFSET_TABLE + 2 * k + 1]
                                             * st[i, S.mirror]), st[i, [S.wind_x, S.wind_y]], st[i, S.own_airspeed])
    sim.step(torch.from_numpy(action))
    new = sim.state.double().numpy()
    turned = angle_between(st[:, S.own_hx], st[:, S.own_hy], new[:, S.own_hx], new[:, S.own_hy])
    before = angle_between(st[:, S.own_hx], st[:, S.own_hy], cmd[:, 0], cmd[:, 1])
    after = angle_between(new[:, S.own_hx], new[:, S.own_hy], cmd[:, 0], cmd[:, 1])
    far = before > limit
    assert far.sum() > b // 2 and (~far).sum() > 0
    assert (turned <= limit + 1e-3).all()
    np.testing.assert_allclose(turned[far], limit, atol=1e-3)
    np.testing.assert_allclose(after[far], before[far] - limit, atol=2e-3)      # towards, the short way
    np.testing.assert_allclose(after[~far], 0.0, atol=1e-3)
    np.testing.assert_allclose(np.hypot(new[:, S.own_hx], new[:, S.own_hy]), 1.0, atol=1e-6)


def test_full_reversal_takes_six_substeps_at_150_deg_s():
    """Commanded from -45 to +45 deg, the default vehicle needs 90/15 = 6 substeps."""
    cfg = fe3lite.SimConfig(decision_dt_s=0.1, substep_dt_s=0.1)
    sim = fe3lite.Simulator(1, cfg)
    sim.reset(fe3lite.generate("paper", 1, seed=1, params={"relative_heading_deg": [90, 90]}))
    course = lambda: float(fe3lite.units.heading_deg(sim.state[0, S.own_hx], sim.state[0, S.own_hy]))  # noqa
    for _ in range(4):
        sim.step(torch.tensor([0]))
    assert course() == pytest.approx(360.0 - 45.0, abs=1e-3)
    seen = []
    for _ in range(7):
        sim.step(torch.tensor([90]))
        seen.append((course() + 180.0) % 360.0 - 180.0)
    np.testing.assert_allclose(seen, [-30, -15, 0, 15, 30, 45, 45], atol=1e-3)


# ------------------------------------------------------------------ mirroring --------
def test_left_encounters_mirror_right_ones_bit_for_bit():
    b = 24
    kw = {k: v for k, v in VARIED.items() if k != "side"}
    right = fe3lite.generate("paper", b, seed=8, params={**kw, "side": "right"})
    left = fe3lite.generate("paper", b, seed=8, params={**kw, "side": "left"})
    xs = [S.own_x0, S.own_xd, S.intr_x0, S.intr_xd, S.wind_x, S.cp_x]
    np.testing.assert_array_equal(left.table[:, xs], -right.table[:, xs])
    sr, sl = fe3lite.Simulator(b), fe3lite.Simulator(b)
    sr.reset(right)
    sl.reset(left)
    assert (sr.state[:, S.mirror] == 1).all() and (sl.state[:, S.mirror] == -1).all()
    mirrored = [S.own_x, S.own_x_lo, S.own_hx, S.intr_x, S.intr_x_lo, S.intr_hx, S.route_ux, S.offset_deg,
                S.mirror] + xs

    def assert_mirror():
        a, m = sr.state.clone(), sl.state.clone()
        m[:, mirrored] = -m[:, mirrored]
        assert torch.equal(a, m)
        assert torch.equal(sr.obs, sl.obs)
        assert torch.equal(sr.flags, sl.flags)

    assert_mirror()
    g = torch.Generator().manual_seed(3)
    rewards = []
    while sr.connected.any():
        a = torch.randint(0, 91, (b,), generator=g)
        sr.step(a)
        sl.step(a)
        assert_mirror()
        rewards.append(sr.reward.clone())
    assert len(rewards) > 20 and sr.flags[:, F.resolved].sum() > 0
    sr.flyout()
    sl.flyout()
    assert_mirror()
    # the agent commanded the same offsets; the left vehicles turned the other way
    assert torch.equal(sl.state[:, S.offset_deg], -sr.state[:, S.offset_deg])


# ------------------------------------------------------------------ batching ---------
def test_masked_reset_touches_only_masked_rows():
    b = 8
    sim = fe3lite.Simulator(b)
    sim.reset(fe3lite.generate("paper", b, seed=1))
    for _ in range(5):
        sim.step(torch.arange(b) * 10)
    before = sim.snapshot()
    fresh_set = fe3lite.generate("paper", b, seed=2)
    mask = torch.zeros(b, dtype=torch.bool)
    mask[[1, 4]] = True
    sim.reset(fresh_set, mask)
    keep = ~mask
    for k in ("state", "flags", "obs"):
        assert torch.equal(getattr(sim, k)[keep], before[k][keep]), k
    fresh = fe3lite.Simulator(b)
    fresh.reset(fresh_set)
    assert torch.equal(sim.state[mask], fresh.state[mask]) and torch.equal(sim.obs[mask], fresh.obs[mask])
    # decisions_total counts across episodes: it survives the reset
    assert (sim.flags[mask, F.decisions_total] == 5).all() and (sim.flags[mask, F.steps] == 0).all()
    fl = sim.flags[mask].clone()
    fl[:, F.decisions_total] = 0
    assert torch.equal(fl, fresh.flags[mask])


def test_results_do_not_depend_on_batch_size():
    """Same seed, same actions: a scenario evolves bit for bit the same alone or among 64."""
    big = fe3lite.Simulator(64)
    big.reset(fe3lite.generate("paper", 64, seed=21, params=VARIED))
    rows = [0, 17, 63]
    small = []
    for j in rows:
        s = fe3lite.Simulator(1)
        s.reset(fe3lite.generate("paper", 1, seed=21, params=VARIED, first_index=j))
        small.append(s)
    g = torch.Generator().manual_seed(4)
    for _ in range(12):
        a = torch.randint(0, 91, (64,), generator=g)
        big.step(a)
        for j, s in zip(rows, small):
            s.step(a[j:j + 1].clone())
    for j, s in zip(rows, small):
        assert torch.equal(s.state[0], big.state[j]) and torch.equal(s.flags[0], big.flags[j])
        assert torch.equal(s.obs[0], big.obs[j])
    assert (big.flags[rows, F.steps] > 0).all()


# ------------------------------------------------------------------ episodes ---------
def test_never_detected_conflict_ends_in_no_conflict():
    """200 m altitude offset: the vehicles fly their routes to the end and are never connected."""
    scen = fe3lite.generate("paper", 6, seed=5, params={"altitude_offset_m": [200.0, 200.0]})
    sim = fe3lite.Simulator(6)
    sim.reset(scen)
    st = sim.state.double()
    assert (sim.phase == Phase.NO_CONFLICT).all() and not sim.connected.any()
    assert (sim.flags[:, F.own_arrived] == 1).all() and (st[:, S.connect_time_s] == -1).all()
    np.testing.assert_allclose(st[:, S.arrival_time_s], 400.0, atol=1e-3)
    np.testing.assert_allclose(st[:, S.own_energy_j], st[:, S.route_energy_j], rtol=1e-5)
    np.testing.assert_allclose(st[:, S.own_path_m], 8000.0, rtol=1e-5)
    snap = sim.snapshot()
    sim.step(hold(sim))
    sim.flyout()
    assert torch.equal(sim.state, snap["state"]) and torch.equal(sim.flags, snap["flags"])


def test_route_following_flyout_reaches_destination_with_route_energy():
    """Holding the original route runs into the NMAC (terminated, t_c = 0); flown out from there,
    the ownship reaches its destination and the whole flight cost exactly the route energy."""
    n = 6
    sim = fe3lite.Simulator(n)
    sim.reset(fe3lite.generate("paper", n, seed=6, params={"wind_speed_m_s": [0.0, 5.0]}))
    while sim.connected.any():
        sim.step(hold(sim))
    st = sim.state.double()
    assert (sim.flags[:, F.nmac] == 1).all() and (sim.flags[:, F.terminated] == 1).all()
    assert (sim.flags[:, F.truncated] == 0).all() and (st[:, S.end_tc_s] == 0).all()
    assert (st[:, S.min_sep_connected_m] < 152.4).all()
    # dE_t: flown path + direct leg - original route = 0 on the route
    np.testing.assert_allclose(st[:, S.extra_energy_j], 0.0, atol=0.5)
    sim.flyout()
    st = sim.state.double().numpy()
    assert (sim.phase == Phase.FLYOUT_DONE).all() and (sim.flags[:, F.own_arrived] == 1).all()
    np.testing.assert_array_equal(st[:, [S.own_x, S.own_y]], st[:, [S.own_xd, S.own_yd]])
    assert (st[:, S.dist_to_dest_m] == 0).all()
    # float32 sums of ~4000 substeps: 1e-4 relative; the float64 twin below shows the identity exactly
    np.testing.assert_allclose(st[:, S.own_energy_j], st[:, S.route_energy_j], rtol=1e-4)
    np.testing.assert_allclose(st[:, S.own_path_m], 8000.0, rtol=1e-4)
    assert (sim.flags[:, F.nmac_after] == 1).all()      # still on the collision course after the end
    windy = int(np.argmax(np.hypot(st[:, S.wind_x], st[:, S.wind_y])))
    twin = ref.ReferenceSim(1)
    twin.reset(st[windy:windy + 1, :S.cp_y + 1])
    while twin.connected.any():
        twin.step(np.array([HOLD]))
    twin.flyout()
    assert twin.flags[0, F.phase] == Phase.FLYOUT_DONE and twin.flags[0, F.nmac] == 1
    assert twin.state[0, S.own_energy_j] == pytest.approx(twin.state[0, S.route_energy_j], rel=1e-9)
    assert twin.state[0, S.own_path_m] == pytest.approx(8000.0, rel=1e-9)
    assert twin.state[0, S.arrival_time_s] == pytest.approx(8000.0 / (
        np.hypot(*twin.state[0, [S.own_hx, S.own_hy]] * 20.0 + twin.state[0, [S.wind_x, S.wind_y]])), rel=1e-9)


def test_truncation_is_separate_from_termination():
    cfg = fe3lite.SimConfig(agent_time_limit_s=5.0, reward=fe3lite.RewardConfig.named("paper"))
    sim = fe3lite.Simulator(4, cfg)
    sim.reset(fe3lite.generate("paper", 4, seed=7))
    for k in range(5):
        assert sim.connected.all()
        sim.step(hold(sim))
    assert (sim.flags[:, F.truncated] == 1).all() and (sim.flags[:, F.terminated] == 0).all()
    assert (sim.phase == Phase.ENDED).all()
    st = sim.state
    # no terminal reward on truncation, only the step terms
    step_terms = -0.002 * st[:, S.step_energy_j] / 1000 + 0.001 * st[:, S.step_progress_m]
    np.testing.assert_allclose(st[:, S.reward].numpy(), step_terms.numpy(), rtol=1e-6, atol=1e-7)
    # the final observation stays in the buffer, and ended rows no longer move
    obs = sim.obs.clone()
    sim.step(hold(sim))
    assert torch.equal(sim.obs, obs) and (sim.flags[:, F.steps] == 5).all()
    # the simulated-time limit truncates as well
    sim = fe3lite.Simulator(4, fe3lite.SimConfig(sim_time_limit_s=60.0))
    sim.reset(fe3lite.generate("paper", 4, seed=7))
    while sim.connected.any():
        sim.step(hold(sim))
    ended = sim.phase == Phase.ENDED
    assert ended.any() and (sim.flags[ended, F.truncated] == 1).all()
    assert ((sim.state[ended, S.time_s] - 60.0).abs() < 1e-3).all()


def _assert_spec_reward(sim):
    st = sim.state.double().numpy()
    fl = sim.flags.numpy()
    ended_now = (fl[:, F.phase] == Phase.ENDED) & (st[:, S.end_time_s] == st[:, S.time_s])
    stepped = (fl[:, F.phase] == Phase.CONNECTED) | ended_now
    step = -0.002 * st[:, S.step_energy_j] / 1000.0 + 0.001 * st[:, S.step_progress_m]
    late = (st[:, S.end_tc_s] < 60.0).astype(float)
    terminal = 0.75 - 0.5 * late - 0.001 * st[:, S.extra_energy_j] / 1000.0
    want = step + np.where(fl[:, F.terminated] == 1, terminal, 0.0)
    np.testing.assert_allclose(st[stepped, S.reward], want[stepped], atol=2e-6)
    # energy: straight-flight power x flown time, flown time = 1 s unless an NMAC cut the step
    full = stepped & (fl[:, F.nmac] == 0)
    np.testing.assert_allclose(st[full, S.step_energy_j], st[full, S.own_power_w], rtol=1e-5)
    return fl[stepped, F.terminated]


def test_reward_is_the_spec_formula():
    """docs/spec.md §4.4 with the memorandum's weights, from the step's columns: random states
    (mostly terminal) and paper episodes (mostly not)."""
    sim = fe3lite.Simulator(64, fe3lite.SimConfig(reward=fe3lite.RewardConfig.named("paper")))
    rng = random_connected(sim, seed=9)
    sim.step(torch.from_numpy(rng.integers(0, 91, 64)))
    terminated = list(_assert_spec_reward(sim))
    sim.reset(fe3lite.generate("paper", 64, seed=9))
    for _ in range(3):
        sim.step(torch.from_numpy(rng.integers(0, 91, 64)))
        terminated += list(_assert_spec_reward(sim))
    assert terminated.count(1) >= 20 and terminated.count(0) >= 20


def test_flyout_that_turns_back_is_not_an_arrival():
    """Regression: a fly-out that starts by turning back more than ~105 deg must not count the
    destination as 'already passed' while the heading is still turning (it flies the whole way)."""
    import numpy as np

    from fe3lite import evalsets
    from fe3lite.layout import S

    es = evalsets.stress_late(20)
    sim = fe3lite.Simulator(20, es.sim_config)
    sim.reset(es.scenarios)
    while bool(sim.connected.any()):
        sim.step(torch.zeros(20, dtype=torch.int64))        # hold -45 deg until the episode ends
    sim.flyout()
    st = sim.state.numpy().astype(np.float64)
    route_len = np.hypot(st[:, S.own_xd] - st[:, S.own_x0], st[:, S.own_yd] - st[:, S.own_y0])
    # no wind: any flown path is at least the straight route, and so is its energy
    assert np.all(st[:, S.own_path_m] >= route_len - 1.0)
    assert np.all(st[:, S.own_energy_j] >= st[:, S.route_energy_j] * (1 - 1e-5))
    assert np.all(sim.column("own_arrived").numpy() == 1)
    at_dest = np.hypot(st[:, S.own_xd] - st[:, S.own_x], st[:, S.own_yd] - st[:, S.own_y])
    assert np.all(at_dest < 1e-3)
