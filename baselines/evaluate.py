"""Run a resolver over an evaluation set and reduce the per-scenario outcomes to the
comparison metrics (one definition, used by ``experiments/compare.py`` and the tests).

Every run flies the scenarios out to the ownship's destination after the episode, so that
whole-flight energy and the separation after the resolution are measured.

Metrics of one (resolver, set), over the scenarios whose conflict was detected:

| key | meaning |
|---|---|
| ``deconflicted_pct`` | resolved, no NMAC, and no loss of separation (nor NMAC) after the resolution |
| ``resolved_pct`` | resolved before NMAC (the memorandum's success, fly-out ignored) |
| ``nmac_count`` / ``truncated_count`` | NMAC while connected / episode hit the time limit |
| ``los_after_count`` | resolved episodes whose fly-out came closer than the NMAC radius |
| ``closest_min_m`` / ``closest_mean_m`` | closest ownship-intruder distance while connected |
| ``tc_before_resolution_min_s`` / ``_mean_s`` | time to conflict at the last decision before the resolution (memorandum Fig. 7) |
| ``late_resolution_count`` | resolutions whose last decision saw t_c < 60 s (the memorandum's lambda_1, Eq. 5) |
| ``tc_at_resolution_min_s`` / ``_mean_s`` | time to conflict right after it (the look-ahead unless a conflict is still predicted on the current heading) |
| ``delta_e_mean_kj`` / ``delta_e_p95_kj`` | dE_t over deconflicted scenarios: whole-flight energy (fly-out) minus the original route's energy |
| ``delta_e_ratio_to_exhaustive`` | sum of dE_t / sum of exhaustive's dE_t over the scenarios both deconflict |
| ``delta_e_excess_mean_kj`` | mean of (dE_t - exhaustive's dE_t) over the same scenarios |
| ``delta_e_ratio_to_optimal`` | the same ratio against the optimal resolver (``baselines.optimal``, the physical limit) |
| ``path_extension_mean_m`` | flown path minus the start-destination distance, deconflicted scenarios |
| ``decisions_mean`` | decision steps per episode |
| ``wall_s`` | wall time of the run (simulation, resolver and fly-out) |

Fly-out validity: a fly-out that flew less than the straight distance left at the end of the
episode (by more than ``FLYOUT_TOLERANCE_M``) would undercount energy, path and
post-resolution separation. Such episodes are left
out of the energy and path statistics, and the exhaustive search never picks one. The
simulator's arrival rule (docs/spec.md §2: "passed" only once the heading has settled on the
direct command) makes the count 0 on every evaluation set.
"""

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from fe3lite import rollout
from fe3lite.layout import F, Phase, S
from fe3lite.sim import Simulator

from .common import FLYOUT_TOLERANCE_M

LATE_THRESHOLD_S = 60.0    # memorandum Eq. 5: a resolution with t_c below this is late

@dataclass
class Run:
    """One resolver on one evaluation set: per-scenario outcomes and derived arrays."""

    resolver: str
    evalset: str
    outcomes: rollout.Outcomes
    wall_s: float
    relative_heading_deg: np.ndarray
    route_length_m: np.ndarray
    end_path_m: np.ndarray        # ownship path flown when the episode ended (NaN: no episode)
    end_dist_to_dest_m: np.ndarray  # ownship distance to its destination when the episode ended
    tc_before_end_s: np.ndarray   # time to conflict at the last decision of the episode (before its step)

    @property
    def flyout_valid(self):
        """False where the fly-out flew less than the straight distance that was left."""
        flown = self.outcomes["own_path_m"] - self.end_path_m
        bad = flown < self.end_dist_to_dest_m - FLYOUT_TOLERANCE_M
        return ~np.nan_to_num(bad, nan=0.0).astype(bool)

    @property
    def conflict(self):
        return np.asarray(self.outcomes["phase"]) != Phase.NO_CONFLICT

    @property
    def deconflicted(self):
        o = self.outcomes
        return (self.conflict & (o["resolved"] != 0) & (o["nmac"] == 0) & (o["los_after"] == 0)
                & (o["nmac_after"] == 0))

    @property
    def delta_e_j(self):
        """Whole-flight ownship energy minus the original route's energy (J), every scenario."""
        return self.outcomes["own_energy_j"] - self.outcomes["route_energy_j"]


class _EpisodeEnd:
    """rollout hook: when each episode ended, the ownship's path and distance to destination,
    and the time to conflict at its last decision (what the resolver saw before resolving)."""

    def __init__(self, sim):
        self.path, self.dist, self.tc = [], [], []
        self._path = torch.full((sim.batch_size,), math.nan, dtype=torch.float32, device=sim.device)
        self._dist = torch.full_like(self._path, math.nan)
        self._tc = torch.full_like(self._path, math.nan)
        self._tc_prev = torch.full_like(self._path, math.nan)

    def __call__(self, kind, sim, rows):
        if kind == "reset":
            for t in (self._path, self._dist, self._tc):
                t.fill_(math.nan)
            self._tc_prev = sim.state[:, S.time_to_conflict_s].clone()
        elif kind == "step":
            ended = sim.flags[:, F.phase] == Phase.ENDED
            self._path = torch.where(ended, sim.state[:, S.own_path_m], self._path)
            self._dist = torch.where(ended, sim.state[:, S.dist_to_dest_m], self._dist)
            self._tc = torch.where(ended & self._tc.isnan(), self._tc_prev, self._tc)
            self._tc_prev = torch.where(sim.connected, sim.state[:, S.time_to_conflict_s], self._tc_prev)
        elif kind == "end":
            self.path.append(self._path[:rows].double().cpu().numpy())
            self.dist.append(self._dist[:rows].double().cpu().numpy())
            self.tc.append(self._tc[:rows].double().cpu().numpy())


