"""Results of a sweep: the per-trial CSV, the per-point summary, and the sensitivity plots.

``results.csv``: one row per trial (point, seed, status, epochs reached, every swept value as
``param:<key>``, the last reported ``val/*`` metrics and the held-out ``test/*`` metrics).
``points.csv`` / ``summary.md``: per point, mean and sample std over its seeds.
``sensitivity_<metric>.png``: for each parameter, the metric against its value: one marker per
trial (hollow where ASHA stopped it early, a cross where the sweep was interrupted before the
trial ended), mean and spread over seeds per value (trials that ran to their end only).
All files are written atomically (``fe3lite.atomic``); NaN is written as an empty cell.
"""

import csv
import io
import json
import math
import re
import textwrap
from pathlib import Path

import numpy as np

from fe3lite.atomic import atomic_file, write_text

from .sweep_space import Space

# (metric, axis label) of the sensitivity figures; the test metric when the test set was flown
PLOT_METRICS = (("deconflicted_pct", "strict success (%)"), ("delta_e_ratio_to_exhaustive", "ΔE_t / exhaustive"))
COUNTED = ("finished", "stopped")    # trials that ran to their end; "incomplete" (interrupted) and "error" are not
SUMMARY_METRICS = ("deconflicted_pct", "delta_e_ratio_to_exhaustive", "nmac_count", "los_after_count")


def value_label(v) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v, separators=(",", ":"))
    return str(v)


def _num(x) -> float:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return math.nan
    return x if math.isfinite(x) else math.nan


def write_csv(rows: list, path):
    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if isinstance(v, float) and not math.isfinite(v) else
                        value_label(v) if isinstance(v, (list, tuple, dict)) else v) for k, v in r.items()})
    write_text(path, buf.getvalue())


def read_csv(space: Space, path) -> list:
    """Rows of a results.csv, numbers as numbers; the swept values of a basic-search point are
    taken from the space (exact types), others parsed as JSON where they parse."""
    points = {pt["point"]: pt for pt in space.points()}
    rows = []
    with open(path, newline="") as f:
        table = list(csv.DictReader(f))
    need = ("trial", "point", "seed", "status", "epochs")
    for n, r in enumerate(table, start=2):
        missing = [k for k in need if r.get(k) in (None, "")]
        if missing:
            raise ValueError(f"{path}: line {n} lacks {missing} (not a sweep's results.csv)")
        for k in ("point", "seed", "epochs"):
            try:
                int(r[k])
            except ValueError:
                raise ValueError(f"{path}: line {n}: {k}={r[k]!r} is not an int") from None
    for r in table:
        row = {}
        for k, v in r.items():
            if k in ("trial", "status", "varied", "error"):
                row[k] = v
            elif k.startswith("param:"):
                try:
                    row[k] = json.loads(v)
                except ValueError:
                    row[k] = v
            else:
                row[k] = _num(v) if v != "" else math.nan
        row["point"], row["seed"], row["epochs"] = int(row["point"]), int(row["seed"]), int(row["epochs"])
        pt = points.get(row["point"])
        if pt is not None and re.fullmatch(r"p\d{3}-s\d+", r["trial"]):
            row.update({f"param:{k}": v for k, v in pt["params"].items()})
        rows.append(row)
    return rows


def metric_of(row: dict, name: str, prefer: str = "test") -> float:
    """A row's metric from the held-out test set when flown, else the last validation."""
    for pre in (prefer, "val"):
        v = _num(row.get(f"{pre}/{name}"))
        if not math.isnan(v):
            return v
    return math.nan


def point_summary(space: Space, rows: list) -> list:
    """Mean and sample std over seeds of each point's metrics (test and val)."""
    out = []
    for p in sorted({r["point"] for r in rows}):
        rs = [r for r in rows if r["point"] == p and r.get("status") in COUNTED]
        if not rs:
            continue
        s = {"point": p, "varied": rs[0].get("varied") or "", "seeds": len(rs),
             **{k: rs[0][k] for k in rs[0] if k.startswith("param:")}}
        for pre in ("test", "val"):
            for m in SUMMARY_METRICS:
                v = np.array([_num(r.get(f"{pre}/{m}")) for r in rs])
                v = v[~np.isnan(v)]
                s[f"{pre}/{m}:mean"] = float(v.mean()) if len(v) else math.nan
                s[f"{pre}/{m}:std"] = float(v.std(ddof=1)) if len(v) > 1 else (0.0 if len(v) else math.nan)
        s["epochs:min"] = min(int(r.get("epochs") or 0) for r in rs)
        out.append(s)
    return out


