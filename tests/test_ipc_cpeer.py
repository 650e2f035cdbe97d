"""The protocol is language-neutral: a simulator written in C from docs/protocol.md
(examples/c_peer/fe3_peer.c, trivial dynamics) is driven by the Python RemoteSim, through
fe3lite.rollout.run, unchanged. Compiled here with the system C compiler; skipped without one."""

import os
import pathlib
import shutil
import signal
import subprocess
import threading
import time

import numpy as np
import pytest
import torch

import fe3lite
from fe3lite import rollout
from fe3lite.ipc import HandshakeRefused, PeerDied, PeerTimeout, RemoteSim
from fe3lite.ipc import protocol as P
from fe3lite.layout import FLAGS, OBS_DIM, SCENARIO, STATE, F, O, Phase, S
from fe3lite.params import PARAMS

SOURCE = pathlib.Path(__file__).resolve().parents[1] / "examples" / "c_peer" / "fe3_peer.c"
B = 8


@pytest.fixture(scope="module")
def peer_binary(tmp_path_factory):
    cc = shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler (cc) on this machine")
    out = tmp_path_factory.mktemp("cpeer") / "fe3_peer"
    r = subprocess.run([cc, "-std=c11", "-O2", "-Wall", "-Wextra", "-Werror", "-o", str(out), str(SOURCE),
                        "-lrt", "-lm"], capture_output=True, text=True)
    assert r.returncode == 0, f"the C peer does not compile:\n{r.stderr}"
    return str(out)


class Peer:
    def __init__(self, binary, fifo_dir):
        self.dir = str(fifo_dir)
        self.popen = subprocess.Popen([binary, self.dir], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT)

    def connect(self, config=None, **kw):
        kw.setdefault("timeout_s", 5.0)
        return RemoteSim(B, config, fifo_dir=self.dir, **kw)

    def finish(self, timeout=5.0):
        rc = self.popen.wait(timeout)
        return rc, self.popen.stdout.read().decode(errors="replace")

    def kill(self):
        if self.popen.poll() is None:
            self.popen.kill()             # SIGKILL ends a stopped process too, without running it again
            self.popen.wait()


@pytest.fixture
def peer(peer_binary, tmp_path):
    p = Peer(peer_binary, tmp_path / "fifos")
    yield p
    p.kill()


class TrivialTwin:
    """The C peer's dynamics in NumPy/torch float32, with the Simulator interface rollout.run uses."""

    TRIVIAL_STEPS = 10

    def __init__(self, batch_size):
        self.batch_size, self.device, self.n_actions = batch_size, torch.device("cpu"), 91
        self.state = torch.zeros(batch_size, len(STATE))
        self.flags = torch.zeros(batch_size, len(FLAGS), dtype=torch.int32)
        self.obs = torch.zeros(batch_size, OBS_DIM)

    @property
    def connected(self):
        return self.flags[:, F.phase] == Phase.CONNECTED

    def _obs(self, rows):
        s = self.state.numpy()
        o = self.obs.numpy()
        o[rows, O.own_x] = np.clip(s[rows, S.own_x] / np.float32(4000), -1, 1)
        o[rows, O.own_y] = np.clip(s[rows, S.own_y] / np.float32(4000), -1, 1)

    def reset(self, src, mask):
        m = mask.numpy()
        s, f = self.state.numpy(), self.flags.numpy()
        s[m, :len(SCENARIO)] = src.numpy()[m]
        s[m, S.own_x], s[m, S.own_y] = s[m, S.own_x0], s[m, S.own_y0]
        for c in (S.time_s, S.reward, S.offset_deg):
            s[m, c] = 0
        f[m, F.phase] = Phase.CONNECTED
        for c in (F.terminated, F.truncated, F.steps):
            f[m, c] = 0
        self._obs(m)

    def step(self, action):
        s, f = self.state.numpy(), self.flags.numpy()
        c = f[:, F.phase] == Phase.CONNECTED
        off = (action.numpy() - 45).astype(np.float32)
        s[c, S.own_x] = s[c, S.own_x] + off[c]
        s[c, S.own_y] = s[c, S.own_y] + s[c, S.own_airspeed] * np.float32(1.0)
        s[c, S.time_s] = s[c, S.time_s] + np.float32(1.0)
        s[c, S.offset_deg] = off[c]
        s[c, S.reward] = np.float32(-0.01) * np.abs(off[c])
        f[c, F.steps] += 1
        f[c, F.last_action] = action.numpy()[c]
        self._obs(c)
        done = c & (f[:, F.steps] >= self.TRIVIAL_STEPS)
        f[done, F.phase] = Phase.ENDED
        f[done, F.terminated] = 1

    def flyout(self, mask=None, max_steps=None):
        f = self.flags.numpy()
        m = mask.numpy() & np.isin(f[:, F.phase], (Phase.ENDED, Phase.FLYOUT))
        f[m, F.phase] = Phase.FLYOUT_DONE


def _policy(sim):
    # depends on what the peer wrote into obs, so the two sides really take turns
    return (45 + torch.round(sim.obs[:, O.own_y] * 40)).long() % 91


def _record(log):
    return lambda kind, sim, rows: log.append((kind, sim.state.clone(), sim.flags.clone(), sim.obs.clone()))


