"""Process-separated mode on CPU against the Python server (``python -m fe3lite.serve``):
equivalence with the in-process simulator, zero copy, errors across the pipe, handshake
refusals, recovery of a stale FIFO directory, and the TorchRL env on a RemoteSim.

One multi-session server (``--sessions 0``) serves every test of this module, so the start-up
cost (imports, Taichi) is paid once; it is started on a directory that a "crashed" run left
behind, which it must recover.
"""

import os
import subprocess
import sys

import pytest
import torch

import fe3lite
from fe3lite import rollout
from fe3lite.ipc import HandshakeRefused, IPCError, RemoteSim
from fe3lite.ipc import channel as C
from fe3lite.ipc import protocol as P
from fe3lite.layout import STATE, F, Phase, S
from fe3lite.scenarios import ScenarioError
from proc_helpers import dead_pid

B = 16


class Served:
    def __init__(self, popen, fifo_dir, log_path, stale_segment):
        self.popen, self.dir, self.log_path, self.stale_segment = popen, str(fifo_dir), log_path, stale_segment

    def log(self) -> str:
        with open(self.log_path, errors="replace") as f:
            return f.read()

    def connect(self, batch_size=B, config=None, **kw):
        kw.setdefault("timeout_s", 60.0)       # the first connection waits for the server's start-up
        return RemoteSim(batch_size, config, fifo_dir=self.dir, **kw)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("ipc")
    fifo_dir = root / "fifos"
    fifo_dir.mkdir()
    # what a crashed run leaves: both FIFOs, an info file of a dead pid, and its segment
    dead = dead_pid()
    stale = f"{P.SHM_PREFIX}{dead}-crashed"
    C.create_segment(stale, 8192).close()
    os.mkfifo(fifo_dir / P.TO_SIM)
    os.mkfifo(fifo_dir / P.TO_AGENT)
    C.write_info(str(fifo_dir), {"pid": dead, "protocol": P.VERSION, "shm_name": stale})
    log_path = root / "serve.log"
    with open(log_path, "wb") as log:
        popen = subprocess.Popen([sys.executable, "-m", "fe3lite.serve", "--fifo-dir", str(fifo_dir), "--arch",
                                  "cpu", "--sessions", "0"], stdin=subprocess.DEVNULL, stdout=log, stderr=log)
    served = Served(popen, fifo_dir, log_path, stale)
    yield served
    popen.terminate()
    rc = popen.wait(30)
    assert rc == 128 + 15, served.log()
    assert os.listdir(fifo_dir) == [], "the server left files behind after SIGTERM"


def _policy(sim):
    """Deterministic, observation-dependent policy: argmax of a fixed random linear map."""
    g = torch.Generator().manual_seed(0)
    w = torch.randn(sim.obs.shape[1], sim.n_actions, generator=g)
    return torch.argmax(sim.obs @ w + 0.01 * torch.arange(sim.n_actions), dim=1)


def _recorder(log):
    def on_event(kind, sim, rows):
        log.append((kind, sim.state.clone(), sim.flags.clone(), sim.obs.clone()))
    return on_event


def test_stale_directory_was_recovered(server):
    with server.connect() as sim:          # the server came up on the stale directory and serves
        sim.ping()
    assert not os.path.exists("/dev/shm" + server.stale_segment)
    log = server.log()
    assert "recovered stale FIFO directory" in log and server.stale_segment in log


def test_same_seeds_same_trajectories_and_rewards(server):
    """The same scenario set and policy give bit-identical buffers at every step, in-process
    and remote, over several chunks, with fly-out."""
    scen = fe3lite.generate("paper", 40, seed=11, params={"side": "both"})
    local_log, remote_log = [], []
    local = fe3lite.Simulator(B)
    out_local = rollout.run(local, scen, _policy, on_event=_recorder(local_log))
    with server.connect() as sim:
        out_remote = rollout.run(sim, scen, _policy, on_event=_recorder(remote_log))
    assert len(local_log) == len(remote_log) > 3 * 40 / B
    for (k1, s1, f1, o1), (k2, s2, f2, o2) in zip(local_log, remote_log):
        assert k1 == k2
        assert torch.equal(f1, f2) and torch.equal(o1, o2)
        assert torch.equal(s1.view(torch.int32), s2.view(torch.int32))     # bitwise, NaN/inf included
    rewards = [s[:, S.reward] for k, s, _, _ in remote_log if k == "step"]
    assert any(bool((r != 0).any()) for r in rewards)
    for k in out_local.columns:
        assert (out_local[k] == out_remote[k]).all(), k


