"""The physical-limit reference: the best single turn per scenario, with a fine angle and a
free switch time.

A *single turn* holds the route course for a delay ``d`` after the connection, then turns to
a constant course offset ``a`` and holds it until the line of sight to the destination is
clear (the simulator's resolution test), then flies direct. The exhaustive search
(``baselines.exhaustive``) is the special case ``d = 0`` on the agent's grid (1 deg offsets,
1 s decisions); this resolver searches a finer grid in a finer simulator:

- the simulator it flies in is the evaluation set's configuration with decisions every
  ``switch_step_s`` (0.1 s: one substep) and offsets every ``angle_step_deg`` (0.5 deg), so
  the turn can start and the resolution be detected ten times as often (``sim_config``);
- stage 1: every 1 deg offset within +-45 deg, each with every delay of ``coarse_delays_s``;
- stage 2: around each scenario's stage-1 best, offsets +-1 deg in ``angle_step_deg`` steps
  and delays +-1 s in ``switch_step_s`` steps;
- choice: the feasible candidate (resolved, no NMAC, no loss of separation or NMAC after the
  resolution, a fly-out that flew at least the distance left) of least measured whole-flight
  dE_t; ties to the smaller delay, then the smaller |offset|; with no feasible candidate, the
  same fall-backs as the exhaustive search.

The stage-1 grid contains the exhaustive search's candidates (delay 0, 1 deg offsets), and in
the finer simulator each of them resolves no later, so by the triangle inequality it costs
no more than in the 1 s simulator: the optimum is never worse than the exhaustive search
(``tests/test_baselines_optimal.py``). Candidates are flown by the simulator's own kernels
from exact copies of the connected rows, so the episode the resolver then flies reproduces
its chosen candidate bit for bit.

With several intruders (a multi-intruder configuration) the candidates fly against all of
them, and the offset is held in the world as in the exhaustive search.

Because the resolver needs its own simulator configuration, ``baselines.evaluate.run``
flies it in ``resolver.sim_config(evalset.sim_config)``; its ``decisions`` count 0.1 s steps.
"""

import math
import time
from dataclasses import dataclass

import torch

from fe3lite.config import ConfigError, SimConfig, is_finite_number
from fe3lite.layout import F, Phase, S
from fe3lite.sim import Simulator

from .common import FLYOUT_TOLERANCE_M, action_to_world, world_to_action


@dataclass(frozen=True)
class OptimalConfig:
    """angle_step_deg: offset resolution of the flown simulator (deg, divides 1 and the max offset);
    switch_step_s: its decision step (s, divides the substep grid); coarse_delays_s: stage-1
    delays (s); refine_angle_deg / refine_delay_s: half-widths of the stage-2 window;
    search_rows: rows of one search batch."""

    angle_step_deg: float = 0.05
    switch_step_s: float = 0.1
    coarse_delays_s: tuple = (1.0, 3.0)
    refine_angle_deg: float = 1.0
    search_rows: int = 65_536

    def __post_init__(self):
        def bad(name, allowed):
            raise ConfigError(f"OptimalConfig.{name}={getattr(self, name)!r} is invalid: must be {allowed}")

        for n in ("angle_step_deg", "switch_step_s", "refine_angle_deg"):
            v = getattr(self, n)
            if not (is_finite_number(v) and v > 0):
                bad(n, "a finite number > 0")
        k = 1.0 / self.angle_step_deg
        if abs(k - round(k)) > 1e-9:
            bad("angle_step_deg", "1 / an integer (0.5, 0.25, ...)")
        delays = tuple(self.coarse_delays_s) if isinstance(self.coarse_delays_s, (list, tuple)) else None
        if not delays or not all(isinstance(d, (int, float)) and math.isfinite(d) and d >= 0 for d in delays):
            bad("coarse_delays_s", "a non-empty list of delays >= 0 s")
        object.__setattr__(self, "coarse_delays_s", delays)
        if not isinstance(self.search_rows, int) or isinstance(self.search_rows, bool) or self.search_rows < 1:
            bad("search_rows", "an int >= 1")


