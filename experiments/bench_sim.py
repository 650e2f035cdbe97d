"""Simulator throughput: connected decision steps per second, against the NumPy twin.

Each timed step is what a training loop does: one full decision step (``decision_dt_s`` with
the default substeps) of every row with random actions, then the auto-reset of the rows whose
episode ended (``Simulator.auto_reset``; their approach flight to the next detection runs inside
the timed loop too). The same steps are also timed with the step kernel alone, and with the
reset given the mask as a tensor (``reset(src, ~sim.connected)``, one torch operation more).
Only real decisions are counted: the sum of the ``decisions_total`` flag column, which the
step kernel increments for connected rows only. The float64 NumPy twin
(``fe3lite.reference``) does the same kind of work on a few rows as the in-run baseline.
The cost of one kernel launch at B = 1 is timed through ``fe3lite.runtime.launch`` and through
Taichi's own launch path, alternated.

    uv run python experiments/bench_sim.py                      # B = 256 ... 262144
    uv run python experiments/bench_sim.py --sizes 4096,65536 --repeats 7 --steps 40

Prints a table, then one JSON line with the machine, backend, versions and the numbers.
"""

import argparse
import json
import os
import statistics
import sys
import time

import fe3lite  # noqa: I001  (first: it sets OMP_WAIT_POLICY before torch's OpenMP runtime loads)
import numpy as np
import torch

from fe3lite.layout import F, Phase
from fe3lite.reference import ReferenceSim


def sync(backend):
    if backend == "cuda":
        import taichi as ti

        ti.sync()
        torch.cuda.synchronize()


def decisions(flags):
    return int(flags[:, F.decisions_total].sum())


def staggered_start(sim, src, actions, stagger):
    """Start the rows' first episodes spread over ``stagger`` warm-up steps, auto-resetting
    episodes that end meanwhile: the timed loop then sees episodes of every age and a steady
    trickle of resets, as a training loop does, instead of a whole batch born together.
    Works on a Simulator and on the NumPy twin alike (host round-trips are fine here)."""
    start = (np.arange(sim.batch_size) * stagger) // sim.batch_size
    kernel = isinstance(sim, fe3lite.Simulator)
    for j in range(stagger):
        phase = sim.flags[:, F.phase].cpu().numpy() if kernel else sim.flags[:, F.phase]
        mask = (start == j) | (phase == Phase.ENDED) | (phase == Phase.NO_CONFLICT)
        sim.reset(src, torch.from_numpy(mask).to(sim.device) if kernel else mask)
        sim.step(actions[j % len(actions)])


def bench_kernels(batch, steps, repeats, stagger, seed, backend, cfg=None):
    sim = fe3lite.Simulator(batch, cfg)
    src = fe3lite.generate("paper", batch, seed=seed).tensor(sim.device)
    g = torch.Generator(device=sim.device).manual_seed(seed)
    actions = [torch.randint(0, sim.n_actions, (batch,), generator=g, device=sim.device) for _ in range(16)]
    staggered_start(sim, src, actions, stagger)

    def run(n, reset="auto"):
        for k in range(n):
            sim.step(actions[k % len(actions)], check=False)
            if reset == "auto":
                sim.auto_reset(src, check=False)
            elif reset == "mask":
                sim.reset(src, sim.flags[:, F.phase] != Phase.CONNECTED, check=False)

    def timed(reset):
        d0 = decisions(sim.flags)
        sync(backend)
        t0, c0 = time.perf_counter(), time.process_time()
        run(steps, reset)
        sync(backend)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        n = decisions(sim.flags) - d0
        return n / dt, dt, cpu, n

    run(3)                                   # compile and warm the caches
    sync(backend)
    rates, seconds, cpu_ns, step_rates, mask_rates = [], [], [], [], []
    for _ in range(repeats):
        # from copies of the same state: the step kernel alone, the steps with the reset given a
        # mask tensor, then the steps with the auto-reset of ended rows that a training loop runs
        snap = sim.snapshot()
        step_rates.append(timed(None)[0])
        sim.load_snapshot(snap)
        mask_rates.append(timed("mask")[0])
        sim.load_snapshot(snap)
        rate, dt, cpu, n = timed("auto")
        rates.append(rate)
        seconds.append(dt / steps)
        cpu_ns.append(1e9 * cpu / n)
    return {"batch": batch, "step_only_decisions_per_s_median": statistics.median(step_rates),
            "mask_reset_decisions_per_s_median": statistics.median(mask_rates),
            "decisions_per_s_median": statistics.median(rates),
            "decisions_per_s": [round(r) for r in rates], "ms_per_step_median": 1e3 * statistics.median(seconds),
            "cpu_ns_per_decision_median": statistics.median(cpu_ns),
            "connected_fraction": float(sim.connected.float().mean())}


