"""fe3lite evaluate: fly a trained checkpoint greedily over a scenario set, with fly-out.

    fe3lite evaluate runs/quick-seed0/checkpoints/last.pt
    fe3lite evaluate CKPT --scenarios sets/test.json --out eval.json
    fe3lite evaluate CKPT --count 1000 --seed 7 --side both

The scenario set is a file written by ``fe3lite.ScenarioSet.save`` or generated here with the
run's generator, 'paper' or 'multi' (default: the run's validation set). A set of another
number of intruders than the run's is flown with that number (the network's observation width,
``obs_intruders``, stays). Every scenario is flown to the
ownship's destination after its episode, so a resolution that later loses separation counts
as a failure (``deconflicted_strict_pct``). Writes the metrics (and the per-scenario
outcomes) as JSON, atomically, and the trajectory log (MCAP) of the first
--log-max-scenarios scenarios next to it; ends with a summary table (``--json``: one JSON line).
"""

import argparse
import json
import sys
import time
from pathlib import Path


def parser(prog="fe3lite evaluate"):
    ap = argparse.ArgumentParser(prog=prog, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", help="a checkpoint written by fe3lite train")
    ap.add_argument("--scenarios", help="scenario-set JSON file (default: generate, see --count/--seed/--side)")
    ap.add_argument("--count", type=int, default=None, help="generated set size (default: the run's validation set)")
    ap.add_argument("--seed", type=int, default=None, help="generated set seed")
    ap.add_argument("--side", default=None, choices=("right", "left", "both"))
    ap.add_argument("--batch", type=int, default=4096, help="parallel scenarios (default 4096)")
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda", "auto"))
    ap.add_argument("--shield", default="auto", choices=("auto", "on", "off"),
                    help="act through the geometric shield: auto (default) as the run trained, on, or off")
    ap.add_argument("--out", default=None, help="output JSON (default: <run>/eval.json)")
    ap.add_argument("--no-outcomes", action="store_true", help="omit per-scenario outcomes from the JSON")
    ap.add_argument("--log", default=None, help="MCAP trajectory log path (default: next to --out)")
    ap.add_argument("--no-log", action="store_true", help="do not write the MCAP trajectory log")
    ap.add_argument("--log-max-scenarios", type=int, default=500,
                    help="log the tracks of the first N scenarios only (default 500; metrics use all)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--json", action="store_true", help="end with one JSON line instead of the summary table")
    ap.add_argument("--verbose", action="store_true", help="keep the libraries' banners and INFO logs")
    return ap


def main(argv=None, prog="fe3lite evaluate") -> int:
    """Exit status: 0, or 2 with a one-line message for bad input (checkpoint, flags, paths)."""
    args = parser(prog).parse_args(argv)
    from fe3lite import cli
    from rl.policy import CheckpointError

    return cli.run(lambda _: _evaluate(args), prog, errors=(CheckpointError,))


def _evaluate(args) -> int:
    from . import quiet

    quiet.libraries(args.verbose)
    import fe3lite
    from fe3lite import cli, metrics, rollout
    from fe3lite.atomic import json_safe, write_json
    from fe3lite.config import ConfigError, SimConfig, from_dict
    from fe3lite.scenarios import ScenarioSet
    from rl.policy import CheckpointError, GreedyPolicy, ShieldedPolicy, check_fits, load_qnet, read_checkpoint
    from rl.pools import family_params

    from . import progress, summary

    for flag, v, low in (("--count", args.count, 1), ("--batch", args.batch, 1),
                         ("--log-max-scenarios", args.log_max_scenarios, 0)):
        if v is not None and v < low:
            raise ConfigError(f"{flag}={v} is invalid: must be >= {low}")
    ck = read_checkpoint(args.checkpoint)
    run_cfg = ck.get("run_config", {})
    if not isinstance(run_cfg, dict):      # read_checkpoint checked its fields
        raise CheckpointError(f"{args.checkpoint}: field 'run_config' must be a dict, got {type(run_cfg).__name__}")
    sim_cfg = from_dict(SimConfig, run_cfg["sim"]) if "sim" in run_cfg else SimConfig()
    if ck["net"]["n_actions"] != sim_cfg.n_actions:
        raise CheckpointError(f"{args.checkpoint}: the network has {ck['net']['n_actions']} actions, its simulator "
                              f"config {sim_cfg.n_actions} (max_offset_deg={sim_cfg.max_offset_deg}, "
                              f"offset_step_deg={sim_cfg.offset_step_deg})")
    check_fits(ck["net"], sim_cfg, args.checkpoint)
    ck_path = Path(args.checkpoint).resolve()
    # runs/<name>/checkpoints/x.pt -> runs/<name>/eval.json; any other checkpoint (models/default.pt)
    # -> runs/eval-<stem>/eval.json
    run_dir = ck_path.parent.parent if ck_path.parent.name == "checkpoints" else Path("runs") / f"eval-{ck_path.stem}"
    out = cli.output_file(Path(args.out) if args.out else run_dir / "eval.json", "--out")
    log_path = None if args.no_log else cli.output_file(Path(args.log) if args.log else out.with_suffix(".mcap"),
                                                        "--log")
    cli.distinct_outputs(log_path, out, "give the trajectory log another name (default: the --out name with .mcap)")
    try:
        rt = fe3lite.runtime.init(args.device)
    except RuntimeError as e:
        raise ConfigError(f"--device={args.device}: {e}") from None
    qnet = load_qnet(args.checkpoint, rt.device)
    if args.scenarios:
        scen = ScenarioSet.load(args.scenarios)
        if scen.n_intruders != sim_cfg.n_intruders:
            if sim_cfg.obs_intruders >= scen.n_intruders:
                raise ConfigError(f"--scenarios: {args.scenarios} has {scen.n_intruders} intruder(s) per scenario, "
                                  f"the network observes {sim_cfg.obs_intruders} besides the most urgent one: it "
                                  f"needs sets of more than {sim_cfg.obs_intruders} intruders")
            sim_cfg = sim_cfg.replace(n_intruders=scen.n_intruders)
    else:
        count = args.count or run_cfg.get("val_scenarios", 100)
        seed = args.seed if args.seed is not None else run_cfg.get("val_seed", 2)
        side = args.side or run_cfg.get("val_side", "right")
        generator = run_cfg.get("generator", "paper")
        scen = fe3lite.generate(generator, count, seed=seed, params=family_params(
            generator, {"side": side}, run_cfg.get("generator_params"), sim_cfg.n_intruders))
    sim = fe3lite.Simulator(min(args.batch, len(scen)), sim_cfg, device=rt.device)
    from baselines.shield import trained_shield

    shield = trained_shield(run_cfg, args.shield)
    if shield is not None:
        policy = ShieldedPolicy(qnet, source=args.checkpoint, shield=shield)
    else:
        policy = GreedyPolicy(qnet, source=args.checkpoint)
    meta = {"checkpoint": str(Path(args.checkpoint).resolve()), "scenarios": repr(scen), "generator": scen.generator,
            "shield": ({"horizon_s": shield.horizon(sim_cfg), "margin": shield.margin} if shield else None),
            "params": scen.params, "seed": scen.seed, "backend": rt.backend, "versions": fe3lite.runtime.versions()}
    logger = None
    if log_path is not None:
        from fe3lite import tracklog

        logger = tracklog.TrackLogger(log_path, metadata={**meta, "sim_config": fe3lite.config.to_dict(sim_cfg)},
                                      scenarios=scen, max_scenarios=args.log_max_scenarios)
        meta["log"] = str(log_path)
    bar = progress.RolloutProgress(len(scen), "evaluate" + (" + log" if logger else ""), not args.no_progress)
    t0 = time.perf_counter()
    try:
        outcomes = rollout.run(sim, scen, policy, flyout=True, on_event=progress.chain(logger, bar))
    finally:
        bar.close()
        if logger is not None:
            logger.close()
    wall = time.perf_counter() - t0
    result = {**meta, "wall_s": wall, "metrics": metrics.set_metrics(outcomes)}
    if not args.no_outcomes:
        result["outcomes"] = {k: v.tolist() for k, v in outcomes.columns.items()}
    write_json(out, result)
    if args.json:
        print(json.dumps(json_safe({"out": str(out), **result["metrics"], "wall_s": round(wall, 2)})))
    else:
        paths = {"metrics": out, **({"tracks": meta["log"]} if "log" in meta else {})}
        print(summary.table({**result["metrics"], "wall_s": wall}, f"evaluate {args.checkpoint}: {len(scen)} scenarios, "
                            "greedy, with fly-out", paths))
    return 0
