"""Process-separated mode vs in-process simulator: round-trip latency and decision throughput.

Measured in one run, on the same machine and backend, alternating the two modes per repeat:

- ping-pong latency: PING -> DONE, the protocol alone (two 20-byte messages, no kernel);
- empty step: ``step()`` on a batch with no connected row, remote and in-process (the
  remote one is ping-pong + the server's kernel launch); their difference is what the
  protocol adds to a step;
- decision steps per second for each batch size: a training-like loop (one step of every
  row with random actions, then a masked reset of the rows whose episode ended), counting
  only real decisions (the ``decisions_total`` flag column, incremented for connected rows),
  after a staggered start so that episodes of every age are in flight; also the CPU time per
  decision of all the processes involved (agent, and simulator for the remote mode), which
  other users' load on a shared machine distorts much less than wall time.

The remote side is one ``python -m fe3lite.serve --sessions 0`` process serving a session per
batch size.

    uv run python experiments/bench_ipc.py                          # B = 150, 4096, 65536
    uv run python experiments/bench_ipc.py --sizes 4096 --repeats 7 --pings 5000

Prints a table, then one JSON line with the machine, backend, versions and the numbers.
"""

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

import fe3lite
from fe3lite.ipc import RemoteSim
from fe3lite.layout import F, Phase

GOAL_RATIO_4096 = 0.80      # remote >= 80 % of in-process decisions/s at B = 4096
GOAL_PING_US = 100.0        # median ping-pong <= 100 us


def sync(backend):
    if backend == "cuda":
        import taichi as ti

        ti.sync()
        torch.cuda.synchronize()


def percentile(xs, q):
    return float(np.percentile(np.asarray(xs), q))


def latencies_us(fn, n, backend):
    out = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        fn()
        sync(backend)
        out.append((time.perf_counter_ns() - t0) / 1e3)
    return out


def decisions(sim):
    return int(sim.flags[:, F.decisions_total].sum())


class Loop:
    """The timed training-like loop on one simulator (either mode)."""

    def __init__(self, sim, seed, stagger):
        b = sim.batch_size
        self.sim = sim
        self.src = fe3lite.generate("paper", b, seed=seed).tensor(sim.device)
        g = torch.Generator(device=sim.device).manual_seed(seed)
        self.actions = [torch.randint(0, sim.n_actions, (b,), generator=g, device=sim.device) for _ in range(16)]
        # staggered start: row i starts its first episode at warm-up step i * stagger / b
        start = torch.div(torch.arange(b, device=sim.device) * stagger, b, rounding_mode="floor")
        sim.flags[:, F.phase] = Phase.EMPTY
        for j in range(stagger):
            ph = sim.flags[:, F.phase]
            mask = (start == j) | (ph == Phase.ENDED) | (ph == Phase.NO_CONFLICT)
            sim.reset(self.src, mask, check=False)
            sim.step(self.actions[j % 16], check=False)
        self.k = 0

    def run(self, n):
        sim = self.sim
        for _ in range(n):
            sim.step(self.actions[self.k % 16], check=False)
            sim.reset(self.src, sim.flags[:, F.phase] != Phase.CONNECTED, check=False)
            self.k += 1


def cpu_ns(pids) -> int:
    """CPU time (ns) used so far by every thread of these processes (/proc/<pid>/task/*/schedstat)."""
    total = 0
    for pid in pids:
        base = f"/proc/{pid}/task"
        for tid in os.listdir(base):
            try:
                with open(f"{base}/{tid}/schedstat") as f:
                    total += int(f.read().split()[0])
            except (OSError, ValueError, IndexError):
                pass
    return total


