"""The simulator against analytic trajectories: straight flight in wind, a constant-rate turn
(its exact discrete sum and the continuous arc), and the connection time of the paper
geometry in closed form (docs/spec.md §1, §3).

Paper geometry (``scenarios.generate_paper``): both vehicles start D = 4000 m from the
conflict point, fly at V, relative heading dpsi, and reach the conflict point together at
D / V. At time t each is d = D - V t from it, so the range is 2 d sin(dpsi/2) and the
relative speed 2 V sin(dpsi/2). The conflict is detected at the first decision step
(t = 0, 1, 2, ... s) at which both

- the intruder is within the broadcast range B: t >= (D - B / (2 sin(dpsi/2))) / V, which is
  t = 200 - 150 / sin(dpsi/2) for the memorandum's D = 4000 m, V = 20 m/s, B = 6000 m;
- the predicted entry into the NMAC circle is within the look-ahead L:
  t_in = D/V - t - R / (2 V sin(dpsi/2)) <= L.
"""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import fe3lite
from fe3lite.layout import F, Phase, S

SETTINGS = settings(max_examples=12, deadline=None, derandomize=True)
HOLD = 45


def ground_speed(va, u, w):
    """Ground speed along the unit course u with airspeed va in the wind w (crabbing)."""
    cross = u[0] * w[1] - u[1] * w[0]
    return math.sqrt(va * va - cross * cross) + float(u @ w)


# ------------------------------------------------------------------ straight flight ---
@SETTINGS
@given(st.floats(20.0, 160.0), st.floats(10.0, 30.0), st.floats(0.0, 8.0), st.integers(0, 2 ** 32))
def test_straight_flight_in_wind(dpsi, speed, wind, seed):
    """Holding the route, each vehicle is at start + ground speed x t along its course at every
    decision step (and on the approach), with its heading crabbed into the wind."""
    params = {"relative_heading_deg": [dpsi, dpsi], "own_speed_m_s": [speed, speed],
              "intruder_speed_m_s": [speed, speed], "wind_speed_m_s": [wind, wind]}
    sc = fe3lite.generate("paper", 1, seed=seed, params=params)
    x0 = sc.table[0]
    w = x0[[S.wind_x, S.wind_y]]
    legs = {}
    for v in ("own", "intr"):
        start = x0[[getattr(S, f"{v}_x0"), getattr(S, f"{v}_y0")]]
        dest = x0[[getattr(S, f"{v}_xd"), getattr(S, f"{v}_yd")]]
        u = (dest - start) / np.linalg.norm(dest - start)
        legs[v] = (start, u, ground_speed(x0[getattr(S, f"{v}_airspeed")], u, w))
    sim = fe3lite.Simulator(1)
    sim.reset(sc)
    assert int(sim.phase[0]) == Phase.CONNECTED
    steps = 0
    while True:
        x = sim.state[0].double().numpy()
        t = x[S.time_s]
        for v, (start, u, gs) in legs.items():
            p = x[[getattr(S, f"{v}_x"), getattr(S, f"{v}_y")]]
            np.testing.assert_allclose(p, start + gs * t * u, atol=2e-3)   # compensated sums: no drift
            air = x[getattr(S, f"{v}_airspeed")] * x[[getattr(S, f"{v}_hx"), getattr(S, f"{v}_hy")]] + w
            np.testing.assert_allclose(air, gs * u, atol=1e-4)         # the ground track is the course
        if not bool(sim.connected.any()):
            break
        sim.step(torch.tensor([HOLD]))
        steps += 1
    assert steps > 0 and int(sim.flags[0, F.nmac]) == 1      # the routes collide


# ------------------------------------------------------------------ turn arc ----------
RATE_DEG_S = 7.0      # 0.7 deg per 0.1 s substep: a 45 deg turn is 64 full substeps and a 0.2 deg snap


