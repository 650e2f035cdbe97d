"""The geometric shield (baselines/shield.py, docs/spec.md §8) against closed forms and the
simulator's own flight."""

import numpy as np
import pytest
import torch

import baselines
import fe3lite
from baselines import evaluate
from baselines.shield import ShieldConfig, course_velocities, predicted_miss, safe_actions, shielded
from fe3lite import ConfigError, SimConfig, evalsets
from fe3lite.layout import S

CFG = SimConfig()
R = CFG.nmac_radius_m


def _reset(n, seed, **params):
    sc = fe3lite.generate("paper", n, seed=seed, params={"side": "both", **params})
    sim = fe3lite.Simulator(n, CFG)
    sim.reset(sc)
    return sim, sc


def test_route_course_miss_is_the_closed_form_and_courses_fly_at_airspeed():
    # docs/spec.md §1: crossing-time offset dt, equal speeds V, relative heading dpsi: the
    # straight-line miss distance is V |dt| cos(dpsi / 2)
    sim, sc = _reset(50, 31, crossing_time_offset_s=[-7.0, 7.0])
    miss = predicted_miss(sim, 1000.0)[:, CFG.center_action].numpy()
    want = 20.0 * np.abs(sc.labels["crossing_time_offset_s"]) * np.cos(np.radians(sc.labels["relative_heading_deg"]) / 2)
    np.testing.assert_allclose(miss, want, atol=0.05)
    # no wind: every course at the airspeed, offset k from the route by (k - 45) deg, mirrored
    v = course_velocities(sim)
    np.testing.assert_allclose(v.norm(dim=-1).numpy(), 20.0, rtol=1e-9)
    u = sim.state[:, [S.route_ux, S.route_uy]].double()
    cosang = (v * u[:, None]).sum(-1) / 20.0
    np.testing.assert_allclose(cosang.numpy(), np.cos(np.radians(np.arange(91) - 45.0))[None].repeat(50, 0),
                               atol=1e-9)


def test_a_crosswind_course_is_crabbed_to_track_it():
    sc = fe3lite.generate("paper", 20, seed=32, params={"side": "both", "wind_speed_m_s": [5.0, 10.0]})
    sim = fe3lite.Simulator(20, CFG)
    sim.reset(sc)
    v = course_velocities(sim)
    st = sim.state.double()
    u = st[:, [S.route_ux, S.route_uy]]
    n = torch.stack([u[:, 1], -u[:, 0]], 1)
    theta = st[:, S.mirror, None] * torch.deg2rad(torch.arange(91, dtype=torch.float64) - 45.0)
    c = u[:, None] * torch.cos(theta)[..., None] + n[:, None] * torch.sin(theta)[..., None]
    cross = v[..., 0] * c[..., 1] - v[..., 1] * c[..., 0]
    assert cross.abs().max() < 1e-9                                         # tracks the course
    air = v - st[:, None, [S.wind_x, S.wind_y]]
    np.testing.assert_allclose(air.norm(dim=-1).numpy(), st[:, S.own_airspeed, None].expand(-1, 91).numpy(),
                               rtol=1e-9)                                   # at its airspeed


@pytest.mark.parametrize("offset", [-7.0, 0.0, 5.0])
def test_every_course_the_shield_allows_keeps_clear_when_flown(offset):
    """Hold each allowed course in the simulator for the shield's horizon (the look-ahead): the
    range never comes within R_nmac while connected (the margin covers the turn onto it)."""
    n = 24
    sim, sc = _reset(n, 33, crossing_time_offset_s=[offset, offset], relative_heading_deg=[30.0, 150.0])
    safe, _ = safe_actions(sim, ShieldConfig())
    rows, acts = torch.nonzero(safe, as_tuple=True)
    pick = torch.randperm(len(rows), generator=torch.Generator().manual_seed(4))[:256]
    rows, acts = rows[pick], acts[pick]
    assert len(rows) == 256 and (~safe).any()                               # some courses forbidden
    sub = sc.select(rows.numpy())
    fly = fe3lite.Simulator(len(rows), CFG)
    fly.reset(sub)
    closest = torch.full((len(rows),), float("inf"), dtype=torch.float64)
    for _ in range(int(CFG.lookahead_s)):
        live = fly.connected.clone()
        if not live.any():
            break
        fly.step(acts)
        closest = torch.where(live, torch.minimum(closest, fly.state[:, S.min_sep_connected_m].double()), closest)
    assert float(closest.min()) >= R, float(closest.min())


