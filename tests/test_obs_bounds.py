"""SimConfig.obs_bounds: the kernels scale each observation by the configured bounds."""

import math

import numpy as np
import pytest

import fe3lite
from fe3lite import ConfigError, SimConfig
from fe3lite.params import OBS_BOUNDS, pack

NAMES = list(fe3lite.OBS.names)
WIDE = 1.0e5


def _first_obs(cfg, n=60):
    sc = fe3lite.generate("paper", n, seed=11, params={"side": "both"})
    sim = fe3lite.Simulator(n, cfg)
    sim.reset(sc.tensor(sim.device))
    return sim.obs.double().numpy(), sim.connected.numpy()


def test_default_bounds_are_the_layout_and_explicit_defaults_change_nothing():
    base, conn = _first_obs(SimConfig())
    same, _ = _first_obs(SimConfig(obs_bounds={"rel_y": [-4200, 4200]}))
    assert conn.all()
    assert np.array_equal(base, same)
    prm = pack(SimConfig())
    assert [tuple(prm[OBS_BOUNDS + 2 * k:OBS_BOUNDS + 2 * k + 2]) for k in range(len(NAMES))] == \
           [(c.low, c.high) for c in fe3lite.OBS.columns]


def test_wider_rel_y_bound_rescales_only_rel_y_and_unclips_it():
    k = NAMES.index("rel_y")
    base, _ = _first_obs(SimConfig())
    wide, _ = _first_obs(SimConfig(obs_bounds={c: (-WIDE, WIDE) for c in NAMES}))
    raw = (wide + 1.0) * WIDE - WIDE                      # the raw features, to ~0.01 m
    got, _ = _first_obs(SimConfig(obs_bounds={"rel_y": [-6000, 6000]}))
    others = [i for i in range(len(NAMES)) if i != k]
    assert np.array_equal(got[:, others], base[:, others])
    np.testing.assert_allclose(got[:, k], raw[:, k] / 6000.0, atol=1e-5)     # closed form of the scaling
    assert (base[:, k] == 1.0).any() and (got[:, k] < 1.0).all()            # 4200 m clips, 6000 m does not
    assert raw[:, k].max() > 4200.0


@pytest.mark.parametrize("bounds, words", [
    ({"rel_q": [0, 1]}, ["rel_q", "observation column"]),
    ({"rel_y": [1, 1]}, ["rel_y", "low < high"]),
    ({"rel_y": [0, math.nan]}, ["rel_y", "finite"]),
    ({"rel_y": [0]}, ["rel_y", "[low, high]"]),
    ("rel_y", ["obs_bounds", "mapping"]),
])
def test_bad_obs_bounds_name_the_column(bounds, words):
    with pytest.raises(ConfigError) as e:
        SimConfig(obs_bounds=bounds)
    for w in words:
        assert w in str(e.value)


def test_obs_bounds_round_trip_through_the_config_dict():
    from fe3lite.config import from_dict, to_dict

    cfg = SimConfig(obs_bounds={"rel_x": [-6000, 6000], "rel_y": [-6000, 6000]})
    again = from_dict(SimConfig, to_dict(cfg))
    assert again == cfg and again.observation_bounds()[NAMES.index("rel_y")] == (-6000.0, 6000.0)
