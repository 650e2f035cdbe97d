"""Taichi kernels of the simulator: one launch per decision step, per masked reset, per fly-out.

The kernels are module-level (compiled once per process, whatever the number of simulators)
and work in place on the torch tensors declared in ``layout.py``. The outermost loop of every
kernel runs over scenarios and is the only parallel one; the per-scenario logic lives in
``@ti.func``s. Each has a float64 NumPy twin in ``reference.py`` used as the test oracle.

Frame: x east, y north, metres; headings clockwise from north, kept as unit vectors
(east, north) so the substep loop needs no trigonometry.

Do not add ``from __future__ import annotations`` here: it breaks Taichi's kernel annotations.
"""

import taichi as ti

from .layout import FLAGS, OBS, OBS_OWN, STATE, F, Phase, S
from .params import EPS_DIST_M, EPS_V2, OBS_BOUNDS, OFFSET_TABLE, TIME_EPS_S, P
from .power import DRAG_PASSES, NEWTON_ITERATIONS

vec2 = ti.math.vec2
INF = ti.math.inf
N_OBS = len(OBS)
N_OWN = len(OBS_OWN)
N_STATE = len(STATE)
N_FLAGS = len(FLAGS)

f32_2d = ti.types.ndarray(dtype=ti.f32, ndim=2)
f32_1d = ti.types.ndarray(dtype=ti.f32, ndim=1)
i32_2d = ti.types.ndarray(dtype=ti.i32, ndim=2)


# ---------------------------------------------------------------- physics ----------
@ti.func
def power_w(prm: ti.template(), vh, vz, yaw_rate):
    """Power required (W) at horizontal/vertical airspeed vh, vz (m/s), yaw rate (rad/s)."""
    m = prm[P.mass]
    rho = prm[P.rho]
    fx = prm[P.front_plate]
    fh = prm[P.top_plate]
    weight = m * prm[P.gravity]
    d_h = 0.5 * rho * fx * vh * vh
    d_v = 0.5 * rho * fh * vz * ti.abs(vz)
    t_z = weight + d_v
    tilt = ti.atan2(d_h, t_z)
    if prm[P.projected] > 0.5:
        for _ in ti.static(range(DRAG_PASSES)):
            c0 = ti.cos(tilt)
            s0 = ti.sin(tilt)
            d_h = 0.5 * rho * (fx * c0 + fh * s0) * vh * vh
            d_v = 0.5 * rho * (fh * c0 + fx * s0) * vz * ti.abs(vz)
            t_z = weight + d_v
            tilt = ti.atan2(d_h, t_z)
    turn_force = m * vh * yaw_rate * prm[P.include_turn_load]
    thrust = ti.sqrt(d_h * d_h + turn_force * turn_force + t_z * t_z)
    c = ti.cos(tilt)
    s = ti.sin(tilt)
    v_n = ti.max(vh * s + vz * c, 0.0)
    v_t = vh * c - vz * s
    r = prm[P.rotor_radius]
    disk = prm[P.n_rotors] * 3.141592653589793 * r * r
    v_hover = ti.sqrt(thrust / (2.0 * rho * disk))
    v = v_hover
    vh4 = v_hover * v_hover * v_hover * v_hover
    for _ in ti.static(range(NEWTON_ITERATIONS)):
        a = v_n + v
        q = a * a + v_t * v_t
        f = v * v * q - vh4
        fp = 2.0 * v * q + 2.0 * v * v * a
        v = ti.max(v - f / fp, 1e-4)
    mu = v_t / prm[P.tip_speed]
    profile = prm[P.include_profile] * prm[P.profile_coef] * (1.0 + prm[P.profile_k] * mu * mu)
    total = prm[P.kappa] * thrust * v + d_h * vh + (weight + d_v) * vz + profile
    return ti.max(total, profile) / prm[P.eta_e]


@ti.func
def wind_heading(u, w, airspeed):
    """Heading unit vector whose air velocity plus the wind w tracks the course u (unit)."""
    n = vec2(u[1], -u[0])                    # right of u
    s = ti.min(ti.max(-w.dot(n) / airspeed, -1.0), 1.0)
    return u * ti.sqrt(1.0 - s * s) + n * s


@ti.func
def rotate_toward(h, c, cos_max, sin_max):
    """Turn heading h towards command c by at most the substep's rate limit.

    Returns (h', dot, cross, limited): dot and cross of h with c, and whether the rate limit bound."""
    dot = h.dot(c)
    cross = h[0] * c[1] - h[1] * c[0]        # < 0: c is to the right (clockwise)
    out = c
    limited = dot < cos_max
    if limited:
        s = sin_max
        if cross > 0.0:
            s = -sin_max
        nh = vec2(h[0] * cos_max + h[1] * s, h[1] * cos_max - h[0] * s)
        out = nh / nh.norm()
    return out, dot, cross, limited


