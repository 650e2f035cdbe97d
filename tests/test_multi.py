"""The multi-intruder simulator (docs/spec.md §7).

Oracles: the pairwise simulator (K = 1 must match it bit for bit), closed-form straight-line
kinematics, and a brute-force NumPy detector that samples each pair's relative motion on a
fine time grid (no closed form shared with the kernels).
"""

import math

import numpy as np
import pytest
import torch

import fe3lite
from fe3lite import rollout
from fe3lite.config import ConfigError, SimConfig
from fe3lite.layout import INTRUDER, OBS, OBS_DIM, OBS_NEIGHBOUR, F, I, Phase, S, scenario_layout
from fe3lite.scenarios import ScenarioError, ScenarioSet
from fe3lite.sim import MultiSimulator, Simulator

MIXED = dict(side="both", wind_speed_m_s=[0.0, 8.0], crossing_time_offset_s=[-10.0, 10.0],
             altitude_offset_m=[-40.0, 40.0], own_speed_m_s=[12.0, 20.0], intruder_speed_m_s=[12.0, 20.0])


def _same(a, b):
    if a.dtype.is_floating_point:
        return bool(((a == b) | (torch.isnan(a) & torch.isnan(b))).all())
    return bool((a == b).all())


def _assert_same_buffers(a, b, tag):
    for k in ("state", "flags", "obs"):
        x, y = getattr(a, k), getattr(b, k)
        if not _same(x, y):
            r, c = (~((x == y) | (torch.isnan(x) & torch.isnan(y)) if x.dtype.is_floating_point else x == y)
                    ).nonzero()[0].tolist()
            raise AssertionError(f"{tag}: {k}[{r}, {c}] pairwise {x[r, c].item()!r} vs multi {y[r, c].item()!r}")


# ------------------------------------------------------------ K = 1 is the pairwise simulator
def test_one_intruder_is_bit_identical_to_the_pairwise_simulator():
    b = 96
    src = fe3lite.generate("paper", b, seed=3, params=MIXED).tensor()
    pair, multi = Simulator(b), MultiSimulator(b)
    assert type(pair) is Simulator
    pair.reset(src)
    multi.reset(src)
    _assert_same_buffers(pair, multi, "reset")
    g = torch.Generator().manual_seed(0)
    for s in range(220):
        act = torch.randint(0, pair.n_actions, (b,), generator=g)
        pair.step(act)
        multi.step(act)
        _assert_same_buffers(pair, multi, f"step {s}")
        ended = pair.flags[:, F.phase] != Phase.CONNECTED
        if s % 40 == 39:   # partial fly-outs of the ended rows, then their auto-reset
            pair.flyout(ended, max_steps=3)
            multi.flyout(ended, max_steps=3)
            _assert_same_buffers(pair, multi, f"fly-out {s}")
        pair.reset(src, ended)
        multi.reset(src, ended)
        _assert_same_buffers(pair, multi, f"reset {s}")
    pair.flyout()
    multi.flyout()
    _assert_same_buffers(pair, multi, "final fly-out")
    assert int(pair.flags[:, F.decisions_total].sum()) > 10_000
    assert bool((multi.primary == 0).all())


def test_the_multi_family_with_one_intruder_is_the_paper_family():
    p = fe3lite.generate("paper", 50, seed=11, params={"side": "both", "wind_speed_m_s": [0, 5]})
    m = fe3lite.generate("multi", 50, seed=11, params={"n_intruders": 1,
                                                        "paper": {"side": "both", "wind_speed_m_s": [0, 5]}})
    assert m.n_intruders == 1 and m.table.tobytes() == p.table.tobytes()


def test_multi_scenarios_are_deterministic_per_index_and_round_trip(tmp_path):
    a = fe3lite.generate("multi", 40, seed=5, params={"n_intruders": 4})
    b = fe3lite.generate("multi", 10, seed=5, params={"n_intruders": 4}, first_index=30)
    assert a.table.shape == (40, 16 + 18) and a.n_intruders == 4
    assert np.array_equal(a.table[30:], b.table)
    assert list(a.layout.names[16:22]) == [f"intr1_{c}" for c in ("x0", "y0", "xd", "yd", "airspeed", "alt")]
    a.save(tmp_path / "m.json")
    assert ScenarioSet.load(tmp_path / "m.json").equals(a)


