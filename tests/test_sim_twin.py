"""The Taichi kernels against their float64 NumPy twin (fe3lite.reference) on random states."""

import numpy as np
import pytest
import torch
from simcheck import (VARIED, assert_flags_equal, assert_obs_close, assert_state_close, random_connected,
                      reward_atol)

import fe3lite
from fe3lite import _kernels
from fe3lite import reference as ref
from fe3lite.layout import F, Phase, S
from fe3lite.params import pack
from fe3lite.power import power_w

CONFIGS = {
    "default": fe3lite.SimConfig(),
    "paper_reward": fe3lite.SimConfig(reward=fe3lite.RewardConfig.named("paper")),
    "turn_load_fine_substeps": fe3lite.SimConfig(
        substep_dt_s=0.05, decision_dt_s=0.5, max_heading_rate_deg_s=60.0, resolution_margin=0.5,
        power=fe3lite.PowerConfig(include_turn_load=True, drag_mode="projected"),
        reward=fe3lite.RewardConfig(w_nmac=-1.0)),
}


def twin_of(sim):
    return ref.ReferenceSim.from_buffers(sim.state, sim.flags, sim.obs, sim.config)


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_step_matches_twin_on_random_states(name):
    cfg = CONFIGS[name]
    sim = fe3lite.Simulator(48, cfg)
    rng = random_connected(sim, seed=11)
    twin = twin_of(sim)
    outcomes = set()
    for k in range(4):
        action = rng.integers(0, cfg.n_actions, sim.batch_size)
        sim.step(torch.from_numpy(action))
        twin.step(action)
        assert_flags_equal(sim.flags, twin.flags, what=f"step {k}: ")
        assert_state_close(sim.state, twin.state, what=f"step {k}: ", reward_atol=reward_atol(cfg))
        assert_obs_close(sim.obs, twin.obs, twin.state, what=f"step {k}: ")
        outcomes |= {(int(a), int(b), int(c)) for a, b, c in sim.flags[:, [F.resolved, F.nmac, F.truncated]]}
        # restart from the kernel's state so that float32 drift does not accumulate in the twin
        twin = twin_of(sim)
    # the random states must have exercised every way a step can end
    assert {(1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, 0)} <= outcomes, outcomes


def test_reset_and_episode_match_twin():
    """Reset (the approach flight to detection), an episode of random actions and the fly-out."""
    b = 10
    scen = fe3lite.generate("paper", b, seed=4, params=VARIED)
    table = scen.table.copy()
    table[0, S.intr_alt] += 200.0          # never detected: NO_CONFLICT after flying to the end
    sim = fe3lite.Simulator(b)
    sim.reset(table)
    twin = ref.ReferenceSim(b)
    twin.reset(table.astype(np.float32).astype(np.float64))   # the kernel reads float32 scenarios
    assert sim.flags[0, F.phase] == Phase.NO_CONFLICT
    assert (sim.flags[1:, F.phase] == Phase.CONNECTED).all()
    assert_flags_equal(sim.flags, twin.flags, what="reset: ")
    # the approach flight is hundreds of float32 substeps: allow for the accumulated rounding
    assert_state_close(sim.state, twin.state, scale=20.0, what="reset: ")
    assert_obs_close(sim.obs, twin.obs, twin.state, atol=1e-4, what="reset: ")
    rng = np.random.default_rng(0)
    for _ in range(25):
        action = rng.integers(0, 91, b)
        sim.step(torch.from_numpy(action))
        twin.step(action)
    assert_flags_equal(sim.flags, twin.flags, what="episode: ")
    assert_state_close(sim.state, twin.state, scale=40.0, what="episode: ", reward_atol=reward_atol(sim.config))
    assert_obs_close(sim.obs, twin.obs, twin.state, atol=1e-4, what="episode: ")
    # fly-out of the rows that ended, from the kernel's state
    twin = twin_of(sim)
    sim.flyout(max_steps=60)
    twin.flyout(max_steps=60)
    assert_flags_equal(sim.flags, twin.flags, what="fly-out: ")
    assert_state_close(sim.state, twin.state, scale=40.0, what="fly-out: ", reward_atol=reward_atol(sim.config))
    assert_obs_close(sim.obs, twin.obs, twin.state, atol=1e-4, what="fly-out: ")
    assert (sim.flags[:, F.phase] == Phase.FLYOUT).any() or (sim.flags[:, F.phase] == Phase.FLYOUT_DONE).any()


