"""Trajectory-log cost: an evaluation rollout with and without the MCAP log, in the same run.

The rollout is what ``experiments/evaluate.py`` does (every scenario flown with fly-out, in
one batch); the baseline is the same rollout without the log, timed in the same process,
interleaved, after a warm-up (kernels compiled). Also reports the file size and the messages
written. With ``--checkpoint`` the policy is a trained DDQN (greedy), otherwise a constant
+30 deg heading offset (every scenario resolved, then flown out).

    uv run python experiments/bench_log.py                      # 200 and 500 scenarios
    uv run python experiments/bench_log.py --counts 500 --repeats 5 --checkpoint runs/x/checkpoints/last.pt
    uv run python experiments/bench_log.py --counts 100 --intruders 4  # 'multi' scenarios: every intruder logged

Prints a table, then one JSON line with the machine, backend, versions and the numbers.
"""

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--counts", default="200,500", help="scenario counts, comma-separated (default 200,500)")
    ap.add_argument("--repeats", type=int, default=3, help="timed repetitions of each variant (median)")
    ap.add_argument("--checkpoint", default=None, help="DDQN checkpoint (default: constant +30 deg offset)")
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--intruders", type=int, default=1, metavar="K",
                    help="intruders per scenario (1: the 'paper' family; K > 1: the 'multi' family)")
    args = ap.parse_args(argv)
    from fe3lite import cli

    counts = cli.int_list(ap, args.counts, "--counts")
    cli.at_least(ap, repeats=(args.repeats, 1), seed=(args.seed, 0), intruders=(args.intruders, 1))

    import torch

    import fe3lite
    from fe3lite import rollout, tracklog

    rt = fe3lite.runtime.init("cpu")
    torch.set_num_threads(1)
    if args.checkpoint:
        from rl.policy import load_policy

        policy = load_policy(args.checkpoint)
    else:
        policy = lambda s: torch.full((s.batch_size,), 75, dtype=torch.int64, device=s.device)  # noqa: E731
    rows, out = [], tempfile.mkdtemp(prefix="bench_log_")
    for n in counts:
        if args.intruders == 1:
            scen = fe3lite.generate("paper", n, seed=args.seed, params={"side": "both"})
        else:
            scen = fe3lite.generate("multi", n, seed=args.seed, params={"n_intruders": args.intruders})
        sim = fe3lite.Simulator(n, fe3lite.SimConfig(n_intruders=args.intruders))
        path = os.path.join(out, f"log{n}.mcap")

        def plain():
            rollout.run(sim, scen, policy, flyout=True)

        def logged():
            with tracklog.TrackLogger(path, scenarios=scen, max_scenarios=None) as log:
                rollout.run(sim, scen, policy, flyout=True, on_event=log)
            return log

        plain()
        logged()                                   # warm-up: kernels compiled, caches filled
        t_plain, t_log = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            plain()
            t_plain.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            log = logged()
            t_log.append(time.perf_counter() - t0)
        with open(path, "rb") as f:
            from mcap.reader import make_reader

            stats = make_reader(f).get_summary().statistics
        rows.append({"scenarios": n, "no_log_s": statistics.median(t_plain), "log_s": statistics.median(t_log),
                     "ratio": statistics.median(t_log) / statistics.median(t_plain),
                     "file_mb": os.path.getsize(path) / 1e6, "messages": stats.message_count,
                     "samples": log.samples_written})
    print(f"{'scenarios':>9} {'no log s':>9} {'log s':>8} {'ratio':>6} {'file MB':>8} {'messages':>9} {'samples':>9}")
    for r in rows:
        print(f"{r['scenarios']:>9} {r['no_log_s']:>9.2f} {r['log_s']:>8.2f} {r['ratio']:>6.2f} {r['file_mb']:>8.2f} "
              f"{r['messages']:>9} {r['samples']:>9}")
    print(json.dumps({"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                      "load_avg_1m": os.getloadavg()[0], "backend": rt.backend, "versions": fe3lite.runtime.versions(),
                      "intruders": args.intruders,
                      "policy": "checkpoint" if args.checkpoint else "offset+30", "repeats": args.repeats,
                      "results": rows}))
    return 0


if __name__ == "__main__":
    from fe3lite_cli.main import run_script

    sys.exit(run_script(main, "bench_log.py"))
