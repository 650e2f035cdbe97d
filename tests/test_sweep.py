"""experiments/sweep.py: the space schema refuses every bad field with a one-line error, the
points are what the design promises, and a 2-trial tiny sweep on local Ray writes the results
CSV, the per-point summary and the sensitivity plots."""

import csv
import importlib.util
import json
import math
import os

import pytest

from rl import sweep_space
from rl.sweep_space import SpaceError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMOKE = os.path.join(ROOT, "experiments", "spaces", "smoke.yaml")


def _space(tmp_path, text, name="s.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return sweep_space.load(p)


def _error(tmp_path, text):
    with pytest.raises(SpaceError) as e:
        _space(tmp_path, text)
    msg = str(e.value)
    assert "\n" not in msg
    return msg


BASE = "preset: tiny\nparams:\n"


@pytest.mark.parametrize("text, words", [
    ("preset: tiny\nparms: {}\n", ["parms", "unknown key", "params"]),
    ("preset: huge\nparams: {lr: {grid: [0.1]}}\n", ["preset", "huge", "tiny"]),
    (BASE + "  lr: {normal: [0, 1]}\n", ["params.lr", "normal", "loguniform"]),
    (BASE + "  lr: {grid: [0.001, -1.0]}\n", ["params.lr.grid[1]", "TrainConfig.lr"]),
    (BASE + "  sim.reward.w_nmc: {grid: [0.0, -1.0]}\n", ["sim.reward.w_nmc", "RewardConfig", "w_nmac"]),
    (BASE + "  lr: {loguniform: [0.0, 0.1]}\n", ["params.lr.loguniform", "> 0"]),
    (BASE + "  lr: {uniform: [0.1, 0.01]}\n", ["params.lr.uniform", "low"]),
    (BASE + "  updates_per_step: {uniform: [1, 8]}\n", ["updates_per_step"]),
    (BASE + "  seed: {grid: [0, 1]}\n", ["params.seed", "seeds"]),
    (BASE + "  sim.obs_bounds: {grid: [{rel_q: [-1, 1]}]}\n", ["obs_bounds", "rel_q", "observation column"]),
    ("preset: tiny\ndesign: one_at_a_time\nparams: {lr: {uniform: [0.001, 0.01]}}\n", ["one_at_a_time", "grid"]),
    ("preset: tiny\nseeds: [0, 0]\nparams: {lr: {grid: [0.01]}}\n", ["seeds", "repeats"]),
    ("preset: tiny\nset: {epochs: 0}\nparams: {lr: {grid: [0.01]}}\n", ["set", "epochs"]),
    ("preset: tiny\nmetric: accuracy\nparams: {lr: {grid: [0.01]}}\n", ["metric", "val/"]),
    ("preset: tiny\nscheduler: {asha: {grace_period: 9}}\nparams: {lr: {grid: [0.01]}}\n", ["grace_period", "1..epochs (2)"]),
    ("preset: tiny\ntest: {set: paper_validation}\nparams: {lr: {grid: [0.01]}}\n", ["test.set", "validation"]),
    ("preset: tiny\nparams: {lr: [0.1, 0.2]}\n", ["params.lr", "one distribution"]),
    ("preset: tiny\nparams: {lr: {grid: [0.1}\n", ["not valid YAML", "line"]),
    ("- 1\n- 2\n", ["mapping"]),
])
def test_bad_space_is_one_line_error_naming_the_field(tmp_path, text, words):
    msg = _error(tmp_path, text)
    assert msg.startswith(str(tmp_path / "s.yaml"))
    for w in words:
        assert w in msg, (w, msg)


def test_one_at_a_time_moves_one_parameter_from_the_base(tmp_path):
    sp = _space(tmp_path, "preset: tiny\ndesign: one_at_a_time\nseeds: [0, 1]\nparams:\n"
                          "  gamma: {grid: [0.9, 0.99]}\n  sim.offset_step_deg: {grid: [1, 3, 5]}\n")
    pts = sp.points()
    base = {"gamma": 0.99, "sim.offset_step_deg": 1}
    assert pts[0]["params"] == base and pts[0]["varied"] is None
    moved = [(p["varied"], p["params"]) for p in pts[1:]]
    assert moved == [("gamma", {**base, "gamma": 0.9}), ("sim.offset_step_deg", {**base, "sim.offset_step_deg": 3}),
                     ("sim.offset_step_deg", {**base, "sim.offset_step_deg": 5})]
    assert len(sp.trials()) == 2 * len(pts)
    cfg = sp.config(pts[3]["params"], seed=1, name="x")
    assert (cfg.sim.offset_step_deg, cfg.sim.n_actions, cfg.seed, cfg.preset) == (5, 19, 1, "tiny")


def test_product_design_crosses_grid_with_shared_random_draws(tmp_path):
    sp = _space(tmp_path, "preset: tiny\nsamples: 3\nsearch_seed: 7\nparams:\n  gamma: {grid: [0.9, 0.99]}\n"
                          "  lr: {loguniform: [1.0e-4, 1.0e-2]}\n")
    pts = sp.points()
    assert len(pts) == 6
    lrs = [p["params"]["lr"] for p in pts]
    assert lrs[0] == lrs[1] and lrs[2] == lrs[3] and len(set(lrs)) == 3     # both gammas see each draw
    assert all(1e-4 <= v <= 1e-2 for v in lrs)
    assert lrs == [p["params"]["lr"] for p in sweep_space.load(tmp_path / "s.yaml").points()]   # reproducible


def test_obs_bounds_and_structured_values_reach_the_config(tmp_path):
    sp = _space(tmp_path, "preset: tiny\nparams:\n  sim.obs_bounds: {grid: [{}, {rel_y: [-6000, 6000]}]}\n")
    cfg = sp.config(sp.points()[1]["params"], seed=0)
    bounds = dict(zip([c.name for c in __import__("fe3lite").OBS.columns], cfg.sim.observation_bounds()))
    assert bounds["rel_y"] == (-6000.0, 6000.0) and bounds["rel_x"] == (-4200.0, 4200.0)


def _sweep_module():
    spec = importlib.util.spec_from_file_location("sweep", os.path.join(ROOT, "experiments", "sweep.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_optuna_refuses_grid_before_starting_ray(tmp_path, capsys):
    assert _sweep_module().main([SMOKE, "--out", str(tmp_path), "--search", "optuna"]) == 2
    err = capsys.readouterr().err
    assert "grid is not supported with --search optuna" in err and "params.lr" in err
    assert not (tmp_path / "smoke").exists()


def test_tiny_sweep_on_local_ray(tmp_path, capsys):
    sweep = _sweep_module()
    rc = sweep.main([SMOKE, "--out", str(tmp_path), "--cpus", "2", "--quiet"])
    out = tmp_path / "smoke"
    assert rc == 0, capsys.readouterr()
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert [(r["point"], r["seed"], r["param:lr"]) for r in rows] == [("0", "0", "0.001"), ("1", "0", "0.003")]
    for r in rows:
        assert r["status"] in ("finished", "stopped") and r["error"] == ""
        assert 1 <= int(r["epochs"]) <= 2
        assert 0 <= float(r["val/deconflicted_pct"]) <= 100 and 0 <= float(r["test/deconflicted_pct"]) <= 100
        assert float(r["test/paired_with_exhaustive"]) <= 20
        ratio = float(r["test/delta_e_ratio_to_exhaustive"]) if r["test/delta_e_ratio_to_exhaustive"] else math.nan
        assert math.isnan(ratio) or ratio > 0.5      # ΔE_t against the exhaustive search, same scenarios
        # the trial is a real training run in its own folder
        trial = out / "trials" / r["trial"]
        assert len(list(csv.DictReader(open(trial / "metrics.csv")))) == int(r["epochs"])
        assert json.loads((trial / "test.json").read_text())["test/epoch"] >= 1
    assert any(r["status"] == "finished" for r in rows)      # ASHA keeps the better one to the end
    points = list(csv.DictReader(open(out / "points.csv")))
    assert len(points) == 2 and all(p["seeds"] == "1" for p in points)
    assert "| point | `lr` |" in (out / "summary.md").read_text()
    for name in ("sensitivity_deconflicted_pct.png", "sensitivity_delta_e_ratio_to_exhaustive.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    info = json.loads((out / "sweep.json").read_text())
    assert (info["trials"], info["error"], info["address"], info["cluster_cpus"]) == (2, 0, "local", 2.0)
    # the report can be rebuilt from results.csv alone
    (out / "summary.md").unlink()
    assert sweep.main([SMOKE, "--out", str(tmp_path), "--report"]) == 0
    assert "| point | `lr` |" in (out / "summary.md").read_text()
    # a second run does not overwrite the sweep; --resume is the way to continue it
    assert sweep.main([SMOKE, "--out", str(tmp_path), "--quiet"]) == 2
    assert "already holds a sweep" in capsys.readouterr().err
