"""Taichi kernels of the dense-airspace mode (``dense.py``): grid binning, detection, flight.

One simulator step is one launch of ``step_kernel`` (two when a policy is asked between
detection and flight), with no host round-trip. Its top-level loops run in order:

1. a scan of the per-cell counts (filled by the previous step's binning) gives every cell's
   end offset; ``scatter_one`` counting-sorts the aircraft into cells (each aircraft
   decrements its cell's offset, which leaves the cell's start there).
2. ``detect_one``: every airborne aircraft scans the 3 x 3 cells around its own; a cell
   is at least the look-ahead reach ``R + 2 v_max T`` wide, so no pair that can be in
   conflict within the look-ahead is missed. It counts conflicts and losses of separation,
   sums the MVP resolution vectors, picks the most urgent intruder, writes the policy
   observation and the pair metrics.
3. ``advance_one``: guidance (direct to destination, or the resolution command), turn-rate
   and acceleration limits, energy from the power model, arrival/despawn, spawn of the next
   flight, and binning into the grid for the next step.

Order independence: the order of aircraft inside a cell depends on thread scheduling, so
every reduction over intruders is order independent by construction: counts and minima,
the urgent intruder chosen by (t_in, slot), and the MVP vector summed in 64-bit fixed point.
The results are bit-identical run to run on the CPU backend whatever the thread count.

Do not add ``from __future__ import annotations`` here: it breaks Taichi's kernel annotations.
"""

import taichi as ti

from . import _kernels as K
from .dense_layout import LOS_SLOTS, OBS_BOUNDS, AF, AI, DP, MI

vec2 = ti.math.vec2
INF = ti.math.inf
OBS_LO = [lo for lo, _ in OBS_BOUNDS]
OBS_HI = [hi for _, hi in OBS_BOUNDS]
FIXED = 1048576.0          # 2^20 units per m/s in the fixed-point MVP sum
MICRO = 1e6

f32_2d = ti.types.ndarray(dtype=ti.f32, ndim=2)
f32_1d = ti.types.ndarray(dtype=ti.f32, ndim=1)
i32_2d = ti.types.ndarray(dtype=ti.i32, ndim=2)
i32_1d = ti.types.ndarray(dtype=ti.i32, ndim=1)
i64_1d = ti.types.ndarray(dtype=ti.i64, ndim=1)


# ------------------------------------------------------------------ helpers ---------
@ti.func
def cell_of(prm: ti.template(), p):
    """Grid cell of a position; positions outside the grid go to the nearest border cell,
    which keeps neighbouring positions in neighbouring cells (clamping is 1-Lipschitz)."""
    nx = ti.cast(prm[DP.grid_nx], ti.i32)
    ny = ti.cast(prm[DP.grid_ny], ti.i32)
    cx = ti.cast(ti.floor((p[0] - prm[DP.grid_x0]) * prm[DP.grid_inv_cell]), ti.i32)
    cy = ti.cast(ti.floor((p[1] - prm[DP.grid_y0]) * prm[DP.grid_inv_cell]), ti.i32)
    return ti.min(ti.max(cx, 0), nx - 1), ti.min(ti.max(cy, 0), ny - 1)


@ti.func
def mix64(x):
    """splitmix64 finaliser (wrapping u64 arithmetic)."""
    x = (x ^ (x >> ti.u64(30))) * ti.u64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> ti.u64(27))) * ti.u64(0x94D049BB133111EB)
    return x ^ (x >> ti.u64(31))


@ti.func
def uniform(seed, slot, flight, draw):
    """Uniform [0, 1) as a pure function of (seed, slot, flight, draw): no state, no thread order."""
    key = mix64(ti.cast(seed, ti.u64) + ti.u64(0x9E3779B97F4A7C15))
    x = mix64(key ^ mix64((ti.cast(slot, ti.u64) << ti.u64(24)) + ti.cast(flight, ti.u64) * ti.u64(16)
                          + ti.cast(draw, ti.u64) + ti.u64(1)))
    return ti.cast(x >> ti.u64(40), ti.f32) * (1.0 / 16777216.0)


