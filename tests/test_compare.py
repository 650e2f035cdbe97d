"""experiments/compare.py on a tiny set: writes the table, the JSON, the figures and the
outcomes; DDQN over three checkpoints is reported as mean and spread."""

import importlib.util
import json
import os

import numpy as np
import pytest
import torch

from rl.policy import build_qnet, save_checkpoint

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _compare_module():
    spec = importlib.util.spec_from_file_location("compare", os.path.join(ROOT, "experiments", "compare.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def compare():
    return _compare_module()


def _checkpoints(tmp_path, n):
    paths = []
    for seed in range(n):
        torch.manual_seed(seed)
        net = {"obs_dim": 10, "n_actions": 91, "hidden": [16, 16], "activation": "leaky_relu"}
        q = build_qnet(10, 91, (16, 16))
        p = tmp_path / f"seed{seed}.pt"
        save_checkpoint(p, q, net)
        paths.append(str(p))
    return paths


def test_compare_writes_table_json_and_figures(tmp_path, compare):
    out = tmp_path / "cmp"
    ckpts = _checkpoints(tmp_path, 3)
    compare.main(["--sets", "paper_validation", "stress_late", "--count", "6", "--out", str(out), "--ddqn", *ckpts])
    md = (out / "compare.md").read_text()
    assert "## paper_validation" in md and "## stress_late" in md
    header = [line for line in md.splitlines() if line.startswith("| resolver |")]
    assert len(header) == 2 and "deconflicted %" in header[0] and "ΔE_t / exhaustive" in header[0]
    for row in ("| none |", "| mvp |", "| exhaustive |", "| ddqn (3 seeds) |"):
        assert md.count(row) == 2
    res = json.loads((out / "compare.json").read_text())
    pv = res["sets"]["paper_validation"]
    assert pv["evalset"]["count"] == 6 and pv["evalset"]["seed"] == 2
    assert pv["summary"]["none"]["deconflicted_pct"] == 0.0
    assert pv["summary"]["exhaustive"]["deconflicted_pct"] == 100.0
    assert pv["summary"]["exhaustive"]["delta_e_ratio_to_exhaustive"] == pytest.approx(1.0)
    assert res["checks"] == {"none_deconflicts_0pct_of_paper_set": True,
                             "exhaustive_deconflicts_100pct_of_paper_set": True}
    agg = pv["summary"]["ddqn"]["decisions_mean"]
    assert len(agg["values"]) == 3 and len(pv["ddqn_per_seed"]) == 3
    assert agg["mean"] == pytest.approx(np.mean(agg["values"]))
    assert agg["std"] == pytest.approx(np.std(agg["values"], ddof=1))
    assert res["sets"]["stress_late"]["evalset"]["lookahead_s"] == 90.0
    assert res["wall_s"] > 0 and res["machine"]["cores"] >= 1
    for fig in ("success_energy.png", "energy_vs_heading.png"):
        data = (out / fig).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    npz = np.load(out / "outcomes_paper_validation.npz")
    assert npz["mvp__resolved"].shape == (6,) and "ddqn_2___steps" in npz.files
    assert not [f for f in os.listdir(out) if f.startswith(".tmp-")]     # atomic writes leave no debris


def test_compare_refuses_bad_arguments(tmp_path, compare, capsys):
    for argv, msg in ((["--sets", "moon"], "'moon' is unknown; available: paper_validation"),
                      (["--resolvers", "ddqn"], "give DDQN checkpoints with --ddqn"),
                      (["--resolvers", "mvp:margin=x"], "margin='x' is invalid"),
                      (["--ddqn", str(tmp_path / "missing.pt")], "no such checkpoint file"),
                      (["--count", "0"], "--count=0 is invalid"),
                      (["--ddqn-spec", "mvp"], "'mvp' is not a ddqn spec"),
                      (["--ddqn-spec", "ddqn:shield=sometimes"], "shield='sometimes' is invalid")):
        with pytest.raises(SystemExit):
            compare.parse_args(argv)
        assert msg in capsys.readouterr().err


def test_baselines_from_an_earlier_comparison(tmp_path, compare):
    """--baselines-from copies the earlier resolvers' rows and uses them as the DDQN's references."""
    first = tmp_path / "base"
    compare.main(["--sets", "paper_validation", "--count", "5", "--resolvers", "none", "exhaustive",
                  "--out", str(first), "--no-plots"])
    ckpts = _checkpoints(tmp_path, 2)
    again = tmp_path / "again"
    res = compare.main(["--sets", "paper_validation", "--count", "5", "--resolvers", "--baselines-from", str(first),
                        "--out", str(again), "--ddqn", *ckpts, "--no-plots"])
    old = json.loads((first / "compare.json").read_text())["sets"]["paper_validation"]["summary"]
    new = res["sets"]["paper_validation"]["summary"]
    assert list(new) == ["exhaustive", "none", "ddqn"] or list(new) == ["none", "exhaustive", "ddqn"]
    assert new["exhaustive"]["delta_e_mean_kj"] == pytest.approx(old["exhaustive"]["delta_e_mean_kj"])
    md = (again / "compare.md").read_text()
    assert "| exhaustive |" in md and "| ddqn (2 seeds) |" in md
    # without --resolvers: the default resolvers it lacks run, the ones it holds are copied
    more = compare.main(["--sets", "paper_validation", "--count", "5", "--baselines-from", str(first),
                         "--out", str(tmp_path / "more"), "--no-plots"])
    rows = more["sets"]["paper_validation"]["summary"]
    assert set(rows) == set(compare.DEFAULT_RESOLVERS)
    assert rows["exhaustive"]["wall_s"] == old["exhaustive"]["wall_s"]            # copied, not run again
    assert rows["shield"]["nmac_count"] == 0 and rows["optimal"]["delta_e_ratio_to_exhaustive"] <= 1.0 + 1e-6


def test_compare_on_multi_intruder_sets_with_a_pairwise_checkpoint(tmp_path, compare):
    out = tmp_path / "cmp"
    ckpt = _checkpoints(tmp_path, 1)
    res = compare.main(["--sets", "test_10k", "multi_k4", "--count", "3", "--resolvers", "none", "mvp", "exhaustive",
                        "--ddqn", *ckpt, "--no-plots", "--out", str(out)])
    k4 = res["sets"]["multi_k4"]
    assert k4["evalset"]["n_intruders"] == 4 and k4["evalset"]["seed"] == 1014
    assert k4["summary"]["none"]["nmac_count"] == 3 and k4["summary"]["exhaustive"]["deconflicted_pct"] == 100.0
    assert "4 intruders" in (out / "compare.md").read_text()
    rows = [line.split(" | ")[:4] for line in (out / "summary.md").read_text().splitlines()[2:]]
    assert rows == [["| test_10k", "1", "3", r] for r in ("none", "mvp", "exhaustive", "ddqn (1 seed)")] + \
        [["| multi_k4", "4", "3", r] for r in ("none", "mvp", "exhaustive", "ddqn (1 seed)")]
