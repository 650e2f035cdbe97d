"""SimConfig.obs_ownship: the ownship's block after the Table-2 features (layout.OBS_OWN,
docs/spec.md §4.1), checked against closed forms and the resolution test.

Paper geometry with a crossing-time offset dt (docs/spec.md §1): both vehicles fly at V, the
intruder reaches the conflict point dt after the ownship, relative heading dpsi. Flying the
route, which at the first detection is the direct leg, the relative velocity is
V (u_i - u_o), of norm 2 V sin(dpsi / 2), and the relative position at the ownship's
crossing is -V dt u_i; its component across the relative velocity, the miss distance, is
V |dt| cos(dpsi / 2).
"""

import math

import numpy as np
import pytest
import torch

import fe3lite
from fe3lite import ConfigError, SimConfig
from fe3lite.layout import OBS_DIM, OBS_OWN, F
from fe3lite.sim import MultiSimulator

OWN = SimConfig(obs_ownship=True)
LO = np.array([c.low for c in OBS_OWN.columns])
HI = np.array([c.high for c in OBS_OWN.columns])


def _si(obs):
    """The ownship block of scaled observations, in deg and m."""
    x = obs[:, OBS_DIM:OBS_DIM + len(OBS_OWN)].double().numpy()
    return LO + (x + 1.0) * 0.5 * (HI - LO)


def test_width_and_the_table2_columns_are_unchanged():
    sc = fe3lite.generate("paper", 40, seed=21, params={"side": "both"})
    plain, own = fe3lite.Simulator(40, SimConfig()), fe3lite.Simulator(40, OWN)
    assert OWN.obs_dim == OBS_DIM + 2 and own.obs.shape == (40, 12)
    plain.reset(sc)
    own.reset(sc)
    action = torch.randint(0, 91, (40,), generator=torch.Generator().manual_seed(3))
    for _ in range(6):
        assert torch.equal(plain.obs, own.obs[:, :OBS_DIM])
        assert torch.equal(plain.state, own.state) and torch.equal(plain.flags, own.flags)
        plain.step(action)
        own.step(action)


def test_direct_miss_at_first_detection_is_the_closed_form_miss_distance():
    n = 60
    sc = fe3lite.generate("paper", n, seed=22, params={"side": "both", "crossing_time_offset_s": [-7.0, 7.0]})
    sim = fe3lite.Simulator(n, OWN)
    sim.reset(sc)
    assert sim.connected.all()
    dpsi = np.radians(sc.labels["relative_heading_deg"])
    dt = sc.labels["crossing_time_offset_s"]
    want = 20.0 * np.abs(dt) * np.cos(dpsi / 2)
    got = _si(sim.obs)
    assert np.all(got[:, 0] == 0.0)                     # no decision yet: no offset held
    np.testing.assert_allclose(got[:, 1], want, atol=0.05)
    assert want.max() > 100.0 and want.min() < 10.0      # the set spans near-collisions and near-misses


@pytest.mark.parametrize("action", [0, 30, 45, 52, 90])
def test_own_offset_is_the_held_action_in_the_agent_frame(action):
    n = 30
    sc = fe3lite.generate("paper", n, seed=23, params={"side": "both"})
    sim = fe3lite.Simulator(n, OWN)
    sim.reset(sc)
    assert set(sc.labels["side"]) == {-1.0, 1.0}         # both mirrorings
    for _ in range(3):
        sim.step(torch.full((n,), action, dtype=torch.int64))
        live = sim.connected.numpy()
        np.testing.assert_allclose(_si(sim.obs)[live, 0], action - 45.0, atol=1e-4)


def test_connected_rows_have_an_unclear_direct_leg_and_resolved_rows_a_clear_one():
    n = 200
    sc = fe3lite.generate("paper", n, seed=24, params={"side": "both", "crossing_time_offset_s": [-7.0, 7.0]})
    sim = fe3lite.Simulator(n, OWN)
    sim.reset(sc)
    rng = torch.Generator().manual_seed(5)
    resolved_seen = 0
    radius = OWN.nmac_radius_m
    for _ in range(120):
        live = sim.connected.clone()
        if not live.any():
            break
        sim.step(torch.randint(45, 91, (n,), generator=rng))
        miss = _si(sim.obs)[:, 1]
        still = sim.connected.numpy()
        done = (live & ~sim.connected).numpy() & (sim.flags[:, F.resolved].numpy() != 0)
        assert np.all(miss[still] < radius + 1e-3)
        assert np.all(miss[done] >= radius - 1e-3)
        resolved_seen += int(done.sum())
    assert resolved_seen > 20


