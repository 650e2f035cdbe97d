"""docs/simulator.md carries the layout tables generated from fe3lite.layout, up to date."""

import pathlib

from fe3lite.layout import FLAGS, STATE, tables_markdown

DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "simulator.md"


def test_layout_tables_in_the_doc_are_current():
    text = DOC.read_text()
    assert tables_markdown() in text, ("docs/simulator.md is out of date with fe3lite.layout: run "
                                       "`uv run python experiments/print_layout.py --write docs/simulator.md`")
    for name in STATE.names + FLAGS.names:
        assert f"`{name}`" in text


def _load_script(name):
    import importlib.util

    path = DOC.parents[1] / "experiments" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_print_layout_refreshes_a_document(tmp_path, monkeypatch):
    script = _load_script("print_layout")
    doc = tmp_path / "doc.md"
    doc.write_text(f"intro\n{script.BEGIN}\nstale\n{script.END}\noutro\n")
    monkeypatch.setattr("sys.argv", ["print_layout.py", "--write", str(doc)])
    script.main()
    text = doc.read_text()
    assert text.startswith("intro\n") and text.endswith("outro\n") and "stale" not in text
    assert tables_markdown() in text


def test_benchmark_script_smoke(monkeypatch, capsys):
    import json

    script = _load_script("bench_sim")
    # runtime.versions() imports torchrl (seconds); the script must record whatever it returns
    stack = {"taichi": "1.7.4", "stub": "yes"}
    monkeypatch.setattr(script.fe3lite.runtime, "versions", lambda: stack)
    monkeypatch.setattr("sys.argv", ["bench_sim.py", "--sizes", "8,16", "--repeats", "2", "--steps", "2",
                                     "--substep-dt", "0.5",
                                     "--stagger", "3", "--twin-rows", "2", "--twin-steps", "2",
                                     "--intruders", "1,3", "--intruder-batch", "16", "--launches", "5"])
    script.main()
    lines = capsys.readouterr().out.strip().splitlines()
    record = json.loads(lines[-1])
    assert record["backend"] == "cpu" and record["versions"] == stack and record["machine"]["cores"] >= 1
    assert record["settings"]["n_substeps"] == 2
    assert [r["batch"] for r in record["results"]] == [8, 16]
    for r in record["results"]:
        assert r["decisions_per_s_median"] > 0 and len(r["decisions_per_s"]) == 2
    assert record["twin"]["decisions"] > 0 and any(line.startswith("|       8 |") for line in lines)
    assert [(r["intruders"], r["batch"]) for r in record["intruders"]] == [(1, 16), (3, 16)]
    assert all(r["pair_steps_per_s_median"] == r["intruders"] * r["decisions_per_s_median"] > 0
               for r in record["intruders"])
    launch = record["launch"]
    assert launch["calls"] == 5 and launch["us_per_launch_median"] > 0 and launch["taichi_us_per_launch_median"] > 0
    assert any(line.startswith("kernel launch at B = 1") for line in lines)


def test_gym_benchmark_script_smoke(monkeypatch, capsys):
    import json

    script = _load_script("bench_gym")
    monkeypatch.setattr(script.fe3lite.runtime, "versions", lambda: {"stub": "yes"})
    script.main(["--steps", "8", "--vector", "3"])
    lines = capsys.readouterr().out.strip().splitlines()
    record = json.loads(lines[-1])
    assert [(r["env"], r["batch"], r["steps"]) for r in record["results"]] == [
        ("Fe3liteGymEnv", 1, 8), ("Fe3liteVectorEnv(3)", 3, 2)]
    for r in record["results"]:
        assert r["ms_per_step_median"] > 0 and r["sim_ms_per_step_median"] > 0
        assert r["ratio_env_over_sim"] == r["ms_per_step_median"] / r["sim_ms_per_step_median"]
    assert any(line.startswith("| Fe3liteVectorEnv(3)") for line in lines)


# ------------------------------------------------------------------ docs/spec.md ------
SPEC = DOC.parent / "spec.md"
POWER_COLUMNS = ("tilt", "thrust", "v_induced", "induced", "parasite", "profile", "total")


def _power_table():
    text = SPEC.read_text()
    body = text.split("<!-- power-table:begin -->")[1].split("<!-- power-table:end -->")[0]
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in body.strip().splitlines()[2:]]
    assert len(rows) >= 5 and all(len(r) == 1 + len(POWER_COLUMNS) for r in rows)
    return rows


def _close_to_printed(value, printed: str):
    want = float(printed)
    decimals = len(printed.split(".")[1]) if "." in printed else 0
    return abs(value - want) <= max(1e-3 * abs(want), 0.5 * 10.0 ** -decimals)


def test_spec_power_table_matches_the_power_model():
    import math

    import numpy as np
    import torch

    import fe3lite
    from fe3lite import _kernels as K
    from fe3lite import params as fparams
    from fe3lite.power import power_parts

    rows = _power_table()
    speeds = [float(r[0]) for r in rows]
    for row in rows:
        parts = power_parts(float(row[0]))
        for name, printed in zip(POWER_COLUMNS, row[1:]):
            value = float(parts[name])
            value = math.degrees(value) if name == "tilt" else value
            assert _close_to_printed(value, printed), f"docs/spec.md §6.5, {name} at {row[0]} m/s: model {value}"
    # the simulator's float32 kernel gives the same totals
    prm = torch.tensor(fparams.pack(fe3lite.SimConfig()), dtype=torch.float32)
    vh = torch.tensor(speeds, dtype=torch.float32)
    out = torch.zeros_like(vh)
    K.power_kernel(prm, vh, torch.zeros_like(vh), torch.zeros_like(vh), out)
    for v, row in zip(out.tolist(), rows):
        assert _close_to_printed(v, row[-1]), f"kernel power at {row[0]} m/s: {v} vs docs/spec.md {row[-1]}"
    assert np.isclose(float(power_parts(20.0)["total"]) * 400 / 1000, 40.4, atol=0.05)   # "the route costs 40.4 kJ"


def test_the_repository_stands_on_its_own():
    """No tracked text file (code, tests, docs, examples) refers to material outside the
    repository; modelling choices are cited as docs/spec.md sections."""
    import re
    import subprocess

    root = DOC.parents[1]
    tracked = subprocess.run(["git", "ls-files"], cwd=root, capture_output=True, text=True).stdout.split()
    if not tracked:                                   # not a git checkout (an unpacked sdist): what is here
        tracked = [str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() and ".venv" not in p.parts]
    files = [root / f for f in tracked if f.endswith((".py", ".md", ".c", ".toml", ".sh", ".yaml", ".json"))]
    spec, shared = "SPEC", "shared"          # spelled apart, so that this line does not match itself
    outside = re.compile(rf"\.\./{shared}|{shared}/(spec|notes|seed)|{spec}\.md|power_model\.md|STACK\.md|"
                         rf"\b{spec} \d|\b{spec} §|issue #\d")
    found = [f"{p.relative_to(root)}:{i}: {line.strip()}" for p in files if p.is_file()
             for i, line in enumerate(p.read_text(errors="replace").splitlines(), 1) if outside.search(line)]
    assert not found, "references to material outside the repository:\n" + "\n".join(found)