@ti.func
def rotate(u, c, s):
    """u rotated clockwise (to the right) by the angle with cosine c and sine s."""
    return vec2(u[0] * c + u[1] * s, u[1] * c - u[0] * s)


@ti.func
def cpa_detect(r, v, dz, dvz, radius, height, lookahead, broadcast):
    """State-based detection (docs/spec.md §3, BlueSky's maths) for relative position r = p_i - p_o and
    relative velocity v = v_i - v_o; dz, dvz vertical. Returns t_cpa, d_cpa, t_in, t_out, conflict."""
    vv = v.dot(v)
    t_cpa = 0.0
    if vv > EPS_V2:
        t_cpa = -r.dot(v) / vv
    m = r + v * t_cpa
    d_cpa2 = m.dot(m)
    t_in_h = INF
    t_out_h = -INF
    if d_cpa2 < radius * radius:
        if vv > EPS_V2:
            dt = ti.sqrt(radius * radius - d_cpa2) / ti.sqrt(vv)
            t_in_h = t_cpa - dt
            t_out_h = t_cpa + dt
        else:                                # inside the circle with no relative motion
            t_in_h = -INF
            t_out_h = INF
    t_in_v = -INF
    t_out_v = INF
    if ti.abs(dvz) > EPS_V2:
        t1 = (-height - dz) / dvz
        t2 = (height - dz) / dvz
        t_in_v = ti.min(t1, t2)
        t_out_v = ti.max(t1, t2)
    elif ti.abs(dz) >= height:
        t_in_v = INF
        t_out_v = -INF
    t_in = ti.max(t_in_h, t_in_v)
    t_out = ti.min(t_out_h, t_out_v)
    conflict = (r.dot(r) <= broadcast * broadcast) and (t_in <= t_out) and (t_out > 0.0) and (t_in <= lookahead)
    return t_cpa, ti.sqrt(d_cpa2), t_in, t_out, conflict


# ------------------------------------------------------------ per-row helpers -------
@ti.func
def _own(state: ti.template(), i):
    return vec2(state[i, S.own_x], state[i, S.own_y]), vec2(state[i, S.own_hx], state[i, S.own_hy])


@ti.func
def _intr(state: ti.template(), i):
    return vec2(state[i, S.intr_x], state[i, S.intr_y]), vec2(state[i, S.intr_hx], state[i, S.intr_hy])


@ti.func
def _velocities(state: ti.template(), flags: ti.template(), i):
    w = vec2(state[i, S.wind_x], state[i, S.wind_y])
    _, ho = _own(state, i)
    _, hi = _intr(state, i)
    vo = state[i, S.own_airspeed] * ho + w
    if flags[i, F.own_arrived] != 0:
        vo = vec2(0.0, 0.0)
    vi = state[i, S.intr_airspeed] * hi + w
    if flags[i, F.intr_arrived] != 0:
        vi = vec2(0.0, 0.0)
    return vo, vi


@ti.func
def _direct_command(p, h, dest, w, airspeed):
    """Heading command that tracks the straight line to dest (h if already there)."""
    d = dest - p
    dn = d.norm()
    c = h
    if dn > EPS_DIST_M:
        c = wind_heading(d / dn, w, airspeed)
    return c


@ti.func
def _turn(h, cmd, cos_max, sin_max, turn_angle):
    """Turn heading h towards cmd within the substep's rate limit.
    Returns (h', turned angle (only if turn_angle), whether the rate limit bound)."""
    h, dot, cross, limited = rotate_toward(h, cmd, cos_max, sin_max)
    turned = 0.0
    if turn_angle:                          # only the turn-load power model needs the angle
        turned = ti.atan2(ti.abs(cross), dot)
        if limited:
            turned = ti.atan2(sin_max, cos_max)
    return h, turned, limited


@ti.func
def compensated_add(p, lo, step):
    """(p + lo) + step as a float32 pair (p', lo') with p' = fl(p + lo + step) and lo' the part
    it lost (Kahan summation): the position stays within an ulp of the exact sum of thousands
    of substeps instead of drifting by their rounding errors."""
    y = step + lo
    t = p + y
    return t, y - (t - p)


