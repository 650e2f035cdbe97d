"""Dense-airspace mode: grid detection against an all-pairs search, traffic conservation,
bad input, determinism, resolvers and the policy plumbing (CPU backend, small N)."""

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fe3lite import dense
from fe3lite.config import ConfigError
from fe3lite.dense_layout import AF, AI



# ------------------------------------------------------------------ the oracle --------
def all_pairs_conflicts(pos, vel, alt, radius, height, lookahead):
    """Every pair (i < j) whose horizontal distance falls below ``radius`` at some time in the
    look-ahead window [0, T] of straight flight, with vertical overlap; plus the pairs too close
    to the boundary to call in float32 (excluded from the comparison).

    Written from the definition, not from the kernel: the smallest distance over the window
    is |r + v t*| with t* the unconstrained closest approach clamped to [0, T]."""
    p = np.asarray(pos, np.float64)
    v = np.asarray(vel, np.float64)
    r = p[None, :, :] - p[:, None, :]
    w = v[None, :, :] - v[:, None, :]
    ww = (w * w).sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(ww > 0, -(r * w).sum(-1) / ww, 0.0)
    t = np.clip(t, 0.0, lookahead)
    d_min = np.linalg.norm(r + w * t[..., None], axis=-1)
    vert = np.abs(alt[None, :] - alt[:, None]) < height
    iu = np.triu_indices(len(p), 1)
    conflict = (d_min < radius) & vert
    ambiguous = (np.abs(d_min - radius) < 1e-3 * radius + 0.05) & vert
    pairs = {(int(i), int(j)) for i, j in zip(*iu) if conflict[i, j]}
    unsure = {(int(i), int(j)) for i, j in zip(*iu) if ambiguous[i, j]}
    return pairs, unsure


def _traffic(n, box, speeds, courses, alts, xs, ys):
    vx = speeds * np.sin(courses)
    vy = speeds * np.cos(courses)
    x, y = xs * box, ys * box
    return dense.Traffic(x, y, alts, vx, vy, x + 1e6 * np.sin(courses), y + 1e6 * np.cos(courses))


@st.composite
def random_traffic(draw):
    n = draw(st.integers(2, 70))
    box = draw(st.sampled_from([300.0, 3_000.0, 20_000.0, 60_000.0]))
    arr = lambda lo, hi: np.array(draw(st.lists(st.floats(lo, hi), min_size=n, max_size=n)), np.float64)  # noqa: E731
    xs, ys = arr(0.0, 1.0), arr(0.0, 1.0)
    speeds = arr(0.5, 25.0)
    courses = arr(0.0, 2 * math.pi)
    alts = np.array(draw(st.lists(st.sampled_from([100.0, 120.0, 200.0]), min_size=n, max_size=n)), np.float64)
    lookahead = draw(st.sampled_from([5.0, 30.0, 120.0, 300.0]))
    radius = draw(st.sampled_from([50.0, 152.4, 900.0]))
    steps = draw(st.sampled_from([0, 0, 4]))
    return _traffic(n, box, speeds, courses, alts, xs, ys), lookahead, radius, steps


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(random_traffic())
def test_grid_finds_exactly_the_all_pairs_conflicts(case):
    traffic, lookahead, radius, steps = case
    cfg = dense.DenseConfig(lookahead_s=lookahead, protected_radius_m=radius, max_turn_rate_deg_s=360.0)
    sim = dense.DenseSim(cfg, traffic, arch="cpu")
    sim.step(steps)                  # aircraft leave the start box: clamped border cells still work
    ac = sim.ac.numpy().astype(np.float64)
    pos, vel, alt = ac[:, [AI.x, AI.y]], ac[:, [AI.vx, AI.vy]], ac[:, AI.z]
    want, unsure = all_pairs_conflicts(pos, vel, alt, radius, cfg.protected_height_m, lookahead)
    got = {tuple(map(int, p)) for p in sim.conflict_pairs()}
    assert got - unsure == want - unsure, (sim.nx, sim.ny, sorted((got ^ want) - unsure)[:5])


