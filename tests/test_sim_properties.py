"""Properties of the simulator on random scenarios and states (Hypothesis), checked against
facts that do not come from the kernels or their NumPy twin: the mirror image of a scenario,
the power model times the flown time, the geometry of the flown positions, a closed-form
closest point of approach and a sampled prediction of the direct leg.

The examples are small (a few rows, tens of steps) so that the file runs in seconds; every
simulator shares the process's compiled kernels.
"""

import math

import numpy as np
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import fe3lite
from fe3lite.layout import F, Phase, S
from fe3lite.power import power_w

SETTINGS = settings(max_examples=15, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
N_ACTIONS = fe3lite.SimConfig().n_actions
R_NMAC = fe3lite.units.NMAC_RADIUS_M


@st.composite
def paper_params(draw, wind=True):
    """Constant-valued paper-family parameters (one scenario per draw) and a seed."""
    def pair(lo, hi):
        v = draw(st.floats(lo, hi, allow_nan=False, allow_infinity=False))
        return [v, v]

    p = {"relative_heading_deg": pair(20.0, 160.0), "own_speed_m_s": pair(10.0, 30.0),
         "intruder_speed_m_s": pair(10.0, 30.0), "crossing_time_offset_s": pair(-7.0, 7.0),
         "altitude_offset_m": pair(-25.0, 25.0), "wind_speed_m_s": pair(0.0, 6.0) if wind else [0.0, 0.0],
         "side": draw(st.sampled_from(["right", "left"]))}
    return p, draw(st.integers(0, 2 ** 32))


def actions(n_steps):
    return st.lists(st.integers(0, N_ACTIONS - 1), min_size=n_steps, max_size=n_steps)


def episode(sim, action_list, record=None):
    """Step every connected row with action_list[k] (cycled) until none is connected."""
    k = 0
    while bool(sim.connected.any()):
        a = torch.full((sim.batch_size,), action_list[k % len(action_list)], dtype=torch.int64)
        if record is not None:
            record(sim)
        sim.step(a)
        k += 1
    return k


# ------------------------------------------------------------------ mirror symmetry ---
MIRRORED_INPUT = [S.own_x0, S.own_xd, S.intr_x0, S.intr_xd, S.wind_x, S.cp_x]
MIRRORED_STATE = MIRRORED_INPUT + [S.own_x, S.own_x_lo, S.own_hx, S.intr_x, S.intr_x_lo, S.intr_hx, S.route_ux,
                                  S.offset_deg, S.mirror]


@SETTINGS
@given(paper_params(), actions(12))
def test_a_mirrored_scenario_evolves_as_the_mirror_image(pp, acts):
    """Negating x in a scenario (east <-> west, done here, not by the generator) gives the
    mirror-image flight: same route-frame actions, same observations, flags and energies;
    every x column negated; the executed offsets of opposite sign."""
    params, seed = pp
    table = fe3lite.generate("paper", 1, seed=seed, params=params).table
    mirror = table.copy()
    mirror[:, MIRRORED_INPUT] = -mirror[:, MIRRORED_INPUT]
    a, b = fe3lite.Simulator(1), fe3lite.Simulator(1)
    a.reset(table)
    b.reset(mirror + 0.0)
    assert a.state[0, S.mirror] == -b.state[0, S.mirror]

    def same():
        m = b.state.clone()
        m[:, MIRRORED_STATE] = -m[:, MIRRORED_STATE]
        assert torch.equal(a.state, m) and torch.equal(a.flags, b.flags) and torch.equal(a.obs, b.obs)

    same()
    k = 0
    while bool(a.connected.any()) and k < 60:
        act = torch.tensor([acts[k % len(acts)]])
        a.step(act)
        b.step(act.clone())
        same()
        k += 1
    a.flyout(a.phase == Phase.ENDED, max_steps=50)
    b.flyout(b.phase == Phase.ENDED, max_steps=50)
    same()


# ------------------------------------------------------------------ batch size --------
@SETTINGS
@given(st.integers(0, 2 ** 32), st.integers(1, 40), st.data())
def test_a_scenario_does_not_depend_on_its_batch(seed, batch, data):
    """Scenario j of a seed evolves bit for bit the same alone and as row j of a batch of any size."""
    j = data.draw(st.integers(0, batch - 1))
    params = {"side": "both", "wind_speed_m_s": [0.0, 8.0], "own_speed_m_s": [12.0, 25.0],
              "intruder_speed_m_s": [12.0, 25.0], "crossing_time_offset_s": [-5.0, 5.0]}
    big = fe3lite.Simulator(batch)
    big.reset(fe3lite.generate("paper", batch, seed=seed, params=params))
    one = fe3lite.Simulator(1)
    one.reset(fe3lite.generate("paper", 1, seed=seed, params=params, first_index=j))
    g = np.random.default_rng(seed)
    for _ in range(15):
        act = torch.from_numpy(g.integers(0, N_ACTIONS, batch))
        big.step(act)
        one.step(act[j:j + 1].clone())
    big.flyout(big.phase == Phase.ENDED, max_steps=30)
    one.flyout(one.phase == Phase.ENDED, max_steps=30)
    assert torch.equal(one.state[0], big.state[j]) and torch.equal(one.flags[0], big.flags[j])
    assert torch.equal(one.obs[0], big.obs[j])


# ------------------------------------------------------------------ energy ------------
@SETTINGS
@given(paper_params(), actions(8))
def test_energy_is_monotone_and_the_integral_of_power(pp, acts):
    """Without the turn-load term the power depends on the airspeed only, so the energy used is
    P(airspeed) x the time flown (the power model in NumPy, the time from the clock), at every
    step, on the approach, during the episode and on the fly-out, and never decreases."""
    params, seed = pp
    sim = fe3lite.Simulator(1)
    sim.reset(fe3lite.generate("paper", 1, seed=seed, params=params))
    p = power_w(float(sim.state[0, S.own_airspeed]))
    energies = []

    def check(s):
        e = float(s.state[0, S.own_energy_j])
        arrived = int(s.flags[0, F.own_arrived]) != 0
        flown = float(s.state[0, S.arrival_time_s]) if arrived else float(s.state[0, S.time_s])
        assert math.isclose(e, p * flown, rel_tol=2e-5, abs_tol=1e-3), (e, p * flown)
        assert not energies or e >= energies[-1]
        energies.append(e)

    check(sim)
    episode(sim, acts, record=check)
    check(sim)
    if int(sim.phase[0]) == Phase.ENDED:
        for _ in range(5):
            sim.flyout(max_steps=40)
            check(sim)
    assert int(sim.flags[0, F.own_arrived]) == 1 or int(sim.phase[0]) == Phase.NO_CONFLICT or len(energies) > 5


@SETTINGS
@given(paper_params(wind=False), actions(6))
def test_turn_load_energy_lies_between_straight_and_full_rate_power(pp, acts):
    """With the turn-load term, each step costs between straight-flight power and the power at
    the maximum yaw rate, times the step; a step that turned costs strictly more."""
    params, seed = pp
    cfg = fe3lite.SimConfig(power=fe3lite.PowerConfig(include_turn_load=True))
    sim = fe3lite.Simulator(1, cfg)
    sim.reset(fe3lite.generate("paper", 1, seed=seed, params=params))
    va = float(sim.state[0, S.own_airspeed])
    p0 = power_w(va, config=cfg.power)
    p_max = power_w(va, yaw_rate=math.radians(cfg.max_heading_rate_deg_s), config=cfg.power)
    k = 0
    while bool(sim.connected.any()) and k < 40:
        h0 = sim.state[0, [S.own_hx, S.own_hy]].double().clone()
        sim.step(torch.tensor([acts[k % len(acts)]]))
        h1 = sim.state[0, [S.own_hx, S.own_hy]].double()
        de = float(sim.state[0, S.step_energy_j])
        if int(sim.flags[0, F.nmac]) == 0 and int(sim.flags[0, F.own_arrived]) == 0:
            dt = cfg.decision_dt_s
            assert p0 * dt * (1 - 1e-5) <= de <= p_max * dt * (1 + 1e-5)
            if float(torch.dot(h0, h1)) < math.cos(math.radians(1.0)):
                assert de > p0 * dt * (1 + 1e-4)
        k += 1


# ------------------------------------------------------------------ path length -------
@SETTINGS
@given(paper_params(), actions(10), st.sampled_from([90.0, 180.0]))
# a late detection held at -45 deg: the fly-out starts by turning back (the case where an
# arrival test that ignores the turn would put the ownship on its destination at once)
@example(({"relative_heading_deg": [60.0, 60.0]}, 0), [0] * 10, 90.0)
def test_path_length_matches_the_positions(pp, acts, lookahead):
    """Each step's ground track is at least the straight distance between its end points and
    at most ground speed x time; holding a settled heading it is exactly that distance; the
    whole path is at least the distance from the start, and the fly-out's at least the
    distance left to the destination, where it ends."""
    params, seed = pp
    sim = fe3lite.Simulator(1, fe3lite.SimConfig(lookahead_s=lookahead))
    sim.reset(fe3lite.generate("paper", 1, seed=seed, params=params))
    st0 = sim.state[0].double()
    start = st0[[S.own_x0, S.own_y0]]
    vmax = float(st0[S.own_airspeed] + torch.hypot(st0[S.wind_x], st0[S.wind_y]))
    dt = sim.config.decision_dt_s
    prev = None
    k = 0
    while bool(sim.connected.any()):
        s0 = sim.state[0].double().clone()
        act = acts[k % len(acts)] if k < 20 else (prev if prev is not None else 45)
        sim.step(torch.tensor([act]))
        s1 = sim.state[0].double()
        chord = float(torch.dist(s1[[S.own_x, S.own_y]], s0[[S.own_x, S.own_y]]))
        dpath = float(s1[S.own_path_m] - s0[S.own_path_m])
        # (own_path_m is a float32 running sum: a difference of two of its values is good to ~1 mm)
        assert chord <= dpath + 2e-3 and dpath <= vmax * dt * (1 + 1e-5) + 2e-3
        if act == prev and float(torch.dot(s0[[S.own_hx, S.own_hy]], s1[[S.own_hx, S.own_hy]])) > 1 - 1e-7:
            assert math.isclose(chord, dpath, rel_tol=1e-4, abs_tol=2e-3)
        prev = act
        k += 1
    p = sim.state[0].double()
    # own_path_m is a float32 running sum (docs/simulator.md): good to a few 1e-6 of its value over an episode
    straight = float(torch.dist(p[[S.own_x, S.own_y]], start))
    assert float(p[S.own_path_m]) >= straight - max(1e-2, 5e-6 * straight)
    if int(sim.phase[0]) == Phase.ENDED:
        # the fly-out goes all the way: a ground track at least as long as the distance left
        left, path0 = float(p[S.dist_to_dest_m]), float(p[S.own_path_m])
        sim.flyout()
        q = sim.state[0].double()
        assert int(sim.flags[0, F.own_arrived]) == 1
        assert torch.equal(q[[S.own_x, S.own_y]], q[[S.own_xd, S.own_yd]])
        # own_path_m gains one float32 rounding per decision step: up to ~3e-5 of its value
        assert float(q[S.own_path_m]) - path0 >= left - 1e-2 - 3e-5 * float(q[S.own_path_m])


# ------------------------------------------------------------------ detection ---------
def closed_form_conflict(r, v, radius, lookahead, dz=0.0, height=fe3lite.units.NMAC_HEIGHT_M):
    """Entry and exit times of |r + v t| < radius from the roots of the quadratic
    |v|^2 t^2 + 2 (r.v) t + |r|^2 - radius^2 = 0 (float64), and whether that is a conflict."""
    a = float(v @ v)
    b = 2.0 * float(r @ v)
    c = float(r @ r) - radius * radius
    disc = b * b - 4 * a * c
    if abs(dz) >= height or a == 0.0 or disc <= 0.0:
        return None
    t_in = (-b - math.sqrt(disc)) / (2 * a)
    t_out = (-b + math.sqrt(disc)) / (2 * a)
    return (t_in, t_out) if (t_out > 0 and t_in <= lookahead) else None


@st.composite
def relative_states(draw):
    """Ownship and intruder positions and ground velocities in a 6 km square."""
    f = lambda lo, hi: draw(st.floats(lo, hi, allow_nan=False, allow_infinity=False))  # noqa: E731
    own = np.array([f(-3000, 3000), f(-3000, 3000)])
    intr = np.array([f(-3000, 3000), f(-3000, 3000)])
    psi_o, psi_i = f(-math.pi, math.pi), f(-math.pi, math.pi)
    vo = f(10, 30) * np.array([math.sin(psi_o), math.cos(psi_o)])
    vi = f(10, 30) * np.array([math.sin(psi_i), math.cos(psi_i)])
    if draw(st.booleans()):              # aim the intruder at the ownship's track: conflicts are common
        aim = own + vo * f(0, 200) - intr
        vi = np.linalg.norm(vi) * aim / max(np.linalg.norm(aim), 1e-9)
    return own, vo, intr, vi


@SETTINGS
@given(st.lists(relative_states(), min_size=8, max_size=8))
def test_time_to_conflict_matches_a_closed_form_cpa(pairs):
    """fe3lite.detect against the roots of |r + v t| = R: time of closest approach, miss
    distance, entry and exit times, and the conflict flag (a closest approach within 5 cm of
    R is left out: there float32 rounding decides)."""
    own, vo, intr, vi = (np.stack(x) for x in zip(*pairs))
    f32 = lambda x: torch.tensor(x, dtype=torch.float32)   # noqa: E731
    out = fe3lite.detect(f32(own), f32(vo), f32(intr), f32(vi), radius_m=R_NMAC, lookahead_s=180.0)
    for i in range(len(pairs)):
        r = (intr[i] - own[i]).astype(np.float32).astype(np.float64)
        v = (vi[i] - vo[i]).astype(np.float32).astype(np.float64)
        if float(v @ v) < 1e-2:          # (almost) no relative motion: conflict only if already inside
            if float(v @ v) == 0.0 and abs(np.linalg.norm(r) - R_NMAC) > 0.05:
                assert bool(out["in_conflict"][i]) == (np.linalg.norm(r) < R_NMAC)
            continue
        t_cpa = -float(r @ v) / float(v @ v)
        d_cpa = float(np.linalg.norm(r + v * t_cpa))
        assert math.isclose(float(out["t_cpa"][i]), t_cpa, rel_tol=1e-4, abs_tol=1e-3)
        assert math.isclose(float(out["d_cpa"][i]), d_cpa, rel_tol=1e-4, abs_tol=2e-2)
        if abs(d_cpa - R_NMAC) < 0.05:
            continue
        want = closed_form_conflict(r, v, R_NMAC, 180.0)
        got = bool(out["in_conflict"][i])
        if want is not None and abs(want[0] - 180.0) < 1e-2:
            continue
        assert got == (want is not None), (i, want, out)
        if want is not None:
            assert math.isclose(float(out["t_in"][i]), want[0], rel_tol=1e-4, abs_tol=5e-3)
            assert math.isclose(float(out["t_out"][i]), want[1], rel_tol=1e-4, abs_tol=5e-3)


@SETTINGS
@given(paper_params(), actions(6))
def test_simulator_time_to_conflict_matches_the_closed_form(pp, acts):
    """The simulator's time-to-conflict column is max(t_in, 0) of the closed form while a
    conflict is predicted, the look-ahead otherwise (velocities from the heading and wind)."""
    params, seed = pp
    sim = fe3lite.Simulator(1)
    sim.reset(fe3lite.generate("paper", 1, seed=seed, params=params))
    cfg = sim.config
    checked = 0

    def check(s):
        nonlocal checked
        x = s.state[0].double().numpy()
        w = x[[S.wind_x, S.wind_y]]
        vo = x[S.own_airspeed] * x[[S.own_hx, S.own_hy]] + w
        vi = x[S.intr_airspeed] * x[[S.intr_hx, S.intr_hy]] + w
        r = x[[S.intr_x, S.intr_y]] - x[[S.own_x, S.own_y]]
        if abs(x[S.d_cpa_m] - cfg.nmac_radius_m) < 0.05 or int(s.flags[0, F.intr_arrived]):
            return
        want = closed_form_conflict(r, vi - vo, cfg.nmac_radius_m, cfg.lookahead_s, dz=x[S.intr_alt] - x[S.own_alt])
        if float(r @ r) > cfg.broadcast_range_m ** 2:          # not heard: no conflict, whatever the geometry
            want = None
        if want is not None and abs(want[0] - cfg.lookahead_s) < 1e-2:
            return
        tc = cfg.lookahead_s if want is None else max(want[0], 0.0)
        assert math.isclose(x[S.time_to_conflict_s], tc, rel_tol=1e-4, abs_tol=5e-3), (x[S.time_to_conflict_s], tc)
        checked += 1

    episode(sim, acts, record=check)
    assert checked >= 1 or int(sim.phase[0]) != Phase.ENDED


# ------------------------------------------------------------------ resolution --------
def sampled_direct_leg_miss(x, intr_gone, dt=0.01):
    """Closest horizontal distance if the ownship now flies straight to its destination at its
    wind-corrected ground speed and the intruder holds its velocity until it leaves, sampled
    every dt seconds (float64, no closed form)."""
    if intr_gone:
        return math.inf
    w = x[[S.wind_x, S.wind_y]]
    po, pi = x[[S.own_x, S.own_y]], x[[S.intr_x, S.intr_y]]
    d = x[[S.own_xd, S.own_yd]] - po
    dist = np.linalg.norm(d)
    u = d / dist
    va = x[S.own_airspeed]
    cross = u[0] * w[1] - u[1] * w[0]          # wind across the track, solved for the crab angle
    gs = math.sqrt(va * va - cross * cross) + float(u @ w)
    horizon = min(dist / gs, x[S.intr_arrival_time_s] - x[S.time_s])
    t = np.arange(0.0, max(horizon, 0.0) + dt, dt)[:, None]
    t = np.minimum(t, max(horizon, 0.0))
    vi = x[S.intr_airspeed] * x[[S.intr_hx, S.intr_hy]] + w
    sep = np.linalg.norm((pi + vi * t) - (po + gs * u * t), axis=1)
    return float(sep.min())


@SETTINGS
@given(paper_params(), st.integers(0, N_ACTIONS - 1), st.sampled_from([0.0, 0.2]))
def test_resolved_means_the_direct_leg_clears_the_radius(pp, action, margin):
    """When a step reports 'resolved', the direct leg from there clears R_nmac (1 + margin) by
    an independent sampled prediction; while an episode continues, it does not."""
    params, seed = pp
    cfg = fe3lite.SimConfig(resolution_margin=margin)
    rr = cfg.nmac_radius_m * (1 + margin)
    sim = fe3lite.Simulator(1, cfg)
    sim.reset(fe3lite.generate("paper", 1, seed=seed, params=params))
    k = 0
    while bool(sim.connected.any()):
        sim.step(torch.tensor([action if k < 30 else N_ACTIONS - 1]))
        x = sim.state[0].double().numpy()
        vertical = abs(x[S.intr_alt] - x[S.own_alt]) < cfg.nmac_height_m
        miss = sampled_direct_leg_miss(x, int(sim.flags[0, F.intr_arrived]) != 0) if vertical else math.inf
        if int(sim.flags[0, F.resolved]):
            assert miss >= rr - 0.05, (miss, rr)
        elif int(sim.flags[0, F.nmac]) == 0 and int(sim.flags[0, F.truncated]) == 0:
            assert miss < rr + 0.05, (miss, rr)
        k += 1