@ti.func
def spawn(prm: ti.template(), ptab: ti.template(), ac: ti.template(), acf: ti.template(), i, seed, along):
    """Start flight ``acf[i, flight]`` of slot i: origin uniform in the sector, course uniform,
    route length uniform in [route_min, route_max], destination kept inside the sector (the
    route is reversed, then shortened, when it would leave). ``along`` > 0 places the aircraft
    that fraction of the way along its route (the steady-state fill at reset)."""
    f = acf[i, AF.flight]
    x0 = prm[DP.sector_x0]
    y0 = prm[DP.sector_y0]
    w = prm[DP.sector_x1] - x0
    h = prm[DP.sector_y1] - y0
    o = vec2(x0 + w * uniform(seed, i, f, 0), y0 + h * uniform(seed, i, f, 1))
    ang = 6.283185307179586 * uniform(seed, i, f, 2)
    length = prm[DP.route_min] + (prm[DP.route_max] - prm[DP.route_min]) * uniform(seed, i, f, 3)
    u = vec2(ti.sin(ang), ti.cos(ang))
    d = o + u * length
    if d[0] < x0 or d[0] > x0 + w or d[1] < y0 or d[1] > y0 + h:
        d = o - u * length
    d = vec2(ti.min(ti.max(d[0], x0), x0 + w), ti.min(ti.max(d[1], y0), y0 + h))
    start = o + (d - o) * along
    cruise = prm[DP.cruise]
    route = (d - start).norm()
    heading = (d - o).normalized()
    ac[i, AI.orig_x] = start[0]
    ac[i, AI.orig_y] = start[1]
    ac[i, AI.dest_x] = d[0]
    ac[i, AI.dest_y] = d[1]
    ac[i, AI.x] = start[0]
    ac[i, AI.y] = start[1]
    ac[i, AI.z] = prm[DP.altitude]
    ac[i, AI.vx] = heading[0] * cruise
    ac[i, AI.vy] = heading[1] * cruise
    ac[i, AI.cruise] = cruise
    ac[i, AI.route_m] = route
    acf[i, AF.flight] = f + 1
    begin_flight(ac, acf, i)


@ti.func
def begin_flight(ac: ti.template(), acf: ti.template(), i):
    ac[i, AI.path_m] = 0.0
    ac[i, AI.energy_j] = 0.0
    ac[i, AI.flight_time_s] = 0.0
    ac[i, AI.ground_s] = 0.0
    acf[i, AF.airborne] = 1
    acf[i, AF.prev_valid] = 0
    acf[i, AF.mode] = 0
    acf[i, AF.hold] = -1
    acf[i, AF.urgent] = -1
    acf[i, AF.n_conflict] = 0
    acf[i, AF.n_los] = 0
    for k in ti.static(range(LOS_SLOTS)):
        acf[i, AF.los_j0 + k] = -1


@ti.func
def power_at(ptab: ti.template(), prm: ti.template(), speed):
    """Power required (W) in level flight at ``speed``: linear interpolation in the table of
    the power model (``power.power_w``) that ``DenseSim`` builds over [0, speed_max]."""
    x = ti.min(ti.max(speed * prm[DP.power_inv_step], 0.0), ti.cast(ptab.shape[0] - 1, ti.f32) - 1e-3)
    k = ti.cast(ti.floor(x), ti.i32)
    w = x - ti.cast(k, ti.f32)
    return ptab[k] * (1.0 - w) + ptab[k + 1] * w


@ti.func
def pair_geometry(ac: ti.template(), i, j):
    """Relative position, velocity and altitude of j seen from i."""
    r = vec2(ac[j, AI.x] - ac[i, AI.x], ac[j, AI.y] - ac[i, AI.y])
    v = vec2(ac[j, AI.vx] - ac[i, AI.vx], ac[j, AI.vy] - ac[i, AI.vy])
    return r, v, ac[j, AI.z] - ac[i, AI.z]


@ti.func
def prev_pair_geometry(ac: ti.template(), i, j):
    """Relative position and velocity of j seen from i at the previous step."""
    r = vec2(ac[j, AI.prev_x] - ac[i, AI.prev_x], ac[j, AI.prev_y] - ac[i, AI.prev_y])
    v = vec2(ac[j, AI.prev_vx] - ac[i, AI.prev_vx], ac[j, AI.prev_vy] - ac[i, AI.prev_vy])
    return r, v