def test_grid_is_used_and_pairs_span_cells():
    """The comparison above is only worth something if the grid has many cells and conflicts
    cross cell borders: check it on one large traffic sample."""
    rng = np.random.default_rng(3)
    n = 1000
    t = _traffic(n, 40_000.0, rng.uniform(5, 25, n), rng.uniform(0, 2 * math.pi, n), np.full(n, 120.0),
                 rng.uniform(0, 1, n), rng.uniform(0, 1, n))
    cfg = dense.DenseConfig(lookahead_s=60.0)
    sim = dense.DenseSim(cfg, t, arch="cpu")
    assert sim.nx * sim.ny >= 100
    got = {tuple(map(int, p)) for p in sim.conflict_pairs()}
    ac = sim.ac.numpy().astype(np.float64)
    want, unsure = all_pairs_conflicts(ac[:, :2], ac[:, 3:5], ac[:, 2], cfg.protected_radius_m,
                                       cfg.protected_height_m, 60.0)
    assert len(want) > 20 and got - unsure == want - unsure
    cell = sim.idx[:, 0].numpy()
    assert any(cell[i] != cell[j] for i, j in want)


def test_conflict_onsets_count_the_initial_pairs_and_los_matches_distance():
    sim = dense.DenseSim(dense.DenseConfig(), dense.crossing_pairs(400, seed=5), arch="cpu")
    pairs = sim.conflict_pairs()
    sim.step(1)
    assert sim.metrics()["conflicts"] == len(pairs) > 50
    # losses of separation: the per-aircraft count equals the brute-force count of close neighbours
    sim.step(240)
    ac = sim.ac.numpy().astype(np.float64)
    # n_los was computed at the start of the last step, on the positions before its advance
    prev = ac[:, [AI.prev_x, AI.prev_y]]
    d = np.linalg.norm(prev[None] - prev[:, None], axis=-1) + np.eye(len(prev)) * 1e9
    near = (d < sim.config.protected_radius_m - 1e-2).sum(1)
    far = (d < sim.config.protected_radius_m + 1e-2).sum(1)
    n_los = sim.column("n_los").numpy()
    assert (near <= n_los).all() and (n_los <= far).all() and n_los.sum() > 0


# ------------------------------------------------------------------ traffic ----------
def test_spawn_and_despawn_conserve_aircraft():
    tc = dense.TrafficConfig(n_aircraft=300, density_per_km2=4.0, route_min_m=1000.0, route_max_m=3000.0,
                             mean_ground_time_s=20.0, seed=11)
    sim = dense.DenseSim(dense.DenseConfig(resolver="mvp", lookahead_s=60.0), tc, arch="cpu")
    half = tc.sector_side_m / 2
    for _ in range(8):
        sim.step(50)
        m = sim.metrics()
        airborne = sim.column("airborne").numpy().astype(bool)
        assert m["airborne"] + m["on_ground"] == tc.n_aircraft
        assert m["spawned"] - m["despawned"] == m["airborne"] - tc.n_aircraft
        assert int(sim.column("flight").sum()) == tc.n_aircraft + m["spawned"]
        dest = np.stack([sim.column("dest_x").numpy(), sim.column("dest_y").numpy()], 1)
        assert (np.abs(dest) <= half + 1e-2).all()
        pos = np.stack([sim.column("x").numpy(), sim.column("y").numpy()], 1)[airborne]
        assert np.isfinite(pos).all()
    assert m["despawned"] > 100 and m["spawned"] > 50 and m["on_ground"] > 0
    # completed flights flew at least their direct route
    assert m["extra_path_m"] >= -1.0 and m["extra_energy_j"] > -1.0