def test_c_peer_serves_a_rollout_that_matches_its_twin_bit_for_bit(peer):
    scen = fe3lite.generate("paper", 20, seed=3, params={"side": "both"})
    remote_log, twin_log = [], []
    with peer.connect() as sim:
        assert int(sim.params[PARAMS.index("n_actions")]) == 91 and sim.params[0] == 0   # written by the C peer
        out = rollout.run(sim, scen, _policy, on_event=_record(remote_log))
        bad = torch.full((B,), 45)
        bad[5] = -1
        with pytest.raises(ValueError, match=r"action\[5\] = -1 is out of range: must be an index in 0..90"):
            sim.step(bad)
        sim.ping()
    rc, log = peer.finish()
    twin_out = rollout.run(TrivialTwin(B), scen, _policy, on_event=_record(twin_log))
    assert len(remote_log) == len(twin_log) > 20
    for (k1, s1, f1, o1), (k2, s2, f2, o2) in zip(remote_log, twin_log):
        assert k1 == k2 and torch.equal(f1, f2) and torch.equal(o1, o2)
        assert torch.equal(s1, s2)
    assert (out["steps"] == 10).all() and (out["phase"] == Phase.FLYOUT_DONE).all()
    for k in out.columns:
        assert (out[k] == twin_out[k]).all(), k
    assert rc == 0, log
    assert os.listdir(peer.dir) == []


def test_c_peer_refuses_another_protocol_version(peer, monkeypatch):
    monkeypatch.setattr(P, "VERSION", 2)
    with pytest.raises(HandshakeRefused, match="protocol version mismatch: the client speaks version 2, "
                                               "the C peer speaks version 1"):
        peer.connect()
    rc, log = peer.finish()
    assert rc == 4 and "handshake refused" in log
    assert os.listdir(peer.dir) == []


def test_c_peer_checks_the_layout_it_is_sent(peer, monkeypatch):
    real = P.buffer_table

    def renamed(batch_size):
        return tuple(P.Buffer(b.name, b.dtype, b.shape, b.offset,
                              tuple("own_east" if (b.name, c) == ("state", "own_x") else c for c in b.columns))
                     for b in real(batch_size))

    monkeypatch.setattr(P, "buffer_table", renamed)
    with pytest.raises(HandshakeRefused, match="column state 'own_x' is missing"):
        peer.connect()
    assert peer.finish()[0] == 4


def test_client_refuses_a_welcome_that_does_not_fit_its_config(peer):
    cfg = fe3lite.SimConfig(max_offset_deg=30)          # 61 actions; the C peer only knows 91
    with pytest.raises(HandshakeRefused, match="n_actions: the client expects 61, the simulator answered 91"):
        peer.connect(config=cfg)
    rc, log = peer.finish()
    assert rc == 4 and "the client refused the handshake: n_actions" in log
    assert os.listdir(peer.dir) == []


def test_c_peer_killed_mid_step_the_client_raises_and_cleans_up(peer):
    sim = peer.connect()
    sim.reset(fe3lite.generate("paper", B, seed=1))
    pid = peer.popen.pid
    os.kill(pid, signal.SIGSTOP)
    killer = threading.Timer(0.3, os.kill, (pid, signal.SIGKILL))
    killer.start()
    t0 = time.monotonic()
    with pytest.raises(PeerDied, match=f"simulator server pid {pid} is gone"):
        sim.step(torch.full((B,), 45))
    assert time.monotonic() - t0 < 5.0
    killer.join()
    assert os.listdir(peer.dir) == [], "the client left the dead peer's FIFOs or info file"
    assert not os.path.exists(f"/dev/shm/fe3lite-cpeer-{pid}")


def test_hung_peer_times_out_and_a_new_peer_recovers_its_directory(peer, peer_binary):
    sim = peer.connect(reply_timeout_s=0.5)
    os.kill(peer.popen.pid, signal.SIGSTOP)
    t0 = time.monotonic()
    with pytest.raises(PeerTimeout, match="still running"):
        sim.ping()
    assert time.monotonic() - t0 < 3.0
    peer.kill()                                   # a crash: its FIFOs and info file stay behind
    assert sorted(os.listdir(peer.dir)) == sorted([P.INFO, P.TO_AGENT, P.TO_SIM])
    again = Peer(peer_binary, peer.dir)
    try:
        with again.connect() as sim2:
            sim2.reset(fe3lite.generate("paper", B, seed=2))
            sim2.step(torch.full((B,), 46))
            assert (sim2.column("own_x") == sim2.column("own_x0") + 1).all()
        rc, log = again.finish()
        assert rc == 0 and "recovered stale FIFO directory" in log
        assert os.listdir(peer.dir) == []
    finally:
        again.kill()


def test_an_interrupted_request_does_not_desynchronise_the_session(peer, monkeypatch):
    sim = peer.connect()
    sim.reset(fe3lite.generate("paper", B, seed=6))
    chan = sim._session.chan
    real_recv = chan.recv

    def interrupted(*a, **k):                     # Ctrl-C while waiting: the answer stays in the pipe
        monkeypatch.setattr(chan, "recv", real_recv)
        raise KeyboardInterrupt

    monkeypatch.setattr(chan, "recv", interrupted)
    with pytest.raises(KeyboardInterrupt):
        sim.step(torch.full((B,), 47))
    sim.step(torch.full((B,), 47))                # reads the owed DONE first, then its own
    assert (sim.column("steps") == 2).all()
    assert (sim.column("own_x") == sim.column("own_x0") + 4).all()
    sim.close()
    assert peer.finish()[0] == 0
