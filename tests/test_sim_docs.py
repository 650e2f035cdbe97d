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
                                     "--stagger", "3", "--twin-rows", "2", "--twin-steps", "2"])
    script.main()
    lines = capsys.readouterr().out.strip().splitlines()
    record = json.loads(lines[-1])
    assert record["backend"] == "cpu" and record["versions"] == stack and record["machine"]["cores"] >= 1
    assert [r["batch"] for r in record["results"]] == [8, 16]
    for r in record["results"]:
        assert r["decisions_per_s_median"] > 0 and len(r["decisions_per_s"]) == 2
    assert record["twin"]["decisions"] > 0 and any(line.startswith("|       8 |") for line in lines)
