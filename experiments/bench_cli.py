"""How long ``fe3lite --help`` and ``fe3lite train --help`` take, against a bare interpreter.

Each command runs as a fresh process (``python -m fe3lite_cli ...``), interleaved with the
baseline ``python -c pass``, --repeats times; prints the medians, the ratio to the baseline,
and one JSON line. Also checks that no Taichi banner is printed.

    uv run python experiments/bench_cli.py --repeats 7
"""

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time

COMMANDS = {"python -c pass": ["-c", "pass"], "fe3lite --help": ["-m", "fe3lite_cli", "--help"],
            "fe3lite train --help": ["-m", "fe3lite_cli", "train", "--help"],
            "fe3lite evaluate --help": ["-m", "fe3lite_cli", "evaluate", "--help"]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats={args.repeats} is invalid: must be >= 1")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    times = {k: [] for k in COMMANDS}
    banner = {}
    for _ in range(args.repeats):
        for name, a in COMMANDS.items():
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, *a], cwd=root, capture_output=True, text=True)
            times[name].append(time.perf_counter() - t0)
            banner[name] = "[Taichi]" in r.stdout + r.stderr
            if r.returncode != 0:
                raise SystemExit(f"{name} failed: {r.stderr[-500:]}")
    base = statistics.median(times["python -c pass"])
    print(f"{'command':<24} {'median s':>9} {'max s':>7} {'x python':>9}  banner")
    for name, ts in times.items():
        print(f"{name:<24} {statistics.median(ts):>9.3f} {max(ts):>7.3f} {statistics.median(ts) / base:>9.1f}  "
              f"{'yes' if banner[name] else 'no'}")
    print(json.dumps({"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                      "load_avg_1m": os.getloadavg()[0], "python": platform.python_version(),
                      "median_s": {k: statistics.median(v) for k, v in times.items()}, "banner": banner}))
    return 0


if __name__ == "__main__":
    from fe3lite_cli.main import run_script

    sys.exit(run_script(main, "bench_cli.py"))
