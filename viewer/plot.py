"""Static plot of one scenario's tracks (PNG) from a trajectory log: the memorandum's Fig 9.

Ownship blue with its agent-controlled (connected) part drawn thicker and brighter, intruder
orange, original routes dashed grey, origins (O) and destinations (D), the original conflict
point, and the NMAC circle around the ownship at the closest approach. A multi-intruder log
draws every intruder (labelled with its index; the closest approach is to any of them). Matplotlib's Agg
backend, so it works without a display.
"""

import math

import numpy as np

from . import scene as sc


def _rgb(c):
    return tuple(v / 255.0 for v in c)


def plot_scenario(track, path, *, dpi: int = 150, title: str | None = None):
    """Write the PNG of one ``log.ScenarioTrack`` to path; returns the path."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    info = track.info
    km = sc.M_TO_SCENE
    fig, ax = plt.subplots(figsize=(6.4, 6.4), dpi=dpi)
    try:
        routes = [(info["own_start"], info["own_dest"], sc.OWN_RGB)]
        routes += [(a, b, sc.INTR_RGB) for a, b in track.intruder_routes]
        for start, dest, rgb in routes:
            ax.plot([start[0] * km, dest[0] * km], [start[1] * km, dest[1] * km], "--", color="0.65", lw=1.0,
                    zorder=1)
            ax.plot(start[0] * km, start[1] * km, "s", color=_rgb(rgb), ms=7, zorder=4)
            ax.plot(dest[0] * km, dest[1] * km, "D", color=_rgb(rgb), ms=7, zorder=4)
            ax.annotate("O", (start[0] * km, start[1] * km), textcoords="offset points", xytext=(6, 6))
            ax.annotate("D", (dest[0] * km, dest[1] * km), textcoords="offset points", xytext=(6, 6))
        cp = info["conflict_point"]
        ax.plot(cp[0] * km, cp[1] * km, "x", color=_rgb(sc.CONFLICT_RGB), ms=10, mew=2, zorder=5,
                label="original conflict point")
        if len(track):
            own = track.own[:, :2] * km
            seg = sc.polyline_segments(np.c_[own, np.zeros(len(own))])[:, :, :2]
            conn = track.connected[:len(seg)]
            # the whole track as one line (no joints between segments), the connected part on top
            ax.plot(own[:, 0], own[:, 1], color=_rgb(sc.OWN_RGB), lw=2.0, zorder=3, solid_capstyle="round")
            if conn.any():
                ax.add_collection(LineCollection(seg[conn], colors=[_rgb(sc.OWN_CONNECTED_RGB)], linewidths=4.0,
                                                 zorder=3))
            ax.plot([], [], color=_rgb(sc.OWN_RGB), lw=2, label="ownship")
            ax.plot([], [], color=_rgb(sc.OWN_CONNECTED_RGB), lw=4, label="ownship, connected (agent)")
            every = track.intruder_xyz[:, :, :2] * km
            for j in range(every.shape[1]):
                ax.plot(every[:, j, 0], every[:, j, 1], color=_rgb(sc.INTR_RGB), lw=2.0, zorder=2,
                        label="intruder" if j == 0 else None)
                if every.shape[1] > 1:
                    ax.annotate(f"{j}", tuple(every[0, j]), textcoords="offset points", xytext=(-10, -12),
                                color=_rgb(sc.INTR_RGB))
            ca = sc.closest_approach(track)
            if ca is not None:
                k, j, d = ca
                intr = every[:, j]
                r = info.get("nmac_radius_m", 152.4) * km
                circ = sc.circle_segments((own[k, 0], own[k, 1], 0.0), r)
                who = f", intruder {j}" if every.shape[1] > 1 else ""
                ax.plot(circ[:, 0, 0], circ[:, 0, 1], color=_rgb(sc.NMAC_RGB), lw=1.2, zorder=4,
                        label=f"NMAC circle at closest approach ({d:.0f} m{who})")
                ax.plot([own[k, 0], intr[k, 0]], [own[k, 1], intr[k, 1]], ":", color=_rgb(sc.NMAC_RGB), lw=1.0)
        e = track.extra_energy_kj
        energy = f", \u0394E_t {e:+.2f} kJ" if math.isfinite(e) else ""
        ax.set_title(title or f"scenario {track.index}: {track.outcome_name}{energy}")
        ax.set_xlabel("east [km]")
        ax.set_ylabel("north [km]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, color="0.9")
        ax.legend(loc="lower left", fontsize=8, framealpha=0.9)
        fig.tight_layout()
        fig.savefig(path, dpi=dpi)
    finally:
        plt.close(fig)
    return path
