"""The shipped model: models/default.json describes models/default.pt, the checkpoint loads as
a resolver and through experiments/evaluate.py, and its training seeds are disjoint from every
evaluation seed."""

import json
import subprocess
import sys
from pathlib import Path

import torch

import baselines
import fe3lite
from fe3lite import evalsets, rollout
from rl.policy import read_checkpoint

ROOT = Path(__file__).resolve().parents[1]
CARD = ROOT / "models" / "default.json"
MODEL = ROOT / "models" / "default.pt"


def test_model_card_describes_the_checkpoint():
    card = json.loads(CARD.read_text())
    assert card["format"] == "fe3lite.model_card" and card["model"] == "default.pt"
    for key in ("preset", "config", "seeds", "training_wall_s", "metrics", "measured_on", "command"):
        assert key in card, key
    ck = read_checkpoint(MODEL)
    assert json.loads(json.dumps(ck["run_config"])) == card["config"]            # the same, as JSON
    assert card["preset"] == card["config"]["preset"] == "default"
    assert card["training_wall_s"] > 0
    for name in (*evalsets.NAMES, "unseen_paper", "unseen_mixed"):
        m = card["metrics"][name]
        assert 0 <= m["ddqn"]["deconflicted_pct"] <= 100 and "exhaustive" in m and "mvp" in m
    seeds = card["seeds"]
    trained = {seeds["train_seed"], seeds["val_seed"], *seeds.get("train_pool_seeds", [])}
    assert not trained & set(seeds["evaluation"].values())
    assert not trained & set(evalsets.RESERVED_SEEDS)


def test_model_loads_as_a_resolver_and_resolves():
    resolver = baselines.make("ddqn", checkpoint=str(MODEL))
    sim = fe3lite.Simulator(4, resolver.sim_config_for(fe3lite.SimConfig()))
    out = rollout.run(sim, evalsets.paper_validation(4).scenarios, resolver)
    assert out["resolved"].sum() >= 3 and isinstance(resolver(sim), torch.Tensor)


def test_model_runs_through_evaluate_py(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "experiments" / "evaluate.py"), str(MODEL), "--count", "3",
                        "--out", str(tmp_path / "eval.json")], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