def bench_intruders(k, batch, steps, repeats, stagger, seed, backend):
    """The multi-intruder simulator (K intruders per scenario, the ``multi`` family) on the same
    work: steps with random actions + masked auto-reset. Reports decisions/s and pair-steps/s
    (decisions x K: ownship-intruder pairs advanced and checked per second)."""
    cfg = fe3lite.SimConfig(n_intruders=k)
    sim = fe3lite.sim.MultiSimulator(batch, cfg)
    src = fe3lite.generate("multi", batch, seed=seed, params={"n_intruders": k}).tensor(sim.device)
    g = torch.Generator(device=sim.device).manual_seed(seed)
    actions = [torch.randint(0, sim.n_actions, (batch,), generator=g, device=sim.device) for _ in range(16)]
    staggered_start(sim, src, actions, stagger)
    rates, cpu_ns = [], []
    for _ in range(repeats):
        d0 = decisions(sim.flags)
        sync(backend)
        t0, c0 = time.perf_counter(), time.process_time()
        for j in range(steps):
            sim.step(actions[j % len(actions)], check=False)
            sim.reset(src, sim.flags[:, F.phase] != Phase.CONNECTED, check=False)
        sync(backend)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        n = decisions(sim.flags) - d0
        rates.append(n / dt)
        cpu_ns.append(1e9 * cpu / n)
    rate = statistics.median(rates)
    return {"intruders": k, "batch": batch, "decisions_per_s_median": rate, "pair_steps_per_s_median": rate * k,
            "decisions_per_s": [round(r) for r in rates], "cpu_ns_per_decision_median": statistics.median(cpu_ns)}


