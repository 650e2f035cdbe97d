"""Scene building on arrays: everything the viewer draws, as batched line segments.

Pure NumPy, no viser: each function returns arrays that map one-to-one onto a viser
``add_line_segments`` / ``add_point_cloud`` call (segments of shape (M, 2, 3), colours of
shape (M, 2, 3) uint8), so that a whole track is one scene object, never one per point, and
the functions are unit-tested without a server or a browser.

Multi-intruder logs (K > 1): every intruder is drawn, the primary (the most urgent one at
the slider's time) in the intruder colour with its protected zone, the others muted with
faded zones; pairwise logs draw as they always have.

Scene units are kilometres (x east, y north, z up), so that a 10 km scenario sits in a
comfortable range for the camera; the altitude is exaggerated by ``Z_EXAGGERATION``.
"""

import math

import numpy as np

M_TO_SCENE = 1e-3          # metres -> scene units (km)
Z_EXAGGERATION = 1.0

OWN_RGB = (31, 97, 217)          # ownship: blue
OWN_CONNECTED_RGB = (0, 191, 255)  # connected segment: bright blue, drawn thicker
INTR_RGB = (255, 140, 13)        # intruder: orange (with K > 1: the primary intruder)
OTHER_INTR_RGB = (214, 171, 122)  # K > 1: the other intruders, muted orange
GONE_RGB = (190, 190, 190)        # K > 1: an intruder that reached its destination and left
OTHER_ZONE_RGB = (240, 170, 170)  # K > 1: the other intruders' protected zones, faded red
ROUTE_RGB = (160, 160, 160)
CONFLICT_RGB = (217, 26, 26)
NMAC_RGB = (217, 26, 26)

OUTCOME_RGB = {"resolved": (40, 160, 60), "nmac": (217, 26, 26), "truncated": (200, 160, 0),
               "no_conflict": (140, 140, 140), "unfinished": (120, 120, 200)}


def to_scene(xyz) -> np.ndarray:
    """(..., 3) metres -> scene units (float32)."""
    p = np.asarray(xyz, dtype=np.float64) * M_TO_SCENE
    p[..., 2] *= Z_EXAGGERATION
    return p.astype(np.float32)


