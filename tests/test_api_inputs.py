"""Bad input through the Python API: step sizes that would never end, counters that would wrap,
unchecked action indices, snapshots and row copies that do not fit, TorchRL actions of the
wrong kind, scenario selections, malformed log segments and checkpoint metadata. Each ends in
one error naming the argument, or (unchecked actions) stays inside the simulator's tables."""

import numpy as np
import pytest
import torch

import fe3lite
from fe3lite.config import ConfigError
from fe3lite.layout import F, S
from fe3lite.scenarios import ScenarioError


def test_step_sizes_and_time_limits_are_bounded_so_that_every_loop_ends():
    with pytest.raises(ConfigError, match=r"SimConfig.decision_dt_s=1e-30 is invalid: must be in \[0.001, 3600\]"):
        fe3lite.SimConfig(decision_dt_s=1e-30, substep_dt_s=1e-30)
    with pytest.raises(ConfigError, match="SimConfig.sim_time_limit_s=3000000000.0 is invalid: must be at most 1e8"):
        fe3lite.SimConfig(sim_time_limit_s=3e9)
    sim = fe3lite.Simulator(2)
    for n in (2 ** 31, 2 ** 32 + 1, 10 ** 12):
        with pytest.raises(ValueError, match=f"max_steps={n} is invalid: must be an int in 1..2147483647"):
            sim.flyout(max_steps=n)


def test_unchecked_action_indices_are_clamped_into_the_offset_table():
    sim = fe3lite.Simulator(4)
    sim.reset(fe3lite.generate("paper", 4, seed=0))
    mirror = sim.state[:, S.mirror].clone()
    sim.step(torch.tensor([10 ** 9, -5000, 3700, 45]), check=False)
    assert sim.flags[:, F.last_action].tolist() == [90, 0, 90, 45]
    assert (sim.state[:, S.offset_deg] * mirror).tolist() == [45.0, -45.0, 45.0, 0.0]
    multi = fe3lite.sim.MultiSimulator(2, fe3lite.SimConfig(n_intruders=2))
    multi.reset(fe3lite.generate("multi", 2, seed=0, params={"n_intruders": 2}))
    multi.step(torch.tensor([-(2 ** 40), 2 ** 40]), check=False)
    assert multi.flags[:, F.last_action].tolist() == [0, 90]


def test_a_snapshot_or_rows_that_do_not_fit_leave_the_simulator_as_it_was():
    a = fe3lite.Simulator(4)
    a.reset(fe3lite.generate("paper", 4, seed=0))
    b = fe3lite.Simulator(4, fe3lite.SimConfig(obs_ownship=True))
    b.reset(fe3lite.generate("paper", 4, seed=1))
    before = b.snapshot()
    nan_state = {**before, "state": before["state"] * float("nan")}
    for bad, msg in ((a.snapshot(), r"snapshot\['obs'\]: expected a torch.float32 tensor of shape \(4, 12\)"),
                     ({"state": 0.0}, r"snapshot: has buffers \['state'\], this simulator"),
                     (nan_state, r"snapshot\['state'\]: holds NaN")):
        with pytest.raises(ValueError, match=msg):
            b.load_snapshot(bad)
        assert all(torch.equal(before[k], v) for k, v in b.snapshot().items())
    with pytest.raises(ValueError, match="copy_rows: src has buffers .* \\(another observation"):
        b.copy_rows(a, torch.arange(4))
    with pytest.raises(ValueError, match="len\\(rows\\) x repeats = 2, this simulator's batch size is 4"):
        a.copy_rows(a, torch.arange(2))
    assert all(torch.equal(before[k], v) for k, v in b.snapshot().items())
    a.load_snapshot(a.snapshot())                               # a snapshot of its own fits