def bench_launch(calls, seed):
    """The cost of one kernel launch: a step and an auto-reset at B = 1, through
    ``fe3lite.runtime.launch`` (on the CPU backend: a reused launch context) and through
    Taichi's own launch path (the kernel called directly), alternated in this run."""
    from fe3lite import _kernels as K

    sim = fe3lite.Simulator(1)
    src = fe3lite.generate("paper", 1, seed=seed).tensor(sim.device)
    sim.reset(src)
    action = torch.full((1,), sim.n_actions // 2, dtype=torch.int64, device=sim.device)
    args = (sim.params, sim.state, sim.flags, sim.obs)

    def fresh():
        K.step_kernel(*args, action)
        K.reset_unconnected_kernel(*args, src)

    def bound():
        fe3lite.runtime.launch(K.step_kernel, *args, action, device=sim.device)
        fe3lite.runtime.launch(K.reset_unconnected_kernel, *args, src, device=sim.device)

    times = {"fe3lite": [], "taichi": []}
    for k in range(2 * calls + 40):
        name, fn = ("fe3lite", bound) if k % 2 else ("taichi", fresh)
        t0 = time.perf_counter()
        fn()
        if k >= 40:                          # after compilation and warm-up
            times[name].append((time.perf_counter() - t0) / 2)
    med = {k: 1e6 * statistics.median(v) for k, v in times.items()}
    return {"calls": calls, "us_per_launch_median": med["fe3lite"], "taichi_us_per_launch_median": med["taichi"],
            "ratio_taichi_over_fe3lite": med["taichi"] / med["fe3lite"]}


def bench_twin(rows, steps, stagger, seed):
    twin = ReferenceSim(rows)
    table = fe3lite.generate("paper", rows, seed=seed).table
    rng = np.random.default_rng(seed)
    actions = [rng.integers(0, twin.n_actions, rows) for _ in range(16)]
    staggered_start(twin, table, actions, stagger)
    d0 = decisions(twin.flags)
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(steps):
        twin.step(actions[k % 16])
        twin.reset(table, ~twin.connected)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = decisions(twin.flags) - d0
    return {"rows": rows, "steps": steps, "decisions": n, "seconds": dt, "decisions_per_s": n / dt,
            "cpu_ns_per_decision": 1e9 * cpu / n}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="256,4096,65536,262144", help="comma-separated batch sizes")
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats per size (the median is quoted)")
    ap.add_argument("--steps", type=int, default=20, help="decision steps per timed repeat")
    ap.add_argument("--stagger", type=int, default=120,
                    help="warm-up steps over which the rows' first episodes start (episode ages spread)")
    ap.add_argument("--twin-rows", type=int, default=8, help="rows of the NumPy twin baseline")
    ap.add_argument("--twin-steps", type=int, default=40, help="decision steps of the NumPy twin baseline")
    ap.add_argument("--intruders", default="1,4,16",
                    help="comma-separated K for the multi-intruder simulator (K=1 runs its kernels on pairwise work)")
    ap.add_argument("--intruder-batch", type=int, default=65536, help="batch size of the multi-intruder runs")
    ap.add_argument("--substep-dt", type=float, default=fe3lite.SimConfig().substep_dt_s,
                    help="substep of the pairwise runs, s (a divisor of the 1 s decision step; 1.0: one substep, "
                         "to separate the per-decision work from the substeps)")
    ap.add_argument("--launches", type=int, default=500,
                    help="timed launches at B = 1 per launch path (the median is quoted)")
    ap.add_argument("--arch", default="auto", choices=("auto", "cpu", "cuda"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    from fe3lite import cli

    sizes = cli.int_list(ap, args.sizes, "--sizes")
    cli.at_least(ap, twin_rows=(args.twin_rows, 1), seed=(args.seed, 0), launches=(args.launches, 1))
    try:
        ks = [int(k) for k in args.intruders.split(",") if k]
    except ValueError:
        ap.error(f"--intruders={args.intruders!r}: must list ints in 1..{fe3lite.layout.MAX_INTRUDERS}")
    if any(not 1 <= k <= fe3lite.layout.MAX_INTRUDERS for k in ks) or args.intruder_batch < 1:
        ap.error(f"--intruders must list ints in 1..{fe3lite.layout.MAX_INTRUDERS}; --intruder-batch must be >= 1")
    if not sizes or min(sizes) < 1 or args.repeats < 1 or args.steps < 1 or args.twin_steps < 1 or args.stagger < 1:
        ap.error("--sizes must list positive ints; --repeats, --steps and --twin-steps, --stagger must be >= 1")
    rt = fe3lite.runtime.init(args.arch)
    cfg = fe3lite.SimConfig(substep_dt_s=args.substep_dt)

    twin = bench_twin(args.twin_rows, args.twin_steps, args.stagger, args.seed)
    launch = bench_launch(args.launches, args.seed)
    results = [bench_kernels(b, args.steps, args.repeats, args.stagger, args.seed, rt.backend, cfg) for b in sizes]
    for r in results:
        r["ratio_vs_twin"] = r["decisions_per_s_median"] / twin["decisions_per_s"]
        r["cpu_ratio_vs_twin"] = twin["cpu_ns_per_decision"] / r["cpu_ns_per_decision_median"]

    print(f"fe3lite simulator, {rt.backend} backend ({rt.cpu_threads} CPU threads), decision step "
          f"{cfg.decision_dt_s:g} s = {cfg.n_substeps} substeps, random actions; 'step kernel only' times the "
          "steps alone, 'reset(mask)' the steps + reset of ended rows given a mask tensor, the other columns "
          "steps + auto_reset of ended rows")
    print(f"| {'B':>7} | {'step kernel only':>16} | {'reset(mask)':>11} | {'decisions/s, median':>19} | "
          f"{'min .. max':>19} | {'ms/step':>8} | {'CPU ns/decision':>15} | {'x twin (wall)':>13} | "
          f"{'x twin (CPU)':>12} |")
    print(f"|{'-' * 9}|{'-' * 18}|{'-' * 13}|{'-' * 21}|{'-' * 21}|{'-' * 10}|{'-' * 17}|{'-' * 15}|{'-' * 14}|")
    for r in results:
        lo, hi = min(r["decisions_per_s"]), max(r["decisions_per_s"])
        print(f"| {r['batch']:>7} | {r['step_only_decisions_per_s_median'] / 1e6:>14.2f} M | "
              f"{r['mask_reset_decisions_per_s_median'] / 1e6:>9.2f} M | "
              f"{r['decisions_per_s_median'] / 1e6:>17.2f} M | "
              f"{lo / 1e6:>7.2f} .. {hi / 1e6:>6.2f} M | {r['ms_per_step_median']:>8.3f} | "
              f"{r['cpu_ns_per_decision_median']:>15.0f} | {r['ratio_vs_twin']:>13.0f} | "
              f"{r['cpu_ratio_vs_twin']:>12.0f} |")
    multi = [bench_intruders(k, args.intruder_batch, args.steps, args.repeats, args.stagger, args.seed, rt.backend)
             for k in ks]
    if multi:
        pairwise = {r["batch"]: r for r in results}.get(args.intruder_batch)
        print(f"multi-intruder simulator, B = {args.intruder_batch}, the 'multi' family, steps + masked auto-reset:")
        print(f"| {'K':>3} | {'decisions/s, median':>19} | {'pair-steps/s':>12} | {'CPU ns/decision':>15} | "
              f"{'x pairwise':>10} |")
        print(f"|{'-' * 5}|{'-' * 21}|{'-' * 14}|{'-' * 17}|{'-' * 12}|")
        for r in multi:
            # against the pairwise steps with the same masked reset (the multi-intruder reset takes a mask)
            base = None if pairwise is None else pairwise["mask_reset_decisions_per_s_median"]
            ratio = "" if base is None else f"{r['decisions_per_s_median'] / base:.2f}"
            print(f"| {r['intruders']:>3} | {r['decisions_per_s_median'] / 1e6:>17.2f} M | "
                  f"{r['pair_steps_per_s_median'] / 1e6:>10.2f} M | {r['cpu_ns_per_decision_median']:>15.0f} | "
                  f"{ratio:>10} |")
        print("x pairwise: the decision rate over the pairwise simulator's with the same masked reset, at the same "
              "B in this run (K = 1 there is the pairwise work through the multi-intruder kernels; K > 1 is more "
              "work per decision)")
    print(f"kernel launch at B = 1 (a step and an auto-reset, median of {launch['calls']} each): "
          f"{launch['us_per_launch_median']:.1f} us through fe3lite.runtime.launch, "
          f"{launch['taichi_us_per_launch_median']:.1f} us through Taichi's own launch path "
          f"(x{launch['ratio_taichi_over_fe3lite']:.1f})")
    print(f"NumPy twin (float64, {twin['rows']} rows x {twin['steps']} steps, {twin['decisions']} decisions): "
          f"{twin['decisions_per_s']:.0f} decisions/s, {twin['cpu_ns_per_decision'] / 1e3:.0f} CPU us/decision")
    if rt.backend == "cpu":
        print("CPU ns/decision is the process's CPU time (all threads) per decision: on a machine whose cores "
              f"are free, the wall rate approaches {rt.cpu_threads} threads x 1e9 / (CPU ns/decision).")
    record = {
        "bench": "sim_decision_steps", "machine": fe3lite.runtime.machine(), "backend": rt.backend,
        "taichi_arch": rt.taichi_arch,
        "cpu_threads": rt.cpu_threads, "versions": fe3lite.runtime.versions(),
        "settings": {"repeats": args.repeats, "steps": args.steps, "decision_dt_s": cfg.decision_dt_s,
                     "n_substeps": cfg.n_substeps, "seed": args.seed, "torch_threads": torch.get_num_threads(),
                     "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY")},
        "results": results, "intruders": multi, "twin": twin, "launch": launch,
    }
    print(json.dumps(record))


if __name__ == "__main__":
    from fe3lite_cli.main import run_script

    sys.exit(run_script(main, "bench_sim.py"))
