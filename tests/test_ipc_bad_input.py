"""Bad input and misuse in the process-separated mode: a closed or broken ``RemoteSim``, a
malformed or lying ``server.info``, garbage bytes in a FIFO. Each ends in one clear error
(never a segfault, a traceback from the server, or a misleading message).
"""

import os
import subprocess
import sys

import pytest
import torch

import fe3lite
from fe3lite.ipc import IPCError, PeerDied, ProtocolError, RemoteSim
from fe3lite.ipc import channel as C
from fe3lite.ipc import protocol as P

B = 8


@pytest.fixture
def unrelated_process():
    """A live process that is not a simulator (what a reused pid points to)."""
    p = subprocess.Popen(["sleep", "60"])
    yield p.pid
    p.kill()
    p.wait()


def test_a_closed_remote_sim_raises_on_every_later_call_and_old_views_stay_readable():
    sim = RemoteSim(B, timeout_s=30.0)
    sim.reset(fe3lite.generate("paper", B, seed=1))
    obs = sim.obs                           # a view taken before close
    before = obs.clone()
    sim.close()
    calls = {"step": lambda: sim.step(torch.zeros(B, dtype=torch.int64)),
             "reset": lambda: sim.reset(fe3lite.generate("paper", B, seed=1)),
             "ping": sim.ping, "flyout": sim.flyout, "obs": lambda: sim.obs, "state": lambda: sim.state,
             "phase": lambda: sim.phase, "column": lambda: sim.column("own_x")}
    for name, call in calls.items():
        with pytest.raises(PeerDied, match=r"closed \(RemoteSim.close\(\) was called\)"):
            call()
    assert torch.equal(obs, before)         # the mapping lives as long as a view does


def test_after_the_server_died_reading_the_buffers_raises_instead_of_crashing():
    import signal

    sim = RemoteSim(B, timeout_s=30.0)
    sim.reset(fe3lite.generate("paper", B, seed=1))
    os.kill(sim.server_pid, signal.SIGKILL)
    with pytest.raises(PeerDied, match="killed by signal 9"):
        sim.step(torch.zeros(B, dtype=torch.int64))
    for call in (lambda: sim.obs, lambda: sim.flags, sim.ping, lambda: sim.step(torch.zeros(B, dtype=torch.int64))):
        with pytest.raises(PeerDied, match=r"session with the simulator is over: .*killed by signal 9$"):
            call()
    sim.close()


def test_garbage_bytes_in_the_request_fifo_are_reported_as_a_protocol_error():
    sim = RemoteSim(B, timeout_s=30.0)
    sim.reset(fe3lite.generate("paper", B, seed=1))
    fd = os.open(os.path.join(sim.fifo_dir, P.TO_SIM), os.O_WRONLY | os.O_NONBLOCK)
    os.write(fd, b"\xde\xad\xbe\xef" * 5)       # one header's worth of noise from a third process
    os.close(fd)
    with pytest.raises(ProtocolError, match=r"the simulator ended the session: protocol error on to_sim.fifo: "
                                            r"bad magic 0xefbeadde") as e:
        sim.step(torch.zeros(B, dtype=torch.int64))
    assert "gone" not in str(e.value).split("\n")[0]
    with pytest.raises(PeerDied, match="session with the simulator is over: the simulator ended the session"):
        sim.ping()
    sim.close()


@pytest.mark.parametrize("content, why", [
    (b"\xff\xfe\x00garbage\x80", "not ASCII text"),
    (b"pid abc\nprotocol 1\n", r"line 1 'pid abc': pid must be an integer >= 1"),
    (b"protocol 1\ndevice cpu\n", "it has no 'pid' line"),
    (b"pid 12\nclient_pid -3\n", r"line 2 'client_pid -3': client_pid must be an integer >= 0"),
])
def test_a_malformed_server_info_is_refused_by_name_on_both_sides(tmp_path, content, why):
    (tmp_path / P.INFO).write_bytes(content)
    with pytest.raises(IPCError, match=rf"{P.INFO} is malformed: {why}"):
        RemoteSim(4, fifo_dir=str(tmp_path), timeout_s=5.0)          # at once: no server can replace it
    with pytest.raises(IPCError, match=rf"{P.INFO} is malformed: {why}"):
        C.recover_dir(str(tmp_path))                                # what a server starting there does
    assert (tmp_path / P.INFO).read_bytes() == content              # a file we do not understand stays


def test_a_server_started_on_a_malformed_server_info_exits_2_with_one_line(tmp_path):
    (tmp_path / P.INFO).write_bytes(b"\x7fELF\x02\x01\x01\x00\xff\xfe binary")
    r = subprocess.run([sys.executable, "-m", "fe3lite.serve", "--fifo-dir", str(tmp_path), "--arch", "cpu"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("fe3lite.serve[")]
    assert len(lines) == 1 and f"cannot start: {tmp_path}/{P.INFO} is malformed: not ASCII text" in lines[0]


def test_a_reused_pid_is_not_taken_for_a_running_simulator(tmp_path, unrelated_process):
    d = str(tmp_path)
    assert C.pid_alive(unrelated_process) and not C.simulator_alive(d, unrelated_process)
    for name in (P.TO_SIM, P.TO_AGENT):
        os.mkfifo(tmp_path / name)
    C.write_info(d, {"pid": unrelated_process, "protocol": P.VERSION, "device": "cpu"})
    with pytest.raises(IPCError, match=rf"stale FIFO directory .*pid {unrelated_process}\) recorded in "
                                       rf"server.info is not running \(or is not a simulator"):
        RemoteSim(4, fifo_dir=d, timeout_s=0.3)
    removed = C.recover_dir(d)                                     # a new server may take the directory
    assert f"{P.INFO} of pid {unrelated_process}, which is not a simulator serving it" in removed
    assert os.listdir(d) == []


def test_a_live_simulator_is_recognised_by_its_open_fifo(tmp_path):
    d = str(tmp_path)
    os.mkfifo(tmp_path / P.TO_SIM)
    fd = C.open_read(os.path.join(d, P.TO_SIM))     # this process now "serves" d
    try:
        assert C.simulator_alive(d, os.getpid())
        C.write_info(d, {"pid": os.getpid(), "protocol": P.VERSION})
        os.unlink(tmp_path / P.TO_SIM)
        os.mkfifo(tmp_path / P.TO_SIM)             # a different FIFO under the same name: not ours
        assert not C.simulator_alive(d, os.getpid())
    finally:
        os.close(fd)