@pytest.mark.parametrize("side", ["right", "left"])
def test_constant_rate_turn_is_the_analytic_arc(side):
    """Commanded +45 deg at 7 deg/s without wind, the ownship turns by exactly 0.7 deg per
    substep and moves along the heading it has turned to: its positions are the closed-form
    sum of a rotating unit vector, lie within half a substep's turn of the continuous arc of
    radius V / omega, and continue straight once the heading reaches the command."""
    cfg = fe3lite.SimConfig(max_heading_rate_deg_s=RATE_DEG_S)
    sc = fe3lite.generate("paper", 1, seed=3, params={"relative_heading_deg": [90.0, 90.0], "side": side})
    sim = fe3lite.Simulator(1, cfg)
    sim.reset(sc)
    x = sim.state[0].double().numpy()
    p0 = x[[S.own_x, S.own_y]]
    psi0 = math.atan2(x[S.own_hx], x[S.own_hy])     # clockwise from north
    mirror = x[S.mirror]                             # the route-frame offset turns left for a left encounter
    va, dt = x[S.own_airspeed], cfg.substep_dt_s
    delta = mirror * math.radians(RATE_DEG_S) * dt
    n_turn = 45.0 / (RATE_DEG_S * dt)                # 64.29 substeps
    omega = delta / dt

    def discrete(n):
        """p0 + sum_{k=1..n} va dt (sin, cos)(psi0 + k delta), summed in closed form."""
        if n == 0:
            return p0.copy()
        mid = psi0 + (n + 1) * delta / 2
        amp = va * dt * math.sin(n * delta / 2) / math.sin(delta / 2)
        return p0 + amp * np.array([math.sin(mid), math.cos(mid)])

    def arc(t):
        c = psi0 + omega * t
        return p0 + (va / omega) * np.array([math.cos(psi0) - math.cos(c), math.sin(c) - math.sin(psi0)])

    n_full = int(n_turn)
    psi_end = psi0 + mirror * math.radians(45.0)
    p_turn = discrete(n_full) + va * dt * np.array([math.sin(psi_end), math.cos(psi_end)])
    for step in range(1, 12):
        sim.step(torch.tensor([90]))
        assert int(sim.phase[0]) == Phase.CONNECTED
        x = sim.state[0].double().numpy()
        n = step * cfg.n_substeps
        p = x[[S.own_x, S.own_y]]
        psi = math.atan2(x[S.own_hx], x[S.own_hy])
        if n <= n_full:
            np.testing.assert_allclose(psi, psi0 + n * delta, atol=2e-5)
            np.testing.assert_allclose(p, discrete(n), atol=0.02)
            # the discrete turn leads the continuous arc by half a substep's turn at most
            assert np.linalg.norm(p - arc(n * dt)) <= va * n * dt * abs(delta) / 2 + 0.02
            np.testing.assert_allclose(np.linalg.norm(p - (p0 + (va / omega) * np.array(
                [math.cos(psi0), -math.sin(psi0)]))), abs(va / omega), atol=va * dt)
        else:
            np.testing.assert_allclose(psi, psi_end, atol=2e-5)
            straight = (n - n_full - 1) * va * dt
            np.testing.assert_allclose(p, p_turn + straight * np.array([math.sin(psi_end), math.cos(psi_end)]),
                                       atol=0.02)
    np.testing.assert_allclose(x[S.own_path_m] - sim.state[0, S.connect_time_s].item() * va, 11 * va, rtol=1e-5)


# ------------------------------------------------------------------ connection time ---
def connection_time(dpsi_deg, speed, cfg, distance=4000.0):
    """First decision-step time of detection, and which condition decided it (see module doc)."""
    s = math.sin(math.radians(dpsi_deg) / 2)
    t_range = (distance - cfg.broadcast_range_m / (2 * s)) / speed
    t_look = distance / speed - cfg.lookahead_s - cfg.nmac_radius_m / (2 * speed * s)
    t = max(t_range, t_look, 0.0)
    return t, ("range" if t_range >= t_look else "lookahead")


@SETTINGS
@given(st.floats(20.0, 160.0), st.floats(12.0, 30.0))
def test_connection_time_is_the_analytic_one(dpsi, speed):
    t, _ = connection_time(dpsi, speed, fe3lite.SimConfig())
    if t > 0 and abs(t - round(t)) < 2e-3:       # a detection within float32 reach of a decision step
        return
    params = {"relative_heading_deg": [dpsi, dpsi], "own_speed_m_s": [speed, speed],
              "intruder_speed_m_s": [speed, speed]}
    sim = fe3lite.Simulator(1)
    sim.reset(fe3lite.generate("paper", 1, seed=0, params=params))
    assert int(sim.phase[0]) == Phase.CONNECTED
    assert float(sim.state[0, S.connect_time_s]) == math.ceil(t)


@pytest.mark.parametrize("dpsi", [110.0, 120.0, 133.0, 145.0, 160.0])
def test_memorandum_connection_time_when_the_broadcast_range_decides(dpsi):
    """The memorandum's geometry: t = 200 - 150 / sin(dpsi/2), rounded up to the decision step."""
    t = 200.0 - 150.0 / math.sin(math.radians(dpsi) / 2)
    assert connection_time(dpsi, 20.0, fe3lite.SimConfig()) == (pytest.approx(t), "range")
    sim = fe3lite.Simulator(1)
    sim.reset(fe3lite.generate("paper", 1, seed=0, params={"relative_heading_deg": [dpsi, dpsi]}))
    x = sim.state[0].double().numpy()
    assert x[S.connect_time_s] == math.ceil(t)
    assert x[S.range_m] <= 6000.0 < 2 * (4000.0 - 20.0 * (x[S.connect_time_s] - 1)) * math.sin(math.radians(dpsi) / 2)
