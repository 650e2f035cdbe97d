"""Evaluate a trained checkpoint greedily on a scenario set, with fly-out.

    uv run python experiments/evaluate.py runs/quick-seed0/checkpoints/last.pt
    uv run python experiments/evaluate.py CKPT --scenarios sets/test.json --out eval.json
    uv run python experiments/evaluate.py CKPT --count 1000 --seed 7 --side both

The scenario set is a file written by ``fe3lite.ScenarioSet.save`` or generated here with the
'paper' generator (default: the run's validation set). Every scenario is flown to the
ownship's destination after its episode, so a resolution that later loses separation counts
as a failure (``deconflicted_strict_pct``). Writes the metrics (and the per-scenario
outcomes) as JSON, atomically.
"""

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", help="a checkpoint written by experiments/train.py")
    ap.add_argument("--scenarios", help="scenario-set JSON file (default: generate, see --count/--seed/--side)")
    ap.add_argument("--count", type=int, default=None, help="generated set size (default: the run's validation set)")
    ap.add_argument("--seed", type=int, default=None, help="generated set seed")
    ap.add_argument("--side", default=None, choices=("right", "left", "both"))
    ap.add_argument("--batch", type=int, default=4096, help="parallel scenarios (default 4096)")
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda", "auto"))
    ap.add_argument("--out", default=None, help="output JSON (default: <run>/eval.json)")
    ap.add_argument("--no-outcomes", action="store_true", help="omit per-scenario outcomes from the JSON")
    ap.add_argument("--log", default=None, help="MCAP trajectory log path (default: next to --out)")
    ap.add_argument("--no-log", action="store_true", help="do not write the MCAP trajectory log")
    ap.add_argument("--log-max-scenarios", type=int, default=500,
                    help="log the tracks of the first N scenarios only (default 500; metrics use all)")
    args = ap.parse_args(argv)

    import fe3lite
    from fe3lite import metrics, rollout
    from fe3lite.config import ConfigError, SimConfig, from_dict
    from fe3lite.atomic import write_json
    from fe3lite.scenarios import ScenarioError, ScenarioSet
    from rl.policy import CheckpointError, GreedyPolicy, load_qnet, read_checkpoint

    try:
        ck = read_checkpoint(args.checkpoint)
        run_cfg = ck.get("run_config", {})
        sim_cfg = from_dict(SimConfig, run_cfg["sim"]) if "sim" in run_cfg else SimConfig()
        rt = fe3lite.runtime.init(args.device)
        qnet = load_qnet(args.checkpoint, rt.device)
        if args.scenarios:
            scen = ScenarioSet.load(args.scenarios)
        else:
            count = args.count or run_cfg.get("val_scenarios", 100)
            seed = args.seed if args.seed is not None else run_cfg.get("val_seed", 2)
            side = args.side or run_cfg.get("val_side", "right")
            scen = fe3lite.generate("paper", count, seed=seed, params={"side": side})
        if args.batch < 1:
            raise ConfigError(f"--batch={args.batch} is invalid: must be >= 1")
    except (CheckpointError, ScenarioError, ConfigError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    ck_path = Path(args.checkpoint).resolve()
    # runs/<name>/checkpoints/x.pt -> runs/<name>/eval.json; any other checkpoint (models/default.pt)
    # -> runs/eval-<stem>/eval.json
    run_dir = ck_path.parent.parent if ck_path.parent.name == "checkpoints" else Path("runs") / f"eval-{ck_path.stem}"
    out = Path(args.out) if args.out else run_dir / "eval.json"
    sim = fe3lite.Simulator(min(args.batch, len(scen)), sim_cfg, device=rt.device)
    meta = {"checkpoint": str(Path(args.checkpoint).resolve()), "scenarios": repr(scen), "generator": scen.generator,
            "params": scen.params, "seed": scen.seed, "backend": rt.backend, "versions": fe3lite.runtime.versions()}
    hook, logger = None, None
    if not args.no_log:
        from fe3lite import tracklog

        log_path = Path(args.log) if args.log else out.with_suffix(".mcap")
        logger = tracklog.TrackLogger(log_path, metadata={**meta, "sim_config": fe3lite.config.to_dict(sim_cfg)},
                                      scenarios=scen, max_scenarios=args.log_max_scenarios)
        hook = logger
        meta["log"] = str(log_path)
    t0 = time.perf_counter()
    try:
        outcomes = rollout.run(sim, scen, GreedyPolicy(qnet), flyout=True, on_event=hook)
    finally:
        if logger is not None:
            logger.close()
    wall = time.perf_counter() - t0
    result = {**meta, "wall_s": wall, "metrics": metrics.set_metrics(outcomes)}
    if not args.no_outcomes:
        result["outcomes"] = {k: v.tolist() for k, v in outcomes.columns.items()}
    from rl.train import _finite_or_none

    write_json(out, _finite_or_none(result))
    print(json.dumps({"out": str(out), **result["metrics"], "wall_s": round(wall, 2)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
