"""Helpers shared by the tests/test_sim_*.py files: random connected states, twin comparison."""

import math

import numpy as np
import torch

import fe3lite
from fe3lite.layout import FLAGS, STATE, F, O, Phase, S

# scenario options that exercise every branch of the reset geometry
VARIED = {"side": "both", "wind_speed_m_s": [0.0, 8.0], "own_speed_m_s": [12.0, 25.0],
          "intruder_speed_m_s": [12.0, 25.0], "crossing_time_offset_s": [-5.0, 5.0]}

# absolute float32 tolerance per unit of a state column (the twin is float64)
ATOL_BY_UNIT = {"m": 2e-2, "s": 2e-3, "J": 2e-1, "W": 1e-3, "m/s": 1e-4, "-": 1e-5, "deg": 1e-4}
RTOL = 2e-6


def random_connected(sim, seed, *, scenarios=None):
    """Fill every row of sim with a random CONNECTED state: a reset scenario whose vehicles are
    then put at random places, headings and times. A mix of far, close (NMAC within a step),
    intruder-about-to-leave and near-time-limit rows, so every branch of the step runs."""
    b = sim.batch_size
    rng = np.random.default_rng(seed)
    if scenarios is None:
        scenarios = fe3lite.generate("paper", b, seed=seed, params=VARIED)
    sim.reset(scenarios)
    st = sim.state.double().numpy().copy()
    fl = sim.flags.numpy().copy()
    kind = rng.integers(0, 4, b)          # 0 far, 1 close, 2 intruder leaving, 3 near time limits
    cp = st[:, [S.cp_x, S.cp_y]]
    own = cp + rng.uniform(-3000, 3000, (b, 2))
    psi = rng.uniform(-math.pi, math.pi, b)
    # intruder on its route (it flies its route heading), somewhere before its destination
    dest_i = st[:, [S.intr_xd, S.intr_yd]]
    start_i = st[:, [S.intr_x0, S.intr_y0]]
    along = rng.uniform(0.0, 1.0, b)[:, None]
    along[kind == 2] = 1.0 - rng.uniform(0.0, 0.003, (int((kind == 2).sum()), 1))
    intr = start_i + (dest_i - start_i) * along
    close = kind == 1
    own[close] = intr[close] + rng.uniform(-250, 250, (int(close.sum()), 2))
    st[:, S.own_x], st[:, S.own_y] = own[:, 0], own[:, 1]
    st[:, S.own_hx], st[:, S.own_hy] = np.sin(psi), np.cos(psi)
    st[:, S.intr_x], st[:, S.intr_y] = intr[:, 0], intr[:, 1]
    st[:, S.dist_to_dest_m] = np.hypot(st[:, S.own_xd] - own[:, 0], st[:, S.own_yd] - own[:, 1])
    fl[:, F.steps] = rng.integers(0, 100, b)
    # simulated time consistent with the intruder's progress along its route
    fl[:, F.substeps] = np.round(along[:, 0] * st[:, S.intr_arrival_time_s] / sim.config.substep_dt_s)
    late = kind == 3
    fl[late, F.steps] = int(round(sim.config.agent_time_limit_s / sim.config.decision_dt_s)) - 1
    st[:, S.time_s] = fl[:, F.substeps] * sim.config.substep_dt_s
    st[:, S.agent_time_s] = fl[:, F.steps] * sim.config.decision_dt_s
    st[:, S.own_energy_j] = rng.uniform(0, 40000, b)
    st[:, S.own_path_m] = rng.uniform(0, 4000, b)
    st[:, S.min_sep_connected_m] = rng.uniform(100, 6000, b)
    fl[:, F.phase] = Phase.CONNECTED
    fl[:, F.own_arrived] = 0
    fl[:, F.intr_arrived] = 0
    sim.state.copy_(torch.from_numpy(st))
    sim.flags.copy_(torch.from_numpy(fl))
    return rng


# columns that jump when d_cpa crosses the NMAC radius (t_in/t_out between +-inf and finite)
TANGENT_COLUMNS = (S.t_in_s, S.t_out_s, S.time_to_conflict_s)


def tangent_rows(twin_state, radius_m, scale=1.0):
    """Rows whose predicted miss distance is within float32 reach of the NMAC radius. After a
    resolution the direct leg grazes the radius by construction, so these are common there."""
    d = np.asarray(twin_state)[:, S.d_cpa_m]
    return np.abs(d - radius_m) < 5 * ATOL_BY_UNIT["m"] * scale


def as_f64(x):
    return np.array(x.cpu().numpy() if isinstance(x, torch.Tensor) else x, dtype=np.float64)


def reward_atol(config) -> float:
    """Tolerance of the reward column: the energy-to-go term is a float32 difference of two
    ~20 kJ energies (ATOL_BY_UNIT["J"] / 10 in reward units), the other terms are small."""
    rc = config.reward
    return max(1e-5, abs(rc.w_energy_to_go) * ATOL_BY_UNIT["J"] / 10 / rc.energy_unit_j)


def assert_state_close(kernel_state, twin_state, *, scale=1.0, radius_m=fe3lite.units.NMAC_RADIUS_M, what="",
                       reward_atol=1e-5):
    """Compare a float32 kernel state with the float64 twin, column by column (inf == inf).

    In rows where d_cpa grazes the NMAC radius, t_in/t_out/time-to-conflict are not compared
    (there a float32 rounding decides between 'no predicted NMAC' and a tangent one)."""
    k, t = as_f64(kernel_state), as_f64(twin_state)
    tangent = tangent_rows(t, radius_m, scale)
    for j, col in enumerate(STATE.columns):
        a, b = k[:, j], t[:, j]
        same_inf = np.isinf(a) & (a == b)
        atol = ATOL_BY_UNIT.get(col.unit, 1e-4) * scale
        if col.name == "reward":
            atol = reward_atol * scale
        with np.errstate(invalid="ignore"):
            ok = same_inf | (np.abs(a - b) <= atol + RTOL * scale * np.abs(b))
        if j in TANGENT_COLUMNS:
            ok |= tangent
        if not ok.all():
            r = int(np.argmin(ok))
            raise AssertionError(f"{what}state column {col.name} differs in row {r}: kernel {a[r]!r}, "
                                 f"twin {b[r]!r} (atol {atol})")


def assert_obs_close(kernel_obs, twin_obs, twin_state, *, atol=2e-5, radius_m=fe3lite.units.NMAC_RADIUS_M,
                     what=""):
    """Observations agree (time to conflict left out where d_cpa grazes the NMAC radius)."""
    k, t = as_f64(kernel_obs), as_f64(twin_obs)
    tangent = tangent_rows(twin_state, radius_m, atol / 2e-5)
    k[tangent, O.time_to_conflict] = t[tangent, O.time_to_conflict]
    np.testing.assert_allclose(k, t, atol=atol, err_msg=f"{what}observation")


def assert_flags_equal(kernel_flags, twin_flags, what=""):
    k, t = as_f64(kernel_flags), as_f64(twin_flags)
    for j, name in enumerate(FLAGS.names):
        if not np.array_equal(k[:, j], t[:, j]):
            r = int(np.argmax(k[:, j] != t[:, j]))
            raise AssertionError(f"{what}flag {name} differs in row {r}: kernel {k[r, j]}, twin {t[r, j]}")
