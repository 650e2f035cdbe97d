"""Simulator.auto_reset against the masked reset it stands for, and the reset's approach flight
against a detection run at every decision step by the float64 NumPy twin."""

import numpy as np
import pytest
import torch

import fe3lite
from fe3lite import reference as ref
from fe3lite.layout import F, Phase, S
from fe3lite.scenarios import ScenarioError

MIXED = {"side": "both", "wind_speed_m_s": [0.0, 8.0], "altitude_offset_m": [-60.0, 60.0],
         "crossing_time_offset_s": [-40.0, 40.0], "own_speed_m_s": [12.0, 25.0], "intruder_speed_m_s": [12.0, 30.0],
         "distance_to_conflict_m": 1500.0, "distance_past_conflict_m": 1500.0}


def bits(t):
    return t.view(torch.int32) if t.dtype == torch.float32 else t


def test_auto_reset_is_the_masked_reset_bit_for_bit():
    b = 96
    a_src = fe3lite.generate("paper", b, seed=21, params=MIXED)
    b_src = fe3lite.generate("paper", b, seed=22, params=MIXED)
    masked, auto = fe3lite.Simulator(b), fe3lite.Simulator(b)
    masked.reset(a_src)
    auto.reset(a_src)
    rng = np.random.default_rng(5)
    seen = set()
    for k in range(80):
        action = torch.from_numpy(rng.integers(0, masked.n_actions, b))
        masked.step(action)
        auto.step(action)
        seen |= set(masked.flags[:, F.phase].tolist())
        src = b_src if k % 2 else a_src
        before = auto.snapshot()
        connected = auto.connected.clone()
        masked.reset(src, ~masked.connected)
        auto.auto_reset(src)
        for name in ("state", "flags", "obs"):
            assert torch.equal(bits(getattr(masked, name)), bits(getattr(auto, name))), f"step {k}: {name} differs"
            # connected rows are left untouched
            assert torch.equal(bits(getattr(auto, name))[connected], bits(before[name])[connected])
    # the run went through ended episodes and scenarios whose conflict is never detected
    assert {Phase.CONNECTED, Phase.ENDED, Phase.NO_CONFLICT} <= seen, seen


def test_auto_reset_loads_never_loaded_rows():
    sim = fe3lite.Simulator(8)
    src = fe3lite.generate("paper", 8, seed=3)
    sim.auto_reset(src)
    ref_sim = fe3lite.Simulator(8)
    ref_sim.reset(src)
    assert torch.equal(bits(sim.state), bits(ref_sim.state)) and torch.equal(sim.flags, ref_sim.flags)
    assert bool(sim.connected.all())


def test_auto_reset_checks_the_rows_it_loads():
    sim = fe3lite.Simulator(4)
    src = fe3lite.generate("paper", 4, seed=3).tensor(sim.device)
    sim.reset(src)
    bad = src.clone()
    bad[2, S.own_airspeed] = float("nan")
    sim.auto_reset(bad)                     # every row connected: row 2 is not loaded
    sim.flags[2, F.phase] = Phase.ENDED
    with pytest.raises(ScenarioError, match="not finite|finite"):
        sim.auto_reset(bad)
    with pytest.raises(ValueError, match="scenarios: shape"):
        sim.auto_reset(src[:3])


@pytest.mark.parametrize("params", [
    {"distance_to_conflict_m": 9000.0, "relative_heading_deg": [150.0, 175.0]},   # starts beyond broadcast range
    {"distance_to_conflict_m": 6000.0, "crossing_time_offset_s": [-80.0, 80.0], "side": "both",
     "own_speed_m_s": [8.0, 40.0], "intruder_speed_m_s": [8.0, 40.0]},
    {"altitude_offset_m": [-35.0, 35.0], "wind_speed_m_s": [0.0, 6.0], "side": "both"},   # some never detected
])
def test_first_detection_time_matches_a_detection_at_every_step(params):
    """The reset skips detections that cannot fire; the twin runs every one of them."""
    b = 24
    table = fe3lite.generate("paper", b, seed=9, params=params).table
    sim = fe3lite.Simulator(b)
    sim.reset(table)
    twin = ref.ReferenceSim(b)
    twin.reset(table.astype(np.float32).astype(np.float64))
    assert np.array_equal(sim.flags[:, F.phase].numpy(), twin.flags[:, F.phase])
    connected = sim.flags[:, F.phase].numpy() == Phase.CONNECTED
    assert connected.any()
    np.testing.assert_array_equal(sim.state[connected, S.connect_time_s].numpy(),
                                  twin.state[connected, S.connect_time_s].astype(np.float32))


def test_multi_intruder_auto_reset_is_its_masked_reset():
    b, k = 24, 3
    cfg = fe3lite.SimConfig(n_intruders=k)
    src = fe3lite.generate("multi", b, seed=6, params={"n_intruders": k})
    masked, auto = fe3lite.Simulator(b, cfg), fe3lite.Simulator(b, cfg)
    masked.reset(src)
    auto.reset(src)
    rng = np.random.default_rng(2)
    for _ in range(30):
        action = torch.from_numpy(rng.integers(0, cfg.n_actions, b))
        masked.step(action)
        auto.step(action)
        masked.reset(src, ~masked.connected)
        auto.auto_reset(src)
    for name, t in masked.buffers().items():
        assert torch.equal(bits(t), bits(auto.buffers()[name])), name