@ti.func
def _move(p, lo, step, step2, dest, direct, settled):
    """Move by one substep's displacement (step, step2 = |step|^2), p + lo the position as a
    compensated pair; when flying direct, detect arrival (destination within this substep's
    travel, or already passed once the heading has settled on the command: while still turning
    back towards the destination it is not passed).
    Returns (p, lo, fraction of the substep flown, arrived)."""
    frac = 1.0
    arrived = 0
    d = dest - p
    if direct and (d.dot(d) <= step2 or (settled and d.dot(step) <= 0.0)):
        frac = ti.min(ti.sqrt(d.dot(d) / step2), 1.0)
        p = dest
        lo = vec2(0.0, 0.0)
        arrived = 1
    else:
        p, lo = compensated_add(p, lo, step)
    return p, lo, frac, arrived


@ti.func
def advance(prm: ti.template(), state: ti.template(), flags: ti.template(), i, own_direct, cmd_own, stop_on_nmac):
    """Fly row i for one decision step. The ownship flies direct to its destination (own_direct)
    or holds the heading cmd_own; the intruder flies its route. Returns
    (ownship energy J, NMAC happened, min squared horizontal range m^2 with the intruder present)."""
    dt = prm[P.substep_dt]
    n_sub = ti.cast(prm[P.n_substeps], ti.i32)
    cmax = prm[P.turn_cos]
    smax = prm[P.turn_sin]
    radius2 = prm[P.nmac_radius] * prm[P.nmac_radius]
    vertical = ti.abs(state[i, S.intr_alt] - state[i, S.own_alt]) < prm[P.nmac_height]
    w = vec2(state[i, S.wind_x], state[i, S.wind_y])
    po, ho = _own(state, i)
    pi, hi = _intr(state, i)
    lo_o = vec2(state[i, S.own_x_lo], state[i, S.own_y_lo])
    lo_i = vec2(state[i, S.intr_x_lo], state[i, S.intr_y_lo])
    dest_o = vec2(state[i, S.own_xd], state[i, S.own_yd])
    dest_i = vec2(state[i, S.intr_xd], state[i, S.intr_yd])
    va_o = state[i, S.own_airspeed]
    va_i = state[i, S.intr_airspeed]
    p_straight = state[i, S.own_power_w]
    turn_load = prm[P.include_turn_load] > 0.5
    own_arr = flags[i, F.own_arrived]
    intr_arr = flags[i, F.intr_arrived]
    n = flags[i, F.substeps]
    # guidance runs at the decision rate: direct-to commands are aimed once per decision step.
    # The intruder holds its route heading (set at reset) and the ownship holds its command once
    # it has turned onto it (h == cmd exactly from then on), so those substep displacements are
    # computed once per decision step.
    if own_direct:
        cmd_own = _direct_command(po, ho, dest_o, w, va_o)
    step_i = (va_i * hi + w) * dt
    step_i2 = step_i.dot(step_i)
    step_c = (va_o * cmd_own + w) * dt
    step_c2 = step_c.dot(step_c)
    len_c = ti.sqrt(step_c2)
    on_cmd = False
    energy = 0.0
    path = 0.0
    nmac = 0
    min_r2 = INF
    for _ in range(n_sub):
        if own_arr == 0:
            po, ho, lo_o, on_cmd, d_energy, d_path, arr = own_substep(
                prm, state, i, po, ho, lo_o, on_cmd, cmd_own, step_c, step_c2, len_c, dest_o, own_direct, w, va_o,
                p_straight, turn_load, cmax, smax, dt, n)
            energy += d_energy
            path += d_path
            own_arr = arr
        if intr_arr == 0:
            pi, lo_i, _frac_i, intr_arr = _move(pi, lo_i, step_i, step_i2, dest_i, True, True)
        n += 1
        if intr_arr == 0:
            r = pi - po
            r2 = r.dot(r)
            min_r2 = ti.min(min_r2, r2)
            if r2 < radius2 and vertical:
                nmac = 1
                if stop_on_nmac:
                    break
        if own_arr != 0 and not stop_on_nmac:
            break
    state[i, S.intr_x] = pi[0]
    state[i, S.intr_y] = pi[1]
    state[i, S.intr_x_lo] = lo_i[0]
    state[i, S.intr_y_lo] = lo_i[1]
    flags[i, F.intr_arrived] = intr_arr
    store_own(state, flags, i, po, ho, lo_o, own_arr, n, dt, energy, path, dest_o)
    return energy, nmac, min_r2


