"""The float64 NumPy twin of the Taichi kernels in ``_kernels.py``: slow, readable, the test oracle.

Every function here mirrors the ``@ti.func`` / ``@ti.kernel`` of the same name, statement for
statement: the same substep order (turn within the rate limit, move, arrival, then the NMAC
test), the same rotation of heading unit vectors, the same decision-rate guidance (direct-to
commands aimed once per decision step), the same detection, resolution, truncation, reward
and observation. The only intended difference is precision: float64 here, float32 in the
kernels. The tests run both on the same states and compare them column by column.

The twin works on one scenario row at a time, on the buffers of ``layout.py``:

- ``st``: float64 array of len(STATE) (``layout.S`` indices), ``fl``: int64 array of
  len(FLAGS) (``layout.F``), ``ob``: float64 array of len(OBS);
- ``prm``: the float64 parameter vector of ``params.pack(cfg)`` (``params.P`` indices).

``detect_np`` is the vectorised twin of the public ``detect.detect``; ``ReferenceSim`` runs
the row functions over a batch with the interface of ``Simulator`` (NumPy arrays instead of
tensors).
"""

import math

import numpy as np

from .config import SimConfig
from .layout import FLAGS, OBS, OBS_DIM, SCENARIO, STATE, F, Phase, S, buffer_column
from .params import EPS_DIST_M, EPS_V2, OBS_BOUNDS, OFFSET_TABLE, POWER_NAMES, TIME_EPS_S, P, pack
from .power import power_parts_from_values
from .scenarios import ScenarioSet, validate_table
from .units import NMAC_HEIGHT_M

INF = math.inf
OBS_LO = np.array([c.low for c in OBS.columns])
OBS_HI = np.array([c.high for c in OBS.columns])


def vec2(x, y):
    return np.array([x, y], dtype=np.float64)


def norm(v):
    return math.sqrt(v.dot(v))


# ---------------------------------------------------------------- physics ----------
def power_w(prm, vh, vz, yaw_rate):
    """Power required (W) at horizontal/vertical airspeed vh, vz (m/s) and yaw rate (rad/s),
    with the constants of the packed parameter vector (the model itself is ``power.py``)."""
    values = {name: float(prm[P.mass + k]) for k, name in enumerate(POWER_NAMES)}
    return float(power_parts_from_values(values, vh, vz, yaw_rate)["total"])


def wind_heading(u, w, airspeed):
    """Heading unit vector whose air velocity plus the wind w tracks the course u (unit)."""
    n = vec2(u[1], -u[0])                    # right of u
    s = min(max(-w.dot(n) / airspeed, -1.0), 1.0)
    return u * math.sqrt(1.0 - s * s) + n * s


def rotate_toward(h, c, cos_max, sin_max):
    """Turn heading h towards command c by at most the substep's rate limit.

    Returns (h', dot, cross, limited): dot and cross of h with c, and whether the limit bound."""
    dot = h.dot(c)
    cross = h[0] * c[1] - h[1] * c[0]        # < 0: c is to the right (clockwise)
    out = c
    limited = dot < cos_max
    if limited:
        s = -sin_max if cross > 0.0 else sin_max
        nh = vec2(h[0] * cos_max + h[1] * s, h[1] * cos_max - h[0] * s)
        out = nh / norm(nh)
    return out, dot, cross, limited


def rotate(u, c, s):
    """u rotated clockwise (to the right) by the angle with cosine c and sine s."""
    return vec2(u[0] * c + u[1] * s, u[1] * c - u[0] * s)


