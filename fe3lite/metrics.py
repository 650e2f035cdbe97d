"""Set-level metrics of docs/spec.md §4.6 (memorandum Figs 5-8) from per-scenario outcomes.

All inputs are per-scenario NumPy arrays (``rollout.Outcomes`` columns or the same names
collected by a training loop). Scenarios whose conflict was never detected are counted
separately and left out of the percentages.
"""

import numpy as np

from .layout import Phase


def _stat(x, fn):
    return float(fn(x)) if len(x) else float("nan")


def set_metrics(o) -> dict:
    """Metrics of one scenario set.

    - ``deconflicted_pct``: resolved before NMAC (the memorandum's success);
    - with fly-out, ``deconflicted_strict_pct`` also requires no loss of separation after the
      resolution (``los_after``), the evaluation's success;
    - ``closest_connected_min_m`` / ``_mean_m``: closest horizontal distance while connected;
    - ``tc_at_resolution_min_s`` / ``_mean_s`` over resolved scenarios;
    - ``total_energy_kj``: ownship energy over the set, flown path + direct leg to destination
      (whole-flight energy with fly-out: ``flight_energy_kj``);
    - ``extra_energy_mean_kj``: mean dE_t (flown + direct leg - original route).
    """
    phase = np.asarray(o["phase"])
    connected = phase != Phase.NO_CONFLICT
    n = int(connected.sum())
    resolved = (np.asarray(o["resolved"]) != 0) & connected
    nmac = (np.asarray(o["nmac"]) != 0) & connected
    trunc = (np.asarray(o["truncated"]) != 0) & connected
    pct = (lambda m: 100.0 * float(m.sum()) / n if n else float("nan"))
    sep = np.asarray(o["min_sep_connected_m"])[connected]
    tc = np.asarray(o["end_tc_s"])[resolved]
    extra = np.asarray(o["extra_energy_j"])[connected]
    total = (extra + np.asarray(o["route_energy_j"])[connected])
    out = {
        "scenarios": int(len(phase)), "connected": n, "never_detected": int((~connected).sum()),
        "deconflicted_pct": pct(resolved), "nmac_count": int(nmac.sum()), "truncated_count": int(trunc.sum()),
        "closest_connected_min_m": _stat(sep, np.min), "closest_connected_mean_m": _stat(sep, np.mean),
        "tc_at_resolution_min_s": _stat(tc, np.min), "tc_at_resolution_mean_s": _stat(tc, np.mean),
        "total_energy_kj": float(total.sum()) / 1000.0,
        "extra_energy_mean_kj": _stat(extra, np.mean) / 1000.0,
        "decisions_mean": _stat(np.asarray(o["steps"])[connected], np.mean),
    }
    cols = o.columns if hasattr(o, "columns") else o
    if getattr(o, "flown_out", "los_after" in cols):
        los = (np.asarray(o["los_after"]) != 0) & resolved
        flight = np.asarray(o["own_energy_j"])[connected]
        out.update({
            "deconflicted_strict_pct": pct(resolved & ~los),
            "los_after_resolution_count": int(los.sum()),
            "nmac_after_resolution_count": int(((np.asarray(o["nmac_after"]) != 0) & resolved).sum()),
            "min_sep_after_m": _stat(np.asarray(o["min_sep_after_m"])[resolved], np.min),
            "flight_energy_kj": float(flight.sum()) / 1000.0,
            "flight_extra_energy_mean_kj": _stat(flight - np.asarray(o["route_energy_j"])[connected], np.mean)
            / 1000.0,
        })
    return out
