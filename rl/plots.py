"""Figures of a training run: memorandum Figs 5-8 (train and validation per epoch) and Fig 9."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fe3lite.atomic import atomic_path  # noqa: E402

from matplotlib.ticker import MaxNLocator  # noqa: E402

# (file, metric key, y label, title); Fig 8 also has a second panel, the memorandum's set total
FIGURES = (
    ("fig5_deconflicted.png", "deconflicted_pct", "deconflicted scenarios (%)", "Fig 5: deconflicted scenarios"),
    ("fig6_closest_distance.png", "closest_connected_min_m", "closest distance while connected, min (m)",
     "Fig 6: closest distance between the two vehicles"),
    ("fig7_time_to_conflict.png", "tc_at_resolution_min_s", "time to conflict at resolution, min (s)",
     "Fig 7: time to conflict when resolved"),
    ("fig8_energy.png", "extra_energy_mean_kj", "mean extra energy per scenario, \u0394E_t (kJ)",
     "Fig 8: extra energy of the manoeuvres"),
)
SPLITS = (("train", "tab:blue", "training"), ("eval", "tab:orange", "validation"))


def _curves(ax, epochs, history, key):
    for split, color, label in SPLITS:
        y = np.array([r.get(f"{split}/{key}", np.nan) for r in history], dtype=float)
        ax.plot(epochs, y, "-o", ms=3, color=color, label=label)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("epoch")
    ax.grid(alpha=0.3)


def _save(fig, path):
    try:
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png")
    finally:
        plt.close(fig)


def training_figures(history, out_dir, nmac_radius_m: float = 152.4):
    """One PNG per metric against the epoch, training (blue) and validation (orange) together.

    Fig 6 marks the NMAC radius; Fig 8 plots the mean extra energy per scenario (training and
    validation sets differ in size, so their totals do not compare), with the memorandum's
    total energy of the set as a second panel."""
    epochs = np.array([r["epoch"] for r in history])
    for fname, key, label, title in FIGURES:
        panels = 2 if key == "extra_energy_mean_kj" else 1
        fig, axes = plt.subplots(1, panels, figsize=(6 * panels, 3.8), squeeze=False)
        ax = axes[0, 0]
        _curves(ax, epochs, history, key)
        if key == "tc_at_resolution_min_s":
            ax.axhline(60.0, color="grey", ls="--", lw=1, label="60 s threshold")
        if key == "closest_connected_min_m":
            ax.axhline(nmac_radius_m, color="tab:red", ls="--", lw=1, label=f"NMAC radius {nmac_radius_m:g} m")
            ax.set_ylim(bottom=0.0)
        ax.set_ylabel(label)
        ax.legend()
        if panels == 2:
            ax.set_title("per scenario (mean)")
            ax2 = axes[0, 1]
            _curves(ax2, epochs, history, "total_energy_kj")
            ax2.set_ylabel("total ownship energy of the set (kJ)")
            ax2.set_title("set total (the memorandum's Fig 8)")
            ax2.legend()
        fig.suptitle(title)
        fig.tight_layout()
        _save(fig, Path(out_dir) / fname)


def track_figure(tracks, path, title=""):
    """Fig 9: ownship (blue) and intruder (orange) tracks, the connected segment in bold."""
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    km = 1e-3
    own, intr, conn = tracks["own_xy"] * km, tracks["intr_xy"] * km, tracks["connected"]
    ax.plot(own[:, 0], own[:, 1], color="tab:blue", lw=1.2, label="ownship")
    ax.plot(intr[:, 0], intr[:, 1], color="tab:orange", lw=1.2, label="intruder")
    if conn.any():
        ax.plot(own[conn, 0], own[conn, 1], color="tab:blue", lw=3.5, alpha=0.6, label="ownship while connected")
    for key, marker, color in (("own_start", "s", "tab:blue"), ("own_dest", "*", "tab:blue"),
                               ("intr_start", "s", "tab:orange"), ("intr_dest", "*", "tab:orange")):
        p = np.asarray(tracks[key]) * km
        ax.plot(p[0], p[1], marker, color=color, ms=9 if marker == "s" else 13)
    ax.plot([], [], "s", color="0.4", ms=8, label="origin (square)")
    ax.plot([], [], "*", color="0.4", ms=12, label="destination (star)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.xaxis.set_major_locator(MaxNLocator(6))
    ax.yaxis.set_major_locator(MaxNLocator(6))
    ax.set_xlabel("east (km)")
    ax.set_ylabel("north (km)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or "Fig 9: tracks")
    _save(fig, path)