@ti.func
def own_substep(prm: ti.template(), state: ti.template(), i, po, ho, lo_o, on_cmd, cmd_own, step_c, step_c2, len_c,
                dest_o, own_direct, w, va_o, p_straight, turn_load, cmax, smax, dt, n):
    """One substep of the ownship towards the heading command (step_c: the substep's
    displacement once on it, step_c2 its square, len_c its length); records the arrival time.
    Returns (position, heading, low-order position, on the command, energy J, path m, arrived)."""
    step = step_c
    step2 = step_c2
    flown = len_c
    turned = 0.0
    if not on_cmd:
        ho, turned, limited = _turn(ho, cmd_own, cmax, smax, turn_load)
        if limited:
            step = (va_o * ho + w) * dt
            step2 = step.dot(step)
            flown = ti.sqrt(step2)
        else:
            on_cmd = True
    po, lo_o, frac, arr = _move(po, lo_o, step, step2, dest_o, own_direct, on_cmd)
    pw = p_straight
    if turn_load:
        pw = power_w(prm, va_o, 0.0, turned / dt)
    if arr != 0:
        state[i, S.arrival_time_s] = (ti.cast(n, ti.f32) + frac) * dt
    return po, ho, lo_o, on_cmd, pw * dt * frac, flown * frac, arr


@ti.func
def store_own(state: ti.template(), flags: ti.template(), i, po, ho, lo_o, own_arr, n, dt, energy, path, dest_o):
    """Write the ownship's state after a decision step's substeps."""
    state[i, S.own_x] = po[0]
    state[i, S.own_y] = po[1]
    state[i, S.own_hx] = ho[0]
    state[i, S.own_hy] = ho[1]
    state[i, S.own_x_lo] = lo_o[0]
    state[i, S.own_y_lo] = lo_o[1]
    flags[i, F.own_arrived] = own_arr
    flags[i, F.substeps] = n
    state[i, S.time_s] = ti.cast(n, ti.f32) * dt
    state[i, S.own_energy_j] += energy
    state[i, S.own_path_m] += path
    state[i, S.dist_to_dest_m] = (dest_o - po).norm()


@ti.func
def detect_row(prm: ti.template(), state: ti.template(), flags: ti.template(), i):
    """Conflict detection for row i at its current state; writes the detection columns."""
    po, _ = _own(state, i)
    pi, _ = _intr(state, i)
    vo, vi = _velocities(state, flags, i)
    t_cpa, d_cpa, t_in, t_out, conflict = cpa_detect(
        pi - po, vi - vo, state[i, S.intr_alt] - state[i, S.own_alt], 0.0, prm[P.nmac_radius],
        prm[P.nmac_height], prm[P.lookahead], prm[P.broadcast_range])
    if flags[i, F.intr_arrived] != 0:         # the intruder has left the airspace
        conflict = False
        t_in = INF
        t_out = -INF
    tc = prm[P.lookahead]
    if conflict:
        tc = ti.max(t_in, 0.0)
    state[i, S.range_m] = (pi - po).norm()
    state[i, S.t_cpa_s] = t_cpa
    state[i, S.d_cpa_m] = d_cpa
    state[i, S.t_in_s] = t_in
    state[i, S.t_out_s] = t_out
    state[i, S.time_to_conflict_s] = tc
    return conflict, t_cpa, vo, vi


@ti.func
def direct_leg(state: ti.template(), i):
    """Ownship's direct leg to its destination from where it is: (ground velocity, time s)."""
    po, _ = _own(state, i)
    d = vec2(state[i, S.own_xd], state[i, S.own_yd]) - po
    w = vec2(state[i, S.wind_x], state[i, S.wind_y])
    va = state[i, S.own_airspeed]
    dn = state[i, S.dist_to_dest_m]
    vg = vec2(0.0, 0.0)
    t = 0.0
    if dn > EPS_DIST_M:
        u = d / dn
        vg = va * wind_heading(u, w, va) + w
        t = dn / vg.dot(u)
    return vg, t


@ti.func
def line_of_sight_clear(prm: ti.template(), state: ti.template(), flags: ti.template(), i, vi):
    """docs/spec.md §3 'resolved': flying direct now, the predicted minimum horizontal distance to the
    intruder until the ownship arrives (or the intruder leaves) is >= R_nmac (1 + margin)."""
    vo, t_own = direct_leg(state, i)
    return _clear_on_direct_leg(prm, state, flags, i, vi, vo, t_own)


@ti.func
def _clear_on_direct_leg(prm: ti.template(), state: ti.template(), flags: ti.template(), i, vi, vo, t_own):
    """line_of_sight_clear given the ownship's direct leg (vo, t_own) = direct_leg(state, i)."""
    rr = prm[P.resolve_radius]
    return direct_miss2(prm, state, flags, i, vi, vo, t_own) >= rr * rr


