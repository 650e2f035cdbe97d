"""Taichi kernels of the multi-intruder simulator (docs/spec.md §7): K intruders per scenario.

Same structure as ``_kernels.py`` (one launch per decision step, per masked reset, per
fly-out; the outer loop over scenarios is the parallel one) and the same physics functions.
The ownship's columns live in ``state`` with the pairwise layout; every intruder lives in
``intr`` (B, K, len(layout.INTRUDER)). After each detection the most urgent intruder (the
*primary*) is copied into the ``intr_*`` and detection columns of ``state``, so that
everything that reads a pairwise state (rewards, resolvers, metrics, logs) reads the
encounter that matters most, and with K = 1 every buffer is bit-identical to the pairwise
kernels' (the arithmetic is the same, statement for statement, in the same order).

Do not add ``from __future__ import annotations`` here: it breaks Taichi's kernel annotations.
"""

import taichi as ti

from ._kernels import (INF, _direct_command, _move, _own, action_index, begin_step, count_step, cpa_detect,
                       direct_leg, end_step, init_own, own_substep, store_own, wind_heading, write_obs)
from .layout import (INTRUDER_SCENARIO, NEIGHBOUR_BOUND_OF, OBS, OBS_DIM, OBS_NEIGHBOUR, OBS_OWN, SCENARIO, F, I, Phase,
                     S)
from .params import EPS_V2, OBS_BOUNDS, TIME_EPS_S, P

vec2 = ti.math.vec2
f32_1d = ti.types.ndarray(dtype=ti.f32, ndim=1)
f32_2d = ti.types.ndarray(dtype=ti.f32, ndim=2)
f32_3d = ti.types.ndarray(dtype=ti.f32, ndim=3)
i32_1d = ti.types.ndarray(dtype=ti.i32, ndim=1)
i32_2d = ti.types.ndarray(dtype=ti.i32, ndim=2)

N_ISC = len(INTRUDER_SCENARIO)
N_SCEN = len(SCENARIO)
N_NB = len(OBS_NEIGHBOUR)
N_OWN = len(OBS_OWN)
# parameter-vector index of the (low) bound of each neighbour column; -1: fixed [0, 1]
NB_BOUND = tuple(-1 if not name else OBS_BOUNDS + 2 * OBS.index(name) for name in NEIGHBOUR_BOUND_OF)


@ti.func
def _intr_pos(intr: ti.template(), i, j):
    return vec2(intr[i, j, I.x], intr[i, j, I.y])


@ti.func
def _intr_vel(state: ti.template(), intr: ti.template(), i, j):
    """Ground velocity of intruder j (zero once it has left)."""
    w = vec2(state[i, S.wind_x], state[i, S.wind_y])
    v = intr[i, j, I.airspeed] * vec2(intr[i, j, I.hx], intr[i, j, I.hy]) + w
    if intr[i, j, I.arrived] != 0.0:
        v = vec2(0.0, 0.0)
    return v


@ti.func
def _own_vel(state: ti.template(), flags: ti.template(), i):
    w = vec2(state[i, S.wind_x], state[i, S.wind_y])
    _, ho = _own(state, i)
    vo = state[i, S.own_airspeed] * ho + w
    if flags[i, F.own_arrived] != 0:
        vo = vec2(0.0, 0.0)
    return vo


@ti.func
def _vertical(prm: ti.template(), state: ti.template(), intr: ti.template(), i, j):
    return ti.abs(intr[i, j, I.alt] - state[i, S.own_alt]) < prm[P.nmac_height]