def cpa_detect(r, v, dz, dvz, radius, height, lookahead, broadcast):
    """State-based detection (docs/spec.md §3) for relative position r = p_i - p_o and relative velocity
    v = v_i - v_o (arrays, last axis 2); dz, dvz vertical (broadcastable). Vectorised.

    Returns t_cpa, d_cpa, t_in, t_out, conflict (float64 arrays and a bool array)."""
    r = np.asarray(r, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    dz = np.asarray(dz, dtype=np.float64)
    dvz = np.asarray(dvz, dtype=np.float64)
    vv = np.sum(v * v, axis=-1)
    moving = vv > EPS_V2
    vv_safe = np.where(moving, vv, 1.0)
    t_cpa = np.where(moving, -np.sum(r * v, axis=-1) / vv_safe, 0.0)
    m = r + v * t_cpa[..., None]
    d_cpa2 = np.sum(m * m, axis=-1)
    inside = d_cpa2 < radius * radius
    dt = np.sqrt(np.maximum(radius * radius - d_cpa2, 0.0)) / np.sqrt(vv_safe)
    # inside the circle with no relative motion: inside forever
    t_in_h = np.where(inside, np.where(moving, t_cpa - dt, -INF), INF)
    t_out_h = np.where(inside, np.where(moving, t_cpa + dt, INF), -INF)
    climbing = np.abs(dvz) > EPS_V2
    dvz_safe = np.where(climbing, dvz, 1.0)
    t1 = (-height - dz) / dvz_safe
    t2 = (height - dz) / dvz_safe
    apart = np.abs(dz) >= height               # level, vertically separated: never overlaps
    t_in_v = np.where(climbing, np.minimum(t1, t2), np.where(apart, INF, -INF))
    t_out_v = np.where(climbing, np.maximum(t1, t2), np.where(apart, -INF, INF))
    t_in = np.maximum(t_in_h, t_in_v)
    t_out = np.minimum(t_out_h, t_out_v)
    conflict = ((np.sum(r * r, axis=-1) <= broadcast * broadcast) & (t_in <= t_out) & (t_out > 0.0)
                & (t_in <= lookahead))
    return t_cpa, np.sqrt(d_cpa2), t_in, t_out, conflict


def detect_np(own_pos, own_vel, intruder_pos, intruder_vel, *, radius_m, lookahead_s,
              broadcast_range_m=math.inf, vertical_m=NMAC_HEIGHT_M, own_alt=None, intruder_alt=None,
              own_vs=None, intruder_vs=None) -> dict:
    """Float64 twin of ``detect.detect`` on NumPy arrays ((B, 2) positions/velocities, (B,)
    altitudes and vertical speeds, default 0); returns the same dict of (B,) arrays."""
    op, ov = np.asarray(own_pos, dtype=np.float64), np.asarray(own_vel, dtype=np.float64)
    ip, iv = np.asarray(intruder_pos, dtype=np.float64), np.asarray(intruder_vel, dtype=np.float64)
    z = np.zeros(op.shape[:-1])
    oz, iz, ovs, ivs = (z if a is None else np.asarray(a, dtype=np.float64)
                        for a in (own_alt, intruder_alt, own_vs, intruder_vs))
    t_cpa, d_cpa, t_in, t_out, conflict = cpa_detect(ip - op, iv - ov, iz - oz, ivs - ovs, radius_m, vertical_m,
                                                     lookahead_s, broadcast_range_m)
    return {"t_cpa": t_cpa, "d_cpa": d_cpa, "t_in": t_in, "t_out": t_out, "in_conflict": conflict}


# ------------------------------------------------------------ per-row helpers -------
def _own(st):
    return vec2(st[S.own_x], st[S.own_y]), vec2(st[S.own_hx], st[S.own_hy])


def _intr(st):
    return vec2(st[S.intr_x], st[S.intr_y]), vec2(st[S.intr_hx], st[S.intr_hy])


def _wind(st):
    return vec2(st[S.wind_x], st[S.wind_y])


def _velocities(st, fl):
    w = _wind(st)
    _, ho = _own(st)
    _, hi = _intr(st)
    vo = st[S.own_airspeed] * ho + w
    if fl[F.own_arrived] != 0:
        vo = vec2(0.0, 0.0)
    vi = st[S.intr_airspeed] * hi + w
    if fl[F.intr_arrived] != 0:
        vi = vec2(0.0, 0.0)
    return vo, vi


def _direct_command(p, h, dest, w, airspeed):
    """Heading command that tracks the straight line to dest (h if already there)."""
    d = dest - p
    dn = norm(d)
    c = h
    if dn > EPS_DIST_M:
        c = wind_heading(d / dn, w, airspeed)
    return c


def _turn(h, cmd, cos_max, sin_max, turn_angle):
    """Turn heading h towards cmd within the substep's rate limit.
    Returns (h', turned angle (only if turn_angle), whether the rate limit bound)."""
    h, dot, cross, limited = rotate_toward(h, cmd, cos_max, sin_max)
    turned = 0.0
    if turn_angle:
        turned = math.atan2(abs(cross), dot)
        if limited:
            turned = math.atan2(sin_max, cos_max)
    return h, turned, limited


def compensated_add(p, lo, step):
    """(p + lo) + step as a pair (p', lo'), Kahan summation (twin of the kernel's)."""
    y = step + lo
    t = p + y
    return t, y - (t - p)


def _move(p, lo, step, step2, dest, direct, settled):
    """Move by one substep's displacement (p + lo the position as a compensated pair); when
    flying direct, detect arrival (destination within this substep's travel, or already passed
    once the heading has settled on the command). Returns (p, lo, fraction flown, arrived)."""
    frac = 1.0
    arrived = 0
    d = dest - p
    if direct and (d.dot(d) <= step2 or (settled and d.dot(step) <= 0.0)):
        frac = min(math.sqrt(d.dot(d) / step2), 1.0)
        p = dest
        lo = vec2(0.0, 0.0)
        arrived = 1
    else:
        p, lo = compensated_add(p, lo, step)
    return p, lo, frac, arrived


def advance(prm, st, fl, own_direct, cmd_own, stop_on_nmac):
    """Fly the row for one decision step (twin of the kernel's ``advance``).

    Returns (ownship energy J, NMAC happened, min squared horizontal range m^2 with the intruder
    present)."""
    dt = prm[P.substep_dt]
    n_sub = int(prm[P.n_substeps])
    cmax = prm[P.turn_cos]
    smax = prm[P.turn_sin]
    radius2 = prm[P.nmac_radius] * prm[P.nmac_radius]
    vertical = abs(st[S.intr_alt] - st[S.own_alt]) < prm[P.nmac_height]
    w = _wind(st)
    po, ho = _own(st)
    pi, hi = _intr(st)
    lo_o = vec2(st[S.own_x_lo], st[S.own_y_lo])
    lo_i = vec2(st[S.intr_x_lo], st[S.intr_y_lo])
    dest_o = vec2(st[S.own_xd], st[S.own_yd])
    dest_i = vec2(st[S.intr_xd], st[S.intr_yd])
    va_o = st[S.own_airspeed]
    va_i = st[S.intr_airspeed]
    p_straight = st[S.own_power_w]
    turn_load = prm[P.include_turn_load] > 0.5
    own_arr = int(fl[F.own_arrived])
    intr_arr = int(fl[F.intr_arrived])
    n = int(fl[F.substeps])
    # guidance at the decision rate: the direct-to command is aimed once per decision step; the
    # intruder holds its route heading and the ownship its command once it has turned onto it
    if own_direct:
        cmd_own = _direct_command(po, ho, dest_o, w, va_o)
    step_i = (va_i * hi + w) * dt
    step_i2 = step_i.dot(step_i)
    step_c = (va_o * cmd_own + w) * dt
    step_c2 = step_c.dot(step_c)
    len_c = math.sqrt(step_c2)
    on_cmd = False
    energy = 0.0
    path = 0.0
    nmac = 0
    min_r2 = INF
    for _ in range(n_sub):
        if own_arr == 0:
            step, step2, flown, turned = step_c, step_c2, len_c, 0.0
            if not on_cmd:
                ho, turned, limited = _turn(ho, cmd_own, cmax, smax, turn_load)
                if limited:
                    step = (va_o * ho + w) * dt
                    step2 = step.dot(step)
                    flown = math.sqrt(step2)
                else:
                    on_cmd = True
            po, lo_o, frac, arr = _move(po, lo_o, step, step2, dest_o, own_direct, on_cmd)
            pw = p_straight
            if turn_load:
                pw = power_w(prm, va_o, 0.0, turned / dt)
            energy += pw * dt * frac
            path += flown * frac
            if arr != 0:
                own_arr = 1
                st[S.arrival_time_s] = (n + frac) * dt
        if intr_arr == 0:
            pi, lo_i, _frac_i, intr_arr = _move(pi, lo_i, step_i, step_i2, dest_i, True, True)
        n += 1
        if intr_arr == 0:
            r = pi - po
            r2 = r.dot(r)
            min_r2 = min(min_r2, r2)
            if r2 < radius2 and vertical:
                nmac = 1
                if stop_on_nmac:
                    break
        if own_arr != 0 and not stop_on_nmac:
            break
    st[S.own_x], st[S.own_y] = po
    st[S.own_hx], st[S.own_hy] = ho
    st[S.intr_x], st[S.intr_y] = pi
    st[S.own_x_lo], st[S.own_y_lo] = lo_o
    st[S.intr_x_lo], st[S.intr_y_lo] = lo_i
    fl[F.own_arrived] = own_arr
    fl[F.intr_arrived] = intr_arr
    fl[F.substeps] = n
    st[S.time_s] = n * dt
    st[S.own_energy_j] += energy
    st[S.own_path_m] += path
    st[S.dist_to_dest_m] = norm(dest_o - po)
    return energy, nmac, min_r2


def detect_row(prm, st, fl):
    """Conflict detection of the row at its current state; writes the detection columns.
    Returns (conflict, t_cpa, own velocity, intruder velocity)."""
    po, _ = _own(st)
    pi, _ = _intr(st)
    vo, vi = _velocities(st, fl)
    t_cpa, d_cpa, t_in, t_out, conflict = (
        x.item() for x in cpa_detect(pi - po, vi - vo, st[S.intr_alt] - st[S.own_alt], 0.0, prm[P.nmac_radius],
                                     prm[P.nmac_height], prm[P.lookahead], prm[P.broadcast_range]))
    if fl[F.intr_arrived] != 0:           # the intruder has left the airspace
        conflict = False
        t_in = INF
        t_out = -INF
    tc = prm[P.lookahead]
    if conflict:
        tc = max(t_in, 0.0)
    st[S.range_m] = norm(pi - po)
    st[S.t_cpa_s] = t_cpa
    st[S.d_cpa_m] = d_cpa
    st[S.t_in_s] = t_in
    st[S.t_out_s] = t_out
    st[S.time_to_conflict_s] = tc
    return conflict, t_cpa, vo, vi


def direct_leg(st):
    """Ownship's direct leg to its destination from where it is: (ground velocity, time s)."""
    po, _ = _own(st)
    d = vec2(st[S.own_xd], st[S.own_yd]) - po
    w = _wind(st)
    va = st[S.own_airspeed]
    dn = st[S.dist_to_dest_m]
    vg = vec2(0.0, 0.0)
    t = 0.0
    if dn > EPS_DIST_M:
        u = d / dn
        vg = va * wind_heading(u, w, va) + w
        t = dn / vg.dot(u)
    return vg, t


def line_of_sight_clear(prm, st, fl, vi):
    """docs/spec.md §3 'resolved': flying direct now, the predicted minimum horizontal distance to the
    intruder until the ownship arrives (or the intruder leaves) is >= R_nmac (1 + margin)."""
    clear = True
    vertical = abs(st[S.intr_alt] - st[S.own_alt]) < prm[P.nmac_height]
    if fl[F.intr_arrived] == 0 and vertical:
        po, _ = _own(st)
        pi, _ = _intr(st)
        vo, t_own = direct_leg(st)
        horizon = min(t_own, st[S.intr_arrival_time_s] - st[S.time_s])
        r = pi - po
        v = vi - vo
        vv = v.dot(v)
        ts = 0.0
        if vv > EPS_V2:
            ts = min(max(-r.dot(v) / vv, 0.0), horizon)
        m = r + v * ts
        rr = prm[P.resolve_radius]
        clear = m.dot(m) >= rr * rr
    return clear


def observation_features(st, t_cpa, vo, vi):
    """The ten Table-2 quantities of the row in SI units, route frame, mirrored (unscaled)."""
    u = vec2(st[S.route_ux], st[S.route_uy])
    n = vec2(u[1], -u[0])
    mir = st[S.mirror]
    cp = vec2(st[S.cp_x], st[S.cp_y])
    po, _ = _own(st)
    pi, _ = _intr(st)
    rel_o = po - cp
    at_cpa = po + vo * max(t_cpa, 0.0) - cp          # predicted position at the CPA (docs/spec.md §4.1)
    rel = pi - po
    relv = vi - vo
    return np.array([
        st[S.time_s], st[S.time_to_conflict_s],
        mir * rel_o.dot(n), rel_o.dot(u),
        mir * at_cpa.dot(n), at_cpa.dot(u),
        mir * rel.dot(n), rel.dot(u),
        mir * relv.dot(n), relv.dot(u),
    ])


def scale_observation(feats, prm=None):
    """Scale Table-2 features to [-1, 1] by their bounds, clipped (works on any leading shape);
    the bounds of the parameter vector ``prm`` (params.OBS_BOUNDS), else layout.OBS's."""
    lo, hi = (OBS_LO, OBS_HI) if prm is None else (prm[OBS_BOUNDS:OBS_BOUNDS + 2 * OBS_DIM:2],
                                                     prm[OBS_BOUNDS + 1:OBS_BOUNDS + 2 * OBS_DIM:2])
    return np.clip(2.0 * (feats - lo) / (hi - lo) - 1.0, -1.0, 1.0)


def write_obs(prm, st, ob, t_cpa, vo, vi):
    ob[:] = scale_observation(observation_features(st, t_cpa, vo, vi), prm)


def finish_detection(prm, st, fl, ob):
    conflict, t_cpa, vo, vi = detect_row(prm, st, fl)
    write_obs(prm, st, ob, t_cpa, vo, vi)
    return conflict, vi


# ------------------------------------------------------------------- kernels --------
def reset_row(prm, src_row):
    """Twin of ``reset_kernel`` for one row: load a scenario row (16 values, ``layout.SCENARIO``)
    and fly it to the first detection of its conflict. Returns new (st, fl, ob) arrays;
    ``decisions_total`` starts at 0 (the simulator keeps it across resets)."""
    src = np.asarray(src_row, dtype=np.float64)
    st = np.zeros(len(STATE))
    fl = np.zeros(len(FLAGS), dtype=np.int64)
    ob = np.zeros(OBS_DIM)
    st[:S.cp_y + 1] = src[:S.cp_y + 1]
    po = vec2(src[S.own_x0], src[S.own_y0])
    pi = vec2(src[S.intr_x0], src[S.intr_y0])
    route = vec2(src[S.own_xd], src[S.own_yd]) - po
    u = route / norm(route)
    ui = vec2(src[S.intr_xd], src[S.intr_yd]) - pi
    ui = ui / norm(ui)
    w = vec2(src[S.wind_x], src[S.wind_y])
    va_o = src[S.own_airspeed]
    ho = wind_heading(u, w, va_o)
    hi = wind_heading(ui, w, src[S.intr_airspeed])
    st[S.route_ux], st[S.route_uy] = u
    st[S.mirror] = 1.0
    if ui.dot(vec2(u[1], -u[0])) > 0.0:   # intruder moving to the right: it comes from the left
        st[S.mirror] = -1.0
    p_straight = power_w(prm, va_o, 0.0, 0.0)
    st[S.own_power_w] = p_straight
    st[S.route_energy_j] = p_straight * norm(route) / (va_o * ho + w).dot(u)
    st[S.own_x], st[S.own_y] = po
    st[S.own_hx], st[S.own_hy] = ho
    st[S.intr_x], st[S.intr_y] = pi
    st[S.intr_hx], st[S.intr_hy] = hi
    st[S.dist_to_dest_m] = norm(route)
    route_i = vec2(src[S.intr_xd], src[S.intr_yd]) - pi
    st[S.intr_arrival_time_s] = norm(route_i) / (src[S.intr_airspeed] * hi + w).dot(ui)
    st[S.min_sep_connected_m] = INF
    st[S.min_sep_after_m] = INF
    st[S.arrival_time_s] = -1.0
    st[S.end_time_s] = -1.0
    st[S.connect_time_s] = -1.0
    fl[F.phase] = Phase.APPROACH
    fl[F.last_action] = -1
    while True:
        conflict, _vi = finish_detection(prm, st, fl, ob)
        if conflict:
            fl[F.phase] = Phase.CONNECTED
            st[S.connect_time_s] = st[S.time_s]
            st[S.connect_tc_s] = st[S.time_to_conflict_s]
            st[S.min_sep_connected_m] = st[S.range_m]
            break
        if fl[F.own_arrived] != 0 or st[S.time_s] >= prm[P.sim_time_limit]:
            fl[F.phase] = Phase.NO_CONFLICT
            break
        advance(prm, st, fl, True, None, False)
    return st, fl, ob


def step_row(prm, st, fl, ob, action):
    """Twin of ``step_kernel`` for one row (mutates st, fl, ob; rows that are not CONNECTED are
    left untouched). action: the action index. Returns ob."""
    if fl[F.phase] != Phase.CONNECTED:
        return ob
    k = int(action)
    mir = st[S.mirror]
    oc = prm[OFFSET_TABLE + 2 * k]
    osn = prm[OFFSET_TABLE + 2 * k + 1] * mir
    u = vec2(st[S.route_ux], st[S.route_uy])
    w = _wind(st)
    va = st[S.own_airspeed]
    cmd = wind_heading(rotate(u, oc, osn), w, va)
    d0 = st[S.dist_to_dest_m]
    _vg0, t_togo0 = direct_leg(st)
    energy, nmac, min_r2 = advance(prm, st, fl, False, cmd, True)
    d1 = st[S.dist_to_dest_m]
    steps = int(fl[F.steps]) + 1
    fl[F.steps] = steps
    fl[F.decisions_total] += 1
    fl[F.last_action] = k
    st[S.offset_deg] = mir * (k - prm[P.center_action]) * prm[P.offset_step_deg]
    agent_time = steps * prm[P.decision_dt]
    st[S.agent_time_s] = agent_time
    if min_r2 < INF:
        st[S.min_sep_connected_m] = min(st[S.min_sep_connected_m], math.sqrt(min_r2))
    _conflict, vi = finish_detection(prm, st, fl, ob)
    terminated = 0
    resolved = 0
    tc_end = st[S.time_to_conflict_s]
    if nmac != 0:
        terminated = 1
        tc_end = 0.0
    elif line_of_sight_clear(prm, st, fl, vi):
        terminated = 1
        resolved = 1
    truncated = 0
    if terminated == 0 and (agent_time >= prm[P.agent_time_limit] - TIME_EPS_S
                            or st[S.time_s] >= prm[P.sim_time_limit] - TIME_EPS_S):
        truncated = 1
    e_unit = prm[P.energy_unit]
    reward = prm[P.w_energy] * energy / e_unit + prm[P.w_progress] * (d0 - d1) / prm[P.distance_unit]
    _vg, t_direct = direct_leg(st)
    if prm[P.w_energy_to_go] != 0.0:
        reward += prm[P.w_energy_to_go] * st[S.own_power_w] * (t_direct - t_togo0) / e_unit
    extra = 0.0
    if terminated != 0 or truncated != 0:
        extra = st[S.own_energy_j] + st[S.own_power_w] * t_direct - st[S.route_energy_j]
        fl[F.phase] = Phase.ENDED
        st[S.end_time_s] = st[S.time_s]
        st[S.end_tc_s] = tc_end
    if terminated != 0:
        late = 1.0 if tc_end < prm[P.late_threshold] else 0.0
        reward += (prm[P.terminal_base] + prm[P.w_late] * late + prm[P.w_extra_energy] * extra / e_unit
                   + prm[P.w_nmac] * nmac)
    st[S.step_energy_j] = energy
    st[S.step_progress_m] = d0 - d1
    st[S.extra_energy_j] = extra
    st[S.reward] = reward
    fl[F.terminated] = terminated
    fl[F.truncated] = truncated
    fl[F.resolved] = resolved
    fl[F.nmac] = nmac
    return ob


def flyout_row(prm, st, fl, ob, max_steps):
    """Twin of ``flyout_kernel`` for one row: fly an ended row (phase ENDED/FLYOUT) direct to the
    ownship's destination for up to max_steps decision steps (mutates st, fl, ob)."""
    ph = fl[F.phase]
    if ph != Phase.ENDED and ph != Phase.FLYOUT:
        return ob
    fl[F.phase] = Phase.FLYOUT
    vertical = abs(st[S.intr_alt] - st[S.own_alt]) < prm[P.nmac_height]
    rr = prm[P.resolve_radius]
    n = 0
    while n < max_steps and fl[F.own_arrived] == 0 and st[S.time_s] < prm[P.sim_time_limit] - TIME_EPS_S:
        _e, nmac, min_r2 = advance(prm, st, fl, True, None, False)
        if min_r2 < INF:
            st[S.min_sep_after_m] = min(st[S.min_sep_after_m], math.sqrt(min_r2))
            if min_r2 < rr * rr and vertical:
                fl[F.los_after] = 1
        if nmac != 0:
            fl[F.nmac_after] = 1
        n += 1
    if fl[F.own_arrived] != 0 or st[S.time_s] >= prm[P.sim_time_limit] - TIME_EPS_S:
        fl[F.phase] = Phase.FLYOUT_DONE
    finish_detection(prm, st, fl, ob)
    return ob


# ------------------------------------------------------------------ batch -----------
class ReferenceSim:
    """The twin with ``Simulator``'s interface on NumPy buffers: ``state`` float64 (B, len(STATE)),
    ``flags`` int64 (B, len(FLAGS)), ``obs`` float64 (B, 10). Rows run one after another."""

    def __init__(self, batch_size: int, config: SimConfig | None = None):
        if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 1:
            raise ValueError(f"batch_size={batch_size!r} is invalid: must be an int >= 1")
        self.config = config if config is not None else SimConfig()
        if self.config.multi:
            raise ValueError(f"config: SimConfig.n_intruders={self.config.n_intruders}: the NumPy twin models "
                             "pairwise scenarios only (n_intruders=1, obs_intruders=0)")
        if self.config.obs_ownship:
            raise ValueError("config: SimConfig.obs_ownship=True: the NumPy twin writes the Table-2 observation "
                             "only (obs_ownship=False)")
        self.batch_size = batch_size
        self.params = pack(self.config)
        self.n_actions = self.config.n_actions
        self.state = np.zeros((batch_size, len(STATE)))
        self.flags = np.zeros((batch_size, len(FLAGS)), dtype=np.int64)
        self.obs = np.zeros((batch_size, OBS_DIM))
        self._full_flyout = math.ceil(self.config.sim_time_limit_s / self.config.decision_dt_s) + 1

    @classmethod
    def from_buffers(cls, state, flags, obs, config: SimConfig | None = None) -> "ReferenceSim":
        """A twin holding float64 copies of a simulator's buffers (tensors or arrays)."""
        state, flags, obs = (np.array(x.cpu().numpy() if hasattr(x, "cpu") else x) for x in (state, flags, obs))
        ref = cls(len(state), config)
        ref.state[:] = state
        ref.flags[:] = flags
        ref.obs[:] = obs
        return ref

    def column(self, name: str) -> np.ndarray:
        buffer, k = buffer_column(name)
        return getattr(self, buffer)[:, k]

    @property
    def connected(self):
        return self.flags[:, F.phase] == Phase.CONNECTED

    def _rows(self, mask):
        if mask is None:
            return range(self.batch_size)
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (self.batch_size,):
            raise ValueError(f"mask: shape is {mask.shape}, expected ({self.batch_size},)")
        return np.flatnonzero(mask)

    def reset(self, scenarios, mask=None):
        table = scenarios.table if isinstance(scenarios, ScenarioSet) else np.asarray(scenarios, dtype=np.float64)
        if table.shape != (self.batch_size, len(SCENARIO)):
            raise ValueError(f"scenarios: shape is {table.shape}, expected ({self.batch_size}, {len(SCENARIO)})")
        rows = self._rows(mask)
        validate_table(table[rows])
        for i in rows:
            total = self.flags[i, F.decisions_total]
            self.state[i], self.flags[i], self.obs[i] = reset_row(self.params, table[i])
            self.flags[i, F.decisions_total] = total
        return self.obs

    def step(self, action):
        action = np.asarray(action)
        if action.shape != (self.batch_size,) or not np.issubdtype(action.dtype, np.integer):
            raise ValueError(f"action: expected {self.batch_size} integer indices, got {action.dtype} {action.shape}")
        if np.any((action < 0) | (action >= self.n_actions)):
            raise ValueError(f"action: indices must be in 0..{self.n_actions - 1}")
        for i in np.flatnonzero(self.connected):
            step_row(self.params, self.state[i], self.flags[i], self.obs[i], action[i])
        return self.obs

    def flyout(self, mask=None, max_steps: int | None = None):
        max_steps = self._full_flyout if max_steps is None else max_steps
        for i in self._rows(mask):
            flyout_row(self.params, self.state[i], self.flags[i], self.obs[i], max_steps)