def run(resolver, evalset, *, batch_size: int = 10_000, device=None) -> Run:
    """Fly ``resolver`` over every scenario of ``evalset`` (with fly-out) and time it."""
    if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 1:
        raise ValueError(f"batch_size={batch_size!r} is invalid: must be an int >= 1")
    config = evalset.sim_config
    if hasattr(resolver, "sim_config"):         # a resolver that flies in a finer simulator (optimal)
        config = resolver.sim_config(config)
    sim = Simulator(min(batch_size, len(evalset)), config, device=device)
    hook = _EpisodeEnd(sim)
    t0 = time.perf_counter()
    with torch.no_grad():
        out = rollout.run(sim, evalset.scenarios, resolver, flyout=True, on_event=hook)
    wall = time.perf_counter() - t0
    sc = evalset.scenarios
    length = np.hypot(sc.column("own_xd") - sc.column("own_x0"), sc.column("own_yd") - sc.column("own_y0"))
    return Run(getattr(resolver, "name", type(resolver).__name__), evalset.name, out, wall,
               sc.labels["relative_heading_deg"].copy(), length, np.concatenate(hook.path), np.concatenate(hook.dist),
               np.concatenate(hook.tc))


def _stat(x, fn):
    return float(fn(x)) if len(x) else math.nan


def _paired_ratio(r: Run, ok, reference: Run):
    """(sum dE_t / sum reference dE_t, mean excess J, pairs) over the scenarios both deconflicted."""
    if len(reference.outcomes) != len(r.outcomes):
        raise ValueError(f"reference run has {len(reference.outcomes)} scenarios, this run {len(r.outcomes)}: "
                         "they must be the same evaluation set")
    both = ok & reference.deconflicted & reference.flyout_valid
    de, ref = r.delta_e_j, reference.delta_e_j
    if not both.any():
        return math.nan, math.nan, 0
    return float(de[both].sum() / ref[both].sum()), float((de[both] - ref[both]).mean()), int(both.sum())


def summarize(r: Run, reference: Run | None = None, optimal: Run | None = None) -> dict:
    """The metrics of the module table for one run; ``reference`` is the exhaustive run on the
    same set (for the energy ratio), or None; ``optimal`` the optimal resolver's run (for
    ``delta_e_ratio_to_optimal``), or None."""
    o = r.outcomes
    c = r.conflict
    n = int(c.sum())
    pct = (lambda m: 100.0 * float((m & c).sum()) / n if n else math.nan)
    resolved = c & (o["resolved"] != 0)
    valid = r.flyout_valid
    ok = r.deconflicted & valid           # energy and path statistics: measured fly-outs only
    de = r.delta_e_j
    out = {
        "scenarios": len(o), "conflicts": n,
        "deconflicted_pct": pct(r.deconflicted), "resolved_pct": pct(resolved),
        "nmac_count": int((c & (o["nmac"] != 0)).sum()), "truncated_count": int((c & (o["truncated"] != 0)).sum()),
        "los_after_count": int((resolved & (o["los_after"] != 0)).sum()),
        "nmac_after_count": int((resolved & (o["nmac_after"] != 0)).sum()),
        "closest_min_m": _stat(o["min_sep_connected_m"][c], np.min),
        "closest_mean_m": _stat(o["min_sep_connected_m"][c], np.mean),
        "tc_at_resolution_min_s": _stat(o["end_tc_s"][resolved], np.min),
        "tc_at_resolution_mean_s": _stat(o["end_tc_s"][resolved], np.mean),
        "tc_before_resolution_min_s": _stat(r.tc_before_end_s[resolved], np.min),
        "tc_before_resolution_mean_s": _stat(r.tc_before_end_s[resolved], np.mean),
        "late_resolution_count": int((resolved & (r.tc_before_end_s < LATE_THRESHOLD_S)).sum()),
        "delta_e_mean_kj": _stat(de[ok], np.mean) / 1000.0,
        "delta_e_p95_kj": _stat(de[ok], lambda x: np.percentile(x, 95)) / 1000.0,
        "delta_e_estimate_mean_kj": _stat(o["extra_energy_j"][ok], np.mean) / 1000.0,
        "delta_e_ratio_to_exhaustive": math.nan, "delta_e_excess_mean_kj": math.nan, "paired_with_exhaustive": 0,
        "path_extension_mean_m": _stat((o["own_path_m"] - r.route_length_m)[ok], np.mean),
        "decisions_mean": _stat(o["steps"][c], np.mean),
        "wall_s": r.wall_s,
    }
    if reference is not None:
        ratio, excess, pairs = _paired_ratio(r, ok, reference)
        out["paired_with_exhaustive"] = pairs
        out["delta_e_ratio_to_exhaustive"] = ratio
        out["delta_e_excess_mean_kj"] = excess / 1000.0
    out["delta_e_ratio_to_optimal"] = _paired_ratio(r, ok, optimal)[0] if optimal is not None else math.nan
    return out


def aggregate(summaries: list) -> dict:
    """Mean and spread (sample standard deviation; 0 for one run) of each metric over runs of
    the same resolver with different training seeds: {key: {"mean", "std", "values"}}."""
    if not summaries:
        raise ValueError("aggregate: needs at least one summary")
    out = {}
    for k in summaries[0]:
        vals = [float(s[k]) for s in summaries]
        arr = np.array(vals, dtype=np.float64)
        finite = arr[np.isfinite(arr)]
        mean = float(finite.mean()) if len(finite) else math.nan
        std = float(finite.std(ddof=1)) if len(finite) > 1 else (0.0 if len(finite) == 1 else math.nan)
        out[k] = {"mean": mean, "std": std, "values": vals}
    return out
