"""A Markdown table of finished training runs: each run's config differences from its preset,
its last and best validation epoch, and its wall time.

    uv run python experiments/summarize_runs.py runs/default-seed0 runs/lev-*     # prints the table

Reads ``config.json``, ``metrics.jsonl`` and ``final.json`` of each run directory.
"""

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from rl.config import preset  # noqa: E402


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def row(run):
    with open(os.path.join(run, "config.json")) as f:
        cfg = json.load(f)
    with open(os.path.join(run, "metrics.jsonl")) as f:
        hist = [json.loads(line) for line in f]
    final = {}
    if os.path.isfile(os.path.join(run, "final.json")):
        with open(os.path.join(run, "final.json")) as f:
            final = json.load(f)
    base = _flat(preset(cfg["preset"]).to_dict())
    diff = {k: v for k, v in _flat(cfg).items() if base.get(k) != v and k not in ("name",)}
    last = hist[-1]
    best = max(hist, key=lambda r: (r.get("eval/deconflicted_strict_pct", 0), -r["eval/extra_energy_mean_kj"]))
    wall = final.get("train_wall_s", sum(r["time/epoch_s"] for r in hist))
    fmt = lambda r: (f"{r.get('eval/deconflicted_strict_pct', float('nan')):.0f} % / {r['eval/nmac_count']} / "  # noqa: E731
                     f"{1000 * r['eval/extra_energy_mean_kj']:.0f} J")
    changes = ", ".join(f"`{k}={v}`" for k, v in sorted(diff.items())) or "–"
    return (f"| {os.path.basename(os.path.normpath(run))} | `{cfg['preset']}` {changes} | {len(hist)} | {fmt(last)} | "
            f"{best['epoch']}: {fmt(best)} | {wall / 60:.1f} |")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+")
    args = p.parse_args(argv)
    print("| run | preset and changes | epochs | last: strict / NMAC / ΔE_t | best epoch: strict / NMAC / ΔE_t | "
          "wall (min) |")
    print("|---|---|---|---|---|---|")
    for r in args.runs:
        print(row(r))


if __name__ == "__main__":
    from fe3lite_cli.main import run_script

    sys.exit(run_script(main, "summarize_runs.py"))