def test_same_seed_same_result_bit_for_bit():
    def run():
        sim = dense.DenseSim(dense.DenseConfig(resolver="mvp", lookahead_s=120.0),
                             dense.TrafficConfig(n_aircraft=500, density_per_km2=3.0, seed=4), arch="cpu")
        sim.step(120)
        return sim.ac.clone(), sim.acf.clone(), sim.met.clone()

    a, b = run(), run()
    for x, y in zip(a, b):
        assert torch.equal(x, y)


def test_mvp_reduces_losses_of_separation():
    out = {}
    for res in ("none", "mvp"):
        sim = dense.DenseSim(dense.DenseConfig(resolver=res), dense.crossing_pairs(300, seed=2), arch="cpu")
        sim.step(450)
        out[res] = sim.metrics()
    assert out["none"]["losses_of_separation"] > 30
    assert out["mvp"]["losses_of_separation"] < 0.2 * out["none"]["losses_of_separation"]
    assert out["mvp"]["resolving_aircraft_steps"] > 0 and out["none"]["resolving_aircraft_steps"] == 0
    assert out["none"]["severity_mean"] is not None and 0 < out["none"]["severity_max"] <= 1


# ------------------------------------------------------------------ policy -----------
def test_policy_gets_ten_features_and_its_actions_are_flown():
    seen = []

    def turn_right(obs):
        seen.append(obs.clone())
        return torch.full((obs.shape[0],), 90, dtype=torch.int64)     # +45 deg, mirrored to the intruder's side

    cfg = dense.DenseConfig(resolver="policy")
    sim = dense.DenseSim(cfg, dense.crossing_pairs(200, seed=1), arch="cpu")
    sim.step(3, policy=turn_right)
    obs = torch.cat(seen)
    assert obs.shape[1] == 10 and obs.shape[0] > 0 and obs.abs().max() <= 1.0
    mode2 = sim.column("action").numpy()
    assert (mode2[sim.column("mode").numpy() == 2] == 90).all()

    def q_values(obs):
        return torch.zeros(obs.shape[0], cfg.n_actions).index_fill_(1, torch.tensor([45]), 1.0)

    sim.step(2, policy=q_values)        # Q-values are reduced by argmax
    assert (sim.column("action").numpy()[sim.column("mode").numpy() == 2] == 45).all()


@pytest.mark.parametrize("bad, match", [
    (lambda o: [0] * o.shape[0], "expected a torch tensor"),
    (lambda o: torch.zeros(o.shape[0], 3), r"expected \(\d+,\) int64"),
    (lambda o: torch.full((o.shape[0],), 91), r"must be in 0\.\.90"),
    (lambda o: torch.full((o.shape[0], 91), float("nan")), r"Q-values contain NaN"),
])
def test_policy_bad_output_is_a_clear_error(bad, match):
    sim = dense.DenseSim(dense.DenseConfig(resolver="policy"), dense.crossing_pairs(100, seed=1), arch="cpu")
    with pytest.raises(dense.PolicyError, match=match):
        sim.step(2, policy=bad)
    with pytest.raises(ValueError, match="needs policy="):
        sim.step(1)


# ------------------------------------------------------------------ bad input --------
@pytest.mark.parametrize("kwargs, field", [
    ({"n_aircraft": 0}, "TrafficConfig.n_aircraft"),
    ({"n_aircraft": -5}, "TrafficConfig.n_aircraft"),
    ({"n_aircraft": 12.5}, "TrafficConfig.n_aircraft"),
    ({"n_aircraft": True}, "TrafficConfig.n_aircraft"),
    ({"n_aircraft": 10 ** 8}, "TrafficConfig.n_aircraft"),
    ({"density_per_km2": 0.0}, "TrafficConfig.density_per_km2"),
    ({"density_per_km2": -1.0}, "TrafficConfig.density_per_km2"),
    ({"density_per_km2": float("nan")}, "TrafficConfig.density_per_km2"),
    ({"density_per_km2": float("inf")}, "TrafficConfig.density_per_km2"),
    ({"density_per_km2": 1e4}, "TrafficConfig.density_per_km2"),
    ({"density_per_km2": "1"}, "TrafficConfig.density_per_km2"),
    ({"n_aircraft": 10, "density_per_km2": 50.0}, "TrafficConfig.route_min_m"),
    ({"route_min_m": 5000.0, "route_max_m": 4000.0}, "TrafficConfig.route_max_m"),
    ({"seed": -1}, "TrafficConfig.seed"),
])
def test_bad_traffic_config_is_a_one_line_error_naming_the_field(kwargs, field):
    with pytest.raises(ConfigError) as e:
        dense.TrafficConfig(**kwargs)
    msg = str(e.value)
    assert msg.startswith(field + "=") and "\n" not in msg and "must be" in msg