@ti.func
def direct_miss2(prm: ti.template(), state: ti.template(), flags: ti.template(), i, vi, vo, t_own):
    """Squared predicted minimum horizontal distance to the intruder on the ownship's direct leg
    (vo, t_own), until it arrives or the intruder leaves; INF where they can no longer meet
    (the intruder has left, or the vertical gap is at least the NMAC height)."""
    miss2 = INF
    vertical = ti.abs(state[i, S.intr_alt] - state[i, S.own_alt]) < prm[P.nmac_height]
    if flags[i, F.intr_arrived] == 0 and vertical:
        po, _ = _own(state, i)
        pi, _ = _intr(state, i)
        horizon = ti.min(t_own, state[i, S.intr_arrival_time_s] - state[i, S.time_s])
        r = pi - po
        v = vi - vo
        vv = v.dot(v)
        ts = 0.0
        if vv > EPS_V2:
            ts = ti.min(ti.max(-r.dot(v) / vv, 0.0), horizon)
        m = r + v * ts
        miss2 = m.dot(m)
    return miss2


@ti.func
def write_obs(prm: ti.template(), state: ti.template(), flags: ti.template(), obs: ti.template(), i, t_cpa, vo,
              vi):
    """Table-2 observation of row i in the route frame, mirrored for left encounters, scaled
    by the configured bounds (params.OBS_BOUNDS); with ``obs_ownship`` then the ownship's
    block (layout.OBS_OWN)."""
    u = vec2(state[i, S.route_ux], state[i, S.route_uy])
    n = vec2(u[1], -u[0])
    mir = state[i, S.mirror]
    cp = vec2(state[i, S.cp_x], state[i, S.cp_y])
    po, _ = _own(state, i)
    pi, _ = _intr(state, i)
    rel_o = po - cp
    # docs/spec.md §4.1: the ownship's predicted position at the CPA (its current one if the CPA is past);
    # not cut at the look-ahead, which would move it short of the conflict on first detection
    at_cpa = po + vo * ti.max(t_cpa, 0.0) - cp
    rel = pi - po
    relv = vi - vo
    feats = ti.Vector([
        state[i, S.time_s], state[i, S.time_to_conflict_s],
        mir * rel_o.dot(n), rel_o.dot(u),
        mir * at_cpa.dot(n), at_cpa.dot(u),
        mir * rel.dot(n), rel.dot(u),
        mir * relv.dot(n), relv.dot(u),
    ])
    for k in ti.static(range(N_OBS)):
        lo = prm[OBS_BOUNDS + 2 * k]
        x = 2.0 * (feats[k] - lo) / (prm[OBS_BOUNDS + 2 * k + 1] - lo) - 1.0
        obs[i, k] = ti.min(ti.max(x, -1.0), 1.0)
    if prm[P.obs_ownship] != 0.0:
        vd, t_own = direct_leg(state, i)
        own = ti.Vector([mir * state[i, S.offset_deg], ti.sqrt(direct_miss2(prm, state, flags, i, vi, vd, t_own))])
        for k in ti.static(range(N_OWN)):
            lo = OBS_OWN.columns[k].low
            x = 2.0 * (own[k] - lo) / (OBS_OWN.columns[k].high - lo) - 1.0
            obs[i, N_OBS + k] = ti.min(ti.max(x, -1.0), 1.0)


@ti.func
def _conflict_possible(prm: ti.template(), state: ti.template(), flags: ti.template(), i):
    """False only where detect_row provably reports no conflict for row i (used by the reset's
    approach flight, whose level vehicles have dvz = 0): the intruder has left, the vertical gap
    is never closed, the range is beyond broadcast, or even closing head-on at the relative speed
    the horizontal intrusion lies beyond the look-ahead. The margin (a thousandth of the distances
    plus a metre) covers the float32 rounding of cpa_detect, so a skipped detection is one that
    could not have fired; where this returns True the exact detection runs."""
    possible = flags[i, F.intr_arrived] == 0 and ti.abs(state[i, S.intr_alt] - state[i, S.own_alt]) < prm[P.nmac_height]
    if possible:
        po, _ = _own(state, i)
        pi, _ = _intr(state, i)
        vo, vi = _velocities(state, flags, i)
        r = pi - po
        v = vi - vo
        bb = prm[P.broadcast_range]
        rr = r.dot(r)
        dist = ti.sqrt(rr)
        radius = prm[P.nmac_radius]
        gap = dist - radius - prm[P.lookahead] * ti.sqrt(v.dot(v))
        possible = rr <= bb * bb * 1.00001 and gap <= 2e-3 * (dist + radius) + 1.0
    return possible


@ti.func
def _conflict_now(prm: ti.template(), state: ti.template(), flags: ti.template(), i):
    """detect_row's conflict verdict for row i, without writing the detection columns."""
    po, _ = _own(state, i)
    pi, _ = _intr(state, i)
    vo, vi = _velocities(state, flags, i)
    _t_cpa, _d_cpa, _t_in, _t_out, conflict = cpa_detect(
        pi - po, vi - vo, state[i, S.intr_alt] - state[i, S.own_alt], 0.0, prm[P.nmac_radius],
        prm[P.nmac_height], prm[P.lookahead], prm[P.broadcast_range])
    return conflict and flags[i, F.intr_arrived] == 0


