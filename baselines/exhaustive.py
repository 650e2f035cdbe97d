"""Exhaustive single-manoeuvre search: the near-optimal reference resolver.

At connection, every scenario is replicated once per action (91 constant heading offsets by
default) into one large simulator batch; each replica holds its offset until its episode
ends (resolved, NMAC or truncated), is then flown out direct to the destination, and the
resolver picks, per scenario, the *feasible* offset with the least extra energy:

- feasible: resolved, no NMAC while connected, neither a loss of separation
  (``los_after``) nor an NMAC after the resolution during the fly-out, and a fly-out that
  really flew at least the straight distance left (the safeguard of ``baselines.evaluate``:
  a fly-out that flew less would look cheap);
- extra energy ``dE_t`` (``energy="flyout"``, the default): measured whole-flight ownship
  energy minus the original route's energy, i.e. what the flight really cost, direct leg
  and its turn included. ``energy="termination"`` ranks by the simulator's estimate at the
  end of the episode instead (state column ``extra_energy_j``: flown energy + straight
  direct leg at cruise power - route energy; the two differ by the final turn only, < 1 J
  on the paper family);
- ties (equal energy to the float) go to the smaller |offset|, right before left;
- no feasible offset: the least-energy offset that resolves without NMAC (ignoring what
  happens after), else the offset with the largest closest distance. ``feasible_count``
  reports how many were feasible.

With several intruders (a multi-intruder simulator) the search is the same: every replica
flies against all of them, and "feasible" means clear of every intruder. An offset is held in
the world: the simulator mirrors actions by the most urgent intruder's side, which can change
during the episode, so the replica's (and then the resolver's) action index follows it.

The search is a batch of ``n_scenarios x n_actions`` rows flown by the same kernels as the
episode itself: the replicas are exact copies of the simulator rows at connection
(``Simulator.copy_rows``: every buffer, all intruders included), so the episode the resolver then flies with the chosen
offset reproduces the search's replica bit for bit. No Python loop runs over scenarios;
large sets are searched in chunks of ``search_rows`` rows.
"""

import math
from dataclasses import dataclass

import torch

from fe3lite.config import ConfigError
from fe3lite.layout import F, Phase, S
from fe3lite.sim import Simulator

from .common import FLYOUT_TOLERANCE_M, action_to_world, center_action, world_to_action

ENERGIES = ("flyout", "termination")


@dataclass(frozen=True)
class ExhaustiveConfig:
    """energy: which dE_t ranks the offsets ("flyout" or "termination", see module docstring);
    search_rows: rows of one search batch (memory ~ 300 B per row)."""

    energy: str = "flyout"
    search_rows: int = 91 * 1024

    def __post_init__(self):
        if self.energy not in ENERGIES:
            raise ConfigError(f"ExhaustiveConfig.energy={self.energy!r} is invalid: must be one of {ENERGIES}")
        if not isinstance(self.search_rows, int) or isinstance(self.search_rows, bool) or self.search_rows < 1:
            raise ConfigError(f"ExhaustiveConfig.search_rows={self.search_rows!r} is invalid: must be an int >= 1")


@dataclass
class SearchResult:
    """Outcome of every (scenario, offset) replica, tensors (n, n_actions), plus the choice (n,)."""

    rows: torch.Tensor            # simulator rows searched (n,)
    resolved: torch.Tensor        # bool
    nmac: torch.Tensor            # bool, while connected
    los_after: torch.Tensor       # bool, loss of separation after the resolution
    nmac_after: torch.Tensor      # bool
    delta_e_j: torch.Tensor       # float64, the ranking energy
    min_sep_m: torch.Tensor       # float64, closest distance while connected and after
    flyout_ok: torch.Tensor       # bool, the fly-out flew at least the straight distance left
    feasible: torch.Tensor        # bool
    action: torch.Tensor          # int64 (n,), the chosen action index
    feasible_count: torch.Tensor  # int64 (n,)


def tie_break_order(n_actions: int, center: int) -> list:
    """Action indices by increasing |offset|, right (+) before left (-)."""
    return sorted(range(n_actions), key=lambda k: (abs(k - center), k < center))


