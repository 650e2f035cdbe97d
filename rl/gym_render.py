"""``render_mode="rgb_array"`` for the Gymnasium adapter: a matplotlib frame of the encounter.

Each frame shows, in km east/north of the scenario frame: both original routes (dashed grey),
origins (squares) and destinations (stars), the original conflict point, the tracks flown
(the approach and the agent's part) (ownship blue, intruder orange), both vehicles with a heading tick,
the intruder's protected zone (NMAC radius) as a circle, and a status line (time, time to
conflict, heading offset, range, outcome). Frames are ``(H, W, 3)`` uint8 arrays of a fixed
size, which is what ``gymnasium.wrappers.RecordVideo`` and ``RenderCollection`` expect.

With several intruders (the multi-intruder simulator's ``intruders`` and ``primary`` buffers
given to ``reset`` and ``record``) every intruder is drawn the same way, the primary (the most
urgent, whose features lead the observation) in orange with its protected zone and the others in
a paler brown, each labelled with its index and, while a conflict with it is predicted, its time
to conflict.

Rendering uses matplotlib's Agg canvas directly (no pyplot, no display) and reads one host copy
of the state per frame: it is for looking at episodes, not for training throughput.
"""

import math

import numpy as np

from fe3lite.layout import INTRUDER, STATE

OWN = "#1f62d9"
INTR = "#ff8c0d"
OTHER = "#b08a5a"          # intruders other than the primary
CONFLICT = "#d91a1a"
_ICOLS = {name: INTRUDER.index(name) for name in (
    "x0", "y0", "xd", "yd", "x", "y", "hx", "hy", "arrived", "conflict", "time_to_conflict_s")}
_COLS = {name: STATE.index(name) for name in (
    "own_x", "own_y", "intr_x", "intr_y", "own_hx", "own_hy", "intr_hx", "intr_hy", "own_x0", "own_y0",
    "own_xd", "own_yd", "intr_x0", "intr_y0", "intr_xd", "intr_yd", "cp_x", "cp_y", "time_s",
    "time_to_conflict_s", "offset_deg", "range_m")}