@ti.func
def advance_multi(prm: ti.template(), state: ti.template(), flags: ti.template(), intr: ti.template(), i,
                  own_direct, cmd_own, stop_on_nmac):
    """``_kernels.advance`` against every intruder. Returns (ownship energy J, NMAC with any
    intruder, min squared horizontal range over the intruders present, the same over those
    that overlap the ownship vertically)."""
    dt = prm[P.substep_dt]
    n_sub = ti.cast(prm[P.n_substeps], ti.i32)
    cmax = prm[P.turn_cos]
    smax = prm[P.turn_sin]
    radius2 = prm[P.nmac_radius] * prm[P.nmac_radius]
    w = vec2(state[i, S.wind_x], state[i, S.wind_y])
    po, ho = _own(state, i)
    lo_o = vec2(state[i, S.own_x_lo], state[i, S.own_y_lo])
    dest_o = vec2(state[i, S.own_xd], state[i, S.own_yd])
    va_o = state[i, S.own_airspeed]
    p_straight = state[i, S.own_power_w]
    turn_load = prm[P.include_turn_load] > 0.5
    own_arr = flags[i, F.own_arrived]
    n = flags[i, F.substeps]
    if own_direct:
        cmd_own = _direct_command(po, ho, dest_o, w, va_o)
    step_c = (va_o * cmd_own + w) * dt
    step_c2 = step_c.dot(step_c)
    len_c = ti.sqrt(step_c2)
    on_cmd = False
    energy = 0.0
    path = 0.0
    nmac = 0
    min_r2 = INF
    min_r2_v = INF
    for _ in range(n_sub):
        if own_arr == 0:
            po, ho, lo_o, on_cmd, d_energy, d_path, arr = own_substep(
                prm, state, i, po, ho, lo_o, on_cmd, cmd_own, step_c, step_c2, len_c, dest_o, own_direct, w, va_o,
                p_straight, turn_load, cmax, smax, dt, n)
            energy += d_energy
            path += d_path
            own_arr = arr
        n += 1
        for j in range(intr.shape[1]):
            if intr[i, j, I.arrived] == 0.0:
                step_i = (intr[i, j, I.airspeed] * vec2(intr[i, j, I.hx], intr[i, j, I.hy]) + w) * dt
                pj, lo_j, _frac_j, arr_j = _move(_intr_pos(intr, i, j), vec2(intr[i, j, I.x_lo], intr[i, j, I.y_lo]),
                                                 step_i, step_i.dot(step_i),
                                                 vec2(intr[i, j, I.xd], intr[i, j, I.yd]), True, True)
                intr[i, j, I.x] = pj[0]
                intr[i, j, I.y] = pj[1]
                intr[i, j, I.x_lo] = lo_j[0]
                intr[i, j, I.y_lo] = lo_j[1]
                intr[i, j, I.arrived] = ti.cast(arr_j, ti.f32)
                if arr_j == 0:
                    r = pj - po
                    r2 = r.dot(r)
                    min_r2 = ti.min(min_r2, r2)
                    if _vertical(prm, state, intr, i, j):
                        min_r2_v = ti.min(min_r2_v, r2)
                        if r2 < radius2:
                            nmac = 1
        if nmac != 0 and stop_on_nmac:
            break
        if own_arr != 0 and not stop_on_nmac:
            break
    store_own(state, flags, i, po, ho, lo_o, own_arr, n, dt, energy, path, dest_o)
    return energy, nmac, min_r2, min_r2_v


@ti.func
def _better(c, tc, r, best_c, best_tc, best_r):
    """Is (conflict c, time to conflict tc, range r) more urgent than the best so far?
    Predicted conflicts first, the soonest first; then the nearest."""
    out = False
    if c > best_c:
        out = True
    elif c == best_c:
        if c != 0:
            out = tc < best_tc or (tc == best_tc and r < best_r)
        else:
            out = r < best_r
    return out


@ti.func
def _copy_primary(state: ti.template(), flags: ti.template(), intr: ti.template(), i, j):
    """The pairwise view: intruder j into the intr_* and detection columns of ``state``."""
    for c in ti.static(range(N_ISC)):
        state[i, S.intr_x0 + c] = intr[i, j, c]
    state[i, S.intr_x] = intr[i, j, I.x]
    state[i, S.intr_y] = intr[i, j, I.y]
    state[i, S.intr_hx] = intr[i, j, I.hx]
    state[i, S.intr_hy] = intr[i, j, I.hy]
    state[i, S.intr_x_lo] = intr[i, j, I.x_lo]
    state[i, S.intr_y_lo] = intr[i, j, I.y_lo]
    state[i, S.intr_arrival_time_s] = intr[i, j, I.arrival_time_s]
    state[i, S.mirror] = intr[i, j, I.mirror]
    state[i, S.range_m] = intr[i, j, I.range_m]
    state[i, S.t_cpa_s] = intr[i, j, I.t_cpa_s]
    state[i, S.d_cpa_m] = intr[i, j, I.d_cpa_m]
    state[i, S.t_in_s] = intr[i, j, I.t_in_s]
    state[i, S.t_out_s] = intr[i, j, I.t_out_s]
    state[i, S.time_to_conflict_s] = intr[i, j, I.time_to_conflict_s]
    flags[i, F.intr_arrived] = ti.cast(intr[i, j, I.arrived], ti.i32)