@ti.func
def mvp_dv(r, v, t_cpa, rpz_m):
    """BlueSky's MVP resolution vector (bluesky/traffic/asas/mvp.py, horizontal part) for one
    pair, r = p_intr - p_own, v = v_intr - v_own: the velocity change the ownship adds."""
    dist = ti.max(r.norm(), 1e-6)
    m = r + v * t_cpa
    d_abs = m.norm()
    i_h = rpz_m - d_abs
    if d_abs <= 10.0:                     # head-on: BlueSky's fixed perpendicular of r
        d_abs = 10.0
        m = vec2(r[1], -r[0]) / dist * d_abs
    push = i_h
    if rpz_m < dist and d_abs < dist:     # outside the zone: BlueSky's tangent "erratum"
        erratum = ti.cos(ti.asin(rpz_m / dist) - ti.asin(d_abs / dist))
        push = rpz_m / erratum - d_abs
    # BlueSky divides by |t_cpa| unguarded; 1 ms keeps the term finite (the speed cap bounds it)
    return -(push / (ti.max(ti.abs(t_cpa), 1e-3) * d_abs)) * m


@ti.func
def write_obs(ac: ti.template(), obs: ti.template(), i, j, t_cpa, t_in, lookahead):
    """The memorandum's 10 features (layout.OBS) for ownship i and its most urgent intruder j:
    route frame of the current flight, origin at the conflict point, mirrored for intruders
    from the left, scaled to [-1, 1] by the same bounds as the pairwise simulator."""
    po = vec2(ac[i, AI.x], ac[i, AI.y])
    vo = vec2(ac[i, AI.vx], ac[i, AI.vy])
    pj = vec2(ac[j, AI.x], ac[j, AI.y])
    vj = vec2(ac[j, AI.vx], ac[j, AI.vy])
    u = vec2(ac[i, AI.dest_x] - ac[i, AI.orig_x], ac[i, AI.dest_y] - ac[i, AI.orig_y])
    u = u / ti.max(u.norm(), 1e-6)
    n = vec2(u[1], -u[0])
    mir = ac[i, AI.mirror]
    cp = vec2(ac[i, AI.cp_x], ac[i, AI.cp_y])
    rel_o = po - cp
    at_cpa = po + vo * ti.max(t_cpa, 0.0) - cp
    rel = pj - po
    relv = vj - vo
    feats = ti.Vector([
        ac[i, AI.flight_time_s], ti.min(ti.max(t_in, 0.0), lookahead),
        mir * rel_o.dot(n), rel_o.dot(u), mir * at_cpa.dot(n), at_cpa.dot(u),
        mir * rel.dot(n), rel.dot(u), mir * relv.dot(n), relv.dot(u),
    ])
    for k in ti.static(range(len(OBS_LO))):
        x = 2.0 * (feats[k] - OBS_LO[k]) / (OBS_HI[k] - OBS_LO[k]) - 1.0
        obs[i, k] = ti.min(ti.max(x, -1.0), 1.0)


# ------------------------------------------------------------------ kernels ---------
@ti.func
def bin_aircraft(prm: ti.template(), ac: ti.template(), acf: ti.template(), idx: ti.template(),
                 grid: ti.template(), i, nx):
    """An airborne aircraft's cell into idx[i, 0], counted in grid[c, 1] (the counting sort's first pass)."""
    if acf[i, AF.airborne] == 1:
        cx, cy = cell_of(prm, vec2(ac[i, AI.x], ac[i, AI.y]))
        c = cy * nx + cx
        idx[i, 0] = c
        ti.atomic_add(grid[c, 1], 1)


@ti.kernel
def bin_kernel(prm: f32_1d, ac: f32_2d, acf: i32_2d, idx: i32_2d, grid: i32_2d):
    """Cell of every airborne aircraft (-1 on the ground) and the per-cell counts (at reset)."""
    nx = ti.cast(prm[DP.grid_nx], ti.i32)
    for c in range(grid.shape[0]):
        grid[c, 1] = 0
    for i in range(ac.shape[0]):
        idx[i, 0] = -1
        bin_aircraft(prm, ac, acf, idx, grid, i, nx)


