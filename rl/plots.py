"""Figures of a training run: memorandum Figs 5-8 (train and validation per epoch) and Fig 9."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fe3lite.atomic import atomic_path  # noqa: E402

FIGURES = (
    ("fig5_deconflicted.png", "deconflicted_pct", "deconflicted scenarios (%)"),
    ("fig6_closest_distance.png", "closest_connected_min_m", "closest distance while connected, min (m)"),
    ("fig7_time_to_conflict.png", "tc_at_resolution_min_s", "time to conflict at resolution, min (s)"),
    ("fig8_total_energy.png", "total_energy_kj", "total ownship energy (kJ)"),
)


def _save(fig, path):
    try:
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png")
    finally:
        plt.close(fig)


def training_figures(history, out_dir):
    """One PNG per metric against the epoch, training (blue) and validation (orange) together."""
    epochs = np.array([r["epoch"] for r in history])
    for fname, key, label in FIGURES:
        fig, ax = plt.subplots(figsize=(6, 3.6))
        for split, color in (("train", "tab:blue"), ("eval", "tab:orange")):
            y = np.array([r.get(f"{split}/{key}", np.nan) for r in history], dtype=float)
            ax.plot(epochs, y, "-o", ms=3, color=color, label={"train": "training", "eval": "validation"}[split])
        if key == "tc_at_resolution_min_s":
            ax.axhline(60.0, color="grey", ls="--", lw=1, label="60 s threshold")
        ax.set_xlabel("epoch")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend()
        _save(fig, Path(out_dir) / fname)


def track_figure(tracks, path, title=""):
    """Fig 9: ownship (blue) and intruder (orange) tracks, the connected segment in bold."""
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    own, intr, conn = tracks["own_xy"], tracks["intr_xy"], tracks["connected"]
    ax.plot(own[:, 0], own[:, 1], color="tab:blue", lw=1.2, label="ownship")
    ax.plot(intr[:, 0], intr[:, 1], color="tab:orange", lw=1.2, label="intruder")
    if conn.any():
        ax.plot(own[conn, 0], own[conn, 1], color="tab:blue", lw=3.5, alpha=0.6, label="ownship while connected")
    for key, marker, color in (("own_start", "s", "tab:blue"), ("own_dest", "*", "tab:blue"),
                               ("intr_start", "s", "tab:orange"), ("intr_dest", "*", "tab:orange")):
        p = tracks[key]
        ax.plot(p[0], p[1], marker, color=color, ms=9)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    _save(fig, path)
