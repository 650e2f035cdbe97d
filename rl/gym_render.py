"""``render_mode="rgb_array"`` for the Gymnasium adapter: a matplotlib frame of the encounter.

Each frame shows, in km east/north of the scenario frame: both original routes (dashed grey),
origins (squares) and destinations (stars), the original conflict point, the tracks flown
(the approach and the agent's part) (ownship blue, intruder orange), both vehicles with a heading tick,
the intruder's protected zone (NMAC radius) as a circle, and a status line (time, time to
conflict, heading offset, range, outcome). Frames are ``(H, W, 3)`` uint8 arrays of a fixed
size, which is what ``gymnasium.wrappers.RecordVideo`` and ``RenderCollection`` expect.

Rendering uses matplotlib's Agg canvas directly (no pyplot, no display) and reads one host copy
of the state per frame: it is for looking at episodes, not for training throughput.
"""

import math

import numpy as np

from fe3lite.layout import STATE

OWN = "#1f62d9"
INTR = "#ff8c0d"
CONFLICT = "#d91a1a"
_COLS = {name: STATE.index(name) for name in (
    "own_x", "own_y", "intr_x", "intr_y", "own_hx", "own_hy", "intr_hx", "intr_hy", "own_x0", "own_y0",
    "own_xd", "own_yd", "intr_x0", "intr_y0", "intr_xd", "intr_yd", "cp_x", "cp_y", "time_s",
    "time_to_conflict_s", "offset_deg", "range_m")}


class EncounterRenderer:
    """Draws frames of one scenario (row 0 of a simulator). ``reset`` clears the track history;
    ``record`` appends the current positions; ``frame`` returns the image."""

    def __init__(self, nmac_radius_m: float, lookahead_s: float, size_px: int = 480):
        from matplotlib.figure import Figure
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        self.nmac_radius_m = float(nmac_radius_m)
        self.lookahead_s = float(lookahead_s)
        self.fig = Figure(figsize=(size_px / 100, size_px / 100), dpi=100)
        self.canvas = FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_axes((0.11, 0.09, 0.86, 0.81))
        self._own, self._intr = [], []
        self._state = None
        self.status = ""

    def reset(self, state_row: np.ndarray):
        """Start a new episode. The approach to the connection is straight route following, so
        the tracks start at the origins."""
        s = {k: float(state_row[i]) for k, i in _COLS.items()}
        self._own, self._intr = [(s["own_x0"], s["own_y0"])], [(s["intr_x0"], s["intr_y0"])]
        self.status = ""
        self.record(state_row)

    def record(self, state_row: np.ndarray, status: str = ""):
        s = {k: float(state_row[i]) for k, i in _COLS.items()}
        self._state = s
        self._own.append((s["own_x"], s["own_y"]))
        self._intr.append((s["intr_x"], s["intr_y"]))
        if status:
            self.status = status

    def frame(self) -> np.ndarray:
        s, ax, km = self._state, self.ax, 1e-3
        ax.clear()
        for who, col in (("own", OWN), ("intr", INTR)):
            x0, y0, xd, yd = (s[f"{who}_{k}"] * km for k in ("x0", "y0", "xd", "yd"))
            ax.plot([x0, xd], [y0, yd], "--", color="0.7", lw=1.0, zorder=1)
            ax.plot(x0, y0, "s", color=col, ms=7, zorder=3)
            ax.plot(xd, yd, "*", color=col, ms=11, zorder=3)
        ax.plot(s["cp_x"] * km, s["cp_y"] * km, "x", color=CONFLICT, ms=9, mew=2, zorder=3)
        for pts, col, who in ((self._own, OWN, "own"), (self._intr, INTR, "intr")):
            p = np.asarray(pts) * km
            ax.plot(p[:, 0], p[:, 1], "-", color=col, lw=2.0, zorder=4)
            x, y = s[f"{who}_x"] * km, s[f"{who}_y"] * km
            ax.plot(x, y, "o", color=col, ms=7, zorder=5)
            hx, hy = s[f"{who}_hx"], s[f"{who}_hy"]
            ax.plot([x, x + 0.4 * hx], [y, y + 0.4 * hy], "-", color=col, lw=1.5, zorder=5)
        a = np.linspace(0.0, 2.0 * math.pi, 73)
        r = self.nmac_radius_m * km
        ax.plot(s["intr_x"] * km + r * np.sin(a), s["intr_y"] * km + r * np.cos(a), color=CONFLICT, lw=1.0,
                zorder=5)
        ax.set_xlim(-4.5, 4.5)
        ax.set_ylim(-4.5, 4.5)
        ax.set_aspect("equal")
        ax.grid(True, color="0.92")
        ax.set_xlabel("east [km]")
        ax.set_ylabel("north [km]")
        tc = s["time_to_conflict_s"]
        tc_txt = "none" if tc >= self.lookahead_s else f"{tc:.0f} s"
        ax.set_title(f"t = {s['time_s']:.0f} s   t_c {tc_txt}   offset {s['offset_deg']:+.0f} deg   "
                     f"range {s['range_m']:.0f} m" + (f"\n{self.status}" if self.status else ""), fontsize=9)
        self.canvas.draw()
        return np.asarray(self.canvas.buffer_rgba())[:, :, :3].copy()

    def close(self):
        self.fig.clear()