@ti.kernel
def step_kernel(prm: f32_1d, ptab: f32_1d, ac: f32_2d, acf: i32_2d, idx: i32_2d, grid: i32_2d, srt: f32_2d,
                met: i64_1d, obs: f32_2d, pairs: i32_2d, seed: ti.i32, detect: ti.template(),
                advance: ti.template(), record: ti.template()):
    """One step (see module docstring): ``detect`` = sort + detection, ``advance`` = flight;
    both in one launch unless a policy has to be asked in between."""
    if ti.static(detect):
        ti.loop_config(serialize=True)
        for c in range(grid.shape[0]):          # end offset of every cell (a scan: serial)
            before = 0
            if c > 0:
                before = grid[c - 1, 0]
            grid[c, 0] = before + grid[c, 1]
        for i in range(ac.shape[0]):
            scatter_one(ac, idx, grid, srt, i)
        for i in range(ac.shape[0]):
            detect_one(prm, ac, acf, idx, grid, srt, met, obs, pairs, record, i)
    if ti.static(advance):
        for c in range(grid.shape[0]):
            grid[c, 1] = 0
        for i in range(ac.shape[0]):
            advance_one(prm, ptab, ac, acf, idx, grid, met, seed, i)
        met[MI.steps] += 1


@ti.func
def scatter_one(ac: ti.template(), idx: ti.template(), grid: ti.template(), srt: ti.template(), i):
    """Counting sort: ``grid[:, 0]`` holds each cell's end on entry and its start once every
    aircraft is placed; ``srt`` gets the kinematic state in sorted order, so the pair loops
    read contiguous rows."""
    c = idx[i, 0]
    if c >= 0:
        k = ti.atomic_sub(grid[c, 0], 1) - 1
        idx[k, 1] = i
        srt[k, 0] = ac[i, AI.x]
        srt[k, 1] = ac[i, AI.y]
        srt[k, 2] = ac[i, AI.vx]
        srt[k, 3] = ac[i, AI.vy]
        srt[k, 4] = ac[i, AI.z]


