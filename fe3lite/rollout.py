"""Run a policy over a scenario set on a simulator and collect per-scenario outcomes.

A *policy* is any callable ``policy(sim) -> action`` returning an int64 tensor (B,) of action
indices on the simulator's device; it may read ``sim.obs`` (the agent's view) or ``sim.state``
(classical resolvers). Scenario sets larger than the batch run in consecutive chunks; every
scenario's result is independent of the batch size and of the chunk it ran in.
"""

from dataclasses import dataclass

import numpy as np
import torch

from .layout import F, Phase, S
from .scenarios import ScenarioSet

# per-scenario outcome columns collected from the simulator after each episode (+ fly-out)
STATE_OUTCOMES = ("connect_time_s", "connect_tc_s", "min_sep_connected_m", "end_time_s", "end_tc_s",
                  "extra_energy_j", "route_energy_j", "own_energy_j", "own_path_m", "min_sep_after_m",
                  "arrival_time_s", "agent_time_s")
FLAG_OUTCOMES = ("terminated", "truncated", "resolved", "nmac", "steps", "los_after", "nmac_after", "phase")


@dataclass
class Outcomes:
    """Per-scenario results (NumPy arrays of length N), in scenario-set order."""

    columns: dict
    flown_out: bool

    def __getitem__(self, k):
        return self.columns[k]

    def __len__(self):
        return len(next(iter(self.columns.values())))


def _snapshot_rows(sim, n):
    st = sim.state[:n].cpu().numpy()
    fl = sim.flags[:n].cpu().numpy()
    out = {k: st[:, getattr(S, k)].astype(np.float64) for k in STATE_OUTCOMES}
    out.update({k: fl[:, getattr(F, k)].astype(np.int64) for k in FLAG_OUTCOMES})
    return out


def run(sim, scenarios, policy, *, flyout: bool = True, on_event=None) -> Outcomes:
    """Run ``policy`` on every scenario (greedy evaluation loop); return per-scenario outcomes.

    on_event(kind, sim, rows): optional hook called with kind in {"reset", "step", "flyout",
    "end"} and the number of valid rows, after each simulator call (used by the trajectory log).
    With flyout=True the scenarios are flown to the destination after the episode, so that
    whole-flight energy and post-resolution separation are measured; the fly-out goes step by
    step (one "flyout" event per decision step) unless the hook has ``wants_flyout_steps = False``.
    """
    if isinstance(scenarios, ScenarioSet):
        table = scenarios.tensor(sim.device)
    else:
        table = scenarios
    n_total, b = table.shape[0], sim.batch_size
    chunks = []
    for start in range(0, n_total, b):
        rows = min(b, n_total - start)
        src = table[start:start + rows]
        if rows < b:   # pad with the first row; padded rows are masked out
            src = torch.cat([src, src[:1].expand(b - rows, -1)], dim=0)
        mask = torch.zeros(b, dtype=torch.bool, device=sim.device)
        mask[:rows] = True
        sim.flags[:, F.phase] = Phase.EMPTY
        sim.reset(src.contiguous(), mask)
        if on_event:
            on_event("reset", sim, rows)
        while bool(sim.connected[:rows].any()):
            sim.step(policy(sim))
            if on_event:
                on_event("step", sim, rows)
        if flyout:
            ended = mask & (sim.flags[:, F.phase] == Phase.ENDED)
            if on_event and getattr(on_event, "wants_flyout_steps", True):   # the hook sees every step
                while bool(((sim.flags[:rows, F.phase] == Phase.FLYOUT) | (sim.flags[:rows, F.phase] == Phase.ENDED)).any()):
                    sim.flyout(ended, max_steps=1)
                    on_event("flyout", sim, rows)
            else:
                sim.flyout(ended)
        if on_event:
            on_event("end", sim, rows)
        chunks.append(_snapshot_rows(sim, rows))
    cols = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
    return Outcomes(cols, flyout)
