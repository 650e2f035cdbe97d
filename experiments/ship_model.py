"""Ship a trained policy: copy its checkpoint to models/default.pt and write the model card
models/default.json (preset, config, seeds, training wall time, metrics).

    uv run python experiments/ship_model.py runs/default-seed0 runs/default-seed1 ... \
        [--compare runs/compare/compare.json]     # reuse the comparison of these checkpoints

Among the given runs, the one shipped is chosen by its own validation (``final.json``: the
best epoch's strict deconfliction, then its mean dE_t, on the run's validation seed), never
by an evaluation set. Its ``checkpoints/best.pt`` (or ``last.pt`` without one) is then
measured, next to MVP and the exhaustive search, on the evaluation sets
(``fe3lite.evalsets``) and on two sets no run was trained, validated or tuned on:

| name | count | seed | scenarios |
|---|---|---|---|
| ``unseen_paper`` | 1,000 | 5001 | paper family, both sides |
| ``unseen_mixed`` | 1,000 | 5002 | both sides, crossing-time offset U[-7, 7] s, airspeeds U[12, 20] m/s and wind U[0, 10] m/s at once |
"""

import argparse
import dataclasses
import json
import math
import os
import shutil
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

import baselines  # noqa: E402
import fe3lite  # noqa: E402
from baselines import evaluate  # noqa: E402
from fe3lite import atomic, evalsets, runtime  # noqa: E402
from fe3lite.config import SimConfig  # noqa: E402

UNSEEN = {
    "unseen_paper": (5001, {"side": "both"}, "paper family, both sides"),
    "unseen_mixed": (5002, {"side": "both", "crossing_time_offset_s": [-7.0, 7.0], "own_speed_m_s": [12.0, 20.0],
                            "intruder_speed_m_s": [12.0, 20.0], "wind_speed_m_s": [0.0, 10.0]},
                     "offset U[-7, 7] s, airspeeds U[12, 20] m/s, wind U[0, 10] m/s at once"),
}
METRICS = ("deconflicted_pct", "nmac_count", "los_after_count", "delta_e_mean_kj", "delta_e_ratio_to_exhaustive",
           "delta_e_ratio_to_optimal", "decisions_mean", "wall_s")


def unseen_set(name, count=None):
    seed, params, desc = UNSEEN[name]
    n = count or 1000
    return evalsets.EvalSet(name, desc, fe3lite.generate("paper", n, seed=seed, params=params), SimConfig())


