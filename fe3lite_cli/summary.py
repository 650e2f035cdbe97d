"""The short table a run ends with (the full metrics are in the JSON files it writes)."""

# (metric key, label, format); keys missing from a result are left out
ROWS = (
    ("scenarios", "scenarios", "{:.0f}"),
    ("deconflicted_pct", "deconflicted", "{:.1f} %"),
    ("deconflicted_strict_pct", "deconflicted, no LoS after", "{:.1f} %"),
    ("nmac_count", "NMAC", "{:.0f}"),
    ("los_after_resolution_count", "loss of separation after resolution", "{:.0f}"),
    ("truncated_count", "truncated", "{:.0f}"),
    ("never_detected", "never detected", "{:.0f}"),
    ("extra_energy_mean_kj", "mean extra energy dE_t", "{:.3f} kJ"),
    ("flight_extra_energy_mean_kj", "mean extra energy, whole flight", "{:.3f} kJ"),
    ("closest_connected_min_m", "closest distance while connected", "{:.0f} m"),
    ("decisions_mean", "mean decisions per episode", "{:.1f}"),
    ("best_epoch", "best validation epoch", "{:.0f}"),
    ("wall_s", "wall time", "{:.1f} s"),
)


def table(metrics: dict, title: str = "", paths: dict | None = None) -> str:
    out = [title] if title else []
    shown = [(label, fmt.format(metrics[k])) for k, label, fmt in ROWS
             if isinstance(metrics.get(k), (int, float)) and metrics.get(k) == metrics.get(k)]
    w = max([len(label) for label, _ in shown] + [len(k) for k in (paths or {})] + [1])
    out += [f"  {label:<{w}}  {value}" for label, value in shown]
    out += [f"  {k:<{w}}  {v}" for k, v in (paths or {}).items()]
    return "\n".join(out)