def test_further_intruders_cross_the_route_where_and_when_drawn():
    """Closed form: each further intruder reaches its crossing point on the ownship's route
    time_offset_s after the ownship would (no wind: straight lines at the airspeeds)."""
    params = {"n_intruders": 3, "crossing_distance_m": [3000.0, 3000.0], "time_offset_s": [12.0, 12.0]}
    sc = fe3lite.generate("multi", 20, seed=2, params=params)
    t = sc.table
    own0, own_d = t[:, [S.own_x0, S.own_y0]], t[:, [S.own_xd, S.own_yd]]
    u = (own_d - own0) / np.linalg.norm(own_d - own0, axis=1, keepdims=True)
    cross = own0 + 3000.0 * u
    t_own = 3000.0 / t[:, S.own_airspeed]
    names = sc.layout.names
    for j in (1, 2):
        p0 = t[:, [names.index(f"intr{j}_x0"), names.index(f"intr{j}_y0")]]
        pd = t[:, [names.index(f"intr{j}_xd"), names.index(f"intr{j}_yd")]]
        va = t[:, names.index(f"intr{j}_airspeed")]
        d = np.linalg.norm(cross - p0, axis=1)
        np.testing.assert_allclose(d / va, t_own + 12.0, rtol=1e-9)
        # the crossing point lies on the intruder's straight route
        v1, v2 = cross - p0, pd - p0
        np.testing.assert_allclose(v1[:, 0] * v2[:, 1] - v1[:, 1] * v2[:, 0], 0.0, atol=1e-6)


# ------------------------------------------------------------ analytic encounters -----------
def _row(own, intruders, wind=(0.0, 0.0), alt=100.0):
    """One scenario row: own = (x0, y0, xd, yd, airspeed); intruders = [(x0, y0, xd, yd, airspeed, dalt)]."""
    head = [*own, alt, *intruders[0][:5], alt + intruders[0][5], *wind, 0.0, 0.0]
    rest = [v for it in intruders[1:] for v in (*it[:5], alt + it[5])]
    return head + rest


def test_nmac_with_a_second_intruder_at_the_closed_form_time():
    """Intruder 0 passes far away; intruder 1 comes head-on. Holding the route, the NMAC is
    with intruder 1 when the range, closing at 40 m/s, first falls below R."""
    own = (0.0, -4000.0, 0.0, 4000.0, 20.0)
    far = (5000.0, -4000.0, 5000.0, 4000.0, 20.0, 0.0)        # parallel, 5 km east: never a conflict
    head_on = (0.0, 5000.0, 0.0, -5000.0, 20.0, 0.0)
    cfg = SimConfig(n_intruders=2)
    sim = fe3lite.Simulator(1, cfg)
    assert isinstance(sim, MultiSimulator)
    sim.reset(torch.tensor([_row(own, [far, head_on])], dtype=torch.float32))
    assert int(sim.primary[0]) == 1 and sim.flags[0, F.phase] == Phase.CONNECTED
    # detection: range <= 6000 m and t_in <= 180 s; closing at 40 m/s from 9000 m
    t_in = (9000.0 - cfg.nmac_radius_m) / 40.0
    t_connect = max(math.ceil((9000.0 - 6000.0) / 40.0 - 1e-9), math.ceil(t_in - cfg.lookahead_s - 1e-9))
    assert float(sim.state[0, S.connect_time_s]) == pytest.approx(t_connect, abs=1e-3)
    while bool(sim.connected.any()):
        sim.step(torch.tensor([sim.config.center_action]))
    assert sim.flags[0, F.nmac] == 1 and sim.flags[0, F.resolved] == 0
    # the NMAC is found at the first substep (0.1 s) inside R, where the episode stops
    t_nmac = math.floor(t_in / 0.1 + 1) * 0.1
    assert float(sim.state[0, S.end_time_s]) == pytest.approx(t_nmac, abs=1e-3)
    assert float(sim.state[0, S.min_sep_connected_m]) < cfg.nmac_radius_m


def test_an_intruder_at_another_altitude_is_not_a_conflict():
    own = (0.0, -4000.0, 0.0, 4000.0, 20.0)
    above = (0.0, 5000.0, 0.0, -5000.0, 20.0, 60.0)        # 60 m above: outside the 30.48 m NMAC height
    level = (-4000.0, 0.0, 4000.0, 0.0, 20.0, 0.0)          # crosses the route's middle when the ownship does
    sim = fe3lite.Simulator(1, SimConfig(n_intruders=2))
    sim.reset(torch.tensor([_row(own, [above, level])], dtype=torch.float32))
    assert int(sim.primary[0]) == 1
    assert sim.intruders[0, 0, I.conflict] == 0 and sim.intruders[0, 1, I.conflict] == 1
    while bool(sim.connected.any()):
        sim.step(torch.tensor([sim.config.center_action]))
    assert sim.flags[0, F.nmac] == 1
    # the intruder above passed straight over the ownship: closest horizontal range ~0, no NMAC counted for it
    assert float(sim.intruders[0, 0, I.y]) < 5000.0