def test_buffers_are_views_of_one_shared_mapping(server):
    with server.connect() as sim:
        raw = sim._session.block.raw
        lo, hi = raw.data_ptr(), raw.data_ptr() + raw.numel()
        for t in (sim.params, sim.state, sim.flags, sim.obs, sim.action_buffer, sim.scenario_buffer,
                  sim.mask_buffer):
            assert lo <= t.data_ptr() and t.data_ptr() + t.numel() * t.element_size() <= hi
        # the mapping is the server's (already unlinked) POSIX segment, not private memory
        with open("/proc/self/maps") as f:
            line = next(ln for ln in f if int(ln.split("-")[0], 16) == lo)
        assert "/dev/shm/fe3lite-" in line and "(deleted)" in line and line.split()[1].startswith("rw-s")
        # a write by the agent is seen by the simulator with nothing sent but a message
        sim.reset(fe3lite.generate("paper", B, seed=3))
        assert bool(sim.connected.all())
        sim.flags[0, F.phase] = Phase.ENDED
        before = sim.state.clone()
        sent, received = sim.pipe_bytes
        sim.step(torch.full((B,), 45))
        assert sim.pipe_bytes == (sent + P.HEADER_SIZE, received + P.HEADER_SIZE)
        assert torch.equal(sim.state[0], before[0])                 # row 0 left alone
        assert not torch.equal(sim.state[1:, S.time_s], before[1:, S.time_s])


def test_errors_cross_the_pipe_with_the_in_process_messages(server):
    local = fe3lite.Simulator(B)
    scen = fe3lite.generate("paper", B, seed=4)
    local.reset(scen)
    bad = torch.full((B,), 45)
    bad[3] = 91
    with pytest.raises(ValueError) as want:
        local.step(bad)
    table = scen.tensor("cpu").clone()
    table[2, 5] = float("nan")
    with pytest.raises(ScenarioError) as want_scen:
        local.reset(table)
    with server.connect() as sim:
        sim.reset(scen)
        snap = sim.snapshot()
        with pytest.raises(ValueError) as got:
            sim.step(bad)
        assert str(got.value) == str(want.value)
        with pytest.raises(ScenarioError) as got_scen:
            sim.reset(table)
        assert str(got_scen.value) == str(want_scen.value)
        sent = sim.pipe_bytes
        with pytest.raises(TypeError, match="action: dtype is torch.int32, expected torch.int64"):
            sim.step(bad.int())                                     # refused here, nothing sent
        assert sim.pipe_bytes == sent
        with pytest.raises(ValueError, match="max_steps=0 is invalid"):
            sim.flyout(max_steps=0)
        sim.ping()                                                  # the session goes on
        after = sim.snapshot()
        assert all(torch.equal(snap[k], after[k]) for k in snap)    # failed requests touched nothing


def test_remote_sim_has_the_simulator_interface(server):
    public = {n for n in dir(fe3lite.Simulator) if not n.startswith("_")}
    public |= {"batch_size", "config", "device", "n_actions", "params", "state", "flags", "obs"}
    with server.connect() as sim:
        missing = sorted(n for n in public if not hasattr(sim, n))
        assert missing == []
        local = fe3lite.Simulator(B)
        for name in ("state", "flags", "obs", "params"):
            a, b = getattr(sim, name), getattr(local, name)
            assert (a.dtype, a.shape, a.device) == (b.dtype, b.shape, b.device), name
        assert torch.equal(sim.params, local.params)                # the server packed the same config
        assert sim.column("own_x").shape == (B,) and sim.n_actions == local.n_actions


