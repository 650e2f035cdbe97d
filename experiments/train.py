"""Train a Double DQN separation-assurance agent.

    uv run python experiments/train.py --preset quick
    uv run python experiments/train.py --preset paper --name paper-s0 --set seed=0
    uv run python experiments/train.py --preset paper --name paper-s0 --resume

Every TrainConfig field can be overridden with ``--set key=value`` (nested simulator fields:
``--set sim.reward.w_nmac=-1``). Outputs go to runs/<name>/ (see rl/train.py).
"""

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fe3lite import cli  # noqa: E402
from rl.config import PRESETS, apply_overrides, preset  # noqa: E402
from rl.policy import CheckpointError  # noqa: E402


def main(argv=None) -> int:
    """Exit status: 0, or 2 with a one-line message for bad input (config, paths, checkpoint)."""
    return cli.run(_main, "train.py", errors=(CheckpointError,), argv=argv)


def _main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="quick", help=f"one of {sorted(PRESETS)} (default: quick)")
    ap.add_argument("--name", default="", help="run name (runs/<name>/); default <preset>-seed<seed>")
    ap.add_argument("--out", default="runs", help="parent folder of runs (default: runs)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config field (repeatable)")
    ap.add_argument("--resume", action="store_true", help="continue the run in runs/<name>/ from its last checkpoint")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    args = ap.parse_args(argv)
    cfg = apply_overrides(preset(args.preset, name=args.name), args.overrides)    # ConfigError: one line, exit 2
    if args.print_config:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    from fe3lite.atomic import json_safe
    from rl.train import train

    out = cli.output_dir(Path(args.out) / cfg.run_name, "--out")     # before any simulator is built
    final = train(cfg, out, resume=args.resume, progress=not args.no_progress)
    print(json.dumps(json_safe({"run": str(out), **final})))
    return 0


if __name__ == "__main__":
    sys.exit(main())