class EncounterRenderer:
    """Draws frames of one scenario (row 0 of a simulator). ``reset`` clears the track history;
    ``record`` appends the current positions; ``frame`` returns the image. ``intruders``, the
    scenario's (K, len(layout.INTRUDER)) rows, and ``primary``, the index of the most urgent one,
    are given with K > 1 (the pairwise columns of ``state_row`` then describe the primary)."""

    def __init__(self, nmac_radius_m: float, lookahead_s: float, size_px: int = 480):
        from matplotlib.figure import Figure
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        self.nmac_radius_m = float(nmac_radius_m)
        self.lookahead_s = float(lookahead_s)
        self.fig = Figure(figsize=(size_px / 100, size_px / 100), dpi=100)
        self.canvas = FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_axes((0.11, 0.09, 0.86, 0.81))
        self._own, self._intr, self._tracks = [], [], []
        self._state = self._rows = None
        self._primary = 0
        self.status = ""

    def reset(self, state_row: np.ndarray, intruders: np.ndarray | None = None, primary: int = 0):
        """Start a new episode. The approach to the connection is straight route following, so
        the tracks start at the origins."""
        s = {k: float(state_row[i]) for k, i in _COLS.items()}
        self._own, self._intr = [(s["own_x0"], s["own_y0"])], [(s["intr_x0"], s["intr_y0"])]
        self._tracks = [] if intruders is None else [[(float(r[_ICOLS["x0"]]), float(r[_ICOLS["y0"]]))]
                                                     for r in np.asarray(intruders)]
        self.status = ""
        self.record(state_row, intruders=intruders, primary=primary)

    def record(self, state_row: np.ndarray, status: str = "", intruders: np.ndarray | None = None, primary: int = 0):
        s = {k: float(state_row[i]) for k, i in _COLS.items()}
        self._state = s
        self._own.append((s["own_x"], s["own_y"]))
        self._intr.append((s["intr_x"], s["intr_y"]))
        if intruders is not None:
            rows = np.asarray(intruders, dtype=np.float64)
            if rows.ndim != 2 or rows.shape != (len(self._tracks), len(INTRUDER)):
                raise ValueError(f"intruders: expected ({len(self._tracks)}, {len(INTRUDER)}) rows (the scenario's "
                                 f"intruders as at reset), got shape {rows.shape}")
            if not 0 <= int(primary) < len(rows):
                raise ValueError(f"primary={primary!r} is invalid: must be an intruder index in 0..{len(rows) - 1}")
            self._rows, self._primary = rows, int(primary)
            for track, r in zip(self._tracks, rows):
                track.append((r[_ICOLS["x"]], r[_ICOLS["y"]]))
        if status:
            self.status = status

    def _vehicle(self, ax, route, track, pos, heading, col, z):
        km = 1e-3
        (x0, y0), (xd, yd) = (route[0] * km, route[1] * km), (route[2] * km, route[3] * km)
        ax.plot([x0, xd], [y0, yd], "--", color="0.7", lw=1.0, zorder=1)
        ax.plot(x0, y0, "s", color=col, ms=7, zorder=z - 1)
        ax.plot(xd, yd, "*", color=col, ms=11, zorder=z - 1)
        p = np.asarray(track) * km
        ax.plot(p[:, 0], p[:, 1], "-", color=col, lw=2.0, zorder=z)
        x, y = pos[0] * km, pos[1] * km
        ax.plot(x, y, "o", color=col, ms=7, zorder=z + 1)
        ax.plot([x, x + 0.4 * heading[0]], [y, y + 0.4 * heading[1]], "-", color=col, lw=1.5, zorder=z + 1)
        return x, y

    def frame(self) -> np.ndarray:
        s, ax, km = self._state, self.ax, 1e-3
        ax.clear()
        ax.plot(s["cp_x"] * km, s["cp_y"] * km, "x", color=CONFLICT, ms=9, mew=2, zorder=3)
        self._vehicle(ax, [s[f"own_{k}"] for k in ("x0", "y0", "xd", "yd")], self._own, (s["own_x"], s["own_y"]),
                      (s["own_hx"], s["own_hy"]), OWN, 4)
        if self._rows is None:            # pairwise: the intruder of the state's columns
            self._vehicle(ax, [s[f"intr_{k}"] for k in ("x0", "y0", "xd", "yd")], self._intr,
                          (s["intr_x"], s["intr_y"]), (s["intr_hx"], s["intr_hy"]), INTR, 4)
            zone = (s["intr_x"], s["intr_y"])
        else:
            c = _ICOLS
            for j, (r, track) in enumerate(zip(self._rows, self._tracks)):
                prim = j == self._primary
                x, y = self._vehicle(ax, [r[c[k]] for k in ("x0", "y0", "xd", "yd")], track, (r[c["x"]], r[c["y"]]),
                                     (r[c["hx"]], r[c["hy"]]), INTR if prim else OTHER, 6 if prim else 2)
                if r[c["arrived"]] == 0 and -4.5 <= x <= 4.5 and -4.5 <= y <= 4.5:
                    label = f"{j}" + (f" {r[c['time_to_conflict_s']]:.0f}s" if r[c["conflict"]] != 0 else "")
                    ax.annotate(label, (x, y), xytext=(5, 5), textcoords="offset points", fontsize=7,
                                color=INTR if prim else OTHER, zorder=8)
            pr = self._rows[self._primary]
            zone = (pr[c["x"]], pr[c["y"]])
        a = np.linspace(0.0, 2.0 * math.pi, 73)
        r = self.nmac_radius_m * km
        ax.plot(zone[0] * km + r * np.sin(a), zone[1] * km + r * np.cos(a), color=CONFLICT, lw=1.0, zorder=5)
        ax.set_xlim(-4.5, 4.5)
        ax.set_ylim(-4.5, 4.5)
        ax.set_aspect("equal")
        ax.grid(True, color="0.92")
        ax.set_xlabel("east [km]")
        ax.set_ylabel("north [km]")
        tc = s["time_to_conflict_s"]
        tc_txt = "none" if tc >= self.lookahead_s else f"{tc:.0f} s"
        who = "" if self._rows is None else f" (intruder {self._primary} of {len(self._rows)})"
        ax.set_title(f"t = {s['time_s']:.0f} s   t_c {tc_txt}{who}   offset {s['offset_deg']:+.0f} deg   "
                     f"range {s['range_m']:.0f} m" + (f"\n{self.status}" if self.status else ""), fontsize=9)
        self.canvas.draw()
        return np.asarray(self.canvas.buffer_rgba())[:, :, :3].copy()

    def close(self):
        self.fig.clear()