def test_forbidden_courses_include_the_route_of_a_real_conflict_and_shielded_picks_allowed_ones():
    sim, _ = _reset(40, 34)
    safe, miss = safe_actions(sim, ShieldConfig())
    assert not safe[:, CFG.center_action].any()          # the paper family: the route collides
    assert safe.any(-1).all()
    q = torch.randn(40, 91, generator=torch.Generator().manual_seed(5))
    a = shielded(q, sim)
    assert safe.gather(1, a[:, None]).all()
    want = q.masked_fill(~safe, -float("inf")).argmax(-1)
    assert torch.equal(a, want)
    # nothing allowed (flown down the route to within a few seconds of the NMAC): the least unsafe course
    while bool((sim.connected & (sim.state[:, S.time_to_conflict_s] > 3.0)).any()):
        sim.step(torch.where(sim.state[:, S.time_to_conflict_s] > 3.0, CFG.center_action, 0))
    safe, miss = safe_actions(sim, ShieldConfig())
    trapped = sim.connected & ~safe.any(-1)
    assert trapped.sum() >= 5
    assert torch.equal(shielded(q, sim)[trapped], miss.argmax(-1)[trapped])


def test_a_shielded_checkpoint_has_no_nmac_where_unshielded_it_collides(tmp_path):
    from rl.policy import build_qnet, save_checkpoint

    torch.manual_seed(0)                                 # an untrained network: it collides often
    p = tmp_path / "untrained.pt"
    save_checkpoint(p, build_qnet(10, 91, (16,)), {"obs_dim": 10, "n_actions": 91, "hidden": [16],
                                                   "activation": "leaky_relu"})
    es = evalsets.stress_offset(300)
    plain = baselines.make("ddqn:shield=off", checkpoint=p)
    guarded = baselines.make("ddqn:shield=on", checkpoint=p)
    s_plain = evaluate.summarize(evaluate.run(plain, es))
    s_guard = evaluate.summarize(evaluate.run(guarded, es))
    assert s_plain["nmac_count"] > 0
    assert s_guard["nmac_count"] == 0
    assert s_guard["deconflicted_pct"] > s_plain["deconflicted_pct"]
    assert guarded.describe()["shield"] == {"horizon_s": None, "margin": 0.05} and "shield" not in plain.describe()


def test_the_collector_stage_keeps_allowed_actions_and_replaces_forbidden_ones():
    from tensordict import TensorDict

    from rl.policy import shield_module

    sim, _ = _reset(30, 35)
    safe, _ = safe_actions(sim, ShieldConfig())
    g = torch.Generator().manual_seed(6)
    action = torch.randint(0, 91, (30,), generator=g)
    action[::2] = CFG.center_action                      # the route: forbidden at the first detection
    q = torch.randn(30, 91, generator=g)
    td = shield_module(sim)(TensorDict({"action": action.clone(), "action_value": q}, batch_size=[30]))
    out = td["action"]
    ok = safe.gather(1, action[:, None])[:, 0]
    assert torch.equal(out[ok], action[ok])
    assert torch.equal(out[~ok], q.masked_fill(~safe, -float("inf")).argmax(-1)[~ok])
    assert (~ok).any() and ok.any()


def test_auto_follows_the_training_run(tmp_path):
    from rl.policy import build_qnet, save_checkpoint

    net = {"obs_dim": 10, "n_actions": 91, "hidden": [8], "activation": "leaky_relu"}
    for trained, want in ((True, True), (False, False)):
        p = tmp_path / f"s{trained}.pt"
        save_checkpoint(p, build_qnet(10, 91, (8,)), net, run_config={"shield": trained, "sim": {}})
        assert ("shield" in baselines.make("ddqn", checkpoint=p).describe()) is want
        assert "shield" not in baselines.make("ddqn:shield=off", checkpoint=p).describe()


