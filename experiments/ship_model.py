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
from fe3lite import atomic, cli, evalsets, runtime  # noqa: E402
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


def _read_dict(path, what):
    """A JSON object from ``path``; ValueError naming the file and what it should be."""
    try:
        with open(path) as f:
            obj = json.load(f)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable {what} ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: not a {what} (a JSON object), got a JSON {type(obj).__name__}")
    return obj


def pick(runs):
    """The run with the best own validation: (strict %, -dE_t) of its best epoch."""
    scored = []
    for r in runs:
        final = _read_dict(os.path.join(r, "final.json"), "final.json of a training run")
        best = final.get("best") or {}
        if not isinstance(best, dict):
            raise ValueError(f"{os.path.join(r, 'final.json')}: 'best' must be an object of metrics")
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
    # everything is checked before any work: the shipped model is replaced only at the end,
    # together with its card, once every set has been measured
    for r in args.runs:
        for name in ("final.json", "config.json"):
            if not os.path.isfile(os.path.join(r, name)):
                p.error(f"{r}: no {name} (not a finished training run)")
    known = [*evalsets.NAMES, *UNSEEN]
    for name in args.sets:
        if name not in known:
            p.error(f"--sets: {name!r} is unknown; available: {', '.join(known)}")
    if args.count is not None and args.count < 1:
        p.error(f"--count={args.count} is invalid: must be >= 1")
    try:
        run, final = pick(args.runs)
        config = _read_dict(os.path.join(run, "config.json"), "config.json of a training run")
        cmp = _read_dict(args.compare, "compare.json") if args.compare else None
        prev = _read_dict(args.reuse_card, "model card") if args.reuse_card else None
    except ValueError as e:
        p.error(str(e))
    ck = os.path.join(run, "checkpoints", "best.pt")
    if not os.path.isfile(ck):
        ck = os.path.join(run, "checkpoints", "last.pt")
    if not os.path.isfile(ck):
        p.error(f"{run}: no checkpoints/best.pt or checkpoints/last.pt")
    missing = [k for k in ("preset", "seed", "train_seed", "train_mix", "val_seed") if k not in config]
    if missing:
        p.error(f"{os.path.join(run, 'config.json')}: lacks {missing} (not a training run's config)")
    try:
        cli.output_dir(args.models, "--models")
        cli.output_file(os.path.join(args.models, "default.pt"), "--models")
    except cli.OutputError as e:
        p.error(str(e))
    torch.set_num_threads(1)
    rt = runtime.init()
    model = ck                          # measured from the run's checkpoint; copied to --models at the end
    seen = {"train_seed": config["train_seed"], "train_mix": config["train_mix"], "val_seed": config["val_seed"]}
    if config.get("train_mix") in ("mixed", "mixed-late"):
        from rl.pools import part_seeds

        seen["train_pool_seeds"] = part_seeds(config["train_seed"], config["train_mix"])
    metrics = {}
    t0 = time.perf_counter()
    if cmp is not None:
        if not isinstance(cmp.get("sets"), dict):
            p.error(f"--compare: {args.compare} is not a compare.py result (no 'sets')")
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
    if prev is not None:                # sets measured by an earlier call for the same checkpoint
        if prev.get("source_run") != os.path.basename(os.path.normpath(run)) or prev.get("checkpoint") != \
                os.path.basename(ck):
            p.error(f"--reuse-card: {args.reuse_card} describes another checkpoint")
        if not isinstance(prev.get("metrics"), dict):
            p.error(f"--reuse-card: {args.reuse_card} has no 'metrics' object (not a model card)")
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
    with atomic.atomic_path(os.path.join(args.models, "default.pt"), suffix=".pt") as tmp:
        shutil.copyfile(ck, tmp)
    atomic.write_json(os.path.join(args.models, "default.json"), _clean(card))
    print(json.dumps({"shipped": run, "checkpoint": ck}))
    return card


if __name__ == "__main__":
    from fe3lite_cli.main import run_script

    sys.exit(run_script(main, "ship_model.py"))