@ti.func
def detect_multi(prm: ti.template(), state: ti.template(), flags: ti.template(), intr: ti.template(),
                 primary: ti.template(), i):
    """Detection against every intruder (docs/spec.md §3 per pair), the choice of the primary
    (docs/spec.md §7.2) and its copy into ``state``. Returns (any conflict, the primary's
    t_cpa, ownship velocity, the primary's velocity)."""
    po, _ = _own(state, i)
    vo = _own_vel(state, flags, i)
    best = primary[i]
    best_c = -1
    best_tc = INF
    best_r = INF
    for j in range(intr.shape[1]):
        pj = _intr_pos(intr, i, j)
        vj = _intr_vel(state, intr, i, j)
        t_cpa, d_cpa, t_in, t_out, conflict = cpa_detect(
            pj - po, vj - vo, intr[i, j, I.alt] - state[i, S.own_alt], 0.0, prm[P.nmac_radius],
            prm[P.nmac_height], prm[P.lookahead], prm[P.broadcast_range])
        gone = intr[i, j, I.arrived] != 0.0
        if gone:                              # this intruder has left the airspace
            conflict = False
            t_in = INF
            t_out = -INF
        tc = prm[P.lookahead]
        if conflict:
            tc = ti.max(t_in, 0.0)
        r = (pj - po).norm()
        intr[i, j, I.range_m] = r
        intr[i, j, I.t_cpa_s] = t_cpa
        intr[i, j, I.d_cpa_m] = d_cpa
        intr[i, j, I.t_in_s] = t_in
        intr[i, j, I.t_out_s] = t_out
        intr[i, j, I.time_to_conflict_s] = tc
        c = ti.cast(conflict, ti.i32)
        intr[i, j, I.conflict] = ti.cast(c, ti.f32)
        if not gone and _better(c, tc, r, best_c, best_tc, best_r):
            best = j
            best_c = c
            best_tc = tc
            best_r = r
    primary[i] = best
    _copy_primary(state, flags, intr, i, best)
    return intr[i, best, I.conflict] != 0.0, intr[i, best, I.t_cpa_s], vo, _intr_vel(state, intr, i, best)


@ti.func
def write_neighbours(prm: ti.template(), state: ti.template(), intr: ti.template(), primary: ti.template(),
                     obs: ti.template(), i, vo):
    """The blocks of the observed neighbours after the 10 Table-2 features (and the ownship's
    block with ``obs_ownship``): the nearest
    intruders present other than the primary, nearest first (ties: lower index), in the
    primary's route frame and mirroring (docs/spec.md §7.3)."""
    first = OBS_DIM + ti.cast(prm[P.obs_ownship] != 0.0, ti.i32) * N_OWN    # after the ownship's block
    n_obs = (obs.shape[1] - first) // N_NB
    u = vec2(state[i, S.route_ux], state[i, S.route_uy])
    nrm = vec2(u[1], -u[0])
    mir = state[i, S.mirror]
    cp = vec2(state[i, S.cp_x], state[i, S.cp_y])
    po, _ = _own(state, i)
    prev_r = -INF
    prev_j = -1
    for s in range(n_obs):
        pick = -1
        pick_r = INF
        for j in range(intr.shape[1]):
            r = intr[i, j, I.range_m]
            after_prev = r > prev_r or (r == prev_r and j > prev_j)
            if j != primary[i] and intr[i, j, I.arrived] == 0.0 and after_prev and r < pick_r:
                pick = j
                pick_r = r
        base = first + s * N_NB
        if pick < 0:
            obs[i, base] = -1.0
            for k in ti.static(range(1, N_NB)):
                obs[i, base + k] = 0.0
        else:
            prev_r = pick_r
            prev_j = pick
            pj = _intr_pos(intr, i, pick)
            vj = _intr_vel(state, intr, i, pick)
            at_cpa = po + vo * ti.max(intr[i, pick, I.t_cpa_s], 0.0) - cp
            rel = pj - po
            relv = vj - vo
            feats = ti.Vector([
                1.0, intr[i, pick, I.time_to_conflict_s],
                mir * at_cpa.dot(nrm), at_cpa.dot(u),
                mir * rel.dot(nrm), rel.dot(u),
                mir * relv.dot(nrm), relv.dot(u),
            ])
            for k in ti.static(range(N_NB)):
                lo = 0.0
                hi = 1.0
                if ti.static(NB_BOUND[k] >= 0):
                    lo = prm[NB_BOUND[k]]
                    hi = prm[NB_BOUND[k] + 1]
                x = 2.0 * (feats[k] - lo) / (hi - lo) - 1.0
                obs[i, base + k] = ti.min(ti.max(x, -1.0), 1.0)