class Optimal:
    """resolver(sim) -> action indices (B,) in ``sim_config(...)``'s action grid: at connection
    the best (delay, offset) single turn is searched; the route course is held for the delay,
    then the offset until the episode ends."""

    name = "optimal"

    def __init__(self, config: OptimalConfig | None = None):
        self.config = config if config is not None else OptimalConfig()
        if not isinstance(self.config, OptimalConfig):
            raise TypeError(f"config: expected an OptimalConfig, got {type(self.config).__name__}")
        self._offset = self._delay = self._searched = None
        self._sims = {}
        self.search_wall_s = 0.0
        self.last_choice = None
        self._base_decision_s = 1.0        # set by sim_config(): the decision step of the evaluation set

    def describe(self) -> dict:
        c = self.config
        return {"resolver": self.name, "angle_step_deg": c.angle_step_deg, "switch_step_s": c.switch_step_s,
                "coarse_delays_s": list(c.coarse_delays_s), "refine_angle_deg": c.refine_angle_deg}

    def sim_config(self, base: SimConfig) -> SimConfig:
        """The finer simulator this resolver flies in: the same physics and limits as ``base``."""
        c = self.config
        self._base_decision_s = base.decision_dt_s
        return base.replace(decision_dt_s=c.switch_step_s, substep_dt_s=min(base.substep_dt_s, c.switch_step_s),
                            offset_step_deg=c.angle_step_deg)

    def _check_sim(self, sim):
        cfg = sim.config
        if (abs(cfg.decision_dt_s - self.config.switch_step_s) > 1e-9
                or abs(cfg.offset_step_deg - self.config.angle_step_deg) > 1e-9):
            raise ValueError(f"optimal: the simulator must be built with resolver.sim_config(...) (decision "
                             f"{self.config.switch_step_s} s, offsets {self.config.angle_step_deg} deg); got "
                             f"{cfg.decision_dt_s} s, {cfg.offset_step_deg} deg")

    def _search_sim(self, rows, sim):
        key = (rows, sim.config, sim.device)
        if key not in self._sims:
            self._sims.clear()
            self._sims[key] = Simulator(rows, sim.config, device=sim.device)
        return self._sims[key]

    @torch.no_grad()
    def _fly(self, sim, rows, offset_k, delay_steps):
        """Fly candidates (offset index (n, m), delay in decision steps (n, m)) from the current
        state of the given rows; returns (feasible, fallback, dE_t, separation), each (n, m)."""
        n, m = offset_k.shape
        per = max(1, self.config.search_rows // m)
        center = sim.config.center_action
        outs = []
        for lo in range(0, n, per):
            chunk = rows[lo:lo + per]
            c = chunk.numel()
            ss = self._search_sim(c * m, sim)
            ss.copy_rows(sim, chunk, m)
            world = action_to_world(ss, offset_k[lo:lo + c].reshape(-1))     # held in the world, as the exhaustive search
            d = delay_steps[lo:lo + c].reshape(-1)
            end_path = torch.full((c * m,), math.nan, dtype=torch.float32, device=sim.device)
            end_dist = torch.full_like(end_path, math.nan)
            start = ss.flags[:, F.steps].clone()
            while bool(ss.connected.any()):
                act = torch.where(ss.flags[:, F.steps] - start < d, torch.full_like(world, center),
                                  world_to_action(ss, world))
                ss.step(act, check=False)
                ended = ss.flags[:, F.phase] == Phase.ENDED
                end_path = torch.where(ended & end_path.isnan(), ss.state[:, S.own_path_m], end_path)
                end_dist = torch.where(ended & end_dist.isnan(), ss.state[:, S.dist_to_dest_m], end_dist)
            ss.flyout(ss.flags[:, F.phase] == Phase.ENDED)
            flyout_ok = ~((ss.state[:, S.own_path_m] - end_path) < end_dist - FLYOUT_TOLERANCE_M)
            st = ss.state.view(c, m, -1)
            fl = ss.flags.view(c, m, -1)
            resolved = fl[..., F.resolved] != 0
            nmac = fl[..., F.nmac] != 0
            ok = flyout_ok.view(c, m)
            feasible = resolved & ~nmac & (fl[..., F.los_after] == 0) & (fl[..., F.nmac_after] == 0) & ok
            fallback = resolved & ~nmac & ok
            de = st[..., S.own_energy_j].double() - st[..., S.route_energy_j].double()
            sep = torch.minimum(st[..., S.min_sep_connected_m], st[..., S.min_sep_after_m]).double()
            outs.append((feasible, fallback, de, sep))
        return tuple(torch.cat(x) for x in zip(*outs))

    @staticmethod
    def _pick(offset_k, delay_steps, center, feasible, fallback, de, sep):
        """Per row, the index of the best candidate: least dE_t among the feasible, ties to the
        smaller delay, then the smaller |offset|, right before left; then the fall-backs."""
        inf = torch.full_like(de, math.inf)
        # candidates sorted by (delay, |offset|, left); argmin over that order returns the first of equal energies
        tie = (delay_steps * 4 * (center + 1) + (offset_k - center).abs() * 2 + (offset_k < center)).double()
        order = tie.argsort(dim=1, stable=True)

        def best(key):
            return order.gather(1, key.gather(1, order).argmin(1, keepdim=True)).squeeze(1)

        i_feas = best(torch.where(feasible, de, inf))
        i_fb = best(torch.where(fallback, de, inf))
        i_sep = best(-sep)
        return torch.where(feasible.any(1), i_feas, torch.where(fallback.any(1), i_fb, i_sep)), feasible.any(1)

    @torch.no_grad()
    def search(self, sim, rows: torch.Tensor):
        """(offset index, delay steps, dE_t, feasible) of the best single turn of each row."""
        t0 = time.perf_counter()
        cfg, c = sim.config, self.config
        center = cfg.center_action
        per_deg = round(1.0 / cfg.offset_step_deg)
        dev = sim.device
        n = rows.numel()
        # the delay that starts the turn where a simulator deciding every base_decision_s would
        # have connected (the first multiple of it at or after this connection)
        t = sim.state[rows, S.time_s].double()
        base = self._base_decision_s
        d_grid = (torch.ceil(t / base - 1e-6) * base - t) / cfg.decision_dt_s
        d_grid = d_grid.round().to(torch.int64)[:, None]
        step = round(1.0 / cfg.decision_dt_s)           # decision steps per second
        # stage 1: every 1 deg offset, turning at the grid's connection (the exhaustive candidates)
        ks = torch.arange(0, cfg.n_actions, per_deg, device=dev)
        k1 = ks.expand(n, -1).contiguous()
        d1 = d_grid.expand_as(k1).contiguous()
        feas, fb, de, sep = self._fly(sim, rows, k1, d1)
        i = self._pick(k1, d1, center, feas, fb, de, sep)[0]
        kb = k1.gather(1, i[:, None])
        # stage 2: offsets from 1 deg inside the stage-1 best out to it, in angle_step_deg steps,
        # turning at the connection, at the grid's connection, and coarse_delays_s after it
        ra = round(c.refine_angle_deg / cfg.offset_step_deg)
        toward = torch.where(kb >= center, -1, 1)           # towards the route course
        fine = kb + toward * torch.arange(0, ra + 1, device=dev)
        fine = fine.clamp(0, cfg.n_actions - 1)
        delays = [torch.zeros_like(d_grid)] + [d_grid + round(x * step) for x in c.coarse_delays_s]
        k2 = fine.repeat(1, len(delays))
        d2 = torch.cat([d.expand_as(fine) for d in delays], 1)
        feas2, fb2, de2, sep2 = self._fly(sim, rows, k2, d2)
        k_all, d_all = torch.cat([k1, k2], 1), torch.cat([d1, d2], 1)
        de_all = torch.cat([de, de2], 1)
        j, any_feas = self._pick(k_all, d_all, center, torch.cat([feas, feas2], 1), torch.cat([fb, fb2], 1),
                                 de_all, torch.cat([sep, sep2], 1))
        out = (k_all.gather(1, j[:, None]).squeeze(1), d_all.gather(1, j[:, None]).squeeze(1),
               de_all.gather(1, j[:, None]).squeeze(1), any_feas)
        self.search_wall_s += time.perf_counter() - t0
        return out

    @torch.no_grad()
    def __call__(self, sim) -> torch.Tensor:
        self._check_sim(sim)
        b = sim.batch_size
        center = sim.config.center_action
        if self._offset is None or self._offset.shape[0] != b or self._offset.device != sim.device:
            self._offset = torch.zeros(b, dtype=torch.int64, device=sim.device)      # world offset steps
            self._delay = torch.zeros(b, dtype=torch.int64, device=sim.device)
            self._searched = torch.zeros(b, dtype=torch.bool, device=sim.device)
        connected = sim.connected
        steps = sim.flags[:, F.steps]
        self._searched &= ~(connected & (steps == 0))
        need = connected & ~self._searched
        if bool(need.any()):
            rows = need.nonzero().squeeze(1)
            k, d, de, feas = self.search(sim, rows)
            # a row searched after its first step: the delay counts from now
            self._offset[rows] = sim.state[rows, S.mirror].to(torch.int64) * (k - center)
            self._delay[rows] = d + steps[rows].to(torch.int64)
            self._searched[rows] = True
            self.last_choice = {"rows": rows, "offset_index": k, "delay_steps": d, "delta_e_j": de, "feasible": feas}
        return torch.where(steps.to(torch.int64) < self._delay, torch.full_like(self._offset, center),
                           world_to_action(sim, self._offset))
