"""Training runs: resume equality, the train.py entry point, evaluate.py, config errors."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from fe3lite.config import ConfigError, SimConfig
from rl.config import TrainConfig, apply_overrides, preset
from rl.train import Trainer

ROOT = Path(__file__).resolve().parents[1]


def _strip_times(history):
    """History without timings; NaN (a metric of an empty subset) as None, so that it compares equal."""
    nan = lambda v: None if isinstance(v, float) and v != v else v  # noqa: E731
    return [{k: nan(v) for k, v in r.items() if not k.startswith("time/")} for r in history]


def test_resume_gives_the_same_metrics_as_an_uninterrupted_run(tmp_path):
    cfg = preset("tiny", epochs=2, shuffle=True)
    full = Trainer(cfg, tmp_path / "full", progress=False)
    full.run()
    part = Trainer(preset("tiny", epochs=1, shuffle=True), tmp_path / "part", progress=False)
    part.run()
    resumed = Trainer(cfg, tmp_path / "part", resume=True, progress=False)
    assert resumed.epoch == 1
    resumed.run()
    assert _strip_times(resumed.history) == _strip_times(full.history)
    for a, b in zip(full.qnet.parameters(), resumed.qnet.parameters()):
        assert torch.equal(a, b)
    for name in ("metrics.csv", "config.json", "final.json", "figures/fig5_deconflicted.png", "checkpoints/best.pt",
                 "figures/fig9_tracks.png", "checkpoints/last.pt", "checkpoints/epoch_002.pt", "val_tracks.mcap"):
        assert (tmp_path / "part" / name).is_file(), name
    # a finished run refuses to be overwritten, and resume refuses a different config
    with pytest.raises(FileExistsError, match="--resume"):
        Trainer(cfg, tmp_path / "full", progress=False)
    with pytest.raises(ConfigError, match="lr"):
        Trainer(preset("tiny", epochs=2, shuffle=True, lr=0.5), tmp_path / "full", resume=True, progress=False)


def test_train_and_evaluate_scripts_smoke(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "experiments" / "train.py"), "--preset", "tiny", "--name", "smoke",
                        "--out", str(tmp_path), "--no-progress", "--set", "epochs=1", "--set", "learner=torchrl", "--json"],
                       capture_output=True, text=True, timeout=300, env={**_env(), "FE3LITE_ARCH": "cpu"})
    assert r.returncode == 0, r.stderr[-2000:]
    final = json.loads(r.stdout.strip().splitlines()[-1])
    assert final["epochs"] == 1 and 0 <= final["deconflicted_pct"] <= 100
    run = tmp_path / "smoke"
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["learner"] == "torchrl" and cfg["preset"] == "tiny"
    rows = (run / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("epoch,train/deconflicted_pct") and len(rows) == 2
    out = tmp_path / "eval.json"
    r = subprocess.run([sys.executable, str(ROOT / "experiments" / "evaluate.py"), str(run / "checkpoints" / "last.pt"),
                        "--count", "6", "--seed", "3", "--side", "both", "--out", str(out)],
                       capture_output=True, text=True, timeout=300, env=_env())
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(out.read_text())
    assert res["metrics"]["scenarios"] == 6 and len(res["outcomes"]["resolved"]) == 6
    assert "deconflicted_strict_pct" in res["metrics"]
    from mcap.reader import make_reader

    with open(tmp_path / "eval.mcap", "rb") as f:          # the trajectory log, on by default
        topics = {ch.topic for ch in make_reader(f).get_summary().channels.values()}
    assert topics and res["log"].endswith("eval.mcap")
    # a bad checkpoint is refused with a message, not a traceback
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    r = subprocess.run([sys.executable, str(ROOT / "experiments" / "evaluate.py"), str(bad), "--no-log"],
                       capture_output=True, text=True, timeout=120, env=_env())
    assert r.returncode == 2 and "not a readable checkpoint" in r.stderr and "Traceback" not in r.stderr


def _env():
    import os

    return {**os.environ, "FE3LITE_ARCH": "cpu"}


@pytest.mark.parametrize("field, value, message", [
    ("lr", -1e-3, "TrainConfig.lr=-0.001 is invalid: must be a finite number > 0"),
    ("train_scenarios", 0, "TrainConfig.train_scenarios=0 is invalid: must be an int in 1..10,000,000"),
    ("device", "gpu", "TrainConfig.device='gpu' is invalid"),
    ("learner", "fast", "TrainConfig.learner='fast' is invalid"),
    ("eps_end", 1.5, "TrainConfig.eps_end=1.5 is invalid"),
    ("batch_size", 10**6, "TrainConfig.batch_size=1000000 is invalid"),
])
def test_bad_configs_are_refused(field, value, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        preset("tiny", **{field: value})


def test_unknown_preset_and_overrides_are_refused():
    with pytest.raises(ConfigError, match="preset='fastest' is unknown"):
        preset("fastest")
    cfg = preset("quick")
    assert apply_overrides(cfg, ["sim.reward.w_nmac=-3", "epochs=7"]).sim.reward.w_nmac == -3.0
    with pytest.raises(ConfigError, match="has no field 'lrr'"):
        apply_overrides(cfg, ["lrr=1"])
    with pytest.raises(ConfigError, match="expected a number"):
        apply_overrides(cfg, ["lr=fast"])
    with pytest.raises(ConfigError, match="SimConfig.nmac_radius_m=-1.0 is invalid"):
        apply_overrides(cfg, ["sim.nmac_radius_m=-1"])


def test_cuda_device_without_gpu_is_refused(tmp_path):
    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    with pytest.raises(ConfigError, match="device='cuda'"):
        Trainer(preset("tiny", device="cuda"), tmp_path / "x", progress=False)


def test_paper_preset_is_the_memorandum_protocol():
    c = preset("paper")
    assert (c.train_scenarios, c.epochs, c.val_scenarios, c.updates_per_step, c.batch_size) == (150, 50, 100, 100, 256)
    assert (c.eps_init, c.eps_end, c.eps_anneal_transitions, c.replay_size) == (1.0, 0.25, 500_000, 300_000)
    assert (c.lr, c.gamma, c.soft_update_zeta, c.hidden, c.activation) == (1e-5, 0.99, 0.99, (64, 64, 64), "leaky_relu")
    r = c.sim.reward
    assert (r.w_energy, r.w_progress, r.w_late, r.w_extra_energy, r.w_nmac) == (-0.002, 0.001, -0.5, -0.001, 0.0)
    assert (r.energy_unit_j, r.distance_unit_m, c.train_side) == (1000.0, 1.0, "right")
    assert TrainConfig.from_dict(c.to_dict()) == c


def test_training_runs_on_the_process_separated_simulator(tmp_path):
    """remote=True: the same tiny run with the simulator in its own process gives the same metrics."""
    local = Trainer(preset("tiny", epochs=1), tmp_path / "local", progress=False)
    local.run()
    remote = Trainer(preset("tiny", epochs=1, remote=True), tmp_path / "remote", progress=False)
    try:
        remote.run()
    finally:
        for s in (remote.env.sim, remote.val_sim):
            s.close()
    assert _strip_times(remote.history) == _strip_times(local.history)


def test_levers_demonstrations_pretraining_dagger_and_pool_run(tmp_path):
    """A tiny run with every learning lever on: the mixed pool is sliced per epoch, the
    exhaustive search's demonstrations and DAgger labels reach the learner, final.json says so."""

    cfg = preset("tiny", epochs=2, train_mix="mixed", pool_scenarios=20, sim=SimConfig(), demo_scenarios=4,
                 pretrain_updates=5, dagger_states=16)
    t = Trainer(cfg, tmp_path / "levers", progress=False)
    first = t.env.table.clone()
    final = t.run()
    assert t.learner.demos["obs"].shape[0] > 4 * 20            # whole episodes of the 4 demo scenarios
    assert t.learner.labels is not None and 0 < t.learner.labels["obs"].shape[0] <= 2 * 16
    assert not torch.equal(first, t.env.table)                 # epoch 2 flew the next slice of the pool
    assert final["demonstrations"]["labels"] > 0 and final["train_wall_s"] > 0
    with pytest.raises(ConfigError, match="dagger_states"):
        preset("tiny", dagger_states=8)