@ti.func
def finish_detection_multi(prm: ti.template(), state: ti.template(), flags: ti.template(), intr: ti.template(),
                           primary: ti.template(), obs: ti.template(), i):
    conflict, t_cpa, vo, vi = detect_multi(prm, state, flags, intr, primary, i)
    write_obs(prm, state, flags, obs, i, t_cpa, vo, vi)
    write_neighbours(prm, state, intr, primary, obs, i, vo)
    return conflict


@ti.func
def line_of_sight_clear_multi(prm: ti.template(), state: ti.template(), intr: ti.template(), i):
    """docs/spec.md §3 'resolved' against every intruder: flying direct now, the predicted
    minimum horizontal distance to each intruder present that overlaps vertically, until the
    ownship arrives or that intruder leaves, is >= R_nmac (1 + margin)."""
    clear = True
    po, _ = _own(state, i)
    vo, t_own = direct_leg(state, i)
    rr = prm[P.resolve_radius]
    for j in range(intr.shape[1]):
        if intr[i, j, I.arrived] == 0.0 and _vertical(prm, state, intr, i, j):
            horizon = ti.min(t_own, intr[i, j, I.arrival_time_s] - state[i, S.time_s])
            r = _intr_pos(intr, i, j) - po
            v = _intr_vel(state, intr, i, j) - vo
            vv = v.dot(v)
            ts = 0.0
            if vv > EPS_V2:
                ts = ti.min(ti.max(-r.dot(v) / vv, 0.0), horizon)
            m = r + v * ts
            if not m.dot(m) >= rr * rr:
                clear = False
    return clear


@ti.func
def _min_range(intr: ti.template(), i):
    out = INF
    for j in range(intr.shape[1]):
        if intr[i, j, I.arrived] == 0.0:
            out = ti.min(out, intr[i, j, I.range_m])
    return out


# ------------------------------------------------------------------- kernels --------
@ti.kernel
def reset_multi_kernel(prm: f32_1d, state: f32_2d, flags: i32_2d, obs: f32_2d, intr: f32_3d, primary: i32_1d,
                       mask: ti.types.ndarray(dtype=ti.u1, ndim=1), src: f32_2d):
    """Load src rows (len(SCENARIO) + 6 (K - 1) columns) into the masked rows and fly them to
    the first detection of a conflict with any intruder."""
    for i in range(state.shape[0]):
        if mask[i]:
            u, w = init_own(prm, state, flags, src, i)
            for j in range(intr.shape[1]):
                base = S.intr_x0
                if j > 0:
                    base = N_SCEN + (j - 1) * N_ISC
                for c in ti.static(range(N_ISC)):
                    intr[i, j, c] = src[i, base + c]
                pj = vec2(intr[i, j, I.x0], intr[i, j, I.y0])
                uj = vec2(intr[i, j, I.xd], intr[i, j, I.yd]) - pj
                uj = uj / uj.norm()
                hj = wind_heading(uj, w, intr[i, j, I.airspeed])
                intr[i, j, I.mirror] = 1.0
                if uj.dot(vec2(u[1], -u[0])) > 0.0:   # moving to the right of the route: it comes from the left
                    intr[i, j, I.mirror] = -1.0
                route_j = vec2(intr[i, j, I.xd], intr[i, j, I.yd]) - pj
                intr[i, j, I.arrival_time_s] = route_j.norm() / (intr[i, j, I.airspeed] * hj + w).dot(uj)
                intr[i, j, I.x] = pj[0]
                intr[i, j, I.y] = pj[1]
                intr[i, j, I.hx] = hj[0]
                intr[i, j, I.hy] = hj[1]
                intr[i, j, I.x_lo] = 0.0
                intr[i, j, I.y_lo] = 0.0
                intr[i, j, I.arrived] = 0.0
            primary[i] = 0
            # fly the routes until the first detection; the last one's observation is written after the loop
            conflict, t_cpa, vo, vi = False, 0.0, vec2(0.0, 0.0), vec2(0.0, 0.0)
            while True:
                conflict, t_cpa, vo, vi = detect_multi(prm, state, flags, intr, primary, i)
                if conflict:
                    flags[i, F.phase] = Phase.CONNECTED
                    state[i, S.connect_time_s] = state[i, S.time_s]
                    state[i, S.connect_tc_s] = state[i, S.time_to_conflict_s]
                    state[i, S.min_sep_connected_m] = _min_range(intr, i)
                    break
                if flags[i, F.own_arrived] != 0 or state[i, S.time_s] >= prm[P.sim_time_limit]:
                    flags[i, F.phase] = Phase.NO_CONFLICT
                    break
                advance_multi(prm, state, flags, intr, i, True, vec2(0.0, 0.0), False)
            write_obs(prm, state, flags, obs, i, t_cpa, vo, vi)
            write_neighbours(prm, state, intr, primary, obs, i, vo)


