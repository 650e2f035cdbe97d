"""One sweep trial, run by Ray Tune: the real trainer in-process, reporting every epoch.

``run_trial(config, ...)`` builds the trial's TrainConfig from the space, trains with
``rl.train.Trainer`` in the trial's own folder (``<sweep>/trials/<trial>/``, the usual run
outputs) and, after every epoch, evaluates the greedy policy on the validation set with
``baselines.evaluate`` and reports the trainer's epoch row plus ``val/*`` (strict success, ΔE_t
ratio against the exhaustive search on the same scenarios) with ``tune.report``. A trial that
finds its folder's ``checkpoints/last.pt`` resumes from it (``--resume`` of a sweep).

``references(space)`` flies the exhaustive search once on the validation and test sets; the
driver computes it and hands it to every trial, so the ΔE_t ratio of all trials shares one
reference. ``test_trial`` evaluates a finished trial's validation-selected checkpoint
(``checkpoints/best.pt``) on the held-out test set.
"""

import math
from pathlib import Path

from .sweep_space import Space

VAL_KEYS = ("deconflicted_pct", "nmac_count", "los_after_count", "truncated_count", "delta_e_mean_kj",
            "delta_e_ratio_to_exhaustive", "paired_with_exhaustive", "decisions_mean")


def trial_name(point: int, seed: int) -> str:
    return f"p{point:03d}-s{seed}"


def validation_set(cfg):
    """The trainer's validation scenarios (cfg.val_*) as an evaluation set flown with cfg.sim."""
    import fe3lite
    from fe3lite.evalsets import EvalSet

    sc = fe3lite.generate("paper", cfg.val_scenarios, seed=cfg.val_seed, params={"side": cfg.val_side})
    return EvalSet("validation", f"paper family, seed {cfg.val_seed}, side {cfg.val_side}", sc, cfg.sim)


def test_set(space: Space, sim_config=None):
    from fe3lite import evalsets

    es = evalsets.get(space.test_set, space.test_count)
    if sim_config is not None:    # the trial's simulator (its actions, observation bounds), the set's look-ahead
        es = evalsets.EvalSet(es.name, es.description, es.scenarios,
                              sim_config.replace(lookahead_s=es.sim_config.lookahead_s))
    return es


def references(space: Space) -> dict:
    """Exhaustive-search runs on the validation and test sets (base config's simulator)."""
    import fe3lite
    from baselines import Exhaustive, evaluate

    base = space.base()
    fe3lite.runtime.init("cpu")
    val = evaluate.run(Exhaustive(), validation_set(base))
    test = evaluate.run(Exhaustive(), test_set(space, base.sim))
    return {"validation": val, "test": test}


ENERGY_WEIGHT_PP = 10.0     # score: strict success (pp) minus this many pp per unit of ΔE_t ratio above 1


def summary(run, reference, prefix: str) -> dict:
    """``<prefix>/*`` metrics of a run against the exhaustive reference on the same scenarios, and
    ``<prefix>/score`` = strict success % - 10 x (ΔE_t / exhaustive - 1): one number for ASHA
    that ranks success first (a 1 pp success gap outweighs 0.1 of energy ratio)."""
    from baselines import evaluate

    s = evaluate.summarize(run, reference)
    out = {f"{prefix}/{k}": float(s[k]) for k in VAL_KEYS}
    ratio = out[f"{prefix}/delta_e_ratio_to_exhaustive"]
    out[f"{prefix}/score"] = out[f"{prefix}/deconflicted_pct"] - (
        ENERGY_WEIGHT_PP * (ratio - 1.0) if math.isfinite(ratio) else 0.0)
    return out


def run_trial(config: dict, *, space: Space, refs: dict, sweep_dir: str):
    """Ray Tune function trainable (see module docstring)."""
    import torch
    from ray import tune

    import fe3lite
    from baselines import evaluate

    from .train import Trainer

    point, seed, params = trial_identity(config, space)
    name = trial_name(point, seed) if point is not None else tune.get_context().get_trial_id()
    cfg = space.config(params, seed, name=name)
    fe3lite.runtime.init("cpu" if cfg.device == "cpu" else "auto", cpu_threads=1)
    torch.set_num_threads(1)
    out = Path(sweep_dir) / "trials" / name
    resume = (out / "checkpoints" / "last.pt").exists()
    val_set = validation_set(cfg)
    reported = []

    def on_epoch(trainer, row):
        with torch.no_grad():
            run = evaluate.run(trainer.greedy(), val_set)
        metrics = {k: float(v) for k, v in row.items() if isinstance(v, (int, float)) and k != "epoch"}
        metrics.update(summary(run, refs["validation"], "val"))
        metrics.update({"epoch": int(row["epoch"]), "point": -1 if point is None else point, "seed": seed})
        reported.append(metrics["epoch"])
        tune.report(metrics)

    trainer = Trainer(cfg, out, resume=resume, progress=False)
    trainer.run(on_epoch=on_epoch)
    if not reported and trainer.history:      # resumed after its last epoch: report where it ended
        on_epoch(trainer, trainer.history[-1])


def trial_identity(config: dict, space: Space):
    """(point, seed, params) of a trial config: a basic-search point, or an Optuna suggestion
    repeated once per seed (``__trial_index__`` from ``tune.search.Repeater``)."""
    if "trial" in config:
        t = config["trial"]
        return t["point"], t["seed"], t["params"]
    params = {p.key: config[p.key] for p in space.params}
    return None, space.seeds[int(config.get("__trial_index__", 0))], params


def test_trial(trial_dir: str, space: Space, reference) -> dict:
    """Held-out test metrics of a trial's validation-selected checkpoint (``test/*``)."""
    import torch

    import fe3lite
    from baselines import evaluate
    from fe3lite.config import SimConfig, from_dict
    from fe3lite.atomic import write_json

    from .policy import load_policy, read_checkpoint

    fe3lite.runtime.init("cpu", cpu_threads=1)
    torch.set_num_threads(1)
    ckpt_dir = Path(trial_dir) / "checkpoints"
    path = ckpt_dir / "best.pt"
    if not path.exists():
        epochs = sorted(ckpt_dir.glob("epoch_*.pt"))
        if not epochs:
            return {}
        path = epochs[-1]
    ck = read_checkpoint(path)
    sim = from_dict(SimConfig, ck["run_config"]["sim"])
    with torch.no_grad():
        run = evaluate.run(load_policy(path), test_set(space, sim))
    out = summary(run, reference, "test")
    out["test/epoch"] = int(ck["progress"]["epoch"])
    write_json(Path(trial_dir) / "test.json", {k: (v if math.isfinite(v) else None) for k, v in out.items()})
    return out