@ti.func
def finish_detection(prm: ti.template(), state: ti.template(), flags: ti.template(), obs: ti.template(), i):
    conflict, t_cpa, vo, vi = detect_row(prm, state, flags, i)
    write_obs(prm, state, flags, obs, i, t_cpa, vo, vi)
    return conflict, vi


# ------------------------------------------------------------------- kernels --------
@ti.func
def init_own(prm: ti.template(), state: ti.template(), flags: ti.template(), src: ti.template(), i):
    """Row i at the start of scenario src[i]: the scenario columns copied in, every other state
    column and flag (but the decision counter) cleared, the ownship at its start on the crabbed
    route heading, its power, route energy and the episode statistics' initial values.
    Returns (route direction u, wind)."""
    for k in ti.static(range(S.cp_y + 1)):
        state[i, k] = src[i, k]
    for k in range(S.cp_y + 1, N_STATE):
        state[i, k] = 0.0
    for k in range(N_FLAGS):
        if k != F.decisions_total:
            flags[i, k] = 0
    po = vec2(src[i, S.own_x0], src[i, S.own_y0])
    route = vec2(src[i, S.own_xd], src[i, S.own_yd]) - po
    u = route / route.norm()
    w = vec2(src[i, S.wind_x], src[i, S.wind_y])
    va_o = src[i, S.own_airspeed]
    ho = wind_heading(u, w, va_o)
    state[i, S.route_ux] = u[0]
    state[i, S.route_uy] = u[1]
    p_straight = power_w(prm, va_o, 0.0, 0.0)
    state[i, S.own_power_w] = p_straight
    state[i, S.route_energy_j] = p_straight * route.norm() / (va_o * ho + w).dot(u)
    state[i, S.own_x] = po[0]
    state[i, S.own_y] = po[1]
    state[i, S.own_hx] = ho[0]
    state[i, S.own_hy] = ho[1]
    state[i, S.dist_to_dest_m] = route.norm()
    state[i, S.min_sep_connected_m] = INF
    state[i, S.min_sep_after_m] = INF
    state[i, S.arrival_time_s] = -1.0
    state[i, S.end_time_s] = -1.0
    state[i, S.connect_time_s] = -1.0
    flags[i, F.phase] = Phase.APPROACH
    flags[i, F.last_action] = -1
    return u, w


@ti.func
def reset_row(prm: ti.template(), state: ti.template(), flags: ti.template(), obs: ti.template(),
              src: ti.template(), i):
    """Load src row i into row i and fly it to the first detection of the conflict."""
    u, w = init_own(prm, state, flags, src, i)
    pi = vec2(src[i, S.intr_x0], src[i, S.intr_y0])
    ui = vec2(src[i, S.intr_xd], src[i, S.intr_yd]) - pi
    ui = ui / ui.norm()
    hi = wind_heading(ui, w, src[i, S.intr_airspeed])
    state[i, S.mirror] = 1.0
    if ui.dot(vec2(u[1], -u[0])) > 0.0:   # intruder moving to the right: it comes from the left
        state[i, S.mirror] = -1.0
    state[i, S.intr_x] = pi[0]
    state[i, S.intr_y] = pi[1]
    state[i, S.intr_hx] = hi[0]
    state[i, S.intr_hy] = hi[1]
    route_i = vec2(src[i, S.intr_xd], src[i, S.intr_yd]) - pi
    state[i, S.intr_arrival_time_s] = route_i.norm() / (src[i, S.intr_airspeed] * hi + w).dot(ui)
    # fly the route until the first detection; only the last one's columns and observation
    # are kept, so they are written once, after the loop, from the same state
    while True:
        if _conflict_possible(prm, state, flags, i):
            if _conflict_now(prm, state, flags, i):
                break
        if flags[i, F.own_arrived] != 0 or state[i, S.time_s] >= prm[P.sim_time_limit]:
            break
        advance(prm, state, flags, i, True, vec2(0.0, 0.0), False)
    conflict, _vi = finish_detection(prm, state, flags, obs, i)
    if conflict:
        flags[i, F.phase] = Phase.CONNECTED
        state[i, S.connect_time_s] = state[i, S.time_s]
        state[i, S.connect_tc_s] = state[i, S.time_to_conflict_s]
        state[i, S.min_sep_connected_m] = state[i, S.range_m]
    else:
        flags[i, F.phase] = Phase.NO_CONFLICT


