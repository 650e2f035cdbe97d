"""Dense airspace, fe3lite against BlueSky 1.1.1 on the same traffic, in the same run.

Traffic: N/2 crossing pairs on a 10 km grid (``fe3lite.dense.crossing_pairs``), 20 m/s,
DT 1 s, conflict detection every step, look-ahead 300 s, protected zone 152.4 m / ±30.48 m.
For every N both simulators are timed with CD and with CD + MVP (aircraft-steps per second,
median of ``--repeats`` blocks), and their flagged conflict pairs are compared on the same
snapshot (t = 0, and after ``--agree-after`` steps of unresolved flight): the agreement is
|both| / |either|. fe3lite's cost growth N = 2000 -> 20000 -> 100000 is measured as well.

BlueSky runs in its own environment, started here as a subprocess on the same machine
(``experiments/_bluesky_peer.py``; BlueSky 1.1.1 breaks on NumPy 2.4, which this project's
lock has), so the project's own install stays lean:

    uv run python experiments/bench_bluesky.py                       # N = 200, 2000, 20000; growth to 100000
    uv run python experiments/bench_bluesky.py --ns 200 2000 --growth 2000 20000 --repeats 3
    uv run python experiments/bench_bluesky.py --no-bluesky          # fe3lite only

The BlueSky environment comes from ``--bluesky-cmd`` (default: ``uv run --no-project --with
bluesky-simulator==1.1.1 --with 'numpy<2.4' python``). It also measures BlueSky's known
pitfalls: the compiled geo helpers selected by ``bs.init`` (pairs flagged by STATEBASED),
NumPy 2.4 (does BlueSky run), and the process-wide singleton (a second ``bs.init``).

Prints a table, then one JSON line (also written atomically to ``--out``) with the machine,
backend, versions, the numbers and, per N, the ratio to BlueSky.
"""

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

from fe3lite import atomic, dense, runtime

DEFAULT_BLUESKY = "uv run --no-project --with bluesky-simulator==1.1.1 --with numpy<2.4 python"
NUMPY24_BLUESKY = "uv run --no-project --with bluesky-simulator==1.1.1 --with numpy>=2.4,<2.5 python"
PEER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_bluesky_peer.py")
RADIUS_M, HEIGHT_M, LOOKAHEAD_S, SPEED_M_S = 152.4, 30.48, 300.0, 20.0

SINGLETON_PROBE = """
import bluesky as bs
bs.init(mode="sim", detached=True)
bs.traf.cre("A1", "EC35", 0.0, 0.0, 90.0, 100.0, 20.0)
first = bs.traf
try:
    bs.init(mode="sim", detached=True)
    print("RESULT second bs.init returned; same Traffic object:", bs.traf is first, "; aircraft:", bs.traf.ntraf)
except BaseException as e:
    print("RESULT second bs.init raised", type(e).__name__, str(e).splitlines()[0] if str(e) else "")
"""


def _parser():
    p = argparse.ArgumentParser(description="fe3lite dense mode against BlueSky, same traffic, same run")
    p.add_argument("--ns", type=int, nargs="+", default=[200, 2000, 20000], help="traffic sizes compared with BlueSky")
    p.add_argument("--growth", type=int, nargs="+", default=[2000, 20000, 100000], help="fe3lite cost-growth sizes")
    p.add_argument("--steps", type=int, default=30, help="timed fe3lite steps per block")
    p.add_argument("--repeats", type=int, default=5, help="timed blocks (median reported)")
    p.add_argument("--agree-after", type=int, default=10, help="second agreement snapshot after this many steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-bluesky", action="store_true", help="time fe3lite only")
    p.add_argument("--bluesky-cmd", default=DEFAULT_BLUESKY, help="command that runs Python with BlueSky installed")
    p.add_argument("--bluesky-timeout", type=float, default=900.0, help="seconds per BlueSky run")
    p.add_argument("--out", default=None, help="also write the JSON record here (atomically)")
    return p


# ------------------------------------------------------------------ fe3lite --------
def fe3lite_rate(traffic, resolver, steps, repeats):
    sim = dense.DenseSim(dense.DenseConfig(resolver=resolver, lookahead_s=LOOKAHEAD_S), traffic)
    sim.step(3)                                    # compile and warm up
    rates, cpu_rates = [], []
    for _ in range(repeats):
        sync()
        t0, c0 = time.perf_counter(), time.process_time()
        sim.step(steps)
        sync()
        rates.append(len(traffic) * steps / (time.perf_counter() - t0))
        cpu_rates.append(len(traffic) * steps / max(time.process_time() - c0, 1e-9))
    return statistics.median(rates), rates, statistics.median(cpu_rates)