def summary_markdown(space: Space, summary: list) -> str:
    keys = [p.key for p in space.params]
    head = "| point | " + " | ".join(f"`{k}`" for k in keys) + \
           " | seeds | min epochs | test strict % | test ΔE/exh. | val strict % | val ΔE/exh. | test NMAC |"
    lines = [head, "|" + "---|" * (len(keys) + 8)]
    f = (lambda s, k, d=1: "–" if math.isnan(s[f"{k}:mean"]) else f"{s[k + ':mean']:.{d}f} ± {s[k + ':std']:.{d}f}")
    for s in summary:
        vals = []
        for k in keys:
            v = value_label(s.get(f"param:{k}"))
            vals.append(f"**{v}**" if s["varied"] == k else v)
        lines.append(f"| {s['point']} | " + " | ".join(vals) +
                     f" | {s['seeds']} | {s['epochs:min']} | {f(s, 'test/deconflicted_pct')} | "
                     f"{f(s, 'test/delta_e_ratio_to_exhaustive', 2)} | {f(s, 'val/deconflicted_pct')} | "
                     f"{f(s, 'val/delta_e_ratio_to_exhaustive', 2)} | {f(s, 'test/nmac_count')} |")
    return "\n".join(lines) + "\n"


def _param_rows(space: Space, rows: list, key: str) -> list:
    """The trials that show parameter ``key``'s effect: in a one-at-a-time design the base
    point and the points that move ``key``; in a product design every trial."""
    if space.design == "one_at_a_time":
        return [r for r in rows if not r.get("varied") or r.get("varied") == key]
    return rows


def sensitivity_figures(space: Space, rows: list, out_dir) -> list:
    """One figure per metric of PLOT_METRICS; returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    seeds = sorted({r["seed"] for r in rows})
    colors = {s: plt.cm.tab10(i % 10) for i, s in enumerate(seeds)}
    have_test = any(not math.isnan(_num(r.get("test/deconflicted_pct"))) for r in rows)
    where = f"{space.test_set}, first {space.test_count}" if have_test else "validation"
    paths = []
    for metric, label in PLOT_METRICS:
        n = len(space.params)
        ncol = min(n, 4)
        nrow = math.ceil(n / ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(max(3.6 * ncol, 7.0), 3.0 * nrow + 0.6), squeeze=False)
        for ax, p in zip(axes.flat, space.params):
            rs = _param_rows(space, rows, p.key)
            xs_raw = [r[f"param:{p.key}"] for r in rs]
            ys = np.array([metric_of(r, metric) for r in rs])
            if p.discrete:
                order = [v for v in p.values]
                base = space.points()[0]["params"][p.key] if space.design == "one_at_a_time" else None
                if not any(value_label(v) == value_label(base) for v in order) and space.design == "one_at_a_time":
                    order = [base] + order
                labels = [value_label(v) for v in order]
                idx = {lab: i for i, lab in enumerate(labels)}
                xs = np.array([idx.get(value_label(v), -1) for v in xs_raw], dtype=float)
                counted = np.array([r.get("status") in COUNTED for r in rs], dtype=bool)
                for i in range(len(labels)):
                    sel = ys[(xs == i) & ~np.isnan(ys) & counted]
                    if len(sel):
                        sd = sel.std(ddof=1) if len(sel) > 1 else 0.0
                        ax.errorbar(i, sel.mean(), yerr=sd, fmt="_", color="k", ms=16, capsize=4, zorder=3)
                ax.set_xlim(-0.5, len(labels) - 0.5)
                ax.set_xticks(range(len(labels)))
                ax.set_xticklabels([textwrap.fill(lab, 18) for lab in labels], fontsize=7,
                                   rotation=30 if 5 < max(map(len, labels)) <= 18 else 0)
                jitter = np.linspace(-0.12, 0.12, len(seeds)) if len(seeds) > 1 else np.zeros(1)
                xs = xs + np.array([jitter[seeds.index(r["seed"])] for r in rs])
            else:
                xs = np.array([float(v) for v in xs_raw])
                if p.kind == "loguniform":
                    ax.set_xscale("log")
            for x, y, r in zip(xs, ys, rs):
                if math.isnan(y):
                    continue
                if r.get("status") not in COUNTED:      # interrupted: shown, not averaged
                    ax.scatter([x], [y], s=22, marker="x", color=colors[r["seed"]], zorder=2)
                    continue
                stopped = r.get("status") == "stopped"
                ax.scatter([x], [y], s=22, facecolors="none" if stopped else colors[r["seed"]],
                           edgecolors=colors[r["seed"]], zorder=2)
            ax.set_title(p.key, fontsize=9)
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=7)
        for ax in axes.flat[n:]:
            ax.axis("off")
        for ax in axes[:, 0]:
            ax.set_ylabel(label, fontsize=8)
        handles = [plt.Line2D([], [], marker="o", ls="", color=colors[s], label=f"seed {s}") for s in seeds]
        handles.append(plt.Line2D([], [], marker="o", ls="", mfc="none", color="gray", label="stopped by ASHA"))
        if any(r.get("status") not in COUNTED for r in rows):
            handles.append(plt.Line2D([], [], marker="x", ls="", color="gray", label="interrupted (not averaged)"))
        handles.append(plt.Line2D([], [], marker="_", ls="", color="k", ms=12, label="mean ± std over seeds"))
        fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=7, frameon=False)
        fig.suptitle(f"{space.name}: {label} on {where}", fontsize=10)
        fig.tight_layout(rect=(0, 0.6 / (3.0 * nrow + 0.6), 1, 0.95))
        path = out_dir / f"sensitivity_{metric}.png"
        with atomic_file(path, "wb") as fh:
            fig.savefig(fh, format="png", dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths
