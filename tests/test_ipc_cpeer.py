"""The C peer (examples/c_peer/fe3_peer.c), a simulator written in C from docs/protocol.md and
docs/spec.md, is driven by the Python RemoteSim through fe3lite.rollout.run, unchanged, and flies
what the Taichi kernels fly: an independent implementation of the model (double precision,
headings as angles, its own power model) checked against fe3lite.Simulator on the same scenarios
and actions. Compiled here with the system C compiler; skipped without one."""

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
from fe3lite import evalsets, rollout
from fe3lite.ipc import HandshakeRefused, PeerDied, PeerTimeout, RemoteSim
from fe3lite.ipc import protocol as P
from fe3lite.layout import FLAGS, SCENARIO, STATE, F, Phase, S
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

    def connect(self, config=None, batch_size=B, **kw):
        kw.setdefault("timeout_s", 5.0)
        return RemoteSim(batch_size, config, fifo_dir=self.dir, **kw)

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


# Tolerances of the comparison: the kernels accumulate positions in float32 (tenths of a metre
# over an episode), the C peer in float64. Discrete outcomes (phase, flags, counters) must agree
# exactly, except that an ownship's arrival at its destination (end of a fly-out, or of a
# scenario without conflict) may fall one substep apart: a tenth of a second, and that
# substep's energy and path.
TOLERANCE = {"m": 1.0, "s": 0.05, "J": 5.0, "W": 1e-3, "-": 1e-4, "deg": 1e-4, "m/s": 0.0}
ARRIVAL_SLACK = {"time_s": 0.1, "arrival_time_s": 0.1, "own_energy_j": 15.0, "own_path_m": 2.0, "substeps": 1}


def _compare(py, c, where):
    pf, cf = py.flags.numpy(), c.flags.numpy()
    assert np.array_equal(pf[:, F.own_arrived], cf[:, F.own_arrived]), f"{where}: flags own_arrived"
    arrived = pf[:, F.own_arrived] != 0
    for k, name in enumerate(FLAGS.names):
        slack = np.where(arrived, ARRIVAL_SLACK.get(name, 0), 0)
        assert np.all(np.abs(pf[:, k] - cf[:, k]) <= slack), f"{where}: flags {name}: {pf[:, k]} vs {cf[:, k]}"
    ps, cs = py.state.numpy().astype(np.float64), c.state.numpy().astype(np.float64)
    n_scen = len(SCENARIO)
    assert np.array_equal(ps[:, :n_scen], cs[:, :n_scen]), f"{where}: the scenario columns differ"
    for k, col in enumerate(STATE.columns):
        a, b = ps[:, k], cs[:, k]
        tol = TOLERANCE[col.unit] + np.where(arrived, ARRIVAL_SLACK.get(col.name, 0.0), 0.0)
        if col.name == "extra_energy_j":     # dE_t at the end of the episode uses the flown energy
            tol = tol + np.where(arrived, ARRIVAL_SLACK["own_energy_j"], 0.0)
        diff = np.where(np.isinf(a) & (a == b), 0.0, np.abs(a - b))
        i = int(np.argmax(diff - tol))
        assert np.all(diff <= tol), (f"{where}: state {col.name}: Taichi {a[i]} vs C {b[i]} (row {i}, "
                                     f"tolerance {tol[i]} {col.unit})")
    assert np.abs(py.obs.numpy() - c.obs.numpy()).max() <= 1e-3, f"{where}: obs"


def _held_offsets(sim):
    """A policy that reads only the scenario (not the observation, whose float32 noise would make the
    two simulators' choices diverge): a per-scenario offset in [-30, 30] deg held 40 s, then straight."""
    offset = torch.remainder(torch.round(sim.state[:, S.intr_x0]), 61).long() - 30
    return torch.where(sim.flags[:, F.steps] < 40, 45 + offset, torch.full_like(offset, 45))


SCENARIO_PARAMS = {"side": "both", "wind_speed_m_s": [0, 8], "crossing_time_offset_s": [-5, 5],
                   "own_speed_m_s": [12, 20], "altitude_offset_m": [-10, 40]}


def test_c_peer_flies_the_taichi_kernels_trajectories(peer):
    n = 32
    scen = fe3lite.generate("paper", n, seed=11, params=SCENARIO_PARAMS)
    reward = fe3lite.config.RewardConfig.named("paper-km")
    cfg = fe3lite.SimConfig(resolution_margin=0.05, reward=reward)
    py = fe3lite.Simulator(n, cfg)
    with peer.connect(config=cfg, batch_size=n) as c:
        assert int(c.params[PARAMS.index("n_actions")]) == 91          # written by the C peer
        py.reset(scen)
        c.reset(scen)
        _compare(py, c, "after reset")
        phases = set(py.flags[:, F.phase].tolist())
        assert Phase.CONNECTED in phases and Phase.NO_CONFLICT in phases   # altitude offsets >= 30.48 m
        t = 0
        while py.connected.any():
            a = _held_offsets(py)
            py.step(a)
            c.step(a)
            t += 1
            _compare(py, c, f"after step {t}")
        ended = py.flags[:, F.phase] == Phase.ENDED
        py.flyout(ended)
        c.flyout(ended)
        _compare(py, c, "after fly-out")
        assert 0 < int(py.column("resolved").sum()) and 0 < int(py.column("nmac").sum())
    assert peer.finish()[0] == 0


