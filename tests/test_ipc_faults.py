"""Faults in the process-separated mode: a peer killed with SIGKILL in the middle of a step,
on either side, is noticed within the timeout, and the survivor leaves nothing behind in
/dev/shm or in the FIFO directory.

"Mid-step" is made deterministic with SIGSTOP: the server is frozen, the step request is
sent (the client is then waiting for DONE), and only then is the victim killed. The client
that gets killed is a forked copy of the test process (a real process, minus the seconds an
interpreter start-up costs); servers are always fresh ``python -m fe3lite.serve`` processes.
"""

import os
import select
import signal
import subprocess
import sys
import threading
import time

import pytest
import torch

import fe3lite
from fe3lite.ipc import PeerDied, RemoteSim
from fe3lite.ipc import protocol as P

TIMEOUT_S = 5.0   # the documented default: a dead peer must be reported within it


def _segments_of(pid: int) -> list:
    return [n for n in os.listdir("/dev/shm") if n.startswith(f"{P.SHM_PREFIX[1:]}{pid}-")]


def test_server_killed_mid_step_raises_within_the_timeout_and_is_cleaned_up():
    sim = RemoteSim(32, timeout_s=TIMEOUT_S)
    pid, fifo_dir = sim.server_pid, sim.fifo_dir
    sim.reset(fe3lite.generate("paper", 32, seed=2))
    sim.step(torch.full((32,), 45))
    os.kill(pid, signal.SIGSTOP)                  # frozen: the next step cannot be answered
    killer = threading.Timer(0.3, os.kill, (pid, signal.SIGKILL))
    killer.start()
    t0 = time.monotonic()
    with pytest.raises(PeerDied, match=r"simulator server pid \d+ .*killed by signal 9"):
        sim.step(torch.full((32,), 45))           # sent, then waiting for DONE when the kill lands
    waited = time.monotonic() - t0
    killer.join()
    assert 0.3 <= waited < TIMEOUT_S
    assert not os.path.exists(fifo_dir), "the client did not remove the dead server's directory"
    assert _segments_of(pid) == []
    with pytest.raises(PeerDied):                 # the session is over; no call can block now
        sim.ping()
    sim.close()


def _client_child(fifo_dir: str, to_parent: int, from_parent: int):
    """Body of the forked client process: connect, reset, say 'ready', wait for 'go', say
    'stepping' and step (the parent kills it while it waits for DONE). Never returns."""
    try:
        sim = RemoteSim(32, fifo_dir=fifo_dir, timeout_s=120.0)
        sim.reset(fe3lite.generate("paper", 32, seed=2))
        os.write(to_parent, b"ready\n")
        os.read(from_parent, 3)
        os.write(to_parent, b"stepping\n")
        sim.step(torch.full((32,), 45))
        os.write(to_parent, b"stepped\n")
    finally:
        os._exit(0)


def _expect(fd: int, word: bytes, timeout_s: float):
    r, _, _ = select.select([fd], [], [], timeout_s)
    assert r, f"the client did not say {word!r} within {timeout_s} s"
    got = os.read(fd, 64).strip()
    assert got == word, f"the client said {got!r} (empty: it died), expected {word!r}"


def test_client_killed_mid_step_ends_the_server_which_cleans_up(tmp_path):
    fifo_dir = tmp_path / "fifos"
    server = subprocess.Popen([sys.executable, "-m", "fe3lite.serve", "--fifo-dir", str(fifo_dir), "--arch", "cpu"],
                              stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    up_r, up_w = os.pipe()
    down_r, down_w = os.pipe()
    client = os.fork()          # a real second process, without a second interpreter start-up
    if client == 0:
        _client_child(str(fifo_dir), up_w, down_r)
    os.close(up_w)              # so that a child that dies early reads as end-of-file here
    os.close(down_r)
    try:
        _expect(up_r, b"ready", 120.0)
        os.kill(server.pid, signal.SIGSTOP)
        os.write(down_w, b"go\n")
        _expect(up_r, b"stepping", 10.0)
        time.sleep(0.3)                           # STEP is in the pipe; the client waits for DONE
        os.kill(client, signal.SIGKILL)
        os.waitpid(client, 0)
        t0 = time.monotonic()
        os.kill(server.pid, signal.SIGCONT)
        rc = server.wait(TIMEOUT_S)               # noticed within the timeout (TimeoutExpired fails)
        waited = time.monotonic() - t0
        log = server.stdout.read().decode(errors="replace")
    finally:
        os.close(up_r)
        os.close(down_w)
        try:
            os.kill(client, signal.SIGKILL)
            os.waitpid(client, 0)
        except (ProcessLookupError, ChildProcessError):
            pass
        if server.poll() is None:
            os.kill(server.pid, signal.SIGCONT)
            server.kill()
            server.wait()
    assert rc == 3, log
    assert f"client pid {client} is gone" in log
    assert waited < TIMEOUT_S
    assert os.listdir(fifo_dir) == [], "the server left files in the FIFO directory"
    assert _segments_of(server.pid) == []
