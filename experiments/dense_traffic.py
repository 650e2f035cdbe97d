"""Fly continuous dense traffic with a resolver, print the metrics, optionally log to MCAP.

    uv run python experiments/dense_traffic.py --n 10000 --density 2 --resolver mvp --minutes 20
    uv run python experiments/dense_traffic.py --n 2000 --resolver none --log runs/dense/traffic.mcap
    uv run python -m viewer runs/dense/traffic.mcap
    uv run python experiments/dense_traffic.py --resolver policy --checkpoint runs/<name>/best.pt

Prints one JSON line: the configuration, the metrics (``DenseSim.metrics``), the wall time
and aircraft-steps per second. ``--out`` also writes it (atomically).
"""

import argparse
import json
import sys
import time

from fe3lite import atomic, cli, dense, runtime
from fe3lite.config import ConfigError, to_dict


def _parser():
    p = argparse.ArgumentParser(description="fe3lite dense-airspace traffic")
    p.add_argument("--n", type=int, default=2000, help="aircraft slots")
    p.add_argument("--density", type=float, default=1.0, help="aircraft per km^2 (sets the sector size)")
    p.add_argument("--resolver", choices=("none", "mvp", "policy"), default="mvp")
    p.add_argument("--checkpoint", default=None, help="trained Q-network (rl.policy checkpoint) for --resolver policy")
    p.add_argument("--lookahead", type=float, default=60.0, help="detection look-ahead, s")
    p.add_argument("--minutes", type=float, default=10.0, help="simulated time")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log", default=None, metavar="FILE.mcap", help="log a sample of the traffic here")
    p.add_argument("--log-sample", type=int, default=400, help="aircraft in the log")
    p.add_argument("--log-every", type=int, default=5, help="log every k-th step")
    p.add_argument("--out", default=None, help="also write the JSON record here")
    return p


MAX_MINUTES = 7 * 24 * 60.0     # a week of simulated time


def main(argv=None):
    args = _parser().parse_args(argv)
    try:
        cfg = dense.DenseConfig(resolver=args.resolver, lookahead_s=args.lookahead)
        traffic = dense.TrafficConfig(n_aircraft=args.n, density_per_km2=args.density, seed=args.seed)
    except ConfigError as e:
        raise SystemExit(f"dense_traffic: {e}") from None
    if not 0 < args.minutes <= MAX_MINUTES:
        raise SystemExit(f"dense_traffic: --minutes {args.minutes} is invalid: must be in (0, {MAX_MINUTES:g}] "
                         "(simulated minutes)")
    if args.log_sample < 1 or args.log_every < 1:
        raise SystemExit(f"dense_traffic: --log-sample {args.log_sample} / --log-every {args.log_every} is invalid: "
                         "both must be >= 1")
    try:                                # where the results go is checked before the simulation runs
        if args.out:
            cli.output_file(args.out, "--out")
        if args.log:
            cli.output_file(args.log, "--log")
            cli.distinct_outputs(args.log, args.out)
    except cli.OutputError as e:
        raise SystemExit(f"dense_traffic: {e}") from None
    policy = None
    if args.resolver == "policy":
        if not args.checkpoint:
            raise SystemExit("dense_traffic: --resolver policy needs --checkpoint runs/<name>/best.pt")
        from rl.policy import CheckpointError, load_qnet

        try:
            policy = load_qnet(args.checkpoint)       # obs (M, 10) -> Q-values (M, 91): the greedy action is taken
        except (CheckpointError, OSError) as e:
            raise SystemExit(f"dense_traffic: {e}") from None
    sim = dense.DenseSim(cfg, traffic)
    steps = int(round(args.minutes * 60 / cfg.dt_s))
    log = None
    if args.log:
        from fe3lite.dense_log import DenseLogger

        log = DenseLogger(args.log, sim, sample=args.log_sample, every=args.log_every,
                          metadata={"command": "experiments/dense_traffic.py"})
    t0 = time.perf_counter()
    try:
        if log is None:
            sim.step(steps, policy=policy)
        else:
            log.write()
            for _ in range(steps):
                sim.step(1, policy=policy)
                log.write()
    finally:
        if log is not None:
            log.close()
    wall = time.perf_counter() - t0
    record = {"config": to_dict(cfg), "traffic": to_dict(traffic), "backend": sim.runtime.backend,
              "machine": runtime.machine(), "versions": runtime.versions(), "steps": steps, "wall_s": wall,
              "aircraft_steps_per_s": sim.n * steps / wall, "metrics": sim.metrics(), "log": args.log,
              "checkpoint": args.checkpoint}
    line = json.dumps(record)
    print(line)
    if args.out:
        atomic.write_json(args.out, record)
    return record


if __name__ == "__main__":
    from fe3lite_cli.main import run_script

    sys.exit(run_script(main, "dense_traffic.py"))