def _clean(x):
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def pick(runs):
    """The run with the best own validation: (strict %, -dE_t) of its best epoch."""
    scored = []
    for r in runs:
        with open(os.path.join(r, "final.json")) as f:
            final = json.load(f)
        best = final.get("best") or {}
        strict = best.get("eval/deconflicted_strict_pct", final.get("deconflicted_strict_pct")) or 0.0
        energy = best.get("eval/extra_energy_mean_kj", final.get("extra_energy_mean_kj"))
        scored.append(((strict, -(energy if energy is not None else math.inf)), r, final))
    scored.sort(key=lambda t: t[0], reverse=True)
    return scored[0][1], scored[0][2]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="run directories (runs/<name>) of the same preset, one per seed")
    p.add_argument("--models", default="models", help="output folder (default models)")
    p.add_argument("--count", type=int, default=None, help="override every set's size (smoke runs)")
    p.add_argument("--sets", nargs="+", default=[*evalsets.NAMES, *UNSEEN], help="sets to measure")
    p.add_argument("--reuse-card", default=None, help="an earlier model card of the same checkpoint: its metrics "
                   "are kept for the sets it covers")
    p.add_argument("--compare", default=None, help="a compare.json whose --ddqn list holds the shipped checkpoint: "
                   "its results are copied for the sets it covers instead of measured again")
    args = p.parse_args(argv)
    for r in args.runs:
        if not os.path.isfile(os.path.join(r, "final.json")):
            p.error(f"{r}: no final.json (not a finished run)")
    torch.set_num_threads(1)
    rt = runtime.init()
    run, final = pick(args.runs)
    ck = os.path.join(run, "checkpoints", "best.pt")
    if not os.path.isfile(ck):
        ck = os.path.join(run, "checkpoints", "last.pt")
    with open(os.path.join(run, "config.json")) as f:
        config = json.load(f)
    os.makedirs(args.models, exist_ok=True)
    model = os.path.join(args.models, "default.pt")
    with atomic.atomic_path(model, suffix=".pt") as tmp:
        shutil.copyfile(ck, tmp)
    seen = {"train_seed": config["train_seed"], "train_mix": config["train_mix"], "val_seed": config["val_seed"]}
    if config.get("train_mix") in ("mixed", "mixed-late"):
        from rl.pools import part_seeds

        seen["train_pool_seeds"] = part_seeds(config["train_seed"], config["train_mix"])
    metrics = {}
    t0 = time.perf_counter()
    if args.compare:
        with open(args.compare) as f:
            cmp = json.load(f)
        for name, block in cmp["sets"].items():
            seeds = [os.path.realpath(x) for x in block["ddqn_seeds"]]
            if os.path.realpath(ck) not in seeds:
                p.error(f"--compare: {ck} is not among its DDQN checkpoints")
            i = seeds.index(os.path.realpath(ck))
            metrics[name] = {"evalset": block["evalset"], "source": args.compare,
                             "ddqn": {m: block["ddqn_per_seed"][i].get(m) for m in METRICS}}
            for spec in ("exhaustive", "mvp", "optimal"):
                if spec in block["summary"]:
                    metrics[name][spec] = {m: block["summary"][spec].get(m) for m in METRICS}
    if args.reuse_card:                 # sets measured by an earlier call for the same checkpoint
        with open(args.reuse_card) as f:
            prev = json.load(f)
        if prev.get("source_run") != os.path.basename(os.path.normpath(run)) or prev.get("checkpoint") != \
                os.path.basename(ck):
            p.error(f"--reuse-card: {args.reuse_card} describes another checkpoint")
        for name, m in prev["metrics"].items():
            metrics.setdefault(name, {**m, "source": args.reuse_card})
    for name in args.sets:
        if name in metrics:
            continue
        es = unseen_set(name, args.count) if name in UNSEEN else evalsets.get(name, args.count)
        runs = {spec: evaluate.run(baselines.make(spec), es, device=rt.device) for spec in ("exhaustive", "mvp")}
        res = baselines.make("ddqn", checkpoint=model, device=rt.device)     # flown as it was trained
        es_ddqn = dataclasses.replace(es, sim_config=res.sim_config_for(es.sim_config))
        runs["ddqn"] = evaluate.run(res, es_ddqn, device=rt.device)
        metrics[name] = {"evalset": es.describe(),
                         **{k: {m: evaluate.summarize(v, runs["exhaustive"]).get(m) for m in METRICS}
                            for k, v in runs.items()}}
        d = metrics[name]["ddqn"]
        print(f"{name:17s} ddqn {d['deconflicted_pct']:6.2f} % NMAC {d['nmac_count']} "
              f"dE/exh {d['delta_e_ratio_to_exhaustive']:.3f}", file=sys.stderr, flush=True)
    card = {
        "format": "fe3lite.model_card", "version": 1, "model": "default.pt", "preset": config["preset"],
        "source_run": os.path.basename(os.path.normpath(run)), "checkpoint": os.path.basename(ck),
        "seeds": {"torch": config["seed"], **seen, "evaluation": {n: m["evalset"]["seed"] for n, m in metrics.items()}},
        "candidates": [os.path.basename(os.path.normpath(r)) for r in args.runs],
        "training_wall_s": final.get("train_wall_s"), "best_epoch": final.get("best_epoch"),
        "validation": final.get("best"), "config": config, "metrics": metrics,
        "measured_on": {"machine": runtime.machine(), "backend": rt.backend, "versions": runtime.versions(),
                        "wall_s": time.perf_counter() - t0},
        "command": "experiments/ship_model.py " + " ".join(sys.argv[1:] if argv is None else argv),
    }
    atomic.write_json(os.path.join(args.models, "default.json"), _clean(card))
    print(json.dumps({"shipped": run, "checkpoint": ck}))
    return card


if __name__ == "__main__":
    main()