@ti.kernel
def reset_kernel(prm: f32_1d, state: f32_2d, flags: i32_2d, obs: f32_2d,
                 mask: ti.types.ndarray(dtype=ti.u1, ndim=1), src: f32_2d):
    """Load src rows into the masked rows and fly them to the first detection of the conflict."""
    for i in range(state.shape[0]):
        if mask[i]:
            reset_row(prm, state, flags, obs, src, i)


@ti.kernel
def reset_unconnected_kernel(prm: f32_1d, state: f32_2d, flags: i32_2d, obs: f32_2d, src: f32_2d):
    """reset_kernel with the mask 'phase is not CONNECTED', read inside the launch."""
    for i in range(state.shape[0]):
        if flags[i, F.phase] != Phase.CONNECTED:
            reset_row(prm, state, flags, obs, src, i)


@ti.kernel
def step_kernel(prm: f32_1d, state: f32_2d, flags: i32_2d, obs: f32_2d,
                action: ti.types.ndarray(dtype=ti.i64, ndim=1)):
    """One decision step of every connected row: execute the heading offset, fly the substeps,
    detect, test resolution / NMAC / truncation, compute the reward and the observation."""
    for i in range(state.shape[0]):
        if flags[i, F.phase] == Phase.CONNECTED:
            k = action_index(prm, action[i])
            cmd, d0, t_togo0 = begin_step(prm, state, i, k)
            energy, nmac, min_r2 = advance(prm, state, flags, i, False, cmd, True)
            agent_time = count_step(prm, state, flags, i, k, min_r2)
            _conflict, vi = finish_detection(prm, state, flags, obs, i)
            vg, t_direct = direct_leg(state, i)      # the direct leg from here, for resolution and reward
            clear = False
            if nmac == 0:
                clear = _clear_on_direct_leg(prm, state, flags, i, vi, vg, t_direct)
            end_step(prm, state, flags, i, energy, nmac, clear, d0, t_togo0, t_direct, agent_time)


@ti.func
def action_index(prm: ti.template(), a):
    """Action a (i64) as an index into the offset table, clamped into 0..n_actions-1: a step
    launched without the action check (``check=False``) never reads outside the table."""
    hi = ti.cast(prm[P.n_actions], ti.i64) - 1
    return ti.cast(ti.min(ti.max(a, ti.cast(0, ti.i64)), hi), ti.i32)


@ti.func
def begin_step(prm: ti.template(), state: ti.template(), i, k):
    """The heading command of action k (mirrored by the row's side), the distance to the
    destination and the direct leg's time before the step."""
    mir = state[i, S.mirror]
    oc = prm[OFFSET_TABLE + 2 * k]
    osn = prm[OFFSET_TABLE + 2 * k + 1] * mir
    u = vec2(state[i, S.route_ux], state[i, S.route_uy])
    w = vec2(state[i, S.wind_x], state[i, S.wind_y])
    va = state[i, S.own_airspeed]
    cmd = wind_heading(rotate(u, oc, osn), w, va)
    _vg0, t_togo0 = direct_leg(state, i)
    return cmd, state[i, S.dist_to_dest_m], t_togo0


@ti.func
def count_step(prm: ti.template(), state: ti.template(), flags: ti.template(), i, k, min_r2):
    """Step counters, the executed offset and the closest distance while connected; returns
    the agent time."""
    steps = flags[i, F.steps] + 1
    flags[i, F.steps] = steps
    flags[i, F.decisions_total] += 1
    flags[i, F.last_action] = k
    state[i, S.offset_deg] = state[i, S.mirror] * ti.cast(k - prm[P.center_action], ti.f32) * prm[P.offset_step_deg]
    agent_time = ti.cast(steps, ti.f32) * prm[P.decision_dt]
    state[i, S.agent_time_s] = agent_time
    if min_r2 < INF:
        state[i, S.min_sep_connected_m] = ti.min(state[i, S.min_sep_connected_m], ti.sqrt(min_r2))
    return agent_time


