"""How closely the C peer (examples/c_peer/fe3_peer.c, double precision, written from
docs/spec.md) and the Taichi kernels (float32) agree, scenario by scenario.

Both fly the same scenario set with the same policy through ``fe3lite.rollout.run`` (the C
peer through ``fe3lite.ipc.RemoteSim``) and the per-scenario outcomes are compared: how many
scenarios differ in each discrete outcome (resolved, NMAC, decision steps, loss of separation
after the resolution, phase) and the largest differences of the continuous ones. A resolution
is declared when the predicted miss distance of the direct leg reaches the NMAC radius, so a
scenario whose miss distance crosses it within float32 error can end one decision step apart.

    uv run python experiments/cpeer_agreement.py                    # 500 scenarios per set
    uv run python experiments/cpeer_agreement.py --count 2000 --seed 5

Needs a C compiler (``cc``). Prints a table, then one JSON line with the machine, versions and
the numbers.
"""

import argparse
import json
import pathlib
import shutil
import subprocess
import sys
import tempfile

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import baselines  # noqa: E402
import fe3lite  # noqa: E402
from fe3lite import rollout  # noqa: E402
from fe3lite.ipc import RemoteSim  # noqa: E402
from fe3lite.layout import F, S  # noqa: E402

SOURCE = pathlib.Path(__file__).resolve().parents[1] / "examples" / "c_peer" / "fe3_peer.c"
SETS = {"paper, right": {}, "paper, both sides": {"side": "both"},
        "both sides, wind 0-8 m/s, speeds 12-20 m/s, offset +-5 s": {
            "side": "both", "wind_speed_m_s": [0, 8], "own_speed_m_s": [12, 20], "crossing_time_offset_s": [-5, 5]}}
DISCRETE = ("resolved", "nmac", "steps", "los_after", "phase")
CONTINUOUS = ("own_energy_j", "min_sep_connected_m", "connect_time_s")


def held_offsets(sim):
    """Reads only the scenario: a per-scenario offset in [-30, 30] deg held 40 s, then straight."""
    offset = torch.remainder(torch.round(sim.state[:, S.intr_x0]), 61).long() - 30
    return torch.where(sim.flags[:, F.steps] < 40, 45 + offset, torch.full_like(offset, 45))


def compile_peer(out_dir):
    cc = shutil.which("cc")
    if cc is None:
        sys.exit("cpeer_agreement.py: no C compiler (cc) on this machine")
    binary = pathlib.Path(out_dir) / "fe3_peer"
    subprocess.run([cc, "-std=c11", "-O2", "-o", str(binary), str(SOURCE), "-lrt", "-lm"], check=True)
    return str(binary)


def run_peer(binary, fifo_dir, scenarios, policy):
    peer = subprocess.Popen([binary, fifo_dir], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        with RemoteSim(len(scenarios), fifo_dir=fifo_dir, timeout_s=10.0) as sim:
            return rollout.run(sim, scenarios, policy)
    finally:
        peer.wait(timeout=10)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--count", type=int, default=500, help="scenarios per set")
    p.add_argument("--seed", type=int, default=21)
    args = p.parse_args()
    if args.count < 1:
        p.error(f"--count {args.count}: must be >= 1")
    fe3lite.runtime.init("cpu")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        binary = compile_peer(tmp)
        for k, (set_name, params) in enumerate(SETS.items()):
            scen = fe3lite.generate("paper", args.count, seed=args.seed, params=params)
            for pol_name, policy in (("held offsets", held_offsets), ("mvp", baselines.make("mvp"))):
                c = run_peer(binary, f"{tmp}/fifo{k}{pol_name[0]}", scen, policy)
                t = rollout.run(fe3lite.Simulator(args.count), scen, policy)
                row = {"set": set_name, "policy": pol_name, "scenarios": args.count,
                       "resolved_taichi": int(t["resolved"].sum()), "resolved_c": int(c["resolved"].sum())}
                row.update({f"differ_{n}": int((c[n] != t[n]).sum()) for n in DISCRETE})
                row.update({f"max_abs_diff_{n}": float(np.nanmax(np.abs(c[n] - t[n]))) for n in CONTINUOUS})
                rows.append(row)
    head = ("set", "policy", "resolved T / C", *(f"differ {n}" for n in DISCRETE), "max |dE| J")
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for r in rows:
        print(f"| {r['set']} | {r['policy']} | {r['resolved_taichi']} / {r['resolved_c']} | "
              + " | ".join(str(r[f"differ_{n}"]) for n in DISCRETE) + f" | {r['max_abs_diff_own_energy_j']:.1f} |")
    print(json.dumps({"machine": fe3lite.runtime.machine(), "backend": "cpu", "versions": fe3lite.runtime.versions(),
                      "count": args.count, "seed": args.seed, "results": rows}))


if __name__ == "__main__":
    from fe3lite_cli.main import run_script

    sys.exit(run_script(main, "cpeer_agreement.py"))