class Exhaustive:
    """resolver(sim) -> action indices (B,). Searches the rows that have just connected
    (``steps == 0``) or were never searched, then holds each row's chosen offset."""

    name = "exhaustive"

    def __init__(self, config: ExhaustiveConfig | None = None):
        self.config = config if config is not None else ExhaustiveConfig()
        if not isinstance(self.config, ExhaustiveConfig):
            raise TypeError(f"config: expected an ExhaustiveConfig, got {type(self.config).__name__}")
        self._choice = None
        self._searched = None
        self._sims = {}
        self.last_search = None
        self.search_wall_s = 0.0

    def describe(self) -> dict:
        return {"resolver": self.name, "energy": self.config.energy, "search_rows": self.config.search_rows}

    def _search_sim(self, rows, sim):
        key = (rows, sim.config, sim.device)
        if key not in self._sims:
            self._sims.clear()                         # keep at most one size (memory)
            self._sims[key] = Simulator(rows, sim.config, device=sim.device)
        return self._sims[key]

    @torch.no_grad()
    def search(self, sim, rows: torch.Tensor) -> SearchResult:
        """Fly every offset from the current state of the given connected rows; choose."""
        import time

        t0 = time.perf_counter()
        n_act = sim.n_actions
        center = center_action(sim)
        order = torch.tensor(tie_break_order(n_act, center), device=sim.device)
        per = max(1, self.config.search_rows // n_act)
        parts = []
        for chunk in rows.split(per):
            n = chunk.numel()
            ss = self._search_sim(n * n_act, sim)
            ss.copy_rows(sim, chunk, n_act)
            # each replica holds its offset in the world (the action's route frame can flip with the most urgent intruder)
            world = action_to_world(ss, torch.arange(n_act, device=sim.device, dtype=torch.int64).repeat(n))
            end_path = torch.full((n * n_act,), math.nan, dtype=torch.float32, device=sim.device)
            end_dist = torch.full_like(end_path, math.nan)
            while bool(ss.connected.any()):
                ss.step(world_to_action(ss, world), check=False)
                ended = ss.flags[:, F.phase] == Phase.ENDED
                end_path = torch.where(ended & end_path.isnan(), ss.state[:, S.own_path_m], end_path)
                end_dist = torch.where(ended & end_dist.isnan(), ss.state[:, S.dist_to_dest_m], end_dist)
            ss.flyout(ss.flags[:, F.phase] == Phase.ENDED)
            flown = ss.state[:, S.own_path_m] - end_path
            flyout_ok = ~(flown < end_dist - FLYOUT_TOLERANCE_M)      # NaN (never ended) compares False
            st = ss.state.view(n, n_act, -1)
            fl = ss.flags.view(n, n_act, -1)
            resolved = fl[..., F.resolved] != 0
            nmac = fl[..., F.nmac] != 0
            los_after = fl[..., F.los_after] != 0
            nmac_after = fl[..., F.nmac_after] != 0
            if self.config.energy == "flyout":
                de = st[..., S.own_energy_j].double() - st[..., S.route_energy_j].double()
            else:
                de = st[..., S.extra_energy_j].double()
            sep = torch.minimum(st[..., S.min_sep_connected_m], st[..., S.min_sep_after_m]).double()
            parts.append((resolved, nmac, los_after, nmac_after, de, sep, flyout_ok.view(n, n_act)))
        resolved, nmac, los_after, nmac_after, de, sep, flyout_ok = (torch.cat(x) for x in zip(*parts))
        feasible = resolved & ~nmac & ~los_after & ~nmac_after & flyout_ok
        fallback = resolved & ~nmac & flyout_ok
        inf = torch.full_like(de, math.inf)
        best = lambda key: order[key[:, order].argmin(1)]               # noqa: E731  (tie-break order)
        pick = best(torch.where(feasible, de, inf))
        pick_fb = best(torch.where(fallback, de, inf))
        pick_sep = best(-sep)
        any_feas = feasible.any(1)
        any_fb = fallback.any(1)
        action = torch.where(any_feas, pick, torch.where(any_fb, pick_fb, pick_sep))
        self.search_wall_s += time.perf_counter() - t0
        return SearchResult(rows, resolved, nmac, los_after, nmac_after, de, sep, flyout_ok, feasible, action,
                            feasible.sum(1))

    @torch.no_grad()
    def __call__(self, sim) -> torch.Tensor:
        b = sim.batch_size
        if self._choice is None or self._choice.shape[0] != b or self._choice.device != sim.device:
            self._choice = torch.zeros(b, dtype=torch.int64, device=sim.device)     # world offset steps
            self._searched = torch.zeros(b, dtype=torch.bool, device=sim.device)
        connected = sim.connected
        fresh = connected & (sim.flags[:, F.steps] == 0)
        self._searched &= ~fresh
        need = connected & ~self._searched
        if bool(need.any()):
            rows = need.nonzero().squeeze(1)
            res = self.search(sim, rows)
            self._choice[rows] = sim.state[rows, S.mirror].to(torch.int64) * (res.action - center_action(sim))
            self._searched[rows] = True
            self.last_search = res
        return world_to_action(sim, self._choice)