@pytest.mark.parametrize("kwargs, field", [
    ({"resolver": "bluesky"}, "DenseConfig.resolver"),
    ({"lookahead_s": 0.0}, "DenseConfig.lookahead_s"),
    ({"protected_radius_m": float("nan")}, "DenseConfig.protected_radius_m"),
    ({"mvp_margin": 0.5}, "DenseConfig.mvp_margin"),
    ({"speed_min_m_s": 30.0}, "DenseConfig.speed_min_m_s"),
])
def test_bad_dense_config_is_a_one_line_error(kwargs, field):
    with pytest.raises(ConfigError, match="^" + field.replace(".", r"\.") + "=") as e:
        dense.DenseConfig(**kwargs)
    assert "\n" not in str(e.value)


def test_bad_traffic_arrays_and_n_are_clear_errors():
    with pytest.raises(ConfigError, match=r"^n_aircraft=3 is invalid: must be an even int"):
        dense.crossing_pairs(3)
    with pytest.raises(ConfigError, match=r"^n_aircraft=0 is invalid"):
        dense.crossing_pairs(0)
    t = dense.crossing_pairs(10)
    x = t.x.copy()
    x[3] = np.nan
    with pytest.raises(ConfigError, match=r"^Traffic\.x: contains NaN or inf at aircraft 3"):
        dense.DenseSim(dense.DenseConfig(), dense.Traffic(x, t.y, t.z, t.vx, t.vy, t.dest_x, t.dest_y), arch="cpu")
    with pytest.raises(ConfigError, match=r"speed of aircraft 0 is 40\.000 m/s"):
        dense.DenseSim(dense.DenseConfig(), dense.Traffic(t.x, t.y, t.z, 2 * t.vx, 2 * t.vy, t.dest_x, t.dest_y),
                       arch="cpu")
    with pytest.raises(ConfigError, match=r"^TrafficConfig\.cruise_speed_m_s=30"):
        dense.DenseSim(dense.DenseConfig(), dense.TrafficConfig(cruise_speed_m_s=30.0), arch="cpu")
    with pytest.raises(ConfigError, match=r"^Traffic\.vy: expected a float array of shape \(10,\)"):
        dense.DenseSim(dense.DenseConfig(), dense.Traffic(t.x, t.y, t.z, t.vx, t.vy[:5], t.dest_x, t.dest_y),
                       arch="cpu")
    sim = dense.DenseSim(dense.DenseConfig(), t, arch="cpu")
    with pytest.raises(ValueError, match=r"^steps=-1 is invalid"):
        sim.step(-1)
    with pytest.raises(KeyError, match="unknown column 'speed'"):
        sim.column("speed")


def test_mode_and_hold_release_after_the_conflict():
    """An MVP resolution is held while the intruder is ahead of CPA and released afterwards:
    after every pair has passed, every aircraft flies direct again."""
    sim = dense.DenseSim(dense.DenseConfig(resolver="mvp"), dense.crossing_pairs(40, seed=9), arch="cpu")
    sim.step(30)
    assert (sim.column("mode").numpy() == 1).any()
    sim.step(900)
    assert (sim.column("mode").numpy() == 0).all() and (sim.column("hold").numpy() == -1).all()
    assert (sim.acf[:, AF.n_conflict] == 0).all()
