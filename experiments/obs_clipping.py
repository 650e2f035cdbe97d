"""How often each observation is clipped at its bound, at the first observation of an episode.

    uv run python experiments/obs_clipping.py                                  # layout bounds
    uv run python experiments/obs_clipping.py --set 'sim.obs_bounds={"rel_x": [-6000, 6000], "rel_y": [-6000, 6000]}'

The observation (docs/simulator.md) scales each quantity to [-1, 1] by its bound and clips it.
A feature clipped in many first observations tells the agent nothing there. For each set
(the training scenarios of the config, its validation set, the first ``--count`` of test_10k),
every scenario is reset to its first detection and the fraction of connected rows whose
raw value lies beyond the low or the high bound (so that it is clipped to -1 or +1) is
reported per column, with the raw range seen. Prints a
Markdown table and, last, one JSON line.
"""

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from fe3lite.config import ConfigError  # noqa: E402
from rl.config import apply_overrides, preset  # noqa: E402


WIDE = 1.0e5     # a bound no feature reaches: the raw value is read back from a simulator scaled with it


def first_observations(scenarios, sim_config):
    """(scaled obs, raw features) of the connected rows right after reset, float64 arrays."""
    import fe3lite

    out = []
    wide = {c.name: (-WIDE, WIDE) for c in fe3lite.OBS.columns}
    for cfg in (sim_config, sim_config.replace(obs_bounds=wide)):
        sim = fe3lite.Simulator(len(scenarios), cfg)
        sim.reset(scenarios.tensor(sim.device))
        out.append(sim.obs.double().cpu().numpy()[sim.connected.cpu().numpy()])
    obs, wide_obs = out
    return obs, (wide_obs + 1.0) * WIDE - WIDE


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="quick", help="config whose training/validation sets are measured")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--count", type=int, default=2000, help="test_10k scenarios measured (default 2000)")
    args = ap.parse_args(argv)
    try:
        cfg = apply_overrides(preset(args.preset), args.overrides)
    except ConfigError as e:
        ap.error(str(e))
    import fe3lite
    from fe3lite import evalsets
    from rl.train import scenario_sets

    fe3lite.runtime.init("cpu")
    train, val = scenario_sets(cfg)
    sets = {f"train (seed {cfg.train_seed}, {cfg.train_side})": train,
            f"validation (seed {cfg.val_seed}, {cfg.val_side})": val,
            f"test_10k (first {args.count})": evalsets.test_10k(args.count).scenarios}
    bounds = cfg.sim.observation_bounds()
    names = [c.name for c in fe3lite.OBS.columns]
    result = {"bounds": dict(zip(names, bounds)), "sets": {}}
    print("| set | rows | " + " | ".join(f"`{n}`" for n in names) + " |")
    print("|---|---|" + "---|" * len(names))
    for label, sc in sets.items():
        obs, raw = first_observations(sc, cfg.sim)
        lo, hi = np.array(bounds).T
        # beyond the bound (a value exactly at it, e.g. sim_time 0 at the first instant, is kept)
        low = (raw < lo - 0.5).mean(axis=0)
        high = (raw > hi + 0.5).mean(axis=0)
        assert np.all(obs[raw < lo - 0.5] == -1.0) and np.all(obs[raw > hi + 0.5] == 1.0)
        cells = [f"{100 * lo:.0f} / {100 * hi:.0f}" for lo, hi in zip(low, high)]
        print(f"| {label} | {len(obs)} | " + " | ".join(cells) + " |")
        result["sets"][label] = {
            "rows": int(len(obs)),
            "clipped_low_pct": dict(zip(names, (100 * low).round(1).tolist())),
            "clipped_high_pct": dict(zip(names, (100 * high).round(1).tolist())),
            "raw_min": dict(zip(names, raw.min(axis=0).round(1).tolist())),
            "raw_max": dict(zip(names, raw.max(axis=0).round(1).tolist())),
        }
    print("\ncells: % of first observations beyond the low / high bound (clipped to -1 / +1); bounds: "
          + ", ".join(f"{n} [{lo:g}, {hi:g}]" for n, (lo, hi) in zip(names, bounds)))
    for label, r in result["sets"].items():
        print(f"raw range on {label}: " + ", ".join(f"{n} [{r['raw_min'][n]:g}, {r['raw_max'][n]:g}]" for n in names))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    from fe3lite_cli.main import run_script

    sys.exit(run_script(main, "obs_clipping.py"))