@pytest.mark.parametrize("spec, words", [
    ("ddqn:shield=maybe", r"shield='maybe' is invalid: must be 'auto' \(as trained\), 'on' or 'off'"),
    ("ddqn:shield=off,horizon_s=90", r"resolver settings \['horizon_s'\] need shield=on"),
    ("ddqn:shield=on,horizon_s=-1", r"ShieldConfig.horizon_s=-1.0 is invalid: must be a number in \[0, 3600\]"),
    ("ddqn:shield=on,margin=nan", r"ShieldConfig.margin=nan is invalid"),
    ("ddqn:shield=on,radius=1", r"resolver setting 'radius=1' is invalid: expected field=value with field one of"),
])
def test_bad_shield_settings_are_refused_by_name(spec, words):
    with pytest.raises((ValueError, ConfigError), match=words):
        baselines.make(spec, checkpoint="models/default.pt")


def test_bad_train_shield_value_is_refused():
    from rl.config import preset

    with pytest.raises(ConfigError, match=r"TrainConfig.shield='yes' is invalid: must be true or false"):
        preset("tiny", shield="yes")


def test_the_shield_alone_resolves_without_nmac_on_its_nearest_safe_course():
    res = baselines.make("shield:margin=0.05")
    assert res.describe() == {"resolver": "shield", "horizon_s": None, "margin": 0.05}
    sim, _ = _reset(40, 36)
    a = res(sim)
    safe, _ = safe_actions(sim, ShieldConfig())
    off = (a - CFG.center_action).abs()
    nearest = torch.where(safe, (torch.arange(91) - CFG.center_action).abs(), 999).amin(-1)
    assert torch.equal(off, nearest) and safe.gather(1, a[:, None]).all()
    s = evaluate.summarize(evaluate.run(res, evalsets.stress_offset(200)))
    assert s["nmac_count"] == 0


def test_a_checkpoint_flies_with_the_shield_horizon_it_was_trained_with(tmp_path):
    from rl.config import preset
    from rl.policy import build_qnet, save_checkpoint

    net = {"obs_dim": 10, "n_actions": 91, "hidden": [8], "activation": "leaky_relu"}
    p = tmp_path / "h.pt"
    save_checkpoint(p, build_qnet(10, 91, (8,)), net, run_config={"shield": True, "shield_horizon_s": 150.0, "sim": {}})
    assert baselines.make("ddqn", checkpoint=p).describe()["shield"] == {"horizon_s": 150.0, "margin": 0.05}
    assert baselines.make("ddqn:shield=on,horizon_s=60", checkpoint=p).describe()["shield"]["horizon_s"] == 60.0
    with pytest.raises(ConfigError, match=r"TrainConfig.shield_horizon_s=100 is invalid: must be null unless shield"):
        preset("tiny", shield_horizon_s=100)
    with pytest.raises(ConfigError, match=r"TrainConfig.shield_horizon_s=-5 is invalid: must be null \(the look-ahead\)"):
        preset("tiny", shield=True, shield_horizon_s=-5)


def test_fe3lite_evaluate_flies_a_shield_trained_checkpoint_shielded(tmp_path):
    import json

    from fe3lite_cli import evaluate as cli_evaluate
    from rl.policy import build_qnet, save_checkpoint

    torch.manual_seed(1)
    p = tmp_path / "run" / "checkpoints" / "best.pt"
    p.parent.mkdir(parents=True)
    save_checkpoint(p, build_qnet(10, 91, (16,)), {"obs_dim": 10, "n_actions": 91, "hidden": [16],
                                                   "activation": "leaky_relu"},
                    run_config={"shield": True, "sim": {}, "val_side": "both"})
    outs = {}
    for mode in ("auto", "off"):
        out = tmp_path / f"{mode}.json"
        rc = cli_evaluate.main([str(p), "--count", "40", "--seed", "9", "--out", str(out), "--no-log", "--no-progress",
                                "--shield", mode])
        assert rc == 0
        outs[mode] = json.loads(out.read_text())
    assert outs["auto"]["shield"] == {"horizon_s": 180.0, "margin": 0.05} and outs["off"]["shield"] is None
    assert outs["auto"]["metrics"]["nmac_count"] == 0
    assert outs["auto"]["outcomes"] != outs["off"]["outcomes"]          # the shield changed what it flew