@ti.func
def detect_one(prm: ti.template(), ac: ti.template(), acf: ti.template(), idx: ti.template(), grid: ti.template(),
               srt: ti.template(), met: ti.template(), obs: ti.template(), pairs: ti.template(),
               record: ti.template(), i):
    """Detection and resolution command of aircraft i (see module docstring)."""
    rpz = prm[DP.rpz]
    hpz = prm[DP.hpz]
    look = prm[DP.lookahead]
    rpz_m = rpz * prm[DP.mvp_margin]
    resolver = ti.cast(prm[DP.resolver], ti.i32)
    nx = ti.cast(prm[DP.grid_nx], ti.i32)
    ny = ti.cast(prm[DP.grid_ny], ti.i32)
    cap = pairs.shape[0]
    reach2 = prm[DP.reach] * prm[DP.reach]
    if acf[i, AF.airborne] == 1:
        c0 = idx[i, 0]
        cx0 = c0 % nx
        cy0 = c0 // nx
        n_conf = 0
        n_los = 0
        urgent = -1
        t_in_best = INF
        t_cpa_best = 0.0
        d_cpa_best = INF
        min_rr = INF
        po = vec2(ac[i, AI.x], ac[i, AI.y])
        vo = vec2(ac[i, AI.vx], ac[i, AI.vy])
        zi = ac[i, AI.z]
        dvx = ti.i64(0)
        dvy = ti.i64(0)
        onsets = 0
        los_onsets = 0
        conf_now = 0
        los_now = 0
        untracked = 0
        seen = ti.Vector([0] * LOS_SLOTS)
        hold = acf[i, AF.hold]
        hold_keep = 0
        prev_i = acf[i, AF.prev_valid]
        for dyc in range(-1, 2):
            cy = cy0 + dyc
            for dxc in range(-1, 2):
                cx = cx0 + dxc
                if 0 <= cx < nx and 0 <= cy < ny:
                    c = cy * nx + cx
                    for k in range(grid[c, 0], grid[c, 0] + grid[c, 1]):
                        j = idx[k, 1]
                        if j == i:
                            continue
                        r = vec2(srt[k, 0] - po[0], srt[k, 1] - po[1])
                        dz = srt[k, 4] - zi
                        rr = r.dot(r)
                        min_rr = ti.min(min_rr, rr)
                        if ti.abs(dz) >= hpz or (rr > reach2 and j != hold):
                            continue              # altitudes are held / beyond any pair's reach
                        v = vec2(srt[k, 2] - vo[0], srt[k, 3] - vo[1])
                        # cheap reject: a conflict within the look-ahead needs |r| <= R + |v| T
                        lim = (rpz + ti.sqrt(v.dot(v)) * look) * 1.00001 + 1e-3
                        if rr > lim * lim and j != hold:
                            continue
                        t_cpa, d_cpa, t_in, t_out, conflict = K.cpa_detect(r, v, dz, 0.0, rpz, hpz, look, INF)
                        dist = ti.sqrt(rr)
                        los = dist < rpz
                        if j == hold and (t_cpa > 0.0 or dist < rpz_m):
                            hold_keep = 1
                        if conflict:
                            n_conf += 1
                            if t_in < t_in_best or (t_in == t_in_best and j < urgent):
                                t_in_best = t_in
                                urgent = j
                                t_cpa_best = t_cpa
                                d_cpa_best = d_cpa
                            if resolver == 1:
                                dv = mvp_dv(r, v, t_cpa, rpz_m)
                                dv = ti.min(ti.max(dv, -1e6), 1e6)
                                dvx += ti.cast(ti.round(dv[0] * FIXED), ti.i64)
                                dvy += ti.cast(ti.round(dv[1] * FIXED), ti.i64)
                        if los:
                            n_los += 1
                        if i < j:
                            was_conf = False
                            was_los = False
                            if (conflict or los) and prev_i == 1 and acf[j, AF.prev_valid] == 1:
                                pr, pv = prev_pair_geometry(ac, i, j)
                                _a, _b, _c, _d, was_conf = K.cpa_detect(pr, pv, dz, 0.0, rpz, hpz, look, INF)
                                was_los = pr.norm() < rpz and ti.abs(dz) < hpz
                            if conflict:
                                conf_now += 1
                                if not was_conf:
                                    onsets += 1
                                if ti.static(record):
                                    p = ti.atomic_add(met[MI.pairs_found], ti.i64(1))
                                    if p < cap:
                                        pairs[p, 0] = i
                                        pairs[p, 1] = j
                            if los:
                                los_now += 1
                                slot = -1
                                for s in ti.static(range(LOS_SLOTS)):
                                    if acf[i, AF.los_j0 + s] == j:
                                        slot = s
                                if slot < 0 and not was_los:
                                    los_onsets += 1
                                if slot < 0:
                                    for s in ti.static(range(LOS_SLOTS)):
                                        if slot < 0 and acf[i, AF.los_j0 + s] == -1 and seen[s] == 0:
                                            slot = s
                                            acf[i, AF.los_j0 + s] = j
                                            ac[i, AI.los_dmin0 + s] = dist
                                    if slot < 0:
                                        untracked += 1
                                for s in ti.static(range(LOS_SLOTS)):
                                    if s == slot:
                                        seen[s] = 1
                                        ac[i, AI.los_dmin0 + s] = ti.min(ac[i, AI.los_dmin0 + s], dist)
        # losses of separation tracked by i that are over (or whose intruder left)
        closed = 0
        sev_sum = ti.i64(0)
        sev_max = ti.i64(0)
        for s in ti.static(range(LOS_SLOTS)):
            if acf[i, AF.los_j0 + s] >= 0 and seen[s] == 0:
                sev = ti.max(rpz - ac[i, AI.los_dmin0 + s], 0.0) / rpz
                su = ti.cast(ti.round(sev * MICRO), ti.i64)
                sev_sum += su
                sev_max = ti.max(sev_max, su)
                closed += 1
                acf[i, AF.los_j0 + s] = -1
        if onsets > 0:
            ti.atomic_add(met[MI.conflicts], ti.i64(onsets))
        if los_onsets > 0:
            ti.atomic_add(met[MI.losses], ti.i64(los_onsets))
        if conf_now > 0:
            ti.atomic_add(met[MI.conflict_pair_steps], ti.i64(conf_now))
        if los_now > 0:
            ti.atomic_add(met[MI.los_pair_steps], ti.i64(los_now))
        if untracked > 0:
            ti.atomic_add(met[MI.los_untracked], ti.i64(untracked))
        if closed > 0:
            ti.atomic_add(met[MI.los_closed], ti.i64(closed))
            ti.atomic_add(met[MI.severity_sum_u], sev_sum)
            ti.atomic_max(met[MI.severity_max_u], sev_max)
        # a new urgent intruder: freeze the conflict point and the side it comes from
        if urgent >= 0 and urgent != acf[i, AF.urgent]:
            cp = po + vo * ti.max(t_cpa_best, 0.0)
            ac[i, AI.cp_x] = cp[0]
            ac[i, AI.cp_y] = cp[1]
            u = vec2(ac[i, AI.dest_x] - ac[i, AI.orig_x], ac[i, AI.dest_y] - ac[i, AI.orig_y])
            rel = vec2(ac[urgent, AI.x], ac[urgent, AI.y]) - po
            ac[i, AI.mirror] = 1.0 if rel.dot(vec2(u[1], -u[0])) >= 0.0 else -1.0
        acf[i, AF.n_conflict] = n_conf
        acf[i, AF.n_los] = n_los
        acf[i, AF.urgent] = urgent
        ac[i, AI.t_in_s] = t_in_best
        ac[i, AI.t_cpa_s] = t_cpa_best
        ac[i, AI.d_cpa_m] = d_cpa_best
        ac[i, AI.min_sep_m] = ti.sqrt(min_rr)
        # the command for the next advance
        mode = 0
        if resolver != 0 and n_conf > 0:
            mode = 1 if resolver == 1 else 2
            acf[i, AF.hold] = urgent
            if resolver == 1:
                ac[i, AI.cmd_vx] = ac[i, AI.vx] + ti.cast(dvx, ti.f32) / FIXED
                ac[i, AI.cmd_vy] = ac[i, AI.vy] + ti.cast(dvy, ti.f32) / FIXED
            else:
                write_obs(ac, obs, i, urgent, t_cpa_best, t_in_best, look)
        elif resolver != 0 and hold >= 0 and hold_keep == 1:
            # BlueSky keeps a resolution until the intruder is past CPA and outside the zone
            mode = 1
            ac[i, AI.cmd_vx] = ac[i, AI.vx]
            ac[i, AI.cmd_vy] = ac[i, AI.vy]
        else:
            acf[i, AF.hold] = -1
        acf[i, AF.mode] = mode


