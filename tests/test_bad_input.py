"""Bad input to the entry points and their files: each ends in one line naming the thing
(exit status 2 from the scripts), never a traceback or a silently wrong number, and results
with nothing to report (NaN metrics) are still written.

The scripts are called in-process through their ``main(argv)`` (same code path as the
command line, minus the interpreter start-up); one subprocess run checks the wiring.
"""

import importlib.util
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import fe3lite
from fe3lite import atomic
from fe3lite.params import MAX_ACTIONS
from fe3lite.config import ConfigError
from fe3lite.scenarios import ScenarioError, ScenarioSet
from rl.config import preset
from rl.policy import CheckpointError, build_qnet, load_qnet, read_checkpoint, save_checkpoint

ROOT = Path(__file__).resolve().parents[1]
NET = {"obs_dim": 10, "n_actions": 91, "hidden": [8], "activation": "leaky_relu"}


def _script(name):
    spec = importlib.util.spec_from_file_location(f"script_{name}", ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def evaluate_py():
    return _script("evaluate")


@pytest.fixture(scope="module")
def train_py():
    return _script("train")


def _one_line_error(capsys, prog, *needles):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"{prog}: error: "), err
    for n in needles:
        assert n in err[0], (n, err[0])
    return err[0]


def _straight_checkpoint(path, n_actions=91, run_config=None, nan=False):
    """A network that always picks the centre action (fly the route): nothing ever resolves."""
    q = build_qnet(10, n_actions, (8,))
    with torch.no_grad():
        for p in q.parameters():
            p.zero_()
        q[-1].bias[n_actions // 2] = 1.0
        if nan:
            q[0].weight[0, 0] = float("nan")
    extra = {} if run_config is None else {"run_config": run_config}
    save_checkpoint(path, q, {**NET, "n_actions": n_actions}, **extra)
    return str(path)


# ------------------------------------------------------------------ results with NaN ---
def test_non_finite_values_are_written_as_null():
    assert atomic.json_safe({"a": float("nan"), "b": [1.0, float("inf")], "c": torch.tensor(2.5).numpy()[()]}) == \
        {"a": None, "b": [1.0, None], "c": 2.5}


def test_an_evaluation_where_nothing_resolves_still_writes_eval_json(evaluate_py, tmp_path, capsys):
    ck = _straight_checkpoint(tmp_path / "straight.pt")
    out = tmp_path / "eval.json"
    rc = evaluate_py.main([ck, "--count", "4", "--seed", "3", "--out", str(out), "--no-log"])
    assert rc == 0, capsys.readouterr().err
    m = json.loads(out.read_text())["metrics"]
    assert m["deconflicted_pct"] == 0.0 and m["connected"] == 4
    assert m["tc_at_resolution_min_s"] is None and m["min_sep_after_m"] is None      # no resolution: null


# ------------------------------------------------------------------ checkpoints ---
@pytest.mark.parametrize("net, message", [
    ({**NET, "obs_dim": 12}, "net obs_dim=12 is invalid: with obs_ownship=False the simulator's observation has 10 "),
    ({**NET, "obs_dim": 18 + 8 * 63}, "net obs_dim=522 is invalid: "),
    ({k: v for k, v in NET.items() if k != "activation"}, "net metadata lacks ['activation']"),
    ("leaky_relu", "field 'net' must be a dict"),
    ({**NET, "hidden": "64"}, "net hidden='64' is invalid"),
    ({**NET, "n_actions": 0}, f"net n_actions=0 is invalid: must be an int in 1..{MAX_ACTIONS}"),
    ({**NET, "activation": "gelu"}, "net activation='gelu' is invalid"),
])
def test_bad_net_metadata_is_refused_by_name(tmp_path, net, message):
    p = tmp_path / "bad.pt"
    torch.save({"format": "fe3lite.ddqn", "version": 1, "net": net, "qnet": build_qnet(10, 91, (8,)).state_dict()}, p)
    with pytest.raises(CheckpointError, match=f"{p}: " + message.replace("[", r"\[").replace("(", r"\(")):
        read_checkpoint(p)


def test_weights_that_are_not_a_state_dict_or_do_not_fit_are_refused(tmp_path):
    p = tmp_path / "bad.pt"
    torch.save({"format": "fe3lite.ddqn", "version": 1, "net": NET, "qnet": "weights"}, p)
    with pytest.raises(CheckpointError, match="field 'qnet' must be a state dict"):
        read_checkpoint(p)
    torch.save({"format": "fe3lite.ddqn", "version": 1, "net": {**NET, "hidden": [16]},
                "qnet": build_qnet(10, 91, (8,)).state_dict()}, p)
    with pytest.raises(CheckpointError, match="weights do not match the network it declares"):
        load_qnet(p)


def test_nan_weights_are_refused(evaluate_py, tmp_path, capsys):
    ck = _straight_checkpoint(tmp_path / "nan.pt", nan=True)
    with pytest.raises(CheckpointError, match=r"weight 0.weight holds NaN or inf"):
        load_qnet(ck)
    assert evaluate_py.main([ck, "--count", "2", "--no-log", "--out", str(tmp_path / "e.json")]) == 2
    _one_line_error(capsys, "fe3lite evaluate", "holds NaN or inf")
    assert not (tmp_path / "e.json").exists()


def test_a_truncated_checkpoint_is_refused(tmp_path):
    ck = Path(_straight_checkpoint(tmp_path / "ok.pt"))
    data = ck.read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[:len(data) // 2])
    with pytest.raises(CheckpointError, match="cut.pt: not a readable checkpoint"):
        read_checkpoint(tmp_path / "cut.pt")


def test_resuming_from_a_weights_only_checkpoint_is_refused(train_py, tmp_path, capsys):
    cfg = preset("tiny", name="r")
    _straight_checkpoint(tmp_path / "r" / "checkpoints" / "last.pt", run_config=cfg.to_dict())
    rc = train_py.main(["--preset", "tiny", "--name", "r", "--out", str(tmp_path), "--resume", "--no-progress"])
    assert rc == 2
    _one_line_error(capsys, "fe3lite train", "last.pt: cannot resume from it: it lacks ['progress', 'learner'")


# ------------------------------------------------------------------ action table ---
def test_a_checkpoint_with_another_action_table_flies_with_its_own(tmp_path):
    import baselines

    sim_cfg = fe3lite.SimConfig(max_offset_deg=30)
    ck = _straight_checkpoint(tmp_path / "a61.pt", n_actions=61,
                              run_config={"sim": fe3lite.config.to_dict(sim_cfg)})
    res = baselines.make("ddqn", checkpoint=ck)
    cfg = res.sim_config_for(fe3lite.SimConfig(lookahead_s=90.0))
    assert cfg.n_actions == 61 and cfg.max_offset_deg == 30 and cfg.lookahead_s == 90.0   # the set's physics kept
    sim = fe3lite.Simulator(2)                                      # 91 actions: its indices would mean other offsets
    sim.reset(fe3lite.generate("paper", 2, seed=1))
    with pytest.raises(ValueError, match="the network has 61 actions, the simulator 91"):
        res(sim)
    bare = baselines.make("ddqn", checkpoint=_straight_checkpoint(tmp_path / "b61.pt", n_actions=61))
    with pytest.raises(CheckpointError, match="the network has 61 actions but the simulator flies 91"):
        bare.sim_config_for(fe3lite.SimConfig())


def test_compare_refuses_bad_checkpoints_and_settings_before_any_work(tmp_path, capsys):
    from fe3lite import cli

    compare = _script("compare")
    base = ["--sets", "paper_validation", "--count", "3", "--resolvers", "none", "--no-plots"]
    cut = tmp_path / "cut.pt"
    cut.write_bytes(Path(_straight_checkpoint(tmp_path / "ok.pt")).read_bytes()[:300])
    assert cli.run(compare.main, "compare.py", (CheckpointError,), [*base, "--out", str(tmp_path / "c1"),
                                                                     "--ddqn", str(cut)]) == 2
    _one_line_error(capsys, "compare.py", "cut.pt: not a readable checkpoint")
    assert not (tmp_path / "c1" / "compare.json").exists()
    bare = _straight_checkpoint(tmp_path / "b61.pt", n_actions=61)
    assert cli.run(compare.main, "compare.py", (CheckpointError,), [*base, "--out", str(tmp_path / "c2"),
                                                                     "--ddqn", bare]) == 2
    _one_line_error(capsys, "compare.py", "the network has 61 actions but the simulator flies 91")
    with pytest.raises(SystemExit) as e:
        compare.parse_args(["--resolvers", "mvp:margin=-1", "--out", str(tmp_path / "c3")])
    assert e.value.code == 2 and "MVPConfig.margin=-1.0 is invalid" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        compare.parse_args(["--out", str(cut)])
    assert f"--out {cut}: exists and is not a directory" in capsys.readouterr().err


def test_compare_runs_a_checkpoint_with_its_own_action_table(tmp_path):
    compare = _script("compare")
    ck = _straight_checkpoint(tmp_path / "a61.pt", n_actions=61,
                              run_config={"sim": fe3lite.config.to_dict(fe3lite.SimConfig(max_offset_deg=30))})
    res = compare.main(["--sets", "paper_validation", "--count", "3", "--resolvers", "none", "--no-plots",
                        "--out", str(tmp_path / "c"), "--ddqn", ck])
    assert res["resolvers"]["ddqn[0]"]["n_actions"] == 61
    s = res["sets"]["paper_validation"]["summary"]
    # both fly the route: the same outcome, whatever the table size
    assert s["ddqn"]["deconflicted_pct"]["mean"] == s["none"]["deconflicted_pct"] == 0.0


# ------------------------------------------------------------------ paths and flags ---
@pytest.mark.parametrize("name", ["../x", "/abs/run", "a/../../b"])
def test_run_names_outside_the_runs_folder_are_refused(train_py, tmp_path, capsys, name):
    with pytest.raises(ConfigError, match=r"TrainConfig.name=.* is invalid: must be a relative path"):
        preset("tiny", name=name)
    assert train_py.main(["--preset", "tiny", "--name", name, "--out", str(tmp_path / "runs")]) == 2
    _one_line_error(capsys, "fe3lite train", "TrainConfig.name=")
    assert not (tmp_path / "x").exists() and sorted(os.listdir(tmp_path)) == []


def test_an_unusable_out_is_refused_before_any_work(train_py, evaluate_py, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert train_py.main(["--preset", "tiny", "--out", str(f), "--no-progress"]) == 2
    _one_line_error(capsys, "fe3lite train", f"--out {f}/tiny-seed0: cannot write there")
    assert train_py.main(["--preset", "tiny", "--out", str(tmp_path), "--name", "file", "--no-progress"]) == 2
    _one_line_error(capsys, "fe3lite train", f"--out {f}: exists and is not a directory")
    ck = _straight_checkpoint(tmp_path / "s.pt")
    assert evaluate_py.main([ck, "--count", "2", "--out", str(f / "eval.json")]) == 2
    _one_line_error(capsys, "fe3lite evaluate", "exists and is not a directory")
    assert evaluate_py.main([ck, "--count", "2", "--out", str(tmp_path)]) == 2
    _one_line_error(capsys, "fe3lite evaluate", f"--out {tmp_path}: is a directory")
    assert evaluate_py.main([ck, "--count", "2", "--out", str(tmp_path / "e.json"), "--log", str(f / "x.mcap")]) == 2
    _one_line_error(capsys, "fe3lite evaluate", "--log ")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_out_is_refused(train_py, tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        assert train_py.main(["--preset", "tiny", "--out", str(ro), "--no-progress"]) == 2
        _one_line_error(capsys, "fe3lite train", "cannot write there")
    finally:
        ro.chmod(0o700)


@pytest.mark.parametrize("flags, message", [
    (["--count", "0"], "--count=0 is invalid: must be >= 1"),
    (["--log-max-scenarios", "-1"], "--log-max-scenarios=-1 is invalid: must be >= 0"),
    (["--batch", "0"], "--batch=0 is invalid: must be >= 1"),
])
def test_evaluate_flags_out_of_range_are_refused(evaluate_py, tmp_path, capsys, flags, message):
    ck = _straight_checkpoint(tmp_path / "s.pt")
    assert evaluate_py.main([ck, *flags, "--out", str(tmp_path / "e.json")]) == 2
    _one_line_error(capsys, "fe3lite evaluate", message)


def test_viewer_png_to_an_unusable_path_is_refused(tmp_path, capsys):
    from viewer.__main__ import main

    f = tmp_path / "file"
    f.write_text("x")
    for out, message in ((tmp_path, "is a directory"), (tmp_path / "missing" / "a.png", "does not exist"),
                         (f / "a.png", "does not exist")):
        assert main([str(tmp_path / "any.mcap"), "--png", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"viewer: error: --png {out}: ") and message in err[0]


def test_viewer_refuses_a_port_that_is_taken(tmp_path, tmp_path_factory, capsys):
    from tracklog_helpers import short_log
    from viewer.__main__ import main

    path = short_log(tmp_path_factory)[0]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert main([path, "--port", str(port), "--exit-after", "0.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (f"viewer: error: port {port} on 127.0.0.1 is in use; choose another --port, "
                       "or --port 0 for any free one")


# ------------------------------------------------------------------ scenario files ---
@pytest.mark.parametrize("text", ["[" * 100_000 + "]" * 100_000,
                                  '{"format": "fe3lite.scenarios", "rows": ' + "[" * 3000 + "]" * 3000 + "}"])
def test_deeply_nested_scenario_json_is_a_scenario_error_naming_the_file(tmp_path, text):
    p = tmp_path / "deep.json"
    p.write_text(text)
    with pytest.raises(ScenarioError, match=f"{p}: not a scenario file: its JSON is nested too deeply"):
        ScenarioSet.load(p)


# ------------------------------------------------------------------ the command line ---
def test_the_scripts_print_one_line_and_exit_2_on_the_command_line(tmp_path):
    env = {**os.environ, "FE3LITE_ARCH": "cpu"}
    r = subprocess.run([sys.executable, str(ROOT / "experiments" / "train.py"), "--preset", "tiny", "--name", "../x",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=300, env=env)
    err = [ln for ln in r.stderr.splitlines() if not ln.startswith("[Taichi]")]
    assert r.returncode == 2 and len(err) == 1 and "TrainConfig.name='../x' is invalid" in err[0], r.stderr
