"""fe3lite train: train a Double DQN separation-assurance agent.

    fe3lite train --preset quick
    fe3lite train --preset paper --name paper-s0 --set seed=0
    fe3lite train --preset paper --name paper-s0 --resume

Every configuration field below can be overridden with ``--set key=value`` (nested simulator
fields: ``--set sim.reward.w_nmac=-1``); a bad value is refused naming the field. Outputs go
to runs/<name>/ (metrics, figures, checkpoints, final.json, val_tracks.mcap); the run ends
with a short summary table (``--json``: the final metrics as one JSON line instead).
"""

import argparse
import json
import sys
from pathlib import Path


def parser(prog="fe3lite train"):
    from fe3lite.config import SimConfig  # noqa: F401  (light: no torch, no Taichi)
    from rl.config import PRESETS, TrainConfig

    from . import fields

    presets = "\n".join(f"  {name}: " + (", ".join(f"{k}={v!r}" for k, v in over.items() if k != "sim") or
                                          "the dataclass defaults (the memorandum's protocol)")
                        + (" (and its own sim: see --print-config)" if "sim" in over else "")
                        for name, over in PRESETS.items())
    ap = argparse.ArgumentParser(prog=prog, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=f"presets (override the defaults below):\n{presets}\n\n"
                                        f"configuration fields (--set KEY=VALUE; type, default):\n"
                                        f"{fields.table(TrainConfig)}")
    ap.add_argument("--preset", default="quick", help=f"one of {sorted(PRESETS)} (default: quick)")
    ap.add_argument("--name", default="", help="run name (runs/<name>/); default <preset>-seed<seed>")
    ap.add_argument("--out", default="runs", help="parent folder of runs (default: runs)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config field (repeatable)")
    ap.add_argument("--resume", action="store_true", help="continue the run in runs/<name>/ from its last checkpoint")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    ap.add_argument("--json", action="store_true", help="end with the final metrics as one JSON line, not a table")
    ap.add_argument("--verbose", action="store_true", help="keep the libraries' banners and INFO logs")
    return ap


def main(argv=None, prog="fe3lite train") -> int:
    """Exit status: 0, or 2 with a one-line message for bad input (config, paths, checkpoint)."""
    args = parser(prog).parse_args(argv)
    from fe3lite import cli
    from rl.policy import CheckpointError

    return cli.run(lambda _: _train(args), prog, errors=(CheckpointError,))


def _train(args) -> int:
    from rl.config import apply_overrides, preset

    cfg = apply_overrides(preset(args.preset, name=args.name), args.overrides)    # ConfigError: one line, exit 2
    if args.print_config:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    from . import quiet, summary

    quiet.libraries(args.verbose)
    from fe3lite import cli
    from fe3lite.atomic import json_safe
    from rl.train import train

    out = cli.output_dir(Path(args.out) / cfg.run_name, "--out")     # before any simulator is built
    final = train(cfg, out, resume=args.resume, progress=not args.no_progress)
    if args.json:
        print(json.dumps(json_safe({"run": str(out), **final})))
    else:
        print(summary.table(final, f"{cfg.run_name}: final validation ({final.get('scenarios', '?')} scenarios, "
                                   "greedy, with fly-out)",
                            {"metrics": out / "final.json", "checkpoints": out / "checkpoints",
                             "tracks": out / "val_tracks.mcap"}))
    return 0
