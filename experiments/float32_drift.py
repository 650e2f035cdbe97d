"""Does float32 rounding change any outcome that matters? The kernels against the float64 twin
on the exhaustive search's chosen manoeuvres.

The exhaustive resolver picks, per scenario, the cheapest feasible constant offset: by
construction the one whose closest approach just clears R_nmac (152.4 m), so its outcome is
as close to a float32 rounding as any outcome the project reports. For each scenario of the
given evaluation sets this script runs the search on the Taichi kernels (float32), then
flies the chosen offset and its two neighbours (one degree each side) through the float64
NumPy twin (``fe3lite.reference``) from the same scenario, and counts the outcomes that
differ: episode length (chosen offset), resolved, NMAC while connected, loss of separation or NMAC after the resolution,
and feasibility (the search's criterion). It also reports how far the ownship's position
at the end of the episode and the closest-approach distance drift between the two.

    uv run python experiments/float32_drift.py                                    # all sets, 200 each
    uv run python experiments/float32_drift.py --sets paper_validation,test_10k --count 1000

Prints a table, then one JSON line with the machine, backend, versions and the numbers.
"""

import argparse
import json
import sys
import time

import numpy as np
import torch

import fe3lite
from baselines.common import FLYOUT_TOLERANCE_M
from baselines.exhaustive import Exhaustive
from fe3lite import evalsets
from fe3lite.layout import F, Phase, S
from fe3lite.reference import ReferenceSim

OUTCOMES = ("resolved", "nmac", "los_after", "nmac_after", "feasible")


def twin_outcomes(es, rows, actions):
    """Fly scenario rows[j] with the constant action actions[j] through the float64 twin."""
    table = es.scenarios.table[rows].astype(np.float32).astype(np.float64)   # the kernels read float32
    twin = ReferenceSim(len(rows), es.sim_config)
    twin.reset(table)
    end_path = np.full(len(rows), np.nan)
    end_dist = np.full(len(rows), np.nan)
    end_xy = np.full((len(rows), 2), np.nan)
    while twin.connected.any():
        twin.step(actions)
        ended = (twin.flags[:, F.phase] == Phase.ENDED) & np.isnan(end_path)
        end_path[ended] = twin.state[ended, S.own_path_m]
        end_dist[ended] = twin.state[ended, S.dist_to_dest_m]
        end_xy[ended] = twin.state[ended][:, [S.own_x, S.own_y]]
    twin.flyout(twin.flags[:, F.phase] == Phase.ENDED)
    fl, st = twin.flags, twin.state
    out = {"resolved": fl[:, F.resolved] != 0, "nmac": fl[:, F.nmac] != 0, "los_after": fl[:, F.los_after] != 0,
           "nmac_after": fl[:, F.nmac_after] != 0}
    flyout_ok = ~(st[:, S.own_path_m] - end_path < end_dist - FLYOUT_TOLERANCE_M)
    out["feasible"] = out["resolved"] & ~out["nmac"] & ~out["los_after"] & ~out["nmac_after"] & flyout_ok
    out["min_sep_m"] = np.minimum(st[:, S.min_sep_connected_m], st[:, S.min_sep_after_m])
    out["end_xy"] = end_xy
    out["steps"] = fl[:, F.steps].copy()
    return out