def test_multi_intruder_blocks_follow_the_ownship_block():
    sc = fe3lite.generate("multi", 24, seed=25, params={"n_intruders": 3, "paper": {"side": "both"}})
    a = MultiSimulator(24, SimConfig(n_intruders=3, obs_intruders=2))
    b = MultiSimulator(24, SimConfig(n_intruders=3, obs_intruders=2, obs_ownship=True))
    assert b.obs.shape == (24, 10 + 2 + 16)
    a.reset(sc)
    b.reset(sc)
    for _ in range(4):
        assert torch.equal(a.obs[:, :OBS_DIM], b.obs[:, :OBS_DIM])
        assert torch.equal(a.obs[:, OBS_DIM:], b.obs[:, OBS_DIM + 2:])
        a.step(torch.full((24,), 60, dtype=torch.int64))
        b.step(torch.full((24,), 60, dtype=torch.int64))
    live = b.connected.numpy()
    np.testing.assert_allclose(_si(b.obs)[live, 0], 15.0, atol=1e-4)


def test_one_intruder_multi_kernels_give_the_pairwise_ownship_block():
    sc = fe3lite.generate("paper", 32, seed=26, params={"side": "both", "crossing_time_offset_s": [-7.0, 7.0]})
    p, m = fe3lite.Simulator(32, OWN), MultiSimulator(32, OWN)
    p.reset(sc)
    m.reset(sc)
    for _ in range(5):
        assert torch.equal(p.obs, m.obs)
        p.step(torch.full((32,), 70, dtype=torch.int64))
        m.step(torch.full((32,), 70, dtype=torch.int64))


def test_bad_value_and_unsupported_paths_are_refused():
    with pytest.raises(ConfigError, match=r"SimConfig.obs_ownship=1 is invalid: must be true or false"):
        SimConfig(obs_ownship=1)
    from fe3lite.reference import ReferenceSim
    with pytest.raises(ValueError, match="obs_ownship=True: the NumPy twin writes the Table-2 observation only"):
        ReferenceSim(4, OWN)
    from fe3lite.ipc.client import RemoteSim
    with pytest.raises(ValueError, match="obs_ownship=True: the process-separated mode serves the Table-2"):
        RemoteSim(4, OWN)


def test_a_checkpoint_flies_with_the_observation_it_was_trained_on(tmp_path):
    import baselines
    from rl.policy import CheckpointError, build_qnet, check_fits, load_qnet, save_checkpoint

    net = {"obs_dim": 12, "n_actions": 91, "hidden": [8], "activation": "leaky_relu", "obs_ownship": True}
    p = tmp_path / "own.pt"
    save_checkpoint(p, build_qnet(12, 91, (8,)), net)
    res = baselines.make("ddqn", checkpoint=p)
    cfg = res.sim_config_for(SimConfig())
    assert cfg.obs_ownship and cfg.obs_dim == 12 and cfg.obs_intruders == 0
    check_fits(net, cfg)
    with pytest.raises(CheckpointError, match=r"reads 12 observation features \(SimConfig obs_ownship=True, "
                                              r"obs_intruders=0\), the simulator gives 10 \(obs_ownship=False, "
                                              r"obs_intruders=0\): fly it with SimConfig\(obs_ownship=True"):
        check_fits(net, SimConfig())
    with pytest.raises(CheckpointError, match=r"reads 12 observation features \(SimConfig obs_ownship=True, "
                                              r"obs_intruders=0\), the simulator gives 10 "):
        res.policy(fe3lite.Simulator(2))              # the greedy policy alone says the same
    bad = tmp_path / "bad.pt"
    save_checkpoint(bad, build_qnet(12, 91, (8,)), {**net, "obs_ownship": "yes"})
    with pytest.raises(CheckpointError, match="net obs_ownship='yes' is invalid: must be true or false"):
        load_qnet(bad)
    plain = tmp_path / "plain.pt"
    save_checkpoint(plain, build_qnet(12, 91, (8,)), {**net, "obs_ownship": False})
    with pytest.raises(CheckpointError, match="net obs_dim=12 is invalid: with obs_ownship=False"):
        load_qnet(plain)
    # flown in a simulator with the block it refuses nothing, and its actions are indices
    sim = fe3lite.Simulator(8, cfg)
    sim.reset(fe3lite.generate("paper", 8, seed=27, params={"side": "both"}))
    a = res(sim)
    assert a.dtype == torch.int64 and a.shape == (8,) and int(a.min()) >= 0 and int(a.max()) < 91
    assert math.isfinite(float(sim.obs.sum()))
