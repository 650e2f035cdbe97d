"""The multirotor power model against the reference values of docs/spec.md §6.5."""

import math

import numpy as np
import pytest
import torch

import fe3lite
from fe3lite.config import PowerConfig
from fe3lite.layout import S
from fe3lite.power import power_parts, power_w

# docs/spec.md §6.5, baseline table: V_h, tilt (deg), T (N), v_i (m/s), P_ind, P_par, P_prof, P_total (W).
# Written as strings: a value is checked to 1e-3 relative or to half a unit of its last printed digit.
BASELINE = """
0  0.00  13.83 5.586 88.85 0.00  12.41 101.3
5  0.76  13.83 4.57  72.77 0.92  12.69 86.4
10 3.04  13.85 2.95  47.06 7.35  13.52 67.9
15 6.82  13.93 2.04  32.74 24.81 14.88 72.4
20 12.00 14.14 1.565 25.45 58.80 16.67 100.9
"""
COLUMNS = ("tilt", "thrust", "v_induced", "induced", "parasite", "profile", "total")


def close_to_printed(value, printed: str):
    want = float(printed)
    decimals = len(printed.split(".")[1]) if "." in printed else 0
    return abs(value - want) <= max(1e-3 * abs(want), 0.5 * 10.0 ** -decimals)


@pytest.mark.parametrize("row", [r.split() for r in BASELINE.strip().splitlines()], ids=lambda r: f"{r[0]}m/s")
def test_baseline_reference_table(row):
    parts = power_parts(float(row[0]))
    for name, printed in zip(COLUMNS, row[1:]):
        value = float(parts[name])
        if name == "tilt":
            value = math.degrees(value)
        assert close_to_printed(value, printed), f"{name} at {row[0]} m/s: {value} vs table {printed}"


def test_projected_plates_variant():
    pc = PowerConfig(drag_mode="projected")
    p20 = power_parts(20.0, config=pc)
    assert close_to_printed(math.degrees(float(p20["tilt"])), "21.4")
    assert close_to_printed(float(p20["thrust"]), "14.86")
    assert close_to_printed(float(p20["parasite"]), "108.4")
    assert close_to_printed(float(p20["total"]), "152.4")
    assert close_to_printed(float(power_w(15.0, config=pc)), "82.5")
    assert close_to_printed(float(power_w(10.0, config=pc)), "69.0")


def test_vertical_climb_values():
    for vz, total, climb in ((3.0, "123.9", "42.0"), (6.0, "157.0", "87.0")):
        p = power_parts(0.0, vz)
        assert close_to_printed(float(p["total"]), total)
        assert close_to_printed(float(p["climb"]), climb)
        # axial climb: the closed form of the momentum equation (docs/spec.md §6.5)
        vh = float(p["v_hover"])
        assert float(p["v_induced"]) == pytest.approx(-vz / 2 + math.sqrt(vz * vz / 4 + vh * vh), rel=1e-9)


def test_hover_identities():
    pc = PowerConfig()
    p = power_parts(0.0)
    weight = pc.mass_kg * pc.gravity_m_s2
    disk = pc.n_rotors * math.pi * (pc.rotor_diameter_m / 2) ** 2
    v_h = math.sqrt(weight / (2 * pc.air_density_kg_m3 * disk))
    assert float(p["thrust"]) == pytest.approx(weight, rel=1e-12)
    assert float(p["v_induced"]) == pytest.approx(v_h, rel=1e-9)         # hover: v_i = v_h
    assert float(p["v_hover"]) == pytest.approx(5.586, abs=5e-4)
    assert float(p["thrust"] * p["v_hover"]) == pytest.approx(77.3, abs=0.05)  # ideal hover power
    assert float(p["total"]) == pytest.approx(pc.kappa * weight * v_h + float(p["profile"]), rel=1e-9)


def test_thrust_times_inflow_is_parasite_plus_climb_power():
    """T V_n = D_h V_h + (W + D_v) V_z with no acceleration (docs/spec.md §6.2)."""
    pc = PowerConfig()
    vh, vz = np.meshgrid(np.linspace(0, 30, 16), np.linspace(0, 8, 9))
    p = power_parts(vh, vz)
    rho = pc.air_density_kg_m3
    d_h = 0.5 * rho * pc.front_plate_area_m2 * vh ** 2
    d_v = 0.5 * rho * pc.top_plate_area_m2 * vz * np.abs(vz)
    v_n = vh * np.sin(p["tilt"]) + vz * np.cos(p["tilt"])
    weight = pc.mass_kg * pc.gravity_m_s2
    np.testing.assert_allclose(p["thrust"] * v_n, d_h * vh + (weight + d_v) * vz, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(p["parasite"], d_h * vh, rtol=1e-12)


def test_high_speed_induced_velocity_and_no_nan_anywhere():
    p = power_parts(60.0)
    assert float(p["v_induced"]) == pytest.approx(float(p["v_hover"]) ** 2 / 60.0, rel=0.05)
    vh, vz = np.meshgrid(np.linspace(0, 30, 61), np.linspace(-10, 10, 41))
    for pc in (PowerConfig(), PowerConfig(drag_mode="projected"), PowerConfig(include_turn_load=True)):
        parts = power_parts(vh, vz, 0.5, pc)
        for k, v in parts.items():
            assert np.all(np.isfinite(v)), k
        assert np.all(parts["total"] >= parts["profile"])      # no regeneration in descent


def test_turn_load_thrust_values():
    """docs/spec.md §6.4: thrust at 20 m/s for yaw rates 3, 5, 10, 15 deg/s."""
    pc = PowerConfig(include_turn_load=True)
    for rate, want in ((0, "14.14"), (3, "14.22"), (5, "14.35"), (10, "14.97"), (15, "15.95")):
        assert close_to_printed(float(power_parts(20.0, 0.0, math.radians(rate), pc)["thrust"]), want)
    assert float(power_w(20.0, 0.0, 0.2)) == float(power_w(20.0))       # off by default


def test_simulator_uses_airspeed_not_ground_speed():
    """Wind changes the ground speed (so the route energy), never the power at a given airspeed."""
    calm = fe3lite.generate("paper", 8, seed=3)
    windy = fe3lite.generate("paper", 8, seed=3, params={"wind_speed_m_s": [6.0, 6.0]})
    sims = []
    for scen in (calm, windy):
        sim = fe3lite.Simulator(8)
        sim.reset(scen)
        sims.append(sim)
    p_calm, p_windy = (s.state[:, S.own_power_w] for s in sims)
    assert torch.equal(p_calm, p_windy)
    assert float(p_calm[0]) == pytest.approx(float(power_w(20.0)), rel=1e-6)
    # route energy = power x time on the route, at the ground speed of a vehicle crabbing into the wind
    e_calm, e_windy = (s.state[:, S.route_energy_j].double().numpy() for s in sims)
    np.testing.assert_allclose(e_calm, float(power_w(20.0)) * 400.0, rtol=1e-6)
    wx, wy = windy.column("wind_x"), windy.column("wind_y")      # the ownship route points north
    ground_speed = 20.0 * np.sqrt(1.0 - (wx / 20.0) ** 2) + wy
    np.testing.assert_allclose(e_windy, float(power_w(20.0)) * 8000.0 / ground_speed, rtol=1e-5)
    assert len(set(np.sign(wy))) == 2          # both head and tail winds were drawn
