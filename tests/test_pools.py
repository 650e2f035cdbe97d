"""Training pools (rl/pools.py): the mixed parts, and the late-detection part in closed form."""

import numpy as np
import pytest
import torch

import fe3lite
from fe3lite import ConfigError, SimConfig
from fe3lite.evalsets import RESERVED_SEEDS
from fe3lite.layout import S
from rl.pools import LATE_PART, MIXED_PARTS, MIXES, part_seeds, training_pool


def test_mixed_late_is_mixed_plus_the_late_part_from_seeds_clear_of_evaluation():
    assert MIXES["mixed-late"] == MIXED_PARTS + (LATE_PART,)
    seeds = part_seeds(1, "mixed-late")
    assert seeds[:4] == part_seeds(1) and len(seeds) == 5 and not set(seeds) & set(RESERVED_SEEDS)
    pool = training_pool(25, 1, "mixed-late", "both")
    assert pool.params["mixed"][-1] == LATE_PART and len(pool) == 25
    # interleaved: every 5th scenario is the late part's (ownship 1900 m from the conflict point)
    own0 = pool.table[:, [0, 1]]
    own_d = np.hypot(*(pool.table[:, [2, 3]] - own0).T)
    assert np.allclose(own_d[4::5], 1900.0 + 4000.0, atol=0.5) and np.allclose(own_d[:4], 8000.0, atol=0.5)


def test_late_part_is_detected_at_once_when_the_closed_form_entry_time_is_in_the_look_ahead():
    """Both vehicles 1900 m from the conflict point at 20 m/s, relative heading dpsi: the range
    closes at 2 V sin(dpsi / 2) and the NMAC circle is entered at
    t_in = (1900 - R / (2 sin(dpsi / 2))) / V, below the 180 s look-ahead: detected at t = 0."""
    cfg = SimConfig()
    sc = fe3lite.generate("paper", 40, seed=77, params=LATE_PART)
    sim = fe3lite.Simulator(40, cfg)
    sim.reset(sc)
    s = np.sin(np.radians(sc.labels["relative_heading_deg"]) / 2)
    t_in = (1900.0 - cfg.nmac_radius_m / (2 * s)) / 20.0
    assert sim.connected.all() and torch.all(sim.state[:, S.time_s] == 0.0)
    np.testing.assert_allclose(sim.state[:, S.time_to_conflict_s].double().numpy(), t_in, atol=0.01)
    assert 60.0 < t_in.min() and t_in.max() < 95.0


def test_unknown_mix_is_refused():
    from rl.config import preset

    with pytest.raises(ConfigError, match=r"TrainConfig.train_mix='late' is invalid: must be 'paper', 'mixed' or "
                                          r"'mixed-late'"):
        preset("tiny", train_mix="late")
