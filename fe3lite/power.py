"""Multirotor power required (docs/spec.md §6): a float64 NumPy reference.

P_total = induced + parasite + climb + profile, from momentum theory with the forward-flight
induced velocity solved by 6 Newton iterations (branch-free, as in the Taichi version in
``_kernels.py``, which is checked against this one). Power uses airspeed, not ground speed.
Descent is clamped (V_n >= 0); the vortex-ring and windmill-brake states are not modelled.
"""

import numpy as np

from .config import PowerConfig
from .params import power_values

NEWTON_ITERATIONS = 6
DRAG_PASSES = 12  # fixed-point passes on the tilt angle for drag_mode="projected" (converged to 1e-4 W)


def power_parts(airspeed_h, airspeed_v=0.0, yaw_rate=0.0, config: PowerConfig = PowerConfig()) -> dict:
    """Power required and its parts, W, for horizontal/vertical airspeed (m/s) and yaw rate (rad/s).

    Accepts scalars or NumPy arrays (broadcast). Returns a dict of float64 arrays with
    ``total, induced, parasite, climb, profile, thrust, tilt, v_induced, v_hover``.
    """
    return power_parts_from_values(power_values(config), airspeed_h, airspeed_v, yaw_rate)


def power_parts_from_values(p, airspeed_h, airspeed_v=0.0, yaw_rate=0.0) -> dict:
    """``power_parts`` with the model's constants given as a mapping with the keys of
    ``params.power_values`` (what the NumPy twin reads from a packed parameter vector)."""
    vh = np.abs(np.asarray(airspeed_h, dtype=np.float64))
    vz = np.asarray(airspeed_v, dtype=np.float64)
    yaw = np.asarray(yaw_rate, dtype=np.float64)
    m, g, rho = p["mass"], p["gravity"], p["rho"]
    weight = m * g
    fx, fh = p["front_plate"], p["top_plate"]
    turn_force = m * vh * yaw * p["include_turn_load"]

    def forces(fx_eff, fh_eff):
        d_h = 0.5 * rho * fx_eff * vh * vh
        d_v = 0.5 * rho * fh_eff * vz * np.abs(vz)
        t_z = weight + d_v
        return d_h, d_v, t_z, np.arctan2(d_h, t_z)

    d_h, d_v, t_z, tilt = forces(fx, fh)
    if p["projected"]:
        for _ in range(DRAG_PASSES):
            c, s = np.cos(tilt), np.sin(tilt)
            d_h, d_v, t_z, tilt = forces(fx * c + fh * s, fh * c + fx * s)
    thrust = np.sqrt(d_h * d_h + turn_force * turn_force + t_z * t_z)
    c, s = np.cos(tilt), np.sin(tilt)
    v_n = np.maximum(vh * s + vz * c, 0.0)      # descent clamped
    v_t = vh * c - vz * s
    disk_area = p["n_rotors"] * np.pi * p["rotor_radius"] ** 2
    v_hover = np.sqrt(thrust / (2 * rho * disk_area))
    v = v_hover
    vh4 = v_hover ** 4
    for _ in range(NEWTON_ITERATIONS):
        a = v_n + v
        q = a * a + v_t * v_t
        f = v * v * q - vh4
        fp = 2 * v * q + 2 * v * v * a
        v = np.maximum(v - f / fp, 1e-4)
    induced = p["kappa"] * thrust * v
    parasite = d_h * vh
    climb = (weight + d_v) * vz
    mu = v_t / p["tip_speed"]
    profile = p["include_profile"] * p["profile_coef"] * (1 + p["profile_k"] * mu * mu)
    total = np.maximum(induced + parasite + climb + profile, profile) / p["eta_e"]
    return {"total": total, "induced": induced, "parasite": parasite, "climb": climb, "profile": profile,
            "thrust": thrust, "tilt": tilt, "v_induced": v, "v_hover": v_hover}


def power_w(airspeed_h, airspeed_v=0.0, yaw_rate=0.0, config: PowerConfig = PowerConfig()):
    """Total power required, W (see ``power_parts``)."""
    return power_parts(airspeed_h, airspeed_v, yaw_rate, config)["total"]