def test_the_torchrl_env_refuses_float_bool_and_one_hot_actions():
    from tensordict import TensorDict

    from rl.env import Fe3liteEnv

    sim = fe3lite.Simulator(4)
    env = Fe3liteEnv(sim, fe3lite.generate("paper", 8, seed=0))
    td = env.reset()
    for action, err, msg in ((torch.full((4,), 44.9), TypeError, "expected integer action indices .* got torch.float32"),
                             (torch.ones(4, dtype=torch.bool), TypeError, "got torch.bool"),
                             (torch.zeros(4, 91, dtype=torch.int64), ValueError, r"shape \(4,\), got shape \(4, 91\)")):
        with pytest.raises(err, match=msg):
            env.step(TensorDict({**td, "action": action}, batch_size=[4]))
    out = env.step(TensorDict({**td, "action": torch.full((4,), 45, dtype=torch.int32)}, batch_size=[4]))
    assert out["next", "observation"].shape == (4, 10)            # an int32 index is still an index


def test_scenario_selections_name_what_is_wrong():
    s = fe3lite.generate("paper", 5, seed=0)
    assert len(s.select([0, 2])) == 2 and len(s.select(slice(0, 2))) == 2 and len(s.select([-1])) == 1
    assert s.select(np.array([True, False, True, False, False])).table.tolist() == s.table[[0, 2]].tolist()
    for rows, msg in (([], "must be a non-empty list of int indices in 0..4"), ("a", "is invalid"),
                      ([1.5], "is invalid"), ([10], "index 10 is out of range for a set of 5 scenarios"),
                      (np.ones(3, bool), "a bool mask must have 5 entries")):
        with pytest.raises(ScenarioError, match=msg):
            s.select(rows)


def test_dense_metrics_with_no_route_length_are_none_not_a_crash():
    from fe3lite import dense

    sim = dense.DenseSim(dense.DenseConfig(resolver="none"), dense.TrafficConfig(n_aircraft=20, density_per_km2=1e-30))
    sim.step(5)
    m = sim.metrics()
    assert m["extra_path_pct"] is None or np.isfinite(m["extra_path_pct"])


@pytest.mark.parametrize("field, value", [("time_s", 5), ("time_s", "ab"), ("action", ["x"]), ("action", [None])])
def test_a_track_segment_field_of_the_wrong_type_is_a_log_error_naming_the_file(tmp_path_factory, tmp_path, field,
                                                                                 value):
    from tracklog_helpers import rewrite_log, short_log

    from viewer.log import LogError, read_log

    bad = rewrite_log(short_log(tmp_path_factory)[0], tmp_path / "bad.mcap",
                      message=lambda topic, d: {**d, field: value} if topic.endswith("/track") else d)
    with pytest.raises(LogError, match=f"{bad}: scenario \\d+: "):
        read_log(bad)


def test_checkpoint_metadata_that_would_not_fit_in_memory_or_is_not_a_name(tmp_path):
    from rl.policy import CheckpointError, read_checkpoint

    ck = read_checkpoint("models/default.pt")
    for net, msg in (({**ck["net"], "hidden": [10 ** 6, 10 ** 6]}, "net hidden=\\[1000000, 1000000\\] is invalid"),
                     ({**ck["net"], "activation": ["relu"]}, "net activation=\\['relu'\\] is invalid")):
        p = tmp_path / "c.pt"
        torch.save({**ck, "net": net}, p)
        with pytest.raises(CheckpointError, match=msg):
            read_checkpoint(p)
    p = tmp_path / "r.pt"
    torch.save({**ck, "run_config": {**ck["run_config"], "shield_horizon_s": "abc"}}, p)
    with pytest.raises(CheckpointError, match=f"{p}: run_config: TrainConfig.shield_horizon_s='abc' is invalid"):
        read_checkpoint(p)


def test_resolver_specs_and_ipc_timeouts_of_the_wrong_kind():
    import baselines
    from fe3lite.ipc import RemoteSim

    for spec in (None, 3):
        with pytest.raises(TypeError, match="resolver spec: expected a string such as 'mvp'"):
            baselines.make(spec)
    for v in (float("inf"), float("nan"), 0):
        with pytest.raises(ValueError, match="timeout_s=.* is invalid: must be a finite number of seconds"):
            RemoteSim(2, timeout_s=v)


