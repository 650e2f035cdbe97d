"""The CUDA backend against the CPU backend and the float64 twin (step, masked reset, fly-out,
detection at B = 1 and 4096), and a CUDA training run with resume. Needs CUDA; skipped without
it. The CUDA side runs in a child interpreter, because this test process is pinned to the
Taichi CPU backend (conftest): the parent prepares the inputs and computes the CPU kernels'
and the twin's results, the child runs the same inputs through the CUDA kernels."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from simcheck import VARIED, assert_flags_equal, assert_obs_close, assert_state_close, random_connected

import fe3lite
from fe3lite import reference as ref

ROOT = Path(__file__).resolve().parents[1]
TWIN_ROWS = 48          # rows compared with the (slow, row-by-row) twin at B = 4096
# observation tolerance against the twin after the hundreds of float32 substeps of an approach
# flight (the CPU kernels differ from the twin by up to 3e-4 there on these inputs)
TWIN_OBS_ATOL = 1e-3
DETECT_KW = dict(radius_m=152.4, lookahead_s=180.0, broadcast_range_m=4000.0, vertical_m=30.48)

CHILD = r"""
import sys
import numpy as np, torch, fe3lite
rt = fe3lite.runtime.init("cuda")
assert rt.backend == "cuda" and rt.taichi_arch == "cuda", rt
inp = dict(np.load(sys.argv[1]))
dev = rt.device
b = inp["step_state"].shape[0]
sim = fe3lite.Simulator(b)
assert sim.device == dev and sim.state.is_cuda
out = {}

def load(prefix):
    sim.state.copy_(torch.from_numpy(inp[prefix + "_state"]))
    sim.flags.copy_(torch.from_numpy(inp[prefix + "_flags"]))
    sim.obs.copy_(torch.from_numpy(inp[prefix + "_obs"]))

def save(prefix):
    out[prefix + "_state"], out[prefix + "_flags"], out[prefix + "_obs"] = (
        sim.state.cpu().numpy().copy(), sim.flags.cpu().numpy().copy(), sim.obs.cpu().numpy().copy())

load("step")
for k, a in enumerate(inp["actions"]):
    sim.step(torch.from_numpy(a).to(dev))
    save(f"step{k}")
load("reset")
sim.reset(torch.from_numpy(inp["table"]).to(dev), torch.from_numpy(inp["reset_mask"]).to(dev))
save("reset_out")
load("flyout")
sim.flyout(torch.from_numpy(inp["flyout_mask"]).to(dev), max_steps=int(inp["flyout_steps"]))
save("flyout_out")
d = fe3lite.detect(*(torch.from_numpy(inp[k]).to(dev) for k in ("own_p", "own_v", "intr_p", "intr_v")),
                   **{k: float(v) for k, v in zip(inp["detect_kw_names"], inp["detect_kw_values"])},
                   own_alt=torch.from_numpy(inp["own_z"]).to(dev), intruder_alt=torch.from_numpy(inp["intr_z"]).to(dev))
for k, v in d.items():
    out["detect_" + k] = v.cpu().numpy().copy()