def test_power_kernel_matches_numpy_model():
    vh, vz, yaw = np.meshgrid(np.linspace(0, 30, 31), np.linspace(-10, 10, 11), [0.0, 0.3], indexing="ij")
    vh, vz, yaw = vh.ravel(), vz.ravel(), yaw.ravel()
    for pc in (fe3lite.PowerConfig(), fe3lite.PowerConfig(drag_mode="projected", include_turn_load=True,
                                                          electrical_efficiency=0.7)):
        prm = torch.tensor(pack(fe3lite.SimConfig(power=pc)), dtype=torch.float32)
        out = torch.empty(len(vh), dtype=torch.float32)
        f32 = [torch.tensor(x, dtype=torch.float32) for x in (vh, vz, yaw)]
        _kernels.power_kernel(prm, *f32, out)
        want = power_w(vh, vz, yaw, pc)
        assert np.all(np.isfinite(out.numpy()))
        np.testing.assert_allclose(out.numpy(), want, rtol=2e-5)


def test_detect_matches_twin_on_random_pairs():
    rng = np.random.default_rng(3)
    n = 4000
    own_p, intr_p = rng.uniform(-3000, 3000, (n, 2)), rng.uniform(-3000, 3000, (n, 2))
    own_v, intr_v = rng.uniform(-25, 25, (n, 2)), rng.uniform(-25, 25, (n, 2))
    own_z, intr_z = rng.uniform(0, 100, n), rng.uniform(0, 100, n)
    own_vs, intr_vs = rng.uniform(-2, 2, n) * (rng.random(n) < 0.5), np.zeros(n)
    # a share of pairs aimed at each other, so that conflicts are common
    aim = rng.random(n) < 0.5
    intr_v[aim] = own_v[aim] + (own_p[aim] - intr_p[aim]) / rng.uniform(20, 300, (int(aim.sum()), 1))
    kw = dict(radius_m=152.4, lookahead_s=180.0, broadcast_range_m=4000.0, vertical_m=30.48)
    arrays = (own_p, own_v, intr_p, intr_v)
    got = fe3lite.detect(*(torch.tensor(a, dtype=torch.float32) for a in arrays), **kw,
                         own_alt=torch.tensor(own_z, dtype=torch.float32),
                         intruder_alt=torch.tensor(intr_z, dtype=torch.float32),
                         own_vs=torch.tensor(own_vs, dtype=torch.float32),
                         intruder_vs=torch.tensor(intr_vs, dtype=torch.float32))
    f32 = lambda a: a.astype(np.float32).astype(np.float64)  # noqa: E731  (same inputs as the kernel)
    want = ref.detect_np(*(f32(a) for a in arrays), **kw, own_alt=f32(own_z), intruder_alt=f32(intr_z),
                         own_vs=f32(own_vs), intruder_vs=f32(intr_vs))
    # decisions exactly at a boundary can flip in float32: leave out the pairs within 1e-3 of one
    edge = ((np.abs(want["d_cpa"] - 152.4) < 1e-2) | (np.abs(want["t_in"] - 180.0) < 1e-2)
            | (np.abs(want["t_out"]) < 1e-2) | (np.abs(want["t_in"] - want["t_out"]) < 1e-2)
            | (np.abs(np.hypot(*(intr_p - own_p).T) - 4000.0) < 1e-2))
    assert edge.sum() < 10
    conflict = got["in_conflict"].numpy()
    assert 300 < want["in_conflict"].sum() < n - 300
    np.testing.assert_array_equal(conflict[~edge], want["in_conflict"][~edge])
    np.testing.assert_allclose(got["t_cpa"].numpy(), want["t_cpa"], rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(got["d_cpa"].numpy(), want["d_cpa"], rtol=1e-4, atol=2e-2)
    for k in ("t_in", "t_out"):
        a, b = got[k].numpy().astype(np.float64), want[k]
        np.testing.assert_array_equal(np.isinf(a)[~edge], np.isinf(b)[~edge], err_msg=k)
        fin = np.isfinite(a) & np.isfinite(b) & ~edge & (np.abs(want["d_cpa"] - 152.4) > 1.0)
        np.testing.assert_allclose(a[fin], b[fin], rtol=1e-4, atol=2e-2, err_msg=k)


def test_observation_is_the_scaled_table2_features():
    """The kernel's observation equals the twin's unscaled route-frame features, scaled."""
    sim = fe3lite.Simulator(24)
    rng = random_connected(sim, seed=2)
    sim.step(torch.from_numpy(rng.integers(0, 91, 24)))
    st = sim.state.double().numpy()
    fl = sim.flags.numpy()
    for i in range(24):
        t_cpa = st[i, S.t_cpa_s]
        vo, vi = ref._velocities(st[i], fl[i])
        feats = ref.observation_features(st[i], t_cpa, vo, vi)
        np.testing.assert_allclose(sim.obs[i].numpy(), ref.scale_observation(feats), atol=2e-5)
    assert sim.obs.abs().max() <= 1.0 and torch.isfinite(sim.obs).all()
