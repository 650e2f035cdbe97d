"""Hyper-parameter and sensitivity sweeps of the trainer on Ray Tune.

    uv run python experiments/sweep.py experiments/spaces/smoke.yaml             # local Ray, embedded
    uv run python experiments/sweep.py SPACE.yaml --search optuna                # Optuna suggests points
    uv run python experiments/sweep.py SPACE.yaml --resume                       # continue an interrupted sweep
    uv run python experiments/sweep.py SPACE.yaml --address ray://head:10001     # an existing Ray cluster

SPACE.yaml is documented in ``rl/sweep_space.py`` and docs/sweeps.md. Each trial is one run
of the real trainer (``rl.train.Trainer``, in the trial's own folder) with one point of the
space and one seed; after every epoch it reports the trainer's metrics plus ``val/*``: strict
success and the ΔE_t ratio against the exhaustive search on the validation set. ASHA stops weak
trials early (``scheduler:`` in the space). When the search is over, every trial's
validation-selected checkpoint is flown on the held-out test set (``test:`` in the space).

Writes to ``<out>/<name>/`` (default ``runs/sweeps/<name>/``): ``results.csv`` (one row per
trial), ``points.csv`` and ``summary.md`` (mean and std over seeds per point),
``sensitivity_deconflicted_pct.png`` and ``sensitivity_delta_e_ratio_to_exhaustive.png``,
``sweep.json`` (space, settings, wall times, machine, versions), ``trials/<trial>/`` (each
trial's run folder), ``tune/`` (Ray Tune's experiment state, for ``--resume``).

Local Ray starts inside this process with ``--cpus`` CPUs (default: all), one trial per CPU,
no dashboard. With ``--address`` the trials run on the cluster's workers, which must see
``--out`` on a shared file system.
"""

import argparse
import json
import math
import os
import pickle
import platform
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rl.sweep_space import SpaceError, load  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("space", help="the space file (YAML), see docs/sweeps.md")
    p.add_argument("--out", default="runs/sweeps", help="parent folder of sweeps (default runs/sweeps)")
    p.add_argument("--search", choices=("basic", "optuna"), default="basic",
                   help="basic: every point of the space (grid, one-at-a-time, random draws); "
                        "optuna: Optuna's TPE suggests 'samples' points (default basic)")
    p.add_argument("--resume", action="store_true", help="continue the sweep in <out>/<name>/ (Tuner.restore)")
    p.add_argument("--address", default=None, help="address of an existing Ray cluster (default: local Ray)")
    p.add_argument("--cpus", type=int, default=None, help="CPUs of the local Ray (default: all of this machine)")
    p.add_argument("--no-test", action="store_true", help="skip the held-out test evaluation")
    p.add_argument("--quiet", action="store_true", help="no Tune progress table")
    p.add_argument("--report", action="store_true",
                   help="only rebuild points.csv, summary.md and the figures from the sweep's results.csv")
    args = p.parse_args(argv)
    if args.cpus is not None and args.cpus < 1:
        p.error(f"--cpus={args.cpus} is invalid: must be >= 1")
    if args.cpus is not None and args.address:
        p.error("--cpus applies to local Ray only; the cluster at --address brings its own CPUs")
    return args


def tune_space(space, search: str):
    """(param_space, search_alg, num_samples) of the Tuner."""
    from ray import tune

    if search == "basic":
        return {"trial": tune.grid_search(space.trials())}, None, 1
    from ray.tune.search import Repeater
    from ray.tune.search.optuna import OptunaSearch

    if space.design != "product":
        raise SpaceError(f"{space.path}: design: {space.design} is not supported with --search optuna; use product")
    dists = {}
    for p in space.params:
        if p.kind == "grid":
            raise SpaceError(f"{space.path}: params.{p.key}: grid is not supported with --search optuna; use choice")
        dists[p.key] = {"choice": lambda v: tune.choice(list(v)), "uniform": lambda v: tune.uniform(*v),
                        "loguniform": lambda v: tune.loguniform(*v)}[p.kind](p.values)
    searcher = Repeater(OptunaSearch(seed=space.search_seed), repeat=len(space.seeds))
    return dists, searcher, space.samples * len(space.seeds)