np.savez(sys.argv[2], **out)
print("ok", b)
"""


def _buffers(sim):
    return sim.state.clone().numpy(), sim.flags.clone().numpy(), sim.obs.clone().numpy()


def _inputs(b, seed):
    """The inputs of every stage, and the CPU kernels' results on them."""
    rng = np.random.default_rng(seed)
    inp, cpu = {}, {}
    sim = fe3lite.Simulator(b)
    random_connected(sim, seed)
    inp["step_state"], inp["step_flags"], inp["step_obs"] = _buffers(sim)
    inp["actions"] = rng.integers(0, sim.n_actions, (3, b))
    for k, a in enumerate(inp["actions"]):
        sim.step(torch.from_numpy(a))
        cpu[f"step{k}"] = _buffers(sim)
    # masked reset over a sim with live rows: the rows left out must stay as they are
    random_connected(sim, seed + 1)
    inp["reset_state"], inp["reset_flags"], inp["reset_obs"] = _buffers(sim)
    inp["table"] = fe3lite.generate("paper", b, seed=seed, params=VARIED).table.astype(np.float32)
    inp["reset_mask"] = rng.random(b) < 0.7 if b > 1 else np.ones(1, dtype=bool)
    sim.reset(torch.from_numpy(inp["table"]), torch.from_numpy(inp["reset_mask"]))
    cpu["reset_out"] = _buffers(sim)
    # fly-out of rows whose episode ended after a few random steps
    for _ in range(30):
        sim.step(torch.from_numpy(rng.integers(0, sim.n_actions, b)))
    inp["flyout_state"], inp["flyout_flags"], inp["flyout_obs"] = _buffers(sim)
    inp["flyout_mask"] = rng.random(b) < 0.8 if b > 1 else np.ones(1, dtype=bool)
    inp["flyout_steps"] = np.int64(60)
    sim.flyout(torch.from_numpy(inp["flyout_mask"]), max_steps=60)
    cpu["flyout_out"] = _buffers(sim)
    # detection on random pairs, half of them aimed at each other
    own_p, intr_p = rng.uniform(-3000, 3000, (b, 2)), rng.uniform(-3000, 3000, (b, 2))
    own_v, intr_v = rng.uniform(-25, 25, (b, 2)), rng.uniform(-25, 25, (b, 2))
    aim = rng.random(b) < 0.5
    intr_v[aim] = own_v[aim] + (own_p[aim] - intr_p[aim]) / rng.uniform(20, 300, (int(aim.sum()), 1))
    for k, v in (("own_p", own_p), ("own_v", own_v), ("intr_p", intr_p), ("intr_v", intr_v),
                 ("own_z", rng.uniform(0, 100, b)), ("intr_z", rng.uniform(0, 100, b))):
        inp[k] = v.astype(np.float32)
    inp["detect_kw_names"] = np.array(list(DETECT_KW))
    inp["detect_kw_values"] = np.array(list(DETECT_KW.values()))
    d = fe3lite.detect(*(torch.from_numpy(inp[k]) for k in ("own_p", "own_v", "intr_p", "intr_v")), **DETECT_KW,
                       own_alt=torch.from_numpy(inp["own_z"]), intruder_alt=torch.from_numpy(inp["intr_z"]))
    cpu["detect"] = {k: v.numpy() for k, v in d.items()}
    return inp, cpu