def timed(loop, steps, backend, pids):
    """(decisions/s, seconds per iteration, decisions, CPU ns of pids) of one timed run."""
    d0 = decisions(loop.sim)
    sync(backend)
    c0 = cpu_ns(pids)
    t0 = time.perf_counter()
    loop.run(steps)
    sync(backend)
    dt = time.perf_counter() - t0
    cpu = cpu_ns(pids) - c0
    n = decisions(loop.sim) - d0
    return n / dt, dt / steps, n, cpu


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="150,4096,65536", help="comma-separated batch sizes")
    ap.add_argument("--repeats", type=int, default=21,
                    help="timed (in-process, remote) pairs per size; medians quoted, the ratio is the "
                    "median of the pairwise ratios")
    ap.add_argument("--steps", type=int, default=10, help="loop iterations per timed run")
    ap.add_argument("--stagger", type=int, default=100, help="warm-up steps over which first episodes start")
    ap.add_argument("--pings", type=int, default=3000, help="round trips for the latency percentiles")
    ap.add_argument("--server-spin-us", type=float, default=0.0, help="server's --spin-us (default 0)")
    ap.add_argument("--client-spin-us", type=float, default=0.0, help="RemoteSim spin_s in us (default 0)")
    ap.add_argument("--arch", default="auto", choices=("auto", "cpu", "cuda"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    from fe3lite import cli

    sizes = cli.int_list(ap, args.sizes, "--sizes")
    if args.seed < 0 or min(args.repeats, args.steps, args.stagger, args.pings) < 1:
        ap.error("--repeats, --steps, --stagger and --pings must be >= 1; --seed >= 0")
    if min(args.server_spin_us, args.client_spin_us) < 0:
        ap.error("--server-spin-us and --client-spin-us must be >= 0")
    torch.set_num_threads(1)
    rt = fe3lite.runtime.init(args.arch)
    backend = rt.backend

    fifo_dir = tempfile.mkdtemp(prefix="fe3lite-bench-ipc-")
    server = subprocess.Popen([sys.executable, "-m", "fe3lite.serve", "--fifo-dir", fifo_dir, "--arch", backend,
                               "--sessions", "0", "--parent-pid", str(os.getpid()),
                               "--spin-us", str(args.server_spin_us)],
                              stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        result = run_all(args, sizes, backend, fifo_dir)
    finally:
        server.terminate()
        server.wait(30)
        shutil.rmtree(fifo_dir, ignore_errors=True)

    print(f"backend {backend}, {result['machine']['cores']} cores: {result['machine']['cpu']}")
    lat = result["latency_us"]
    print("\nround trip (us)                  median      p99")
    for name, key in (("ping-pong (PING -> DONE)", "ping"), ("empty step, remote", "empty_step_remote"),
                      ("empty step, in-process", "empty_step_inprocess")):
        print(f"  {name:<28} {lat[key]['median']:>9.1f} {lat[key]['p99']:>9.1f}")
    print(f"  protocol cost of a step (median remote - in-process): {lat['step_overhead_median']:.1f} us")
    print("\ndecision steps/s     median of the runs                      best run"
          "                 CPU ns per decision (all processes)")
    print("     B         in-process      remote remote/in    in-process      remote remote/in"
          "    in-process   remote  in/remote")
    for r in result["throughput"]:
        print(f"{r['batch']:>6} {r['inprocess_decisions_per_s']:>18,.0f} {r['remote_decisions_per_s']:>11,.0f} "
              f"{r['ratio']:>9.1%} {r['inprocess_best']:>13,.0f} {r['remote_best']:>11,.0f} {r['ratio_best']:>9.1%}"
              f" {r['inprocess_cpu_ns_per_decision']:>13,.0f} {r['remote_cpu_ns_per_decision']:>8,.0f}"
              f" {r['cpu_ratio']:>10.1%}")
    g = result["goals"]
    print(f"\ngoal median ping-pong <= {GOAL_PING_US:g} us: {'met' if g['ping_met'] else 'NOT met'}; "
          f"goal remote >= {GOAL_RATIO_4096:.0%} of in-process at B=4096: "
          + ("not measured" if g["ratio_4096_met"] is None else ("met" if g["ratio_4096_met"] else "NOT met")))
    print(json.dumps(result, separators=(",", ":")))


def run_all(args, sizes, backend, fifo_dir):
    # --- latency, on a small batch (nothing connected: the kernels return at once)
    b0 = min(sizes)
    local = fe3lite.Simulator(b0)
    spin = args.client_spin_us * 1e-6
    remote = RemoteSim(b0, fifo_dir=fifo_dir, timeout_s=120.0, spin_s=spin)  # waits out the server's start-up
    hold = torch.full((b0,), local.n_actions // 2, dtype=torch.int64, device=local.device)
    for _ in range(50):                                             # compile, warm the caches
        remote.ping()
        remote.step(hold, check=False)
        local.step(hold, check=False)
    ping = latencies_us(remote.ping, args.pings, backend)
    empty_remote = latencies_us(lambda: remote.step(hold, check=False), args.pings, backend)
    empty_local = latencies_us(lambda: local.step(hold, check=False), args.pings, backend)
    remote.close()
    lat = {k: {"median": statistics.median(v), "p99": percentile(v, 99), "n": len(v)}
           for k, v in (("ping", ping), ("empty_step_remote", empty_remote), ("empty_step_inprocess", empty_local))}
    lat["step_overhead_median"] = lat["empty_step_remote"]["median"] - lat["empty_step_inprocess"]["median"]

    # --- throughput, the two modes alternating per repeat
    rows = []
    for b in sizes:
        local = fe3lite.Simulator(b)
        remote = RemoteSim(b, fifo_dir=fifo_dir, timeout_s=60.0, spin_s=spin)
        loops = {"inprocess": Loop(local, args.seed, args.stagger), "remote": Loop(remote, args.seed, args.stagger)}
        for loop in loops.values():
            loop.run(3)
        rates = {k: [] for k in loops}
        per_step = {k: [] for k in loops}
        cpu = {k: [0, 0] for k in loops}     # decisions, CPU ns (agent + simulator processes)
        pids = {"inprocess": [os.getpid()], "remote": [os.getpid(), remote.server_pid]}
        order = list(loops)
        for i in range(args.repeats):       # short runs, in pairs, order alternating: load drift cancels
            for k in (order if i % 2 == 0 else order[::-1]):
                r, s, n, c = timed(loops[k], args.steps, backend, pids[k])
                rates[k].append(r)
                per_step[k].append(s)
                cpu[k][0] += n
                cpu[k][1] += c
        remote.close()
        cpu_per = {k: c / max(n, 1) for k, (n, c) in cpu.items()}
        med = {k: statistics.median(v) for k, v in rates.items()}
        pair_ratio = statistics.median(a / b for a, b in zip(rates["remote"], rates["inprocess"]))
        best = {k: max(v) for k, v in rates.items()}
        rows.append({"batch": b, "inprocess_decisions_per_s": med["inprocess"],
                     "remote_decisions_per_s": med["remote"], "ratio": pair_ratio,
                     "inprocess_best": best["inprocess"], "remote_best": best["remote"],
                     "ratio_best": best["remote"] / best["inprocess"],
                     "inprocess_cpu_ns_per_decision": cpu_per["inprocess"],
                     "remote_cpu_ns_per_decision": cpu_per["remote"],
                     "cpu_ratio": cpu_per["inprocess"] / cpu_per["remote"],
                     "inprocess_ms_per_iteration": 1e3 * statistics.median(per_step["inprocess"]),
                     "remote_ms_per_iteration": 1e3 * statistics.median(per_step["remote"]),
                     "inprocess_all": [round(x) for x in rates["inprocess"]],
                     "remote_all": [round(x) for x in rates["remote"]]})
    r4096 = next((r["ratio"] for r in rows if r["batch"] == 4096), None)
    return {"bench": "ipc", "machine": fe3lite.runtime.machine(), "backend": backend,
            "taichi_arch": fe3lite.runtime.current().taichi_arch,
            "versions": fe3lite.runtime.versions(), "protocol_version": fe3lite.ipc.VERSION,
            "settings": {"repeats": args.repeats, "steps": args.steps, "stagger": args.stagger,
                         "pings": args.pings, "seed": args.seed, "torch_threads": torch.get_num_threads(),
                         "server_spin_us": args.server_spin_us, "client_spin_us": args.client_spin_us},
            "latency_us": lat, "throughput": rows,
            "goals": {"ping_median_us_max": GOAL_PING_US, "ping_met": lat["ping"]["median"] <= GOAL_PING_US,
                      "ratio_4096_min": GOAL_RATIO_4096,
                      "ratio_4096_met": None if r4096 is None else r4096 >= GOAL_RATIO_4096}}


if __name__ == "__main__":
    from fe3lite_cli.main import run_script

    sys.exit(run_script(main, "bench_ipc.py"))