def init_ray(args):
    import logging

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if not args.address:
        # workers run this interpreter (the project's environment) directly: Ray's `uv run`
        # hook would package the working tree and start each worker through uv
        os.environ.setdefault("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    # Ray renices its workers by +15; trials then keep the niceness the sweep was started with
    os.environ.setdefault("RAY_worker_niceness", "0")
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    import ray

    kw = dict(include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False,
              ignore_reinit_error=True)
    if args.address:
        ray.init(address=args.address, **kw)
    else:
        ray.init(num_cpus=args.cpus or os.cpu_count() or 1, **kw)
    return ray


def load_references(space, sweep_dir: Path, resume: bool):
    """Exhaustive-search reference runs, computed once and kept with the sweep."""
    from fe3lite.atomic import atomic_file
    from rl.sweep_trial import references

    path = sweep_dir / "references.pkl"
    if resume and path.exists():
        with open(path, "rb") as f:
            return pickle.load(f)
    refs = references(space)
    with atomic_file(path, "wb") as f:
        pickle.dump(refs, f)
    return refs


def _params_json(path) -> dict:
    try:
        return json.loads((Path(path) / "params.json").read_text())
    except (OSError, TypeError, ValueError):
        return {}


def tune_statuses(space, tune_dir: Path) -> dict:
    """{trial name: Tune status} from the experiment state (TERMINATED, ERROR, RUNNING, PENDING, ...)."""
    from ray.tune import ExperimentAnalysis

    from rl.sweep_trial import trial_identity, trial_name

    out = {}
    for t in ExperimentAnalysis(str(tune_dir)).trials:
        point, seed, _ = trial_identity(t.config or {}, space) if (t.config or {}).get("trial") else (None, 0, {})
        out[trial_name(point, seed) if point is not None else t.trial_id] = t.status
    return out


def row_status(tune_status: str, error: bool, epochs: int, max_epochs: int) -> str:
    """finished, stopped (by ASHA), incomplete (the sweep was interrupted while it ran) or error."""
    if error or tune_status == "ERROR":
        return "error"
    if tune_status != "TERMINATED":
        return "incomplete"
    return "finished" if epochs >= max_epochs else "stopped"


def trial_rows(space, results, max_epochs: int, statuses: dict) -> list:
    from rl.sweep_trial import trial_identity, trial_name

    points = {pt["point"]: pt for pt in space.points()}
    rows, seen = [], {}
    for res in results:
        cfg = res.config or _params_json(res.path)
        if not cfg:               # never started (interrupted before it): nothing to report
            continue
        point, seed, params = trial_identity(cfg, space)
        trial_id = os.path.basename(res.path) if res.path else ""
        if point is None:           # Optuna: one point per distinct suggestion
            key = json.dumps(params, sort_keys=True, default=str)
            point = seen.setdefault(key, len(seen))
            name = trial_id
        else:
            name = trial_name(point, seed)
        m = res.metrics or {}
        epochs = int(m.get("epoch") or 0)
        if not m and not res.error:   # started but reported nothing before the interruption
            continue
        status = row_status(statuses.get(name, "TERMINATED"), bool(res.error), epochs, max_epochs)
        row = {"trial": name, "trial_id": trial_id, "point": point, "seed": seed, "status": status, "epochs": epochs,
               "varied": points[point]["varied"] if point in points and space.design == "one_at_a_time" else "",
               **{f"param:{k}": v for k, v in params.items()}}
        row.update({k: v for k, v in m.items() if k.startswith(("val/", "eval/")) and isinstance(v, (int, float))})
        row["time/trial_s"] = float(m.get("time_total_s") or math.nan)
        row["error"] = str(res.error).strip().splitlines()[-1][:200] if res.error else ""
        rows.append(row)
    return sorted(rows, key=lambda r: (r["point"], r["seed"]))


def test_phase(space, rows, sweep_dir: Path, reference) -> float:
    """Fly every trial's validation-selected checkpoint on the test set, here in the driver
    (a test rollout costs far less than starting a worker for it); kept per trial in
    ``trials/<trial>/test.json``, so a resumed sweep does not fly it again."""
    from rl.sweep_trial import test_trial

    t0 = time.perf_counter()
    for r in rows:
        d = sweep_dir / "trials" / r["trial"]
        done = d / "test.json"
        try:
            if done.exists():
                r.update({k: (math.nan if v is None else v) for k, v in json.loads(done.read_text()).items()})
            elif (d / "checkpoints").exists():
                r.update(test_trial(str(d), space, reference))
        except Exception as e:        # one broken trial must not lose the others' results
            r["error"] = (r["error"] + "; " if r["error"] else "") + f"test: {type(e).__name__}: {e}"[:200]
    return time.perf_counter() - t0


def write_report(space, rows, sweep_dir: Path) -> list:
    from fe3lite.atomic import write_text
    from rl import sweep_report

    summary = sweep_report.point_summary(space, rows)
    sweep_report.write_csv(summary, sweep_dir / "points.csv")
    write_text(sweep_dir / "summary.md", sweep_report.summary_markdown(space, summary))
    return sweep_report.sensitivity_figures(space, rows, sweep_dir)


def report_only(space, sweep_dir: Path) -> int:
    from rl import sweep_report

    path = sweep_dir / "results.csv"
    if not path.exists():
        print(f"error: --report: {path} does not exist (run the sweep first)", file=sys.stderr)
        return 2
    rows = sweep_report.read_csv(space, path)
    if (sweep_dir / "tune").exists():      # statuses as Tune recorded them (e.g. after an interruption)
        statuses = tune_statuses(space, sweep_dir / "tune")
        max_epochs = space.base().epochs
        for r in rows:
            if r["trial"] in statuses and r["status"] != "error":
                r["status"] = row_status(statuses[r["trial"]], False, r["epochs"], max_epochs)
        sweep_report.write_csv(rows, path)
    figures = write_report(space, rows, sweep_dir)
    print(json.dumps({"sweep": str(sweep_dir), "trials": len(rows), "figures": [str(f) for f in figures]}))
    return 0


def main(argv=None):
    args = parse_args(argv)
    try:
        space = load(args.space)
        tune_space(space, args.search)    # refuses Optuna-incompatible spaces before Ray starts
    except SpaceError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    sweep_dir = (Path(args.out) / space.name).resolve()
    tune_dir = sweep_dir / "tune"
    if args.report:
        return report_only(space, sweep_dir)
    if args.resume and not tune_dir.exists():
        print(f"error: --resume: {sweep_dir} holds no sweep to resume", file=sys.stderr)
        return 2
    if not args.resume and tune_dir.exists():
        print(f"error: {sweep_dir} already holds a sweep; use --resume to continue it or change 'name:'",
              file=sys.stderr)
        return 2
    sweep_dir.mkdir(parents=True, exist_ok=True)

    t_start = time.perf_counter()
    ray = init_ray(args)
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler

    import fe3lite
    from fe3lite.atomic import write_json
    from rl import sweep_report
    from rl.sweep_trial import run_trial

    t0 = time.perf_counter()
    refs = load_references(space, sweep_dir, args.resume)
    t_refs = time.perf_counter() - t0
    max_epochs = space.base().epochs
    trainable = tune.with_resources(
        tune.with_parameters(run_trial, space=space, refs=refs, sweep_dir=str(sweep_dir)), {"cpu": 1})
    param_space, search_alg, num_samples = tune_space(space, args.search)
    scheduler = None
    if space.scheduler:
        scheduler = ASHAScheduler(time_attr="epoch", max_t=max_epochs, **space.scheduler["asha"])
    run_config = tune.RunConfig(name="tune", storage_path=str(sweep_dir), verbose=0 if args.quiet else 1,
                                failure_config=tune.FailureConfig(max_failures=0))
    t0 = time.perf_counter()
    if args.resume:
        tuner = tune.Tuner.restore(str(tune_dir), trainable, resume_errored=True,
                                   param_space=param_space if search_alg is None else None)
    else:
        tuner = tune.Tuner(trainable, param_space=param_space, run_config=run_config, tune_config=tune.TuneConfig(
            metric=space.metric, mode=space.mode, scheduler=scheduler, search_alg=search_alg,
            num_samples=num_samples, reuse_actors=True, trial_dirname_creator=lambda t: t.trial_id))
    results = tuner.fit()
    t_fit = time.perf_counter() - t0

    rows = trial_rows(space, results, max_epochs, tune_statuses(space, tune_dir))
    t_test = 0.0 if args.no_test else test_phase(space, rows, sweep_dir, refs["test"])
    sweep_report.write_csv(rows, sweep_dir / "results.csv")
    figures = write_report(space, rows, sweep_dir)
    resources = ray.cluster_resources()
    ray.shutdown()

    counts = {s: sum(r["status"] == s for r in rows) for s in ("finished", "stopped", "incomplete", "error")}
    info = {
        "space": space.path, "name": space.name, "search": args.search, "design": space.design,
        "address": args.address or "local", "cluster_cpus": resources.get("CPU"),
        "trials": len(rows), "points": len({r["point"] for r in rows}), "seeds": list(space.seeds), **counts,
        "max_epochs": max_epochs, "metric": space.metric, "mode": space.mode, "scheduler": space.scheduler,
        "test": {"set": space.test_set, "count": space.test_count, "flown": not args.no_test},
        "base_config": space.base().to_dict(),
        "wall_s": {"references": t_refs, "tune_fit": t_fit, "test": t_test, "total": time.perf_counter() - t_start},
        "machine": {"host": platform.node(), "cpus": os.cpu_count(), "platform": platform.platform()},
        "versions": {**fe3lite.runtime.versions(), "ray": ray.__version__},
        "command": " ".join([os.path.basename(sys.argv[0]) or "sweep.py", *(argv if argv is not None else sys.argv[1:])]),
    }
    write_json(sweep_dir / "sweep.json", info)
    print(json.dumps({"sweep": str(sweep_dir), "trials": len(rows), **counts, "wall_s": round(info["wall_s"]["total"], 1),
                      "results": str(sweep_dir / "results.csv"), "figures": [str(f) for f in figures]}))
    if counts["incomplete"] or any(st != "TERMINATED" and st != "ERROR"
                                   for st in tune_statuses(space, tune_dir).values()):
        print(f"the sweep was interrupted: continue it with --resume", file=sys.stderr)
    return 1 if counts["error"] or counts["incomplete"] else 0


if __name__ == "__main__":
    from fe3lite_cli.main import run_script

    sys.exit(run_script(main, "sweep.py"))