# ------------------------------------------------------------ brute-force detection ---------
def _brute_detect(po, vo, pis, vis, dz, cfg, gone):
    """Per intruder: (conflict, time to conflict) by sampling |r + v t| on a 0.01 s grid, and
    whether the case is too close to a boundary for a grid to decide (skip those)."""
    t = np.arange(0.0, cfg.lookahead_s + 1e-9, 0.01)
    out = []
    for pi, vi, z, g in zip(pis, vis, dz, gone):
        r, v = pi - po, vi - vo
        d = np.hypot(r[0] + v[0] * t, r[1] + v[1] * t)
        inside = d < cfg.nmac_radius_m
        rng = math.hypot(*r)
        conflict = (not g) and abs(z) < cfg.nmac_height_m and rng <= cfg.broadcast_range_m and bool(inside.any())
        tc = float(t[np.argmax(inside)]) if conflict else cfg.lookahead_s
        ambiguous = (abs(d.min() - cfg.nmac_radius_m) < 0.5 or abs(rng - cfg.broadcast_range_m) < 1.0
                     or abs(abs(z) - cfg.nmac_height_m) < 1e-3)
        out.append((conflict, tc, ambiguous))
    return out


def _velocity(airspeed, h, wind):
    return airspeed * h + wind


@pytest.mark.parametrize("k", [3, 6])
def test_multi_intruder_detection_agrees_with_a_brute_force_check(k):
    b = 48
    params = {"n_intruders": k, "time_offset_s": [-40.0, 40.0], "crossing_distance_m": [1500.0, 7500.0],
              "paper": {**MIXED, "altitude_offset_m": [-45.0, 45.0]}}
    sc = fe3lite.generate("multi", b, seed=21 + k, params=params)
    cfg = SimConfig(n_intruders=k)
    sim = fe3lite.Simulator(b, cfg)
    sim.reset(sc)
    g = torch.Generator().manual_seed(k)
    checked = primaries = 0
    for step in range(60):
        st, fl, it = sim.state.double().numpy(), sim.flags.numpy(), sim.intruders.double().numpy()
        for row in range(b):
            if fl[row, F.phase] not in (Phase.CONNECTED, Phase.ENDED):
                continue
            wind = st[row, [S.wind_x, S.wind_y]]
            po = st[row, [S.own_x, S.own_y]]
            vo = np.zeros(2) if fl[row, F.own_arrived] else _velocity(st[row, S.own_airspeed],
                                                                     st[row, [S.own_hx, S.own_hy]], wind)
            pis = it[row][:, [I.x, I.y]]
            gone = it[row][:, I.arrived] != 0
            vis = [np.zeros(2) if gone[j] else _velocity(it[row, j, I.airspeed], it[row, j, [I.hx, I.hy]], wind)
                   for j in range(k)]
            dz = it[row][:, I.alt] - st[row, S.own_alt]
            brute = _brute_detect(po, vo, pis, vis, dz, cfg, gone)
            for j, (conflict, tc, ambiguous) in enumerate(brute):
                if ambiguous:
                    continue
                assert bool(it[row, j, I.conflict]) == conflict, (step, row, j)
                if conflict:
                    assert it[row, j, I.time_to_conflict_s] == pytest.approx(tc, abs=0.011), (step, row, j)
                checked += 1
            # the primary: predicted conflicts first, the soonest first, else the nearest present
            if not any(a for _, _, a in brute):
                conf = [(tc, j) for j, (c, tc, _) in enumerate(brute) if c]
                if conf:
                    tcs = sorted(conf)
                    if len(tcs) == 1 or tcs[1][0] - tcs[0][0] > 0.05:
                        assert int(sim.primary[row]) == tcs[0][1], (step, row)
                        primaries += 1
        sim.step(torch.randint(0, sim.n_actions, (b,), generator=g))
    assert checked > 1000 and primaries > 100


