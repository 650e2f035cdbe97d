"""Write trajectory logs (MCAP) of a policy, for the viewer and Foxglove; or stream one live.

    # every scenario of a set, route following (no checkpoint needed)
    uv run python experiments/log_tracks.py eval --policy route --count 20 --side both --out runs/demo/eval.mcap
    # a trained policy on a scenario file
    uv run python experiments/log_tracks.py eval --checkpoint runs/x/checkpoints/last.pt --scenarios val.json \\
        --out runs/x/val.mcap
    # K = 4 intruders per scenario (the 'multi' family): every intruder is logged and drawn
    uv run python experiments/log_tracks.py eval --generator multi --intruders 4 --count 20 --out runs/demo/multi.mcap
    # live mode: fly one scenario at 10x real time, flushing every step, and open the viewer on it
    uv run python experiments/log_tracks.py live --checkpoint runs/x/checkpoints/last.pt --scenario-index 3 --serve

Policies: ``route`` (hold the original route: offset 0; the paper's routes collide, so this
ends in NMAC), ``offset:<deg>`` (a constant heading offset as a policy chooses it, in the
mirrored route frame, so the same turn relative to the intruder's side), or
``--checkpoint PATH`` (greedy policy of a DDQN checkpoint).

Scenarios: ``--scenarios FILE`` (a scenario-set JSON of any number of intruders), or
generated: ``--generator paper`` (the memorandum's pairwise family) or ``--generator multi
--intruders K`` (K intruders converging on the ownship's route; K = 1 is the paper family).
The simulator gets as many intruders as the scenarios have; ``--obs-intruders k`` sets how
many neighbours the observation holds (default: what the checkpoint's network takes, else 0).

The simulator runs here; the viewer (``python -m viewer FILE --follow``) is a separate
process that only reads the file, so live mode never puts the simulator in the viewer.
"""

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


class ConstantOffset:
    """policy(sim) -> the same heading offset (deg, route frame) for every row."""

    def __init__(self, offset_deg: int, sim_config):
        half = sim_config.center_action
        k = half + round(offset_deg / sim_config.offset_step_deg)
        if not 0 <= k < sim_config.n_actions:
            raise ValueError(f"--policy offset:{offset_deg} is out of range: the offset must be within "
                             f"+-{sim_config.max_offset_deg} deg")
        self.index = k
        self.__name__ = "route" if offset_deg == 0 else f"offset:{offset_deg}"

    def __call__(self, sim):
        import torch

        return torch.full((sim.batch_size,), self.index, dtype=torch.int64, device=sim.device)


def make_policy(args, sim_config):
    if args.checkpoint:
        import baselines

        pol = baselines.make("ddqn", checkpoint=args.checkpoint)     # as trained (shielded if it was)
        pol.__name__ = f"checkpoint:{args.checkpoint}"
        return pol
    spec = args.policy
    if spec == "route":
        return ConstantOffset(0, sim_config)
    if spec.startswith("offset:"):
        try:
            return ConstantOffset(int(spec.split(":", 1)[1]), sim_config)
        except ValueError as e:
            raise SystemExit(f"error: {e}" if "range" in str(e) else f"error: --policy {spec!r}: offset must be "
                             "an integer number of degrees, e.g. offset:30") from None
    raise SystemExit(f"error: --policy {spec!r} is unknown: use route, offset:<deg> or --checkpoint PATH")


def load_scenarios(args):
    import fe3lite

    if args.scenarios:
        if args.generator != "paper" or args.intruders is not None:
            raise fe3lite.ScenarioError("--generator / --intruders describe generated scenarios: give them "
                                        "without --scenarios (a scenario file holds its own intruders)")
        return fe3lite.ScenarioSet.load(args.scenarios)
    if args.generator == "paper":
        if args.intruders not in (None, 1):
            raise fe3lite.ScenarioError(f"--intruders {args.intruders} needs --generator multi (the paper family "
                                        "has one intruder)")
        return fe3lite.generate("paper", args.count, seed=args.seed, params={"side": args.side})
    params = {"paper": {"side": args.side}}
    if args.intruders is not None:
        params["n_intruders"] = args.intruders
    return fe3lite.generate("multi", args.count, seed=args.seed, params=params)


def sim_config(args, n_intruders):
    """The simulator's config for scenarios of n_intruders intruders; the observed neighbours from
    --obs-intruders, else from the checkpoint's observation size (10, + 2 with the ownship's
    block, + 8 per neighbour)."""
    import fe3lite

    k, own = args.obs_intruders, False
    if args.checkpoint:
        from rl.policy import obs_intruders_of, obs_ownship_of, read_checkpoint

        obs_dim = int(read_checkpoint(args.checkpoint)["net"]["obs_dim"])    # CheckpointError: one line, exit 2
        own = obs_ownship_of(obs_dim)
        if k is not None and k != obs_intruders_of(obs_dim):
            raise fe3lite.ConfigError(f"--obs-intruders {k}: the checkpoint reads {obs_dim} observation features, "
                                      f"which is obs_intruders={obs_intruders_of(obs_dim)}; leave --obs-intruders "
                                      "out with --checkpoint")
        k = obs_intruders_of(obs_dim) if k is None else k
    return fe3lite.SimConfig(n_intruders=n_intruders, obs_intruders=k or 0, obs_ownship=own)


