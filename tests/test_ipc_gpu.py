"""Process-separated mode on the GPU: the shared block is device memory the server allocates
with cuMemAlloc and the agent opens with cuIpcOpenMemHandle on its cudaIpcMemHandle_t. Needs
CUDA; skipped without it. Runs in a child interpreter because this test process is pinned to
the Taichi CPU backend (conftest)."""

import os
import subprocess
import sys

import pytest

SCRIPT = r"""
import os, signal, sys, threading, time
import torch, fe3lite
from fe3lite import rollout
from fe3lite.ipc import PeerDied, RemoteSim
from fe3lite.ipc import protocol as P

fe3lite.runtime.init("cuda")
b = 256
scen = fe3lite.generate("paper", 2 * b, seed=21, params={"side": "both"})

def policy(sim):
    g = torch.Generator(device=sim.device).manual_seed(0)
    w = torch.randn(sim.obs.shape[1], sim.n_actions, generator=g, device=sim.device)
    return torch.argmax(sim.obs @ w, dim=1)

def record(log):
    return lambda kind, sim, rows: log.append((sim.state.clone(), sim.flags.clone(), sim.obs.clone()))

local_log, remote_log = [], []
local = fe3lite.Simulator(b)
out_local = rollout.run(local, scen, policy, on_event=record(local_log))
sim = RemoteSim(b, device="cuda")
assert sim.state.is_cuda and sim.state.device == local.state.device
raw = sim._session.block.raw
assert raw.data_ptr() <= sim.state.data_ptr() < raw.data_ptr() + raw.numel()
out_remote = rollout.run(sim, scen, policy, on_event=record(remote_log))
assert len(local_log) == len(remote_log) > 4
for (s1, f1, o1), (s2, f2, o2) in zip(local_log, remote_log):
    assert torch.equal(f1, f2) and torch.equal(o1, o2)
    assert torch.equal(s1.view(torch.int32), s2.view(torch.int32))
for k in out_local.columns:
    assert (out_local[k] == out_remote[k]).all(), k
sent, received = sim.pipe_bytes
sim.reset(scen.tensor("cuda")[:b].contiguous())
sim.step(torch.full((b,), 45, device="cuda"))
assert sim.pipe_bytes == (sent + 2 * P.HEADER_SIZE, received + 2 * P.HEADER_SIZE)
# the server killed mid-step on the GPU path
pid = sim.server_pid
os.kill(pid, signal.SIGSTOP)
threading.Timer(0.3, os.kill, (pid, signal.SIGKILL)).start()
t0 = time.monotonic()
try:
    sim.step(torch.full((b,), 45, device="cuda"))
    raise AssertionError("no error after the server was killed")
except PeerDied:
    assert time.monotonic() - t0 < 5.0
assert not os.path.exists(sim.fifo_dir)
print("ok")
"""


@pytest.mark.gpu
def test_cuda_ipc_path_matches_in_process_cuda():
    env = dict(os.environ, FE3LITE_ARCH="cuda")
    r = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "ok" in r.stdout, r.stdout[-3000:] + r.stderr[-3000:]


LEAK_SCRIPT = r"""
import subprocess, sys, tempfile, time
import torch, fe3lite
from fe3lite.ipc import RemoteSim

d = tempfile.mkdtemp()
server = subprocess.Popen([sys.executable, "-m", "fe3lite.serve", "--fifo-dir", d, "--sessions", "0", "--arch", "cuda"])
b = 65536                    # a block of about 25 MB
free = []
try:
    for k in range(6):
        # timeout_s: the first connection waits for the server to start
        with RemoteSim(b, device="cuda", fifo_dir=d, timeout_s=120) as sim:
            sim.ping()
        time.sleep(0.5)          # the server ends the session after the client's SHUTDOWN
        free.append(torch.cuda.mem_get_info()[0])
finally:
    server.terminate()
    server.wait(30)
block = fe3lite.ipc.protocol.total_bytes(fe3lite.ipc.protocol.buffer_table(b))
# after the first session, the device's free memory does not shrink by a block per session
assert free[1] - free[-1] < 2 * block, (free, block)
print("ok")
"""


@pytest.mark.gpu
def test_cuda_ipc_sessions_do_not_leak_a_block_each():
    """A server serving session after session frees each session's block: the agent has no
    reference count to release (torch's IPC handles needed one, which raw clients never did)."""
    env = dict(os.environ, FE3LITE_ARCH="cuda")
    r = subprocess.run([sys.executable, "-c", LEAK_SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "ok" in r.stdout, r.stdout[-3000:] + r.stderr[-3000:]