def test_resolved_means_a_clear_line_of_sight_past_every_intruder():
    """At every resolution, sample the direct leg to the destination against each intruder's
    straight line until it leaves: all stay at least R away."""
    k, b = 4, 64
    cfg = SimConfig(n_intruders=k)
    sc = fe3lite.generate("multi", b, seed=31, params={"n_intruders": k, "time_offset_s": [-30.0, 30.0]})
    sim = fe3lite.Simulator(b, cfg)
    sim.reset(sc)
    fixed = (torch.arange(b) * 7) % sim.n_actions      # each row holds one offset of the whole range
    seen = 0
    while bool(sim.connected.any()):
        was = sim.connected.clone()
        sim.step(fixed)
        done = was & (sim.flags[:, F.resolved] != 0)
        for row in done.nonzero().flatten().tolist():
            st, it = sim.state[row].double().numpy(), sim.intruders[row].double().numpy()
            wind = st[[S.wind_x, S.wind_y]]
            po, dest = st[[S.own_x, S.own_y]], st[[S.own_xd, S.own_yd]]
            dist = np.linalg.norm(dest - po)
            u = (dest - po) / dist
            nrm = np.array([u[1], -u[0]])
            s = -wind @ nrm / st[S.own_airspeed]
            vo = st[S.own_airspeed] * (u * math.sqrt(1 - s * s) + nrm * s) + wind
            t_own = dist / (vo @ u)
            for j in range(k):
                if it[j, I.arrived] or abs(it[j, I.alt] - st[S.own_alt]) >= cfg.nmac_height_m:
                    continue
                horizon = min(t_own, it[j, I.arrival_time_s] - st[S.time_s])
                t = np.linspace(0.0, max(horizon, 0.0), 20001)
                vi = _velocity(it[j, I.airspeed], it[j, [I.hx, I.hy]], wind)
                r = it[j, [I.x, I.y]] - po
                d = np.hypot(r[0] + (vi - vo)[0] * t, r[1] + (vi - vo)[1] * t)
                assert d.min() >= cfg.nmac_radius_m - 0.05, (row, j, d.min())
            seen += 1
    assert seen > 5


# ------------------------------------------------------------ the observation ---------------
def test_neighbour_blocks_are_the_nearest_others_in_the_primary_frame():
    k, n_obs = 5, 3
    cfg = SimConfig(n_intruders=k, obs_intruders=n_obs)
    sc = fe3lite.generate("multi", 32, seed=8, params={"n_intruders": k})
    sim = fe3lite.Simulator(32, cfg)
    sim.reset(sc)
    for _ in range(5):
        sim.step(torch.full((32,), 50, dtype=torch.int64))
    assert sim.obs.shape == (32, OBS_DIM + n_obs * len(OBS_NEIGHBOUR)) == (32, cfg.obs_dim)
    lo = {c.name: c.low for c in OBS.columns}
    hi = {c.name: c.high for c in OBS.columns}
    st, it, ob = sim.state.double().numpy(), sim.intruders.double().numpy(), sim.obs.double().numpy()
    for row in range(32):
        p = int(sim.primary[row])
        po = st[row, [S.own_x, S.own_y]]
        u = st[row, [S.route_ux, S.route_uy]]
        nrm = np.array([u[1], -u[0]])
        mir = st[row, S.mirror]
        assert mir == it[row, p, I.mirror]
        others = [j for j in range(k) if j != p and not it[row, j, I.arrived]]
        rng = [math.hypot(*(it[row, j, [I.x, I.y]] - po)) for j in others]
        order = [others[i] for i in np.argsort(rng, kind="stable")][:n_obs]
        for s in range(n_obs):
            blk = ob[row, OBS_DIM + 8 * s: OBS_DIM + 8 * (s + 1)]
            if s >= len(order):
                assert blk[0] == -1.0 and not blk[1:].any()
                continue
            j = order[s]
            rel = it[row, j, [I.x, I.y]] - po
            want = [mir * rel @ nrm, rel @ u]
            for v, name, got in zip(want, ("rel_x", "rel_y"), blk[4:6]):
                scaled = min(max(2 * (v - lo[name]) / (hi[name] - lo[name]) - 1, -1.0), 1.0)
                assert got == pytest.approx(scaled, abs=1e-4), (row, s, name)
            assert blk[0] == 1.0


def test_a_pairwise_state_view_follows_the_primary():
    k = 3
    sim = fe3lite.Simulator(16, SimConfig(n_intruders=k))
    sim.reset(fe3lite.generate("multi", 16, seed=4, params={"n_intruders": k}))
    for _ in range(3):
        sim.step(torch.full((16,), 45, dtype=torch.int64))
    rows = torch.arange(16)
    p = sim.primary.long()
    for name in ("x", "y", "hx", "hy", "range_m", "time_to_conflict_s", "t_cpa_s", "mirror"):
        col = {"x": S.intr_x, "y": S.intr_y, "hx": S.intr_hx, "hy": S.intr_hy, "range_m": S.range_m,
               "time_to_conflict_s": S.time_to_conflict_s, "t_cpa_s": S.t_cpa_s, "mirror": S.mirror}[name]
        assert torch.equal(sim.state[:, col], sim.intruders[rows, p, INTRUDER.index(name)]), name
    # the overall time to conflict is the soonest of all intruders'
    tc = sim.intruder_column("time_to_conflict_s")
    live = sim.intruder_column("arrived") == 0
    soonest = torch.where(live, tc, torch.full_like(tc, math.inf)).min(1).values
    assert torch.equal(sim.state[:, S.time_to_conflict_s], soonest)