@ti.func
def advance_one(prm: ti.template(), ptab: ti.template(), ac: ti.template(), acf: ti.template(), idx: ti.template(),
                grid: ti.template(), met: ti.template(), seed, i):
    """Fly slot i one step, despawn it on arrival, spawn its next flight when due, bin it."""
    dt = prm[DP.dt]
    vmin = prm[DP.speed_min]
    vmax = prm[DP.speed_max]
    turn_cos = prm[DP.turn_cos]
    turn_sin = prm[DP.turn_sin]
    dv_max = prm[DP.accel_max] * dt
    nx = ti.cast(prm[DP.grid_nx], ti.i32)
    center = ti.cast(prm[DP.center_action], ti.i32)
    idx[i, 0] = -1
    if acf[i, AF.airborne] == 1:
        p = vec2(ac[i, AI.x], ac[i, AI.y])
        v = vec2(ac[i, AI.vx], ac[i, AI.vy])
        dest = vec2(ac[i, AI.dest_x], ac[i, AI.dest_y])
        cruise = ac[i, AI.cruise]
        to_dest = dest - p
        mode = acf[i, AF.mode]
        cmd = to_dest / ti.max(to_dest.norm(), 1e-6) * cruise
        if mode == 1:
            cmd = vec2(ac[i, AI.cmd_vx], ac[i, AI.cmd_vy])
        elif mode == 2:
            u = vec2(dest[0] - ac[i, AI.orig_x], dest[1] - ac[i, AI.orig_y])
            u = u / ti.max(u.norm(), 1e-6)
            off = ac[i, AI.mirror] * ti.cast(acf[i, AF.action] - center, ti.f32) * prm[DP.offset_step_rad]
            cmd = K.rotate(u, ti.cos(off), ti.sin(off)) * cruise
            ac[i, AI.cmd_vx] = cmd[0]
            ac[i, AI.cmd_vy] = cmd[1]
        if mode != 0:
            ti.atomic_add(met[MI.resolving_steps], ti.i64(1))
        # speed: capped to the envelope, changed at most accel_max * dt per step
        s_cmd = ti.min(ti.max(cmd.norm(), vmin), vmax)
        s_now = v.norm()
        s_new = s_now + ti.min(ti.max(s_cmd - s_now, -dv_max), dv_max)
        # course: turned toward the command by at most the turn rate per step
        h = v / ti.max(s_now, 1e-6)
        c_hat = cmd / ti.max(cmd.norm(), 1e-6)
        if s_now < 1e-6:
            h = c_hat
        h, _dot, _cross, _limited = K.rotate_toward(h, c_hat, turn_cos, turn_sin)
        v_new = h * s_new
        ac[i, AI.prev_x] = p[0]
        ac[i, AI.prev_y] = p[1]
        ac[i, AI.prev_vx] = v[0]
        ac[i, AI.prev_vy] = v[1]
        acf[i, AF.prev_valid] = 1
        remaining = to_dest.norm()
        step_len = s_new * dt
        arrived = remaining <= prm[DP.arrival_radius] or step_len >= remaining
        frac = 1.0
        if arrived:                          # the last partial step ends at the destination
            frac = ti.min(remaining / ti.max(step_len, 1e-6), 1.0)
        new_x = dest[0]
        new_y = dest[1]
        if not arrived:
            new_x = p[0] + v_new[0] * dt
            new_y = p[1] + v_new[1] * dt
        ac[i, AI.x] = new_x
        ac[i, AI.y] = new_y
        ac[i, AI.vx] = v_new[0]
        ac[i, AI.vy] = v_new[1]
        dt_used = dt * frac
        ac[i, AI.path_m] += ti.min(step_len, remaining)
        ac[i, AI.energy_j] += power_at(ptab, prm, s_new) * dt_used
        ac[i, AI.flight_time_s] += dt
        if arrived:
            route = ac[i, AI.route_m]
            p_cruise = power_at(ptab, prm, cruise)
            ti.atomic_add(met[MI.despawned], ti.i64(1))
            ti.atomic_add(met[MI.route_mm], ti.cast(ti.round(route * 1e3), ti.i64))
            ti.atomic_add(met[MI.path_mm], ti.cast(ti.round(ac[i, AI.path_m] * 1e3), ti.i64))
            ti.atomic_add(met[MI.route_energy_mj],
                          ti.cast(ti.round(p_cruise * route / cruise * 1e3), ti.i64))
            ti.atomic_add(met[MI.energy_mj], ti.cast(ti.round(ac[i, AI.energy_j] * 1e3), ti.i64))
            acf[i, AF.airborne] = 0
            acf[i, AF.prev_valid] = 0
            acf[i, AF.n_conflict] = 0
            acf[i, AF.n_los] = 0
            acf[i, AF.urgent] = -1
            acf[i, AF.hold] = -1
            acf[i, AF.mode] = 0
            ac[i, AI.ground_s] = 2.0 * prm[DP.ground_mean] * uniform(seed, i, acf[i, AF.flight], 7)
    elif prm[DP.respawn] > 0.5:
        ac[i, AI.ground_s] -= dt
        if ac[i, AI.ground_s] <= 0.0:
            spawn(prm, ptab, ac, acf, i, seed, 0.0)
            ti.atomic_add(met[MI.spawned], ti.i64(1))
    bin_aircraft(prm, ac, acf, idx, grid, i, nx)


@ti.kernel
def fill_kernel(prm: f32_1d, ptab: f32_1d, ac: f32_2d, acf: i32_2d, seed: ti.i32):
    """Continuous traffic at reset: every slot airborne on its first flight, placed a uniform
    fraction of the way along its route (so the sector starts near its steady state)."""
    for i in range(ac.shape[0]):
        acf[i, AF.flight] = 0
        spawn(prm, ptab, ac, acf, i, seed, 0.98 * uniform(seed, i, 0, 6))