def test_non_default_config_is_honoured(server):
    cfg = fe3lite.SimConfig(decision_dt_s=2.0, substep_dt_s=0.5, max_offset_deg=30)
    scen = fe3lite.generate("paper", B, seed=8)
    local = fe3lite.Simulator(B, cfg)
    local.reset(scen)
    with server.connect(config=cfg) as sim:
        assert sim.n_actions == 61
        sim.reset(scen)
        for _ in range(5):
            a = _policy(local)
            local.step(a)
            sim.step(a)
        assert torch.equal(sim.state, local.state) and torch.equal(sim.params, local.params)


def test_version_mismatch_is_refused(server, monkeypatch):
    monkeypatch.setattr(P, "VERSION", 2)
    with pytest.raises(HandshakeRefused, match="protocol version mismatch: the client speaks version 2, "
                                               "the server speaks version 1"):
        server.connect()


def test_layout_mismatch_is_refused_naming_the_difference(server, monkeypatch):
    real = P.buffer_table

    def renamed(batch_size):
        out = []
        for b in real(batch_size):
            if b.name == "state":
                b = P.Buffer(b.name, b.dtype, b.shape, b.offset,
                             tuple("own_east" if c == "own_x" else c for c in b.columns))
            out.append(b)
        return tuple(out)

    monkeypatch.setattr(P, "buffer_table", renamed)
    i = STATE.index("own_x")
    with pytest.raises(HandshakeRefused, match=rf"layout mismatch \(client vs server\): column state\[{i}\]: "
                                               r"client 'own_east', server 'own_x'"):
        server.connect()
    monkeypatch.undo()
    with server.connect() as sim:                                   # the server goes on serving
        sim.ping()


def test_one_agent_at_a_time(server):
    with server.connect() as first:
        with pytest.raises(IPCError, match=f"is serving client pid {os.getpid()}"):
            server.connect(timeout_s=0.3)
        first.ping()


def test_connecting_to_a_missing_or_stale_directory_fails_clearly(tmp_path):
    with pytest.raises(IPCError, match="no simulator is serving"):
        RemoteSim(4, fifo_dir=str(tmp_path), timeout_s=0.2)
    C.write_info(str(tmp_path), {"pid": dead_pid(), "protocol": P.VERSION})
    with pytest.raises(IPCError, match="stale FIFO directory .* is not running"):
        RemoteSim(4, fifo_dir=str(tmp_path), timeout_s=0.2)


def test_torchrl_env_runs_on_the_remote_simulator(server):
    from torchrl.envs.utils import check_env_specs

    from rl.env import Fe3liteEnv

    scen = fe3lite.generate("paper", 24, seed=5)
    local_env = Fe3liteEnv(fe3lite.Simulator(8), scen)
    with server.connect(batch_size=8) as sim:
        env = Fe3liteEnv(sim, scen)
        check_env_specs(env)
        check_env_specs(local_env)          # same calls on both, so both schedules stay in step
        torch.manual_seed(1)
        remote = env.rollout(30, break_when_any_done=False)
        torch.manual_seed(1)
        local = local_env.rollout(30, break_when_any_done=False)
    for key in (("next", "observation"), ("next", "reward"), ("next", "terminated"), "action", "scenario"):
        assert torch.equal(remote[key], local[key]), key


def test_make_simulator_switches_modes(server):
    from fe3lite.ipc import make_simulator

    assert isinstance(make_simulator(4), fe3lite.Simulator)
    with make_simulator(4, fifo_dir=server.dir, timeout_s=30.0) as sim:
        assert isinstance(sim, RemoteSim)
    with pytest.raises(TypeError, match="remote=True only"):
        make_simulator(4, timeout_s=1.0)


def test_close_is_idempotent_and_later_calls_fail_clearly(server):
    sim = server.connect()
    sim.close()
    sim.close()
    assert sim.closed
    with pytest.raises(IPCError, match="closed"):
        sim.ping()