def measure(name, count, deltas):
    es = evalsets.get(name, count)
    n = len(es)
    sim = fe3lite.Simulator(n, es.sim_config)
    sim.reset(es.scenarios)
    rows = sim.connected.nonzero().squeeze(1)
    res = Exhaustive().search(sim, rows)
    n_act = sim.n_actions
    r = rows.cpu().numpy()
    chosen = res.action.cpu().numpy()
    out = {"set": name, "scenarios": n, "connected": len(r), "actions_checked": 0,
           "flips": {k: 0 for k in OUTCOMES}, "flips_chosen": {k: 0 for k in OUTCOMES}, "episode_length_differs": 0}
    sep_diff, pos_diff, chosen_sep = [], [], []
    k_idx = np.arange(len(r))
    for delta in deltas:
        act = np.clip(chosen + delta, 0, n_act - 1)
        tw = twin_outcomes(es, r, act)
        kern = {k: getattr(res, k).cpu().numpy()[k_idx, act] for k in OUTCOMES}
        for k in OUTCOMES:
            f = int((kern[k] != tw[k]).sum())
            out["flips"][k] += f
            if delta == 0:
                out["flips_chosen"][k] = f
        out["actions_checked"] += len(r)
        sep_diff.append(np.abs(res.min_sep_m.cpu().numpy()[k_idx, act] - tw["min_sep_m"]))
        if delta == 0:
            chosen_sep = res.min_sep_m.cpu().numpy()[k_idx, act]
            # where the ownship is when the episode ends (the fly-out puts it on its destination exactly)
            ep = fe3lite.Simulator(len(r), es.sim_config)
            ep.reset(es.scenarios.tensor(ep.device)[rows])
            a = torch.from_numpy(act).to(ep.device)
            while bool(ep.connected.any()):
                ep.step(a)
            out["episode_length_differs"] = int((ep.flags[:, F.steps].cpu().numpy() != tw["steps"]).sum())
            pos_diff = np.hypot(*(ep.state[:, [S.own_x, S.own_y]].double().cpu().numpy() - tw["end_xy"]).T)
    sep_diff = np.concatenate(sep_diff)
    feas = chosen_sep[np.isfinite(chosen_sep)]
    out.update({"chosen_min_sep_m": [float(feas.min()), float(np.median(feas)), float(feas.max())],
                "min_sep_drift_m_median": float(np.median(sep_diff)), "min_sep_drift_m_max": float(sep_diff.max()),
                "end_position_drift_m_median": float(np.median(pos_diff)),
                "end_position_drift_m_max": float(pos_diff.max())})
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", default=",".join(evalsets.NAMES), help="comma-separated evaluation set names")
    ap.add_argument("--count", type=int, default=200, help="scenarios per set (its first COUNT)")
    ap.add_argument("--chosen-only", action="store_true", help="fly only the chosen offset through the twin")
    args = ap.parse_args()
    names = [s for s in args.sets.split(",") if s]
    if args.count < 1 or not names:
        ap.error("--count must be >= 1 and --sets must name at least one set")
    rt = fe3lite.runtime.init("cpu")          # the twin comparison is a CPU-backend property
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    deltas = (0,) if args.chosen_only else (0, -1, 1)
    print("outcomes that differ between the float32 kernels and the float64 twin, on the exhaustive search's "
          + ("chosen offset" if args.chosen_only else "chosen offset and its two neighbours (3 manoeuvres per "
             "connected scenario)"))
    print(f"| {'set':<17} | {'manoeuvres':>10} | " + " | ".join(f"{k:>10}" for k in OUTCOMES)
          + " | episode length | chosen min sep (m) min/med/max | sep drift med/max (m) | end pos drift med/max (m)   |")
    print(f"|{'-' * 19}|{'-' * 12}|" + "|".join("-" * 12 for _ in OUTCOMES)
          + f"|{'-' * 16}|{'-' * 32}|{'-' * 23}|{'-' * 29}|", flush=True)
    results = []
    for name in names:
        r = measure(name, args.count, deltas)
        results.append(r)
        s = r["chosen_min_sep_m"]
        print(f"| {r['set']:<17} | {r['actions_checked']:>10} | "
              + " | ".join(f"{r['flips'][k]:>10}" for k in OUTCOMES)
              + f" | {r['episode_length_differs']:>14}"
              + f" | {s[0]:.2f} / {s[1]:.2f} / {s[2]:.2f}".ljust(33)
              + f"| {r['min_sep_drift_m_median']:.4f} / {r['min_sep_drift_m_max']:.4f}".ljust(24)
              + f"| {r['end_position_drift_m_median']:.4f} / {r['end_position_drift_m_max']:.4f}".ljust(30) + "|",
              flush=True)
    record = {"bench": "float32_drift", "machine": fe3lite.runtime.machine(), "backend": rt.backend,
              "versions": fe3lite.runtime.versions(), "count": args.count, "results": results,
              "wall_s": time.perf_counter() - t0}
    print(json.dumps(record))


if __name__ == "__main__":
    from fe3lite_cli.main import run_script

    sys.exit(run_script(main, "float32_drift.py"))
