"""The fe3lite command: subcommands, help built from the config dataclasses, clear errors."""

import subprocess
import sys
from pathlib import Path

import pytest

from fe3lite_cli import fields, main as cli
from fe3lite_cli.summary import table
from rl.config import TrainConfig

ROOT = Path(__file__).resolve().parents[1]


def _run(*args):
    return subprocess.run([sys.executable, "-m", "fe3lite_cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)


def test_top_level_help_lists_every_command_and_imports_nothing_heavy():
    code = ("import sys; from fe3lite_cli.main import main; main(['--help']); "
            "print('HEAVY' if {'torch', 'taichi', 'torchrl'} & set(sys.modules) else 'LIGHT')")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    for name in ("train", "evaluate", "compare", "sweep", "tracks", "view", "serve", "bench"):
        assert f"  {name} " in r.stdout
    assert r.stdout.strip().endswith("LIGHT")


def test_train_help_lists_config_fields_with_types_and_defaults_without_taichi():
    code = ("import sys; from fe3lite_cli.main import main\n"
            "try:\n    main(['train', '--help'])\nexcept SystemExit:\n    pass\n"
            "print('HEAVY' if {'torch', 'taichi', 'torchrl'} & set(sys.modules) else 'LIGHT')")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "usage: fe3lite train" in out and "[Taichi]" not in out + r.stderr
    lines = {ln.split()[0]: ln.split() for ln in out.splitlines() if ln.startswith("  ") and len(ln.split()) >= 3}
    assert lines["lr"][1:3] == ["float", "1e-05"]
    assert lines["sim.reward.w_nmac"][1:3] == ["float", "0.0"]
    assert lines["sim.power.include_turn_load"][1:3] == ["bool", "False"]
    assert out.strip().endswith("LIGHT")


def test_field_rows_cover_every_leaf_of_the_config():
    keys = [k for k, *_ in fields.rows(TrainConfig)]
    assert len(keys) == len(set(keys))
    assert "sim" not in keys and "sim.reward" not in keys and "sim.power.mass_kg" in keys
    # every row is a key --set accepts
    from rl.config import apply_overrides, preset

    cfg = preset("tiny")
    for key, typ, default, _ in fields.rows(TrainConfig):
        if typ in ("int", "float", "bool", "str") and key != "preset":
            text = default.strip("'")
            apply_overrides(cfg, [f"{key}={text}"])


def test_bad_commands_and_missing_scripts_say_what_to_do(tmp_path, monkeypatch, capsys):
    assert cli.main(["nope"]) == 2
    assert "unknown command 'nope'" in capsys.readouterr().err
    assert cli.main(["bench", "nope"]) == 2
    assert "usage: fe3lite bench" in capsys.readouterr().err
    monkeypatch.setattr(cli, "ROOT", tmp_path)              # an installed package: no experiments/
    assert cli.main(["compare", "--help"]) == 2
    assert "experiments/compare.py is not here" in capsys.readouterr().err


def test_script_commands_get_their_own_program_name(tmp_path, monkeypatch, capsys):
    (tmp_path / "experiments").mkdir()
    (tmp_path / "experiments" / "sweep.py").write_text(
        "import argparse\ndef main(argv=None):\n    p = argparse.ArgumentParser()\n    p.add_argument('--n', type=int)\n"
        "    a = p.parse_args(argv)\n    print(p.prog, a.n)\n    return 0\n")
    monkeypatch.setattr(cli, "ROOT", tmp_path)
    assert cli.main(["sweep", "--n", "3"]) == 0
    assert capsys.readouterr().out.strip() == "fe3lite sweep 3"


def test_view_dispatches_to_the_viewer():
    r = _run("view", str(ROOT / "missing.mcap"), "--list")
    assert r.returncode == 2 and "no such file" in r.stderr and "Traceback" not in r.stderr


def test_summary_table_is_short_and_readable():
    t = table({"scenarios": 100, "deconflicted_pct": 99.0, "nmac_count": 1, "extra_energy_mean_kj": 0.5123,
               "wall_s": 12.34, "other": [1, 2]}, "title", {"metrics": "runs/x/final.json"})
    lines = t.splitlines()
    assert lines[0] == "title" and len(lines) == 7
    assert "99.0 %" in t and "0.512 kJ" in t and "12.3 s" in t and "runs/x/final.json" in t


@pytest.mark.parametrize("args", [["--version"]])
def test_version(args, capsys):
    assert cli.main(args) == 0
    assert capsys.readouterr().out.startswith("fe3lite")