@ti.func
def end_step(prm: ti.template(), state: ti.template(), flags: ti.template(), i, energy, nmac, clear, d0, t_togo0,
             t_direct, agent_time):
    """Termination (NMAC, else resolved when the line of sight is clear), truncation, the
    reward (docs/spec.md §4.4) and the step outputs, after the step's detection."""
    d1 = state[i, S.dist_to_dest_m]
    terminated = 0
    resolved = 0
    tc_end = state[i, S.time_to_conflict_s]
    if nmac != 0:
        terminated = 1
        tc_end = 0.0
    elif clear:
        terminated = 1
        resolved = 1
    truncated = 0
    if terminated == 0 and (agent_time >= prm[P.agent_time_limit] - TIME_EPS_S
                            or state[i, S.time_s] >= prm[P.sim_time_limit] - TIME_EPS_S):
        truncated = 1
    e_unit = prm[P.energy_unit]
    reward = prm[P.w_energy] * energy / e_unit + prm[P.w_progress] * (d0 - d1) / prm[P.distance_unit]
    if prm[P.w_energy_to_go] != 0.0:      # energy-to-go potential: the step terms telescope
        reward += prm[P.w_energy_to_go] * state[i, S.own_power_w] * (t_direct - t_togo0) / e_unit
    extra = 0.0
    if terminated != 0 or truncated != 0:
        extra = state[i, S.own_energy_j] + state[i, S.own_power_w] * t_direct - state[i, S.route_energy_j]
        flags[i, F.phase] = Phase.ENDED
        state[i, S.end_time_s] = state[i, S.time_s]
        state[i, S.end_tc_s] = tc_end
    if terminated != 0:
        late = 0.0
        if tc_end < prm[P.late_threshold]:
            late = 1.0
        reward += (prm[P.terminal_base] + prm[P.w_late] * late + prm[P.w_extra_energy] * extra / e_unit
                   + prm[P.w_nmac] * ti.cast(nmac, ti.f32))
    state[i, S.step_energy_j] = energy
    state[i, S.step_progress_m] = d0 - d1
    state[i, S.extra_energy_j] = extra
    state[i, S.reward] = reward
    flags[i, F.terminated] = terminated
    flags[i, F.truncated] = truncated
    flags[i, F.resolved] = resolved
    flags[i, F.nmac] = nmac


@ti.kernel
def flyout_kernel(prm: f32_1d, state: f32_2d, flags: i32_2d, obs: f32_2d,
                  mask: ti.types.ndarray(dtype=ti.u1, ndim=1), max_steps: ti.i32):
    """Fly ended rows direct to the ownship's destination for up to max_steps decision steps,
    tracking whole-flight energy and the separation after the episode."""
    for i in range(state.shape[0]):
        ph = flags[i, F.phase]
        if mask[i] and (ph == Phase.ENDED or ph == Phase.FLYOUT):
            flags[i, F.phase] = Phase.FLYOUT
            vertical = ti.abs(state[i, S.intr_alt] - state[i, S.own_alt]) < prm[P.nmac_height]
            rr = prm[P.resolve_radius]
            n = 0
            while (n < max_steps and flags[i, F.own_arrived] == 0
                   and state[i, S.time_s] < prm[P.sim_time_limit] - TIME_EPS_S):
                _e, nmac, min_r2 = advance(prm, state, flags, i, True, vec2(0.0, 0.0), False)
                if min_r2 < INF:
                    state[i, S.min_sep_after_m] = ti.min(state[i, S.min_sep_after_m], ti.sqrt(min_r2))
                    if min_r2 < rr * rr and vertical:
                        flags[i, F.los_after] = 1
                if nmac != 0:
                    flags[i, F.nmac_after] = 1
                n += 1
            if flags[i, F.own_arrived] != 0 or state[i, S.time_s] >= prm[P.sim_time_limit] - TIME_EPS_S:
                flags[i, F.phase] = Phase.FLYOUT_DONE
            finish_detection(prm, state, flags, obs, i)


@ti.kernel
def detect_kernel(own_p: f32_2d, own_v: f32_2d, intr_p: f32_2d, intr_v: f32_2d, own_z: f32_1d,
                  intr_z: f32_1d, own_vz: f32_1d, intr_vz: f32_1d, out: f32_2d,
                  radius: ti.f32, height: ti.f32, lookahead: ti.f32, broadcast: ti.f32):
    """Public batched detection: out[:, 0:5] = t_cpa, d_cpa, t_in, t_out, in_conflict."""
    for i in range(out.shape[0]):
        t_cpa, d_cpa, t_in, t_out, conflict = cpa_detect(
            vec2(intr_p[i, 0] - own_p[i, 0], intr_p[i, 1] - own_p[i, 1]),
            vec2(intr_v[i, 0] - own_v[i, 0], intr_v[i, 1] - own_v[i, 1]),
            intr_z[i] - own_z[i], intr_vz[i] - own_vz[i], radius, height, lookahead, broadcast)
        out[i, 0] = t_cpa
        out[i, 1] = d_cpa
        out[i, 2] = t_in
        out[i, 3] = t_out
        out[i, 4] = ti.cast(conflict, ti.f32)


@ti.kernel
def power_kernel(prm: f32_1d, vh: f32_1d, vz: f32_1d, yaw: f32_1d, out: f32_1d):
    """Power model on arrays (test and analysis helper)."""
    for i in range(out.shape[0]):
        out[i] = power_w(prm, vh[i], vz[i], yaw[i])
