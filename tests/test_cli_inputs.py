"""Bad command-line input ends in one line naming the argument, and writes nothing: outputs that
are not regular files, a viewer host it cannot listen on, unbounded sizes and seeds, malformed
result folders, and the entry points that each command goes through."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from fe3lite import atomic, cli
from fe3lite.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def _script(name):
    spec = importlib.util.spec_from_file_location(f"_test_{name}", ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _fe3lite(*args, timeout=180):
    return subprocess.run([sys.executable, "-m", "fe3lite_cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


# ------------------------------------------------------------------ outputs -----------
def test_atomic_writes_refuse_what_is_not_a_regular_file_and_leave_it_alone(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    folder = tmp_path / "folder"
    folder.mkdir()
    for target, kind in ((fifo, "not a regular file"), (folder, "a directory")):
        with pytest.raises(atomic.NotARegularFile, match=f"{target}: exists and is {kind}"):
            atomic.write_json(target, {"a": 1})
        with pytest.raises(cli.OutputError, match=f"--out {target}: "):
            cli.output_file(target, "--out")
    assert fifo.is_fifo() and folder.is_dir() and not list(folder.iterdir())
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".tmp-")] == []
    atomic.write_json(tmp_path / "ok.json", {"a": 1})           # a regular file, new or existing, is fine
    atomic.write_json(tmp_path / "ok.json", {"a": 2})
    assert json.loads((tmp_path / "ok.json").read_text()) == {"a": 2}


def test_evaluate_refuses_a_device_as_out_and_the_log_on_the_out_file(tmp_path):
    r = _fe3lite("evaluate", "models/default.pt", "--count", "2", "--out", "/dev/null")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1] == ("fe3lite evaluate: error: --out /dev/null: exists and is not a "
                                                 "regular file (a device, FIFO, socket or dangling link); give a "
                                                 "file name")
    assert Path("/dev/null").is_char_device()
    out = tmp_path / "e.json"
    r = _fe3lite("evaluate", "models/default.pt", "--count", "2", "--out", str(out), "--log", str(out))
    assert r.returncode == 2 and f"--log {out}: is the --out file" in r.stderr
    assert not out.exists()


# ------------------------------------------------------------------ the entry points --
def test_every_command_returns_its_status_and_no_arg_mains_get_their_arguments():
    r = _fe3lite("bench", "sim", "--sizes", "abc")
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1] == (
        "fe3lite bench sim: error: --sizes 'abc' is invalid: must be a comma-separated list of ints >= 1")
    r = _fe3lite("bench", "ipc", "--help")
    assert r.returncode == 0 and r.stdout.startswith("usage: fe3lite bench ipc")


def test_compare_through_fe3lite_ends_with_status_0_and_bad_checkpoints_in_one_line(tmp_path):
    r = _fe3lite("compare", "--sets", "paper_validation", "--count", "3", "--resolvers", "none", "--no-plots",
                 "--out", str(tmp_path / "c"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "c" / "compare.json").is_file()
    text = tmp_path / "text.pt"
    text.write_text("not a checkpoint")
    r = _fe3lite("compare", "--ddqn", str(text), "--sets", "paper_validation", "--count", "3", "--out",
                 str(tmp_path / "c2"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert f"fe3lite compare: error: {text}: not a readable checkpoint" in r.stderr


def test_compare_checks_threads_and_the_baselines_folder_first(tmp_path, capsys):
    compare = _script("compare")
    base = ["--sets", "paper_validation", "--count", "3", "--resolvers", "none", "--out", str(tmp_path / "o")]
    (tmp_path / "empty").mkdir()
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "compare.json").write_text("{not json")
    cases = [(["--threads", "0"], "--threads=0 is invalid: must be >= 1"),
             (["--baselines-from", str(tmp_path / "missing")], "not a directory"),
             (["--baselines-from", str(tmp_path / "empty")], "no compare.json there"),
             (["--baselines-from", str(tmp_path / "junk")], "not a readable compare.json (JSONDecodeError")]
    for extra, msg in cases:
        with pytest.raises(SystemExit) as e:
            compare.parse_args([*base, *extra])
        assert e.value.code == 2
        assert msg in capsys.readouterr().err


def test_a_stray_os_or_value_error_is_one_line_unless_asked_for_its_traceback(monkeypatch, capsys):
    def main(_argv):
        raise IsADirectoryError(21, "Is a directory", "some/dir")

    assert cli.run(main, "tool") == cli.EXIT_USER_ERROR
    err = capsys.readouterr().err.strip()
    assert err == ("tool: error: IsADirectoryError: [Errno 21] Is a directory: 'some/dir' (FE3LITE_TRACEBACK=1 "
                   "shows where it came from)")
    monkeypatch.setenv("FE3LITE_TRACEBACK", "1")
    with pytest.raises(IsADirectoryError):
        cli.run(main, "tool")

    def bug(_argv):
        raise KeyError("not an input error")

    with pytest.raises(KeyError):                               # a bug keeps its traceback
        cli.run(bug, "tool")


# ------------------------------------------------------------------ ship_model --------
def test_ship_model_checks_everything_before_it_touches_the_models_folder(tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "final.json").write_text(json.dumps({"best": {"eval/deconflicted_strict_pct": 100.0}}))
    (run / "config.json").write_text(json.dumps({"preset": "tiny", "seed": 0, "train_seed": 1, "train_mix": "paper",
                                                 "val_seed": 2}))
    (run / "checkpoints" / "best.pt").write_bytes(b"new")
    models = tmp_path / "models"
    models.mkdir()
    (models / "default.pt").write_bytes(b"shipped")
    for extra, msg in ((["--sets", "bogus"], "--sets: 'bogus' is unknown"),
                       (["--count", "0"], "--count=0 is invalid"),
                       (["--compare", str(tmp_path / "missing.json")], "missing.json: not a readable compare.json")):
        r = subprocess.run([sys.executable, "experiments/ship_model.py", str(run), "--models", str(models), *extra],
                           cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and "Traceback" not in r.stderr and msg in r.stderr, r.stderr[-1500:]
    (run / "final.json").write_text("[1, 2]")
    r = subprocess.run([sys.executable, "experiments/ship_model.py", str(run), "--models", str(models)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "final.json: not a final.json of a training run (a JSON object)" in r.stderr
    assert (models / "default.pt").read_bytes() == b"shipped" and sorted(os.listdir(models)) == ["default.pt"]


# ------------------------------------------------------------------ viewer ------------
@pytest.mark.parametrize("extra, msg", [
    (["--host", "256.1.1.1"], "--host '256.1.1.1': cannot be resolved"),
    (["--host", "bogus.invalid"], "--host 'bogus.invalid': cannot be resolved"),
    (["--port", "70000"], "--port 70000 is invalid: must be in 0..65535"),
    (["--time", "nan"], "--time nan: must be a finite time in seconds"),
    (["--png", "out.xyz"], "the extension 'xyz' is not an image format matplotlib writes"),
])
def test_viewer_refuses_what_it_cannot_serve_or_write_before_it_starts(tmp_path_factory, capsys, extra, msg):
    from tracklog_helpers import short_log
    from viewer.__main__ import main

    path = short_log(tmp_path_factory)[0]
    assert main([path, "--port", "0", "--exit-after", "0.1", *extra]) == 2
    assert msg in capsys.readouterr().err.strip().splitlines()[-1]


def test_viewer_check_listen_accepts_a_free_port():
    from viewer.__main__ import check_listen

    check_listen("127.0.0.1", 0)


# ------------------------------------------------------------------ configs -----------
@pytest.mark.parametrize("overrides, msg", [
    ({"seed": 10 ** 23}, "TrainConfig.seed=100000000000000000000000 is invalid: must be an int in "
                         "0..9,223,372,036,854,775,807"),
    ({"hidden": (10 ** 11,)}, "TrainConfig.hidden=(100000000000,) is invalid: must be a list of 1..64 layer widths"),
    ({"replay_size": 10 ** 12}, "TrainConfig.replay_size=1000000000000 is invalid: must be an int in 1..100,000,000"),
    ({"train_scenarios": 10 ** 11}, "TrainConfig.train_scenarios=100000000000 is invalid: must be an int in "
                                    "1..10,000,000"),
])
def test_train_config_bounds_what_seeding_and_memory_allow(overrides, msg):
    from rl.config import preset

    with pytest.raises(ConfigError) as e:
        preset("tiny", **overrides)
    assert str(e.value).startswith(msg)


def test_sweep_space_refuses_binary_files_huge_seeds_and_counts(tmp_path):
    from rl.sweep_space import SpaceError, from_dict, load

    binary = tmp_path / "model.pt"
    binary.write_bytes(b"\x80\x02\xff\xfe" * 10)
    with pytest.raises(SpaceError, match="not a text \\(UTF-8\\) file"):
        load(binary)
    base = {"params": {"lr": {"grid": [1e-4, 1e-3]}}}
    with pytest.raises(SpaceError, match="seeds: .* must be a non-empty list of ints in 0..9223372036854775807"):
        from_dict({**base, "seeds": [10 ** 23]})
    with pytest.raises(SpaceError, match="test.count: 100000000 is invalid: must be an int in 1..10,000,000"):
        from_dict({**base, "test": {"set": "test_10k", "count": 100_000_000}})


def test_runtime_and_serve_refuse_bad_thread_counts_and_a_missing_gpu(tmp_path, capsys):
    from fe3lite import runtime
    from fe3lite.serve import main as serve

    with pytest.raises(ValueError, match="cpu_threads=-4 is invalid: must be an int in 1..1024"):
        runtime.init("cpu", cpu_threads=-4)
    with pytest.raises(SystemExit):
        serve(["--fifo-dir", str(tmp_path / "f"), "--cpu-threads", "-4"])
    assert "--cpu-threads=-4 is invalid: must be in 1..1024" in capsys.readouterr().err
    if not __import__("torch").cuda.is_available():
        with pytest.raises(runtime.BackendUnavailable, match="no CUDA device"):
            runtime.init("cuda")
        assert issubclass(runtime.BackendUnavailable, cli.user_errors())


def test_checkpoint_paths_that_are_folders_or_empty_say_so(tmp_path):
    from rl.policy import CheckpointError, read_checkpoint

    with pytest.raises(CheckpointError, match="is a directory; give a checkpoint file"):
        read_checkpoint(tmp_path)
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"empty.pt: is empty \(0 bytes\), not a checkpoint"):
        read_checkpoint(empty)


# ------------------------------------------------------------------ scripts -----------
def test_log_tracks_checks_its_options_and_the_checkpoint_width_before_flying(tmp_path, capsys):
    log_tracks = _script("log_tracks")
    base = ["eval", "--count", "2", "--out", str(tmp_path / "t.mcap")]
    assert log_tracks.main(["eval", "--count", "2", "--out", str(tmp_path)]) == 2
    assert "is a directory; give a file name" in capsys.readouterr().err
    assert log_tracks.main([*base, "--batch", "0"]) == 2
    assert "--batch must be >= 1" in capsys.readouterr().err
    assert log_tracks.main([*base, "--checkpoint", str(ROOT / "models" / "default.pt"), "--obs-intruders", "2"]) == 2
    assert "--obs-intruders 2: the checkpoint reads 12 observation features" in capsys.readouterr().err
    assert not (tmp_path / "t.mcap").exists()


def test_dense_traffic_checks_minutes_and_outputs_before_it_simulates(tmp_path):
    dense_traffic = _script("dense_traffic")
    for extra, msg in ((["--minutes", "inf"], "--minutes inf is invalid: must be in (0, 10080]"),
                       (["--out", str(tmp_path)], f"--out {tmp_path}: is a directory"),
                       (["--log-every", "0"], "--log-every 0 is invalid")):
        with pytest.raises(SystemExit, match=msg.replace("(", "\\(").replace("[", "\\[").replace("]", "\\]")):
            dense_traffic.main(["--n", "20", *extra])


def test_sweep_report_names_a_malformed_results_file(tmp_path):
    from rl import sweep_report
    from rl.sweep_space import from_dict

    space = from_dict({"params": {"lr": {"grid": [1e-4, 1e-3]}}})
    bad = tmp_path / "results.csv"
    bad.write_text("trial,status\np000-s0,done\n")
    with pytest.raises(ValueError, match=r"results.csv: line 2 lacks \['point', 'seed', 'epochs'\]"):
        sweep_report.read_csv(space, bad)


def test_evaluate_names_the_checkpoint_and_the_field_of_a_bad_run_config(tmp_path):
    import torch

    from rl.policy import read_checkpoint

    ck = read_checkpoint(ROOT / "models" / "default.pt")
    for field, value, msg in (("val_scenarios", -5, "TrainConfig.val_scenarios=-5 is invalid"),
                              ("shield", "yes", "TrainConfig.shield='yes' is invalid: must be true or false")):
        bad = tmp_path / f"{field}.pt"
        torch.save({**ck, "run_config": {**ck["run_config"], field: value}}, bad)
        r = _fe3lite("evaluate", str(bad), "--count", "2", "--out", str(tmp_path / "e.json"))
        assert r.returncode == 2 and "Traceback" not in r.stderr
        assert f"fe3lite evaluate: error: {bad}: run_config: {msg}" in r.stderr, r.stderr[-800:]