@ti.kernel
def step_multi_kernel(prm: f32_1d, state: f32_2d, flags: i32_2d, obs: f32_2d, intr: f32_3d, primary: i32_1d,
                      action: ti.types.ndarray(dtype=ti.i64, ndim=1)):
    """``_kernels.step_kernel`` against every intruder: NMAC with any, resolved when the line of
    sight is clear of all, the observation of the primary and the observed neighbours."""
    for i in range(state.shape[0]):
        if flags[i, F.phase] == Phase.CONNECTED:
            k = action_index(prm, action[i])
            cmd, d0, t_togo0 = begin_step(prm, state, i, k)
            energy, nmac, min_r2, _min_r2_v = advance_multi(prm, state, flags, intr, i, False, cmd, True)
            agent_time = count_step(prm, state, flags, i, k, min_r2)
            finish_detection_multi(prm, state, flags, intr, primary, obs, i)
            clear = False
            if nmac == 0:
                clear = line_of_sight_clear_multi(prm, state, intr, i)
            _vg, t_direct = direct_leg(state, i)
            end_step(prm, state, flags, i, energy, nmac, clear, d0, t_togo0, t_direct, agent_time)


@ti.kernel
def flyout_multi_kernel(prm: f32_1d, state: f32_2d, flags: i32_2d, obs: f32_2d, intr: f32_3d, primary: i32_1d,
                        mask: ti.types.ndarray(dtype=ti.u1, ndim=1), max_steps: ti.i32):
    """``_kernels.flyout_kernel`` against every intruder."""
    for i in range(state.shape[0]):
        ph = flags[i, F.phase]
        if mask[i] and (ph == Phase.ENDED or ph == Phase.FLYOUT):
            flags[i, F.phase] = Phase.FLYOUT
            rr = prm[P.resolve_radius]
            n = 0
            while (n < max_steps and flags[i, F.own_arrived] == 0
                   and state[i, S.time_s] < prm[P.sim_time_limit] - TIME_EPS_S):
                _e, nmac, min_r2, min_r2_v = advance_multi(prm, state, flags, intr, i, True, vec2(0.0, 0.0), False)
                if min_r2 < INF:
                    state[i, S.min_sep_after_m] = ti.min(state[i, S.min_sep_after_m], ti.sqrt(min_r2))
                    if min_r2_v < rr * rr:
                        flags[i, F.los_after] = 1
                if nmac != 0:
                    flags[i, F.nmac_after] = 1
                n += 1
            if flags[i, F.own_arrived] != 0 or state[i, S.time_s] >= prm[P.sim_time_limit] - TIME_EPS_S:
                flags[i, F.phase] = Phase.FLYOUT_DONE
            finish_detection_multi(prm, state, flags, intr, primary, obs, i)
