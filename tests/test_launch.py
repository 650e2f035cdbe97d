"""CPU launches through a reused launch context (runtime._BoundLaunch) against Taichi's own path.

The bound launch must give the same bits as a fresh Taichi launch whatever changes between calls:
new action and mask tensors every step, scalar arguments, two simulators of different batch
sizes sharing the kernels, and a tensor of another dtype (which Taichi's path must then check).
"""

import os
import subprocess
import sys

import pytest
import torch

import fe3lite
from fe3lite import runtime
from fe3lite import _kernels as K
from fe3lite.layout import F, Phase

BUFFERS = ("state", "flags", "obs")


@pytest.fixture
def plain(monkeypatch):
    """Every CPU launch through Taichi's own path (a fresh context per call)."""
    def use_plain():
        monkeypatch.setattr(runtime, "_launch_cpu", lambda kernel, args: kernel(*args))
    return use_plain


def drive(make_sim, family, params, seed):
    """Steps with fresh action tensors, auto-resets, masked resets with fresh masks and fly-outs
    with varying max_steps on two simulators of different sizes, interleaved; returns the
    buffers after every call."""
    sims = [make_sim(b) for b in (5, 12)]
    srcs = [fe3lite.generate(family, s.batch_size, seed=seed + j, params=params).tensor(s.device)
            for j, s in enumerate(sims)]
    g = torch.Generator().manual_seed(seed)
    seen = []

    def record(s):
        seen.append({n: getattr(s, n).clone() for n in BUFFERS})

    for s, src in zip(sims, srcs):
        s.reset(src)
    for k in range(60):
        for s, src in zip(sims, srcs):
            # wide turns, so that episodes end (and fly out) within the run
            s.step(torch.randint(s.n_actions - 12, s.n_actions, (s.batch_size,), generator=g))
            record(s)
            if k % 2 == 0:
                s.flyout(s.flags[:, F.phase] == Phase.ENDED, max_steps=1 + k % 4)
                record(s)
                s.reset(src, s.flags[:, F.phase] != Phase.CONNECTED)
            else:
                s.auto_reset(src)
            record(s)
    return seen


@pytest.mark.parametrize("family,params,make_sim", [
    ("paper", None, lambda b: fe3lite.Simulator(b)),
    ("multi", {"n_intruders": 3},
     lambda b: fe3lite.sim.MultiSimulator(b, fe3lite.SimConfig(n_intruders=3))),
])
def test_bound_launches_are_bit_identical_to_taichi_launches(plain, family, params, make_sim):
    fe3lite.runtime.init("cpu")
    bound = drive(make_sim, family, params, seed=11)
    plain()
    fresh = drive(make_sim, family, params, seed=11)
    for b, f in zip(bound, fresh):
        for n in BUFFERS:
            assert torch.equal(b[n], f[n]), n
    # the runs did something: episodes ended, flew out and were replaced
    assert int(bound[-1]["flags"][:, F.decisions_total].sum()) > 40
    assert any(bool(((b["flags"][:, F.phase] == Phase.FLYOUT) | (b["flags"][:, F.phase] == Phase.FLYOUT_DONE)).any())
               for b in bound)


def test_a_tensor_of_another_dtype_goes_through_taichis_checks():
    fe3lite.runtime.init("cpu")
    sim = fe3lite.Simulator(4)
    vh = torch.full((4,), 10.0)
    out = torch.zeros(4)
    args = (sim.params, vh, torch.zeros(4), torch.zeros(4), out)
    for _ in range(2):                        # the second call is a bound launch
        runtime.launch(K.power_kernel, *args, device=sim.device)
    expected = out.clone()
    assert torch.all(expected > 0)
    with pytest.raises(Exception, match="(?i)f32|float|dtype|type"):
        runtime.launch(K.power_kernel, sim.params, vh.double(), *args[2:], device=sim.device)
    out.zero_()
    runtime.launch(K.power_kernel, *args, device=sim.device)
    assert torch.equal(out, expected)


def test_a_kernel_reads_the_tensor_it_is_given_now():
    """A new tensor at a new address (or of a new length) replaces the one a bound launch held."""
    fe3lite.runtime.init("cpu")
    sim = fe3lite.Simulator(4)
    firsts = []
    for n, v in ((4, 10.0), (4, 14.0), (7, 18.0), (7, 18.0)):
        vh, out, fresh = torch.full((n,), v), torch.zeros(n), torch.zeros(n)
        runtime.launch(K.power_kernel, sim.params, vh, torch.zeros(n), torch.zeros(n), out, device=sim.device)
        K.power_kernel(sim.params, vh, torch.zeros(n), torch.zeros(n), fresh)     # Taichi's own path
        assert torch.equal(out, fresh) and torch.all(out > 0)
        firsts.append(float(out[0]))
    assert len(set(firsts)) == 3


def dense_run(resolver, policy=None):
    from fe3lite import dense

    sim = dense.DenseSim(dense.DenseConfig(resolver=resolver), dense.crossing_pairs(60, seed=3), arch="cpu")
    seen = []
    for _ in range(6):
        sim.step(5, policy=policy)
        seen.append((sim.ac.clone(), sim.acf.clone(), sim.met.clone(), sim.conflict_pairs()))
    return seen


@pytest.mark.parametrize("resolver", ["mvp", "policy"])
def test_dense_bound_launches_keep_template_instantiations_apart(plain, resolver):
    """The dense step kernel's template arguments (detect / advance / record) select different
    compiled kernels: each is bound on its own and gives Taichi's bits."""
    fe3lite.runtime.init("cpu")
    policy = (lambda obs: torch.full((obs.shape[0],), 7, dtype=torch.int64)) if resolver == "policy" else None
    bound = dense_run(resolver, policy)
    plain()
    fresh = dense_run(resolver, policy)
    for b, f in zip(bound, fresh):
        for x, y in zip(b[:3], f[:3]):
            assert torch.equal(x, y)
        assert (b[3] == f[3]).all() and b[3].shape == f[3].shape
    assert len(bound[-1][3]) > 0 or int(bound[-1][2].sum()) > 0


def python_without_policy(code, policy=None):
    """stdout of ``python -c code`` in the repository, with OMP_WAIT_POLICY unset (or ``policy``)."""
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if policy is not None:
        env["OMP_WAIT_POLICY"] = policy
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True,
                          timeout=300, cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__)))).stdout


@pytest.mark.parametrize("given,expected", [(None, "PASSIVE"), ("ACTIVE", "ACTIVE")])
def test_importing_fe3lite_makes_openmp_wait_passively_unless_told_otherwise(given, expected):
    out = python_without_policy("import os, fe3lite; print(os.environ['OMP_WAIT_POLICY'])", given)
    assert out.split()[-1] == expected


def test_a_bound_launch_keeps_no_simulator_alive():
    import gc
    import weakref

    fe3lite.runtime.init("cpu")
    sim = fe3lite.Simulator(3)
    sim.reset(fe3lite.generate("paper", 3, seed=0))
    for _ in range(3):
        sim.step(torch.full((3,), 45, dtype=torch.int64))
    state = weakref.ref(sim.state)
    del sim
    gc.collect()
    assert state() is None


def test_importing_the_rl_package_sets_the_policy_before_torch_loads():
    # an import hook prints the policy at the moment torch starts loading
    code = """
import importlib.abc, os, sys
class AtTorch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "torch":
            print("policy-at-torch", os.environ.get("OMP_WAIT_POLICY"))
            sys.meta_path.remove(self)
        return None
sys.meta_path.insert(0, AtTorch())
import rl.gym_env
"""
    assert "policy-at-torch PASSIVE" in python_without_policy(code)