def fe3lite_pairs(traffic, after):
    sim = dense.DenseSim(dense.DenseConfig(resolver="none", lookahead_s=LOOKAHEAD_S), traffic)
    out = {"0": sim.conflict_pairs()}
    if after:
        sim.step(after)
        out[str(after)] = sim.conflict_pairs()
    return out


def sync():
    if runtime.current().backend == "cuda":
        import taichi as ti
        import torch

        ti.sync()
        torch.cuda.synchronize()


# ------------------------------------------------------------------ BlueSky --------
def bluesky_run(cmd, npz, *, cd, geo, reso, steps, repeats, pairs_at, timeout):
    argv = shlex.split(cmd) + [PEER, npz, "--cd", cd, "--geo", geo, "--reso", reso, "--steps", str(steps),
                               "--repeats", str(repeats), "--warmup", "1", "--pairs-at", *map(str, pairs_at)]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(argv, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        err = (p.stderr.strip().splitlines() or ["(no output)"])[-1]
        return {"error": f"exit {p.returncode}: {err}"}
    out = json.loads(lines[-1])
    out["wall_s"] = time.perf_counter() - t0
    return out


def bluesky_steps(n):
    """Timed BlueSky steps per block and blocks: its CD is all-pairs, so large N gets few."""
    return (10, 3) if n <= 500 else (3, 2) if n <= 5000 else (1, 1)


def agreement(a, b):
    a = {tuple(p) for p in np.asarray(a).reshape(-1, 2).tolist()}
    b = {tuple(p) for p in np.asarray(b).reshape(-1, 2).tolist()}
    union = a | b
    return {"fe3lite": len(a), "bluesky": len(b), "both": len(a & b), "only_fe3lite": len(a - b),
            "only_bluesky": len(b - a), "agreement": len(a & b) / len(union) if union else 1.0}


def probe_numpy24(cmd, npz, timeout):
    """BlueSky's wind field asked for the wind at one position (windfield.getdata's scalar
    path, which GETWIND uses) under the benchmark's NumPy and under NumPy 2.4; and whether the
    benchmark traffic itself (no wind) runs under NumPy 2.4."""
    out = {}
    for label, c in (("numpy<2.4", cmd), ("numpy 2.4", NUMPY24_BLUESKY)):
        try:
            p = subprocess.run(shlex.split(c) + [PEER, npz, "--wind-probe"], capture_output=True, text=True,
                               timeout=timeout)
            lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
            out[label] = json.loads(lines[-1]) if lines else {"error": f"exit {p.returncode}"}
        except subprocess.TimeoutExpired:
            out[label] = {"error": "timed out"}
    r = bluesky_run(NUMPY24_BLUESKY, npz, cd="STATEBASED", geo="numpy", reso="OFF", steps=1, repeats=1,
                    pairs_at=[0], timeout=timeout)
    out["benchmark traffic under numpy 2.4"] = r.get("error") or f"runs (numpy {r.get('numpy')})"
    return out


def probe_singleton(cmd, timeout):
    try:
        p = subprocess.run(shlex.split(cmd) + ["-c", SINGLETON_PROBE], capture_output=True, text=True,
                           timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": "timed out"}
    res = [ln[len("RESULT "):] for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    return {"result": res[-1] if res else f"exit {p.returncode}: {(p.stderr.strip().splitlines() or [''])[-1]}"}


# ------------------------------------------------------------------ main -----------
def main(argv=None):
    args = _parser().parse_args(argv)
    rt = runtime.init()
    record = {"bench": "dense_vs_bluesky", "machine": runtime.machine(), "backend": rt.backend,
              "cpu_threads": rt.cpu_threads, "versions": runtime.versions(),
              "traffic": {"generator": "crossing_pairs", "spacing_m": 10_000.0, "speed_m_s": SPEED_M_S, "dt_s": 1.0,
                          "lookahead_s": LOOKAHEAD_S, "radius_m": RADIUS_M, "height_m": HEIGHT_M, "rows": 16,
                          "seed": args.seed},
              "command": " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv if argv is not None else sys.argv[1:])]),
              "n": {}, "growth": {}, "pitfalls": {}}
    tmp = tempfile.mkdtemp(prefix="bench_bluesky_")
    for n in args.ns:
        traffic = dense.crossing_pairs(n, seed=args.seed, lookahead_s=LOOKAHEAD_S, radius_m=RADIUS_M)
        npz = os.path.join(tmp, f"traffic_{n}.npz")
        np.savez(npz, x=traffic.x, y=traffic.y, z=traffic.z, vx=traffic.vx, vy=traffic.vy, rpz_m=RADIUS_M,
                 hpz_m=HEIGHT_M, lookahead_s=LOOKAHEAD_S)
        row = {"fe3lite": {}, "bluesky": {}, "ratio": {}, "agreement": {}}
        for label, res in (("cd", "none"), ("cd_mvp", "mvp")):
            med, rates, cpu = fe3lite_rate(traffic, res, args.steps, args.repeats)
            row["fe3lite"][label] = {"aircraft_steps_per_s": med, "all": rates, "aircraft_steps_per_cpu_s": cpu}
        ours = fe3lite_pairs(traffic, args.agree_after)
        if not args.no_bluesky:
            bs_steps, bs_rep = bluesky_steps(n)
            # STATEBASED holds ~20 N x N float64 matrices (3.2 GB each at N = 20 000): not run there.
            # CSTATEBASED flags pairs that are not in conflict (see the agreement), so MVP behind it would
            # resolve phantom conflicts: it is timed with CD only.
            runs = [("STATEBASED", "numpy", "cd", "OFF"), ("STATEBASED", "numpy", "cd_mvp", "MVP")] if n <= 5000 else []
            runs.append(("CSTATEBASED", "numpy", "cd", "OFF"))
            for cd, geo, label, reso in runs:
                pairs_at = ([0, args.agree_after] if n <= 5000 else [0]) if reso == "OFF" else [0]
                r = bluesky_run(args.bluesky_cmd, npz, cd=cd, geo=geo, reso=reso, steps=bs_steps, repeats=bs_rep,
                                pairs_at=pairs_at, timeout=args.bluesky_timeout)
                row["bluesky"][f"{cd}/{label}"] = {k: v for k, v in r.items() if k != "pairs"}
                if "error" in r:
                    print(f"BlueSky {cd} {reso} N={n}: {r['error']}", file=sys.stderr)
                    continue
                for k, theirs in r.get("pairs", {}).items():
                    if k in ours:
                        row["agreement"][f"{cd}/t={k}s"] = agreement(ours[k], theirs)
            if n <= 5000:     # the compiled-geo pitfall: STATEBASED after bs.init picked _cgeo
                r = bluesky_run(args.bluesky_cmd, npz, cd="STATEBASED", geo="compiled", reso="OFF", steps=1,
                                repeats=1, pairs_at=[0], timeout=args.bluesky_timeout)
                if "error" not in r:
                    row["agreement"]["STATEBASED+compiled_geo/t=0s"] = agreement(ours["0"], r["pairs"]["0"])
                    row["agreement"]["STATEBASED+compiled_geo/t=0s"]["geo"] = r.get("geo_kwikqdrdist")
            for label in ("cd", "cd_mvp"):
                theirs = [v["aircraft_steps_per_s"] for k, v in row["bluesky"].items()
                          if k.endswith("/" + label) and "aircraft_steps_per_s" in v]
                if theirs:
                    best = max(theirs)
                    row["ratio"][label] = row["fe3lite"][label]["aircraft_steps_per_s"] / best
                    row["bluesky"][f"best/{label}"] = best
                cpu = [v["aircraft_steps_per_cpu_s"] for k, v in row["bluesky"].items()
                       if k.endswith("/" + label) and isinstance(v, dict) and "aircraft_steps_per_cpu_s" in v]
                if cpu:
                    row["ratio"][label + "_cpu_time"] = row["fe3lite"][label]["aircraft_steps_per_cpu_s"] / max(cpu)
        record["n"][str(n)] = row
        _print_row(n, row)
    for n in args.growth:
        traffic = dense.crossing_pairs(n, seed=args.seed, lookahead_s=LOOKAHEAD_S, radius_m=RADIUS_M)
        med, rates, cpu = fe3lite_rate(traffic, "none", args.steps, args.repeats)
        record["growth"][str(n)] = {"aircraft_steps_per_s": med, "ms_per_step": 1e3 * n / med, "all": rates,
                                    "aircraft_steps_per_cpu_s": cpu, "cpu_ms_per_step": 1e3 * n / cpu}
    gs = sorted(record["growth"], key=int)
    for a, b in zip(gs, gs[1:]):
        ra, rb = record["growth"][a], record["growth"][b]
        record["growth"][f"{a}->{b}"] = {"n_ratio": int(b) / int(a),
                                          "step_time_ratio": rb["ms_per_step"] / ra["ms_per_step"],
                                          "cpu_step_time_ratio": rb["cpu_ms_per_step"] / ra["cpu_ms_per_step"]}
    if not args.no_bluesky and args.ns:
        npz = os.path.join(tmp, f"traffic_{args.ns[0]}.npz")
        record["pitfalls"]["numpy_2_4"] = probe_numpy24(args.bluesky_cmd, npz, args.bluesky_timeout)
        record["pitfalls"]["singleton"] = probe_singleton(args.bluesky_cmd, args.bluesky_timeout)
    _print_summary(record)
    line = json.dumps(record)
    print(line)
    if args.out:
        atomic.write_json(args.out, record)
    return record


def _print_row(n, row):
    f = row["fe3lite"]
    b = row["bluesky"]
    print(f"N={n:>6}: fe3lite CD {f['cd']['aircraft_steps_per_s'] / 1e6:8.3f} M/s, CD+MVP "
          f"{f['cd_mvp']['aircraft_steps_per_s'] / 1e6:8.3f} M/s", flush=True)
    for k, v in b.items():
        if isinstance(v, dict) and "aircraft_steps_per_s" in v:
            print(f"          BlueSky {k:<22} {v['aircraft_steps_per_s'] / 1e3:10.2f} k/s", flush=True)
    for k, v in row["ratio"].items():
        print(f"          ratio {k:<7} {v:10.1f}x", flush=True)
    for k, v in row["agreement"].items():
        print(f"          agreement {k:<32} {v['agreement']:.4f} ({v['both']} both, {v['only_fe3lite']} only "
              f"fe3lite, {v['only_bluesky']} only BlueSky)", flush=True)


def _print_summary(record):
    m = record["machine"]
    print(f"\nmachine: {m['cpu']}, {m['cores']} cores; backend {record['backend']}; {record['versions']}")
    print("| N | fe3lite CD (M ac-steps/s) | fe3lite CD+MVP | BlueSky best CD (k/s) | BlueSky best CD+MVP | ratio CD | "
          "ratio CD+MVP |")
    print("|---|---|---|---|---|---|---|")
    for n, row in record["n"].items():
        f, b, r = row["fe3lite"], row["bluesky"], row["ratio"]
        bs_cd, bs_mvp = b.get("best/cd"), b.get("best/cd_mvp")
        print(f"| {n} | {f['cd']['aircraft_steps_per_s'] / 1e6:.3f} | {f['cd_mvp']['aircraft_steps_per_s'] / 1e6:.3f} | "
              f"{bs_cd / 1e3 if bs_cd else float('nan'):.2f} | {bs_mvp / 1e3 if bs_mvp else float('nan'):.2f} | "
              f"{r.get('cd', float('nan')):.0f}x | {r.get('cd_mvp', float('nan')):.0f}x |")
    print("| N | fe3lite CD ms/step (wall) | M ac-steps/s (wall) | CPU ms/step | M ac-steps per CPU-s |")
    print("|---|---|---|---|---|")
    for n, g in record["growth"].items():
        if "ms_per_step" in g:
            print(f"| {n} | {g['ms_per_step']:.2f} | {g['aircraft_steps_per_s'] / 1e6:.3f} | {g['cpu_ms_per_step']:.2f} | "
                  f"{g['aircraft_steps_per_cpu_s'] / 1e6:.3f} |")
        else:
            print(f"| {n} | step time x{g['step_time_ratio']:.2f} for N x{g['n_ratio']:.0f} | | "
                  f"x{g['cpu_step_time_ratio']:.2f} | |")
    for k, v in record["pitfalls"].items():
        print(f"pitfall {k}: {v}")


if __name__ == "__main__":
    from fe3lite_cli.main import run_script

    sys.exit(run_script(main, "bench_bluesky.py"))