def polyline_segments(points) -> np.ndarray:
    """(n, 3) points -> (n-1, 2, 3) segments between consecutive points (empty for n < 2)."""
    p = np.asarray(points, dtype=np.float32)
    if len(p) < 2:
        return np.zeros((0, 2, 3), dtype=np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


def srgb_to_linear(rgb) -> np.ndarray:
    """uint8 sRGB -> uint8 linear. viser's web client hands line-segment vertex colours to
    three.js, which treats vertex colours as linear and gamma-encodes them on output; without
    this, orange (255, 140, 13) is drawn as pale yellow (231, 203, 99)."""
    c = np.asarray(rgb, dtype=np.float64) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return np.round(lin * 255.0).astype(np.uint8)


def colors_for(n, rgb) -> np.ndarray:
    """(n, 2, 3) uint8 colours, one colour for every segment end (sRGB, as given)."""
    return np.broadcast_to(np.asarray(rgb, dtype=np.uint8), (n, 2, 3)).copy()


def index_at(t, t_now) -> int:
    """Index of the last sample at or before t_now (0 if t_now precedes every sample)."""
    t = np.asarray(t)
    if len(t) == 0:
        return 0
    return int(max(np.searchsorted(t, t_now, side="right") - 1, 0))


def position_at(t, points, t_now) -> np.ndarray:
    """Linear interpolation of (n, 3) points sampled at times t, clamped to the ends."""
    t = np.asarray(t, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    return np.stack([np.interp(t_now, t, p[:, k]) for k in range(p.shape[1])]).astype(np.float32)


def split_track(t, points, connected, t_now):
    """Segments of a track flown up to t_now, split into (normal, connected) segment arrays.

    ``connected[i]`` marks sample i as agent-controlled; segment i -> i+1 is connected when
    its start sample is. The segment in progress at t_now ends at the interpolated position.
    """
    t = np.asarray(t, dtype=np.float64)
    p = np.asarray(points, dtype=np.float32)
    connected = np.asarray(connected, dtype=bool)
    if len(t) == 0:
        empty = np.zeros((0, 2, 3), dtype=np.float32)
        return empty, empty
    k = index_at(t, t_now)
    pts = p[:k + 1]
    if k + 1 < len(t) and t_now > t[k]:
        pts = np.concatenate([pts, position_at(t, p, t_now)[None]], axis=0)
    seg = polyline_segments(pts)
    conn = connected[:len(seg)]
    return seg[~conn], seg[conn]


def circle_segments(center, radius, n=64) -> np.ndarray:
    """A horizontal circle of radius around center as (n, 2, 3) segments."""
    a = np.linspace(0.0, 2.0 * math.pi, n + 1)
    c = np.asarray(center, dtype=np.float64)
    ring = np.stack([c[0] + radius * np.sin(a), c[1] + radius * np.cos(a), np.full(n + 1, c[2])], axis=1)
    return polyline_segments(ring.astype(np.float32))


def cross_segments(center, size) -> np.ndarray:
    """An X marker of half-width size at center: (2, 2, 3) segments."""
    c = np.asarray(center, dtype=np.float32)
    d1 = np.array([size, size, 0.0], dtype=np.float32)
    d2 = np.array([size, -size, 0.0], dtype=np.float32)
    return np.stack([np.stack([c - d1, c + d1]), np.stack([c - d2, c + d2])])


def arrow_segments(pos, heading_deg, length) -> np.ndarray:
    """A heading arrow (shaft + two head strokes) from pos along heading_deg: (3, 2, 3) segments."""
    p = np.asarray(pos, dtype=np.float64)
    h = math.radians(float(heading_deg))
    u = np.array([math.sin(h), math.cos(h), 0.0])
    tip = p + length * u
    out = [np.stack([p, tip])]
    for s in (+1, -1):
        a = h + math.pi + s * math.radians(25.0)
        out.append(np.stack([tip, tip + 0.35 * length * np.array([math.sin(a), math.cos(a), 0.0])]))
    return np.stack(out).astype(np.float32)


def route_segments(info) -> np.ndarray:
    """The original routes (origin -> destination) of a scenario, in scene units: (1 + K, 2, 3),
    the ownship's first (K = 1 for a pairwise log)."""
    intr = [[q["start"], q["dest"]] for q in info["intruders"]] if info.get("intruders") else \
        [[info["intr_start"], info["intr_dest"]]]
    return to_scene(np.array([[info["own_start"], info["own_dest"]], *intr], dtype=np.float64))


def primary_at(track, k) -> int:
    """The primary (most urgent) intruder at sample k: 0 for a pairwise log."""
    if track.primary is None or len(track.primary) == 0:
        return 0
    return int(track.primary[min(max(k, 0), len(track.primary) - 1)])


def closest_approach(track):
    """(sample k, intruder j, range m) of the closest approach to any intruder still in the
    airspace (pairwise: the range column), or None when no range is known."""
    if track.intruders is None:
        rng = track.columns["range_m"]
        if not len(track) or not np.isfinite(rng).any():
            return None
        k = int(np.nanargmin(rng))
        return k, 0, float(rng[k])
    rng = np.where(track.intruders["arrived"], np.nan, track.intruders["range_m"])
    if not rng.size or not np.isfinite(rng).any():
        return None
    k, j = np.unravel_index(int(np.nanargmin(rng)), rng.shape)
    return int(k), int(j), float(rng[k, j])


def intruder_states(track, t_now):
    """Every intruder at t_now: (K, 3) positions (scene units), (K,) headings (deg), (K,) gone
    (arrived: it left the airspace), and the primary's index."""
    k = index_at(track.t, t_now)
    if track.intruders is None:
        pos = position_at(track.t, to_scene(track.intr), t_now)[None] if len(track) else np.zeros((1, 3), np.float32)
        return pos, np.array([track.columns["intr_heading_deg"][k]]), np.zeros(1, bool), 0
    xyz = to_scene(track.intruder_xyz)
    pos = np.stack([position_at(track.t, xyz[:, j], t_now) for j in range(xyz.shape[1])])
    return pos, track.intruders["heading_deg"][k], track.intruders["arrived"][k], primary_at(track, k)


def intruder_track_segments(track, t_now, capacity):
    """Every intruder's track flown up to t_now as one fixed-size (K * capacity, 2, 3) array
    (each intruder's unused rest collapsed onto its last point), and the primary's index."""
    xyz = to_scene(track.intruder_xyz)
    out = np.zeros((xyz.shape[1], capacity, 2, 3), np.float32)
    for j in range(xyz.shape[1]):
        seg, _ = split_track(track.t, xyz[:, j], np.zeros(len(track), bool), t_now)
        seg = seg[:capacity]
        if len(seg):
            out[j, :len(seg)] = seg
            out[j, len(seg):] = seg[-1, 1]
        elif len(xyz):
            out[j] = xyz[0, j]
    return out.reshape(-1, 2, 3), primary_at(track, index_at(track.t, t_now))


def intruder_lines(track, k, look=None) -> list:
    """Status-panel lines of every intruder at sample k (K > 1), the primary first, then by urgency."""
    c = track.intruders
    look = track.info.get("lookahead_s", 180.0) if look is None else look
    p = primary_at(track, k)
    tc, rng = c["time_to_conflict_s"][k], c["range_m"][k]
    order = sorted(range(track.n_intruders), key=lambda j: (j != p, bool(c["arrived"][k, j]),
                                                           not c["conflict"][k, j], tc[j], rng[j]))
    lines = []
    for j in order:
        if c["arrived"][k, j]:
            what = "arrived (left the airspace)"
        else:
            t_txt = fmt(tc[j], ".1f", " s") if c["conflict"][k, j] and tc[j] < look else "none predicted"
            what = f"time to conflict **{t_txt}**, range {fmt(rng[j], '.0f', ' m')}" if j == p else \
                f"time to conflict {t_txt}, range {fmt(rng[j], '.0f', ' m')}"
        lines.append(f"{'**primary** ' if j == p else ''}intruder {j}: {what}")
    return lines


def overview_segments(tracks, which="own"):
    """Every scenario's whole track as one (M, 2, 3) array with per-segment outcome colours."""
    segs, cols = [], []
    for tr in tracks:
        pts = to_scene(tr.own if which == "own" else tr.intr)
        s = polyline_segments(pts)
        segs.append(s)
        cols.append(colors_for(len(s), OUTCOME_RGB.get(tr.outcome_name.split(",")[0], OUTCOME_RGB["unfinished"])))
    if not segs:
        return np.zeros((0, 2, 3), np.float32), np.zeros((0, 2, 3), np.uint8)
    return np.concatenate(segs), np.concatenate(cols)


def fmt(v, spec, unit="", none="n/a"):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return none
    return f"{v:{spec}}{unit}"


def scenario_label(track) -> str:
    """Dropdown label: index, outcome and dE_t, e.g. ``#0003 resolved  dE_t +0.33 kJ``."""
    e = track.extra_energy_kj
    energy = f"  \u0394E_t {e:+.2f} kJ" if math.isfinite(e) else ""
    return f"#{track.index:04d} {track.outcome_name}{energy}"


def status_markdown(track, t_now) -> str:
    """The text panel at t_now: time, phase, heading offset, time to conflict, range, energy."""
    c = track.columns
    k = index_at(track.t, t_now)
    tc = c["time_to_conflict_s"][k]
    look = track.info.get("lookahead_s", 180.0)
    tc_txt = "none predicted" if math.isfinite(tc) and tc >= look else fmt(tc, ".1f", " s")
    off = c["offset_deg"][k]
    phase = track.phase[k]
    if phase in ("CONNECTED", "ENDED") and track.action[k] >= 0:
        steer = f"heading offset: **{fmt(off, '+.0f', ' deg')}** (action {track.action[k]})"
    elif phase == "APPROACH":
        steer = "heading offset: none (following its route, not yet connected)"
    elif phase == "CONNECTED":
        steer = "heading offset: none yet (connected, first decision pending)"
    else:
        steer = "heading offset: none (direct to destination after the episode)"
    lines = [
        f"**t = {t_now:.1f} s** &nbsp; phase **{phase}**",
        steer,
        f"time to conflict: **{tc_txt}**",
        f"range: {fmt(c['range_m'][k], '.0f', ' m')} &nbsp; energy: {fmt(c['own_energy_j'][k] / 1000.0, '.2f', ' kJ')}",
    ]
    if track.intruders is not None:
        lines[2] = f"time to conflict (primary, intruder {primary_at(track, k)}): **{tc_txt}**"
        lines.append(f"{track.n_intruders} intruders:")
        lines += [f"&nbsp; {x}" for x in intruder_lines(track, k, look)]
    o = track.outcome
    if o is not None:
        lines.append(f"outcome: **{track.outcome_name}**, \u0394E_t {fmt(track.extra_energy_kj, '+.2f', ' kJ')}, "
                     f"closest while connected {fmt(o.get('min_sep_connected_m'), '.0f', ' m')}")
    return "  \n".join(lines)


def predicted_conflict(track, k):
    """Ownship position at the predicted CPA of sample k (scene units), or None without a conflict."""
    c = track.columns
    look = track.info.get("lookahead_s", 180.0)
    tc, tcpa = c["time_to_conflict_s"][k], c["t_cpa_s"][k]
    if track.phase[k] != "CONNECTED" or not (math.isfinite(tc) and tc < look and math.isfinite(tcpa)):
        return None
    wind = track.info.get("wind", [0.0, 0.0])
    va = track.info.get("own_airspeed", 20.0)
    h = math.radians(c["own_heading_deg"][k])
    v = np.array([va * math.sin(h) + wind[0], va * math.cos(h) + wind[1], 0.0])
    p = np.array([c["own_x"][k], c["own_y"][k], c["own_alt"][k]]) + v * min(max(tcpa, 0.0), look)
    return to_scene(p)


def bounds(tracks):
    """(centre, half-extent) of every track and route in scene units, for the camera."""
    pts = [to_scene(tr.own) for tr in tracks] + [to_scene(tr.intruder_xyz.reshape(-1, 3)) for tr in tracks]
    pts += [route_segments(tr.info).reshape(-1, 3) for tr in tracks]
    pts = [p for p in pts if len(p)]
    if not pts:
        return np.zeros(3, np.float32), 5.0
    allp = np.concatenate(pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    return ((lo + hi) / 2).astype(np.float32), float(max(np.max(hi - lo) / 2, 0.5))