def _parser():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    for name in ("eval", "live"):
        s = sub.add_parser(name)
        s.add_argument("--out", default=f"runs/tracks/{name}.mcap", help="MCAP file to write")
        s.add_argument("--policy", default="route", help="route | offset:<deg> (ignored with --checkpoint)")
        s.add_argument("--checkpoint", default=None, help="DDQN checkpoint (greedy policy)")
        s.add_argument("--scenarios", default=None, help="scenario-set JSON file (default: generate 'paper')")
        s.add_argument("--count", type=int, default=20, help="scenarios to generate without --scenarios")
        s.add_argument("--seed", type=int, default=0)
        s.add_argument("--side", default="both", choices=("right", "left", "both"),
                       help="side of the (first) intruder in generated scenarios")
        s.add_argument("--generator", default="paper", choices=("paper", "multi"),
                       help="scenario family to generate without --scenarios (multi: K intruders)")
        s.add_argument("--intruders", type=int, default=None, metavar="K",
                       help="intruders per scenario with --generator multi (1..64; default 4)")
        s.add_argument("--obs-intruders", type=int, default=None, metavar="k",
                       help="neighbours in the observation (default: what --checkpoint takes, else 0)")
        s.add_argument("--origin", default="37.4152,-122.0647",
                       help="geodetic origin 'lat,lon[,alt]' of the scenario frame (Foxglove Map panel)")
        s.add_argument("--arch", default="auto", choices=("auto", "cpu", "cuda"))
        s.add_argument("--no-scene", action="store_true", help="skip the Foxglove SceneUpdate/LocationFix channels")
    sub.choices["eval"].add_argument("--batch", type=int, default=256, help="simulator batch size")
    sub.choices["eval"].add_argument("--max-scenarios", type=int, default=None,
                                     help="log only the first N scenarios")
    live = sub.choices["live"]
    live.add_argument("--scenario-index", type=int, default=0, help="which scenario of the set to fly")
    live.add_argument("--realtime", type=float, default=10.0,
                      help="simulated seconds per wall-clock second (0: as fast as possible)")
    live.add_argument("--serve", action="store_true", help="also start the viewer (a separate process) on the file")
    live.add_argument("--port", type=int, default=8080, help="viewer port with --serve")
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    import fe3lite
    from fe3lite import cli, rollout, tracklog

    try:
        origin = tuple(float(v) for v in args.origin.split(","))
        origin = tracklog.check_origin(origin)
    except (ValueError, tracklog.TrackLogError) as e:
        print(f"error: --origin {args.origin!r}: {e}", file=sys.stderr)
        return 2
    try:
        scen = load_scenarios(args)
    except fe3lite.ScenarioError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.command == "eval" and (args.batch < 1 or (args.max_scenarios is not None and args.max_scenarios < 0)):
        print(f"error: --batch {args.batch} / --max-scenarios {args.max_scenarios} is invalid: --batch must be >= 1, "
              "--max-scenarios >= 0", file=sys.stderr)
        return 2
    try:
        cli.output_file(args.out, "--out")
    except cli.OutputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.command == "live" and not 0 <= args.scenario_index < len(scen):
        print(f"error: --scenario-index {args.scenario_index} is out of range: the set has {len(scen)} scenarios "
              f"(0..{len(scen) - 1})", file=sys.stderr)
        return 2
    fe3lite.runtime.init(args.arch)
    try:
        cfg = sim_config(args, scen.n_intruders)
    except fe3lite.ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    policy = make_policy(args, cfg)
    meta = {"command": " ".join(sys.argv), "policy": policy.__name__, "seed": scen.seed}
    scene = not args.no_scene
    if args.command == "eval":
        sim = fe3lite.Simulator(min(args.batch, len(scen)), cfg)
        t0 = time.perf_counter()
        out = tracklog.log_rollout(sim, scen, policy, args.out, meta, origin=origin, scene=scene, location=scene,
                                   max_scenarios=args.max_scenarios)
        from fe3lite.metrics import set_metrics

        m = set_metrics(out)
        print(json.dumps({"out": args.out, "scenarios": len(scen), "deconflicted_pct": m["deconflicted_pct"],
                          "wall_s": round(time.perf_counter() - t0, 2)}))
        return 0

    # live: one scenario, paced, every event flushed so that a follower sees it at once
    one = scen.select([args.scenario_index])
    meta["scenario_index_in_set"] = args.scenario_index
    viewer = None
    if args.serve:
        viewer = subprocess.Popen([sys.executable, "-m", "viewer", args.out, "--follow", "--port", str(args.port)],
                                  cwd=str(ROOT))
    sim = fe3lite.Simulator(1, cfg)
    pace = cfg.decision_dt_s / args.realtime if args.realtime > 0 else 0.0
    try:
        with tracklog.TrackLogger(args.out, metadata=meta, origin=origin, scenarios=one, scene=scene,
                                  location=scene, flush_interval_s=0.0, first_index=args.scenario_index) as log:
            def hook(kind, s, rows):
                log(kind, s, rows)
                if pace and kind in ("step", "flyout"):
                    time.sleep(pace)

            rollout.run(sim, one, policy, flyout=True, on_event=hook)
        print(f"wrote {args.out}; open it with: uv run python -m viewer {args.out}", flush=True)
        if viewer is not None:
            print("the viewer keeps serving; Ctrl-C to stop", flush=True)
            viewer.wait()
    except KeyboardInterrupt:
        pass
    finally:
        if viewer is not None and viewer.poll() is None:
            viewer.terminate()
            viewer.wait(10)
    return 0


if __name__ == "__main__":
    from fe3lite_cli.main import run_script

    sys.exit(run_script(main, "log_tracks.py"))