def test_booleans_are_not_numbers_and_a_fifo_is_not_a_scenario_file(tmp_path):
    import os

    from fe3lite.scenarios import PaperParams, ScenarioSet

    for make, field in ((lambda: fe3lite.SimConfig(resolution_margin=True), "SimConfig.resolution_margin"),
                        (lambda: fe3lite.PowerConfig(electrical_efficiency=True), "PowerConfig.electrical_efficiency")):
        with pytest.raises(ConfigError, match=f"{field}=True is invalid"):
            make()
    with pytest.raises(ScenarioError, match="params.cruise_alt_m=True is invalid"):
        PaperParams(cruise_alt_m=True)
    z = torch.zeros(2, 2)
    for kw in ({"radius_m": True}, {"lookahead_s": True}, {"broadcast_range_m": True}):
        args = {"radius_m": 50.0, "lookahead_s": 30.0, **kw}
        with pytest.raises(ValueError, match=f"{next(iter(kw))}=True is invalid"):
            fe3lite.detect(z, z, z, z, **args)
    from fe3lite.tracklog import TrackLogError, TrackLogger

    with pytest.raises(TrackLogError, match="max_scenarios=True is invalid"):
        TrackLogger(tmp_path / "t.mcap", max_scenarios=True)
    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)
    with pytest.raises(ScenarioError, match="pipe.json: not a regular file"):
        ScenarioSet.load(fifo)                                  # refused at once, not a blocking read


@pytest.mark.parametrize("make, match", [
    (lambda: fe3lite.SimConfig(power=fe3lite.PowerConfig(mass_kg=1e30)), r"SimConfig.power=.* is invalid: in float32"),
    (lambda: fe3lite.SimConfig(power=fe3lite.PowerConfig(mass_kg=1e39)), r"PowerConfig.mass_kg=1e\+39 is invalid"),
    (lambda: fe3lite.SimConfig(power=fe3lite.PowerConfig(air_density_kg_m3=1e-40)),
     r"PowerConfig.air_density_kg_m3=1e-40 is invalid: the kernels compute in float32"),
    (lambda: fe3lite.SimConfig(reward=fe3lite.RewardConfig(energy_unit_j=1e-45)),
     r"RewardConfig.energy_unit_j=1e-45 is invalid"),
    (lambda: fe3lite.SimConfig(reward=fe3lite.RewardConfig(energy_unit_j=1e-30)),
     r"SimConfig.reward=.* is invalid: its energy terms can reach"),
    (lambda: fe3lite.SimConfig(reward=fe3lite.RewardConfig(w_nmac=-1e35)),
     r"SimConfig.reward=.* is invalid: its terminal terms"),
    (lambda: fe3lite.SimConfig(obs_bounds={"own_x": (-1e39, 1e39)}),
     r"SimConfig.obs_bounds\['own_x'\]=.* is invalid: high - low must be a positive finite float32"),
    (lambda: fe3lite.SimConfig(obs_bounds={"own_x": (1e6, 1e6 + 0.01)}),
     r"SimConfig.obs_bounds\['own_x'\]=.* is invalid"),
])
def test_configs_the_float32_kernels_cannot_compute_are_refused(make, match):
    """Values that overflow or underflow float32, in the parameters or in the power model and
    reward they give, are refused when the simulator is built, instead of NaN rewards."""
    with pytest.raises(ConfigError, match=match):
        fe3lite.Simulator(2, make())


def test_large_but_computable_configs_are_accepted():
    sim = fe3lite.Simulator(2, fe3lite.SimConfig(power=fe3lite.PowerConfig(mass_kg=5000.0, rotor_diameter_m=8.0)))
    src = fe3lite.generate("paper", 2, seed=0)
    sim.reset(src)
    sim.step(torch.full((2,), 45, dtype=torch.int64))
    assert bool(torch.isfinite(sim.reward).all())