# ------------------------------------------------------------ determinism, batch size -------
def test_same_seed_same_result_whatever_the_batch_size():
    k = 4
    cfg = SimConfig(n_intruders=k, obs_intruders=2)
    sc = fe3lite.generate("multi", 24, seed=13, params={"n_intruders": k})

    def policy(sim):
        return (sim.flags[:, F.steps].long() * 7 + 30) % sim.n_actions

    full = rollout.run(fe3lite.Simulator(24, cfg), sc, policy)
    small = rollout.run(fe3lite.Simulator(5, cfg), sc, policy)
    for key in ("own_energy_j", "min_sep_connected_m", "end_time_s", "resolved", "nmac", "los_after"):
        assert np.array_equal(full[key], small[key]), key


# ------------------------------------------------------------ bad input ---------------------
@pytest.mark.parametrize("kwargs, words", [
    ({"n_intruders": 0}, ["SimConfig.n_intruders", "1..64"]),
    ({"n_intruders": 65}, ["SimConfig.n_intruders", "1..64"]),
    ({"n_intruders": 2.0}, ["SimConfig.n_intruders", "an int"]),
    ({"n_intruders": True}, ["SimConfig.n_intruders"]),
    ({"n_intruders": 3, "obs_intruders": 64}, ["SimConfig.obs_intruders", "0..63"]),
    ({"obs_intruders": -1}, ["SimConfig.obs_intruders"]),
])
def test_a_bad_k_is_refused_naming_the_field(kwargs, words):
    with pytest.raises(ConfigError) as info:
        SimConfig(**kwargs)
    msg = str(info.value)
    assert "\n" not in msg and all(w in msg for w in words), msg


def test_scenarios_of_another_k_are_refused():
    sim = fe3lite.Simulator(4, SimConfig(n_intruders=3))
    pairwise = fe3lite.generate("paper", 4, seed=0)
    with pytest.raises(Exception) as info:
        sim.reset(pairwise)
    assert "expected 28" in str(info.value) and "n_intruders=3" in str(info.value)
    four = fe3lite.generate("multi", 4, seed=0, params={"n_intruders": 4})
    with pytest.raises(Exception) as info:
        fe3lite.Simulator(4).reset(four)
    assert "expected 16" in str(info.value) and "n_intruders=1" in str(info.value)
    with pytest.raises(ScenarioError, match="params.n_intruders"):
        fe3lite.generate("multi", 4, params={"n_intruders": 0})
    with pytest.raises(ScenarioError, match="a scenario row has 20 columns"):
        ScenarioSet(np.zeros((2, 20)), {}, "custom", {}, 0)


def test_a_bad_intruder_column_is_named():
    sc = fe3lite.generate("multi", 3, seed=0, params={"n_intruders": 3})
    t = sc.table.copy()
    t[1, sc.layout.index("intr2_airspeed")] = 90.0
    with pytest.raises(ScenarioError, match=r"intr2_airspeed\[1\] = 90.0 is out of range"):
        ScenarioSet(t, sc.labels, "multi", sc.params, 0)
    t = sc.table.copy()
    t[2, sc.layout.index("intr1_y0")] = math.nan
    with pytest.raises(ScenarioError, match=r"intr1_y0\[2\] = nan: must be finite"):
        ScenarioSet(t, sc.labels, "multi", sc.params, 0)


def test_scenario_layout_names_every_column_once():
    lay = scenario_layout(16)
    assert len(lay) == 16 + 6 * 15 and len(set(lay.names)) == len(lay)


def test_the_pairwise_only_modes_refuse_a_multi_intruder_config():
    from fe3lite.ipc import RemoteSim
    from fe3lite.reference import ReferenceSim

    cfg = SimConfig(n_intruders=2)
    with pytest.raises(ValueError, match="process-separated mode serves pairwise scenarios only"):
        RemoteSim(2, cfg)
    with pytest.raises(ValueError, match="NumPy twin models pairwise scenarios only"):
        ReferenceSim(2, cfg)