def test_c_peer_and_kernels_agree_on_every_held_offset_with_late_detection(peer):
    """The exhaustive search's workload, on the late-detection stress set (look-ahead 90 s, read by
    the C peer from the HELLO config): every offset held to the end of the episode, then the
    fly-out. Large offsets held long make the fly-out turn far back, where an arrival rule that
    declares a destination passed while still turning would cut the fly-out short."""
    es = evalsets.get("stress_late", 10)
    n = len(es) * 91
    scen = es.scenarios.select(np.repeat(np.arange(len(es)), 91))
    action = torch.arange(91).repeat(len(es))
    py = fe3lite.Simulator(n, es.sim_config)
    with peer.connect(config=es.sim_config, batch_size=n) as c:
        py.reset(scen)
        c.reset(scen)
        _compare(py, c, "after reset")
        while py.connected.any() or c.connected.any():
            py.step(action)
            c.step(action)
        ended = py.flags[:, F.phase] == Phase.ENDED
        left, path_before = c.column("dist_to_dest_m").clone(), c.column("own_path_m").clone()
        py.flyout(ended)
        c.flyout(ended)
        for k in ("resolved", "nmac", "truncated", "phase", "own_arrived"):
            assert torch.equal(py.column(k), c.column(k)), k
        apart = py.column("steps") != c.column("steps")       # a resolution one step apart (see below)
        assert int(apart.sum()) <= n // 50 and bool(((py.column("steps") - c.column("steps")).abs() <= 1).all())
        same = ~apart
        assert bool((c.column("own_path_m") - path_before >= left - 1.0)[ended].all())   # every fly-out is flown
        # min_sep_after_m is sampled once per substep: an arrival one substep apart moves it by up to a
        # substep of relative motion (40 m/s x 0.1 s)
        for k, tol in (("own_path_m", 2.0), ("own_energy_j", 20.0), ("min_sep_after_m", 5.0)):
            d = (py.column(k) - c.column(k)).abs()[same & ended]
            assert bool((d <= tol).all()), f"{k}: Taichi and C differ by {float(d.max())} (tolerance {tol})"
    assert peer.finish()[0] == 0


def test_c_peer_serves_a_rollout_with_the_simulators_outcomes(peer):
    scen = fe3lite.generate("paper", 20, seed=3, params=SCENARIO_PARAMS)
    with peer.connect() as sim:
        out = rollout.run(sim, scen, _held_offsets)
        bad = torch.full((B,), 45)
        bad[5] = -1
        with pytest.raises(ValueError, match=r"action\[5\] = -1 is out of range: must be an index in 0..90"):
            sim.step(bad)
        sim.ping()
    rc, log = peer.finish()
    want = rollout.run(fe3lite.Simulator(B), scen, _held_offsets)
    for k in ("phase", "terminated", "truncated", "resolved", "nmac", "connect_time_s"):
        assert np.array_equal(out[k], want[k]), k
    # A resolution is declared when the predicted miss distance of the direct leg reaches R; the
    # kernels' float32 positions (a few centimetres off) can put that one decision step apart
    # from the C peer's (experiments/cpeer_agreement.py: 7 to 45 of 500 scenarios, depending on the
    # set and the policy). Such rows may differ in what follows; every other row must agree.
    steps_apart = out["steps"] != want["steps"]
    assert np.all(np.abs(out["steps"] - want["steps"]) <= 1) and steps_apart.sum() <= 2
    same = ~steps_apart
    for k in ("los_after", "nmac_after"):
        assert np.array_equal(out[k][same], want[k][same]), k
    for k in ("end_time_s", "end_tc_s", "min_sep_connected_m", "min_sep_after_m"):
        assert np.allclose(out[k][same], want[k][same], atol=1.0), k
    assert np.allclose(out["own_energy_j"][same], want["own_energy_j"][same], atol=20.0)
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


def test_c_peer_refuses_a_config_it_does_not_model(peer):
    cfg = fe3lite.SimConfig(power=fe3lite.config.PowerConfig(include_turn_load=True))
    with pytest.raises(HandshakeRefused, match='config: "include_turn_load":true is not modelled by the C peer'):
        peer.connect(config=cfg)
    rc, log = peer.finish()
    assert rc == 4 and "handshake refused" in log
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
            assert (sim2.column("steps") == 1).all()
            assert (sim2.column("offset_deg") == sim2.column("mirror")).all()     # +1 deg, mirrored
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
    assert (sim.column("steps") == 2).all() and (sim.column("agent_time_s") == 2.0).all()
    sim.close()
    assert peer.finish()[0] == 0


def test_cpeer_agreement_script_smoke(peer_binary, monkeypatch, capsys):
    import importlib.util
    import json

    path = SOURCE.parents[2] / "experiments" / "cpeer_agreement.py"
    spec = importlib.util.spec_from_file_location("cpeer_agreement", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    monkeypatch.setattr(script.fe3lite.runtime, "versions", lambda: {"stub": "yes"})
    monkeypatch.setattr("sys.argv", ["cpeer_agreement.py", "--count", "4"])
    script.main()
    record = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert record["count"] == 4 and record["machine"]["cores"] >= 1 and len(record["results"]) == 6
    for r in record["results"]:
        assert r["scenarios"] == 4 and 0 <= r["differ_steps"] <= 4
