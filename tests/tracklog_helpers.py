"""Shared by the trajectory-log and viewer tests: one short logged run per test process.

Four 'paper' scenarios (both sides, 1 km past the conflict point so that each flight is
about 250 s), batch size 3 so that the run has two batches (one padded); even rows hold the
route (NMAC), odd rows turn 30 deg (resolved).
"""

import os

import torch

import fe3lite
from fe3lite import tracklog

PARAMS = {"side": "both", "distance_past_conflict_m": 1000.0}
SEED = 7
ORIGIN = (52.0, 4.5, 10.0)
_cache = {}


def mixed_policy(sim):
    a = torch.full((sim.batch_size,), 45, dtype=torch.int64, device=sim.device)
    a[1::2] = 75
    return a


def short_log(tmp_path_factory):
    """(path, outcomes, sim, scenarios) of the shared short run, written once per process."""
    if "log" not in _cache:
        d = tmp_path_factory.mktemp("tracklog")
        path = os.path.join(d, "eval.mcap")
        scen = fe3lite.generate("paper", 4, seed=SEED, params=PARAMS)
        sim = fe3lite.Simulator(3)
        out = tracklog.log_rollout(sim, scen, mixed_policy, path, {"run": "test", "seed": SEED}, origin=ORIGIN)
        _cache["log"] = (path, out, sim, scen)
    return _cache["log"]