def _run_cuda(inp, tmp_path):
    src, dst = tmp_path / "in.npz", tmp_path / "out.npz"
    np.savez(src, **inp)
    r = subprocess.run([sys.executable, "-c", CHILD, str(src), str(dst)], capture_output=True, text=True,
                       timeout=600, cwd=ROOT, env={**os.environ, "FE3LITE_ARCH": "cuda", "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0 and "ok" in r.stdout, r.stdout[-3000:] + r.stderr[-3000:]
    return dict(np.load(dst))


def _close(got, want, what, scale=1.0, atol_obs=2e-5):
    """CUDA buffers (state, flags, obs) against CPU or twin buffers, with the twin tests' tolerances."""
    assert_flags_equal(got[1], want[1], what=what)
    assert_state_close(got[0], want[0], scale=scale, what=what)
    assert_obs_close(got[2], want[2], want[0], atol=atol_obs, what=what)


def _cuda(out, prefix):
    return out[prefix + "_state"], out[prefix + "_flags"], out[prefix + "_obs"]


def _twin_rows(b):
    return np.arange(b) if b <= TWIN_ROWS else np.linspace(0, b - 1, TWIN_ROWS).astype(int)


@pytest.mark.gpu
@pytest.mark.parametrize("b", [1, 4096])
def test_cuda_kernels_match_the_cpu_kernels_and_the_twin(b, tmp_path):
    inp, cpu = _inputs(b, seed=17)
    out = _run_cuda(inp, tmp_path)
    rows = _twin_rows(b)
    # step: each of three steps, from the same state on both backends; twin restarted from CUDA's state
    before = (inp["step_state"], inp["step_flags"], inp["step_obs"])
    for k, a in enumerate(inp["actions"]):
        got = _cuda(out, f"step{k}")
        _close(got, cpu[f"step{k}"], f"B={b} step {k}, CUDA vs CPU: ")
        twin = ref.ReferenceSim.from_buffers(*(x[rows] for x in before))
        twin.step(a[rows])
        _close(tuple(x[rows] for x in got), (twin.state, twin.flags, twin.obs), f"B={b} step {k}, CUDA vs twin: ")
        before = got
    # masked reset: the approach flight is hundreds of float32 substeps (tolerance as the twin tests)
    got = _cuda(out, "reset_out")
    _close(got, cpu["reset_out"], f"B={b} masked reset, CUDA vs CPU: ", scale=20.0, atol_obs=1e-4)
    left = ~inp["reset_mask"]
    assert np.array_equal(got[0][left].view(np.int32), inp["reset_state"][left].view(np.int32))
    twin = ref.ReferenceSim.from_buffers(*(inp[f"reset_{k}"][rows] for k in ("state", "flags", "obs")))
    twin.reset(inp["table"][rows].astype(np.float64), inp["reset_mask"][rows])
    _close(tuple(x[rows] for x in got), (twin.state, twin.flags, twin.obs), f"B={b} masked reset, CUDA vs twin: ",
           scale=20.0, atol_obs=TWIN_OBS_ATOL)
    # fly-out
    got = _cuda(out, "flyout_out")
    _close(got, cpu["flyout_out"], f"B={b} fly-out, CUDA vs CPU: ", scale=40.0, atol_obs=1e-4)
    twin = ref.ReferenceSim.from_buffers(*(inp[f"flyout_{k}"][rows] for k in ("state", "flags", "obs")))
    twin.flyout(inp["flyout_mask"][rows], max_steps=60)
    _close(tuple(x[rows] for x in got), (twin.state, twin.flags, twin.obs), f"B={b} fly-out, CUDA vs twin: ",
           scale=40.0, atol_obs=TWIN_OBS_ATOL)
    # detection: same decisions as the CPU kernel, same numbers as the twin (away from boundaries)
    f64 = {k: inp[k].astype(np.float64) for k in ("own_p", "own_v", "intr_p", "intr_v", "own_z", "intr_z")}
    want = ref.detect_np(f64["own_p"], f64["own_v"], f64["intr_p"], f64["intr_v"], **DETECT_KW,
                         own_alt=f64["own_z"], intruder_alt=f64["intr_z"], own_vs=np.zeros(b), intruder_vs=np.zeros(b))
    edge = ((np.abs(want["d_cpa"] - 152.4) < 1e-2) | (np.abs(want["t_in"] - 180.0) < 1e-2)
            | (np.abs(want["t_out"]) < 1e-2) | (np.abs(np.hypot(*(inp["intr_p"] - inp["own_p"]).T) - 4000.0) < 1e-2))
    np.testing.assert_array_equal(out["detect_in_conflict"][~edge], cpu["detect"]["in_conflict"][~edge])
    np.testing.assert_array_equal(out["detect_in_conflict"][~edge], want["in_conflict"][~edge])
    for k in ("t_cpa", "d_cpa"):
        np.testing.assert_allclose(out["detect_" + k], cpu["detect"][k], rtol=1e-4, atol=2e-2, err_msg=k)
        np.testing.assert_allclose(out["detect_" + k], want[k], rtol=1e-4, atol=2e-2, err_msg=k)


@pytest.mark.gpu
def test_cuda_training_runs_and_resumes(tmp_path):
    """The tiny preset on the GPU for one epoch, then --resume to the second: both finish and
    the resumed run continues the first one's history."""
    train = [sys.executable, str(ROOT / "experiments" / "train.py"), "--preset", "tiny", "--name", "cuda",
             "--out", str(tmp_path), "--no-progress", "--set", "device=cuda"]
    env = {**os.environ, "FE3LITE_ARCH": "cuda", "PYTHONPATH": str(ROOT)}
    r = subprocess.run(train + ["--set", "epochs=1"], capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    first = (tmp_path / "cuda" / "metrics.jsonl").read_text().splitlines()
    r = subprocess.run(train + ["--set", "epochs=2", "--resume"], capture_output=True, text=True, timeout=600,
                       env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    final = json.loads(r.stdout.strip().splitlines()[-1])
    assert final["epochs"] == 2 and 0 <= final["deconflicted_pct"] <= 100
    rows = (tmp_path / "cuda" / "metrics.jsonl").read_text().splitlines()
    assert len(rows) == 2 and rows[0] == first[0]
    ck = torch.load(tmp_path / "cuda" / "checkpoints" / "last.pt", map_location="cpu", weights_only=True)
    assert ck["progress"]["epoch"] == 2 and len(ck["rng"]["cuda"]) == torch.cuda.device_count()
