"""TorchRL environment over the batched fe3lite simulator.

``Fe3liteEnv`` is an ``EnvBase`` with ``batch_size=[B]``: row i of the env is row i of the
simulator (in-process ``fe3lite.Simulator`` or the process-separated ``RemoteSim``; anything
with the same interface). One ``step`` is one kernel launch for all rows.

| key | shape | meaning |
|---|---|---|
| ``observation`` | (B, ``config.obs_dim``) float32 | in [-1, 1]: the Table-2 features of the most urgent intruder (``fe3lite.layout.OBS``), then ``obs_intruders`` blocks of ``layout.OBS_NEIGHBOUR`` (10 features for pairwise scenarios) |
| ``action`` | (B,) int64 | heading offset index 0..90 (offset = index - 45 deg) |
| ``reward`` | (B, 1) float32 | docs/spec.md §4.4, computed in the step kernel from ``SimConfig.reward`` |
| ``terminated`` | (B, 1) bool | resolved (clear line of sight) or NMAC |
| ``truncated`` | (B, 1) bool | agent / simulation time limit, or an idle row (see ``valid``) |
| ``valid`` | (B,) bool | this row carried a real transition in this step |
| ``scenario`` | (B,) int64 | index of the scenario in the env's scenario table (-1: idle) |

Scenario schedule (``rl.schedule.Schedule``, ``assign="shared"``: the rows being reset take
the next scenarios in row order). ``schedule="cycle"`` hands scenarios 0, 1, 2, ... (mod N) to
rows as they reset, forever. ``schedule="epoch"`` runs each scenario of the table once per epoch
(``start_epoch()``); rows with nothing left to run are *idle*: their steps are flagged
``valid=False`` and ``truncated=True`` so that TorchRL resets them, and training code drops
them before the replay buffer. Scenarios whose conflict is never detected are counted in
``never_detected`` and never trained on.

Scenario tables have ``sim.config.scenario_columns`` columns (16 + 6 per further intruder,
``fe3lite.layout.scenario_layout``): a table, or ``ScenarioSet``, for another number of intruders
than the simulator's ``SimConfig.n_intruders`` is refused.

The simulator buffers are used by the kernels in place; the env hands TorchRL a copy of the
per-step outputs (obs, reward, flags: a few floats per row), so that TensorDicts kept by the
caller never change under it.
"""

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from fe3lite.layout import F, Phase, S
from fe3lite.scenarios import ScenarioError, ScenarioSet, validate_table

from .schedule import Schedule

# per-episode outcome columns kept for the epoch metrics (state float / flag int)
_RESULT_STATE = ("min_sep_connected_m", "end_tc_s", "extra_energy_j", "route_energy_j", "own_energy_j",
                 "connect_tc_s")
_RESULT_FLAGS = ("resolved", "nmac", "truncated", "steps", "phase")


class Fe3liteEnv(EnvBase):
    """Batched TorchRL env over ``sim``; see the module docstring for keys and schedules."""

    batch_locked = True

    def __init__(self, sim, scenarios, *, schedule: str = "cycle", validate_actions: bool = True):
        if schedule not in ("cycle", "epoch"):
            raise ValueError(f"schedule={schedule!r} is invalid: must be 'cycle' or 'epoch'")
        b = sim.batch_size
        super().__init__(device=sim.device, batch_size=torch.Size([b]))
        self.sim = sim
        self.schedule = schedule
        self.validate_actions = validate_actions
        self.table = self._scenario_table(scenarios, sim)
        table = self.table
        self.n_scenarios = table.shape[0]
        self.scenario_index = torch.full((b,), -1, dtype=torch.int64, device=self.device)
        # rows reset take the next scenarios in row order (epoch: each scenario once)
        self.scheduler = Schedule(b, assign="shared", size=self.n_scenarios,
                                  limit=self.n_scenarios if schedule == "epoch" else None, device=self.device)
        n = self.n_scenarios
        self.results = {k: torch.zeros(n + 1, device=self.device) for k in _RESULT_STATE}
        self.results.update({k: torch.zeros(n + 1, dtype=torch.int64, device=self.device) for k in _RESULT_FLAGS})
        self._make_specs()

    @staticmethod
    def _scenario_table(scenarios, sim) -> torch.Tensor:
        """The (N, config.scenario_columns) float32 table on the simulator's device; refuses a table
        for another number of intruders than the simulator's, naming both."""
        k = sim.config.n_intruders
        cols = sim.config.scenario_columns
        if isinstance(scenarios, ScenarioSet):
            if scenarios.n_intruders != k:
                raise ScenarioError(f"scenarios: the ScenarioSet has {scenarios.n_intruders} intruder(s) per scenario "
                                    f"({scenarios.table.shape[1]} columns), the simulator SimConfig.n_intruders={k} "
                                    f"({cols} columns)")
            return scenarios.tensor(sim.device)
        if not isinstance(scenarios, torch.Tensor):
            raise TypeError(f"scenarios: expected a ScenarioSet or a (N, {cols}) tensor, "
                            f"got {type(scenarios).__name__}")
        validate_table(scenarios.detach().cpu().double().numpy(), "scenarios", n_intruders=k)
        return scenarios.to(device=sim.device, dtype=torch.float32).contiguous()

    def _make_specs(self):
        b = self.batch_size
        d = self.sim.config.obs_dim
        lo = torch.tensor([-1.0] * d)
        self.observation_spec = Composite(
            observation=Bounded(low=lo.expand(*b, d), high=(-lo).expand(*b, d), shape=(*b, d),
                                dtype=torch.float32, device=self.device),
            valid=Categorical(2, shape=b, dtype=torch.bool, device=self.device),
            scenario=Unbounded(shape=b, dtype=torch.int64, device=self.device),
            shape=b, device=self.device)
        self.action_spec = Categorical(self.sim.n_actions, shape=b, dtype=torch.int64, device=self.device)
        self.reward_spec = Unbounded(shape=(*b, 1), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*b, 1), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(*b, 1), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(*b, 1), dtype=torch.bool, device=self.device),
            shape=b, device=self.device)

    # ------------------------------------------------------------------ schedule --
    def start_epoch(self, order=None):
        """Epoch schedule: queue every scenario once (in ``order`` if given) and free all rows."""
        if self.schedule != "epoch":
            raise RuntimeError("start_epoch() needs schedule='epoch'")
        self.scheduler.restart(order=order)
        for v in self.results.values():
            v.zero_()
        self.sim.flags[:, F.phase] = Phase.EMPTY
        self.scenario_index.fill_(-1)

    def epoch_finished(self) -> bool:
        """All scenarios of the epoch handed out and no row still connected (one host sync)."""
        return bool(self.epoch_done())

    def epoch_done(self) -> torch.Tensor:
        """``epoch_finished()`` as a bool tensor on the env's device (no host sync)."""
        return self.scheduler.exhausted() & ~self.sim.connected.any()

    def epoch_results(self) -> dict:
        """Per-scenario outcomes of the current epoch as NumPy arrays (names as fe3lite.rollout)."""
        return {k: v[:-1].cpu().numpy() for k, v in self.results.items()}

    @property
    def never_detected(self) -> int:
        return int((self.results["phase"][:-1] == Phase.NO_CONFLICT).sum())

    # ------------------------------------------------------------------ EnvBase ---
    def _reset(self, tensordict=None, **kwargs):
        b = self.batch_size[0]
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(b)
        if mask is None:
            mask = torch.ones(b, dtype=torch.bool, device=self.device)
        # hand out the next scenarios to the rows being reset, in row order, without a host sync
        idx, has = self.scheduler.take(mask)
        src = self.table[idx.clamp(min=0)]
        self.scenario_index = torch.where(mask, idx, self.scenario_index)
        self.sim.flags[:, F.phase] = torch.where(mask & ~has, Phase.EMPTY, self.sim.flags[:, F.phase])
        self.sim.reset(src, has, check=False)
        if self.schedule == "epoch":
            # record never-detected scenarios so that they are reported, not trained on
            nd = has & (self.sim.flags[:, F.phase] == Phase.NO_CONFLICT)
            self.results["phase"].scatter_(0, torch.where(nd, idx, self.n_scenarios), Phase.NO_CONFLICT)
        obs = torch.where(has.unsqueeze(-1), self.sim.obs, torch.zeros_like(self.sim.obs))
        false = torch.zeros(b, 1, dtype=torch.bool, device=self.device)
        return TensorDict({"observation": obs, "valid": self.sim.connected.clone(),
                           "scenario": self.scenario_index.clone(), "done": false, "terminated": false.clone(),
                           "truncated": false.clone()}, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict):
        action = tensordict["action"]
        b = self.batch_size[0]
        if action.dtype.is_floating_point or action.dtype.is_complex or action.dtype == torch.bool:
            raise TypeError(f"action: expected integer action indices (int64) in 0..{self.sim.n_actions - 1}, "
                            f"got {action.dtype}")
        if action.numel() != b:
            raise ValueError(f"action: expected one action index per scenario, shape ({b},), got shape "
                             f"{tuple(action.shape)} (a one-hot action spec is not used here)")
        if action.dtype != torch.int64 or not action.is_contiguous():
            action = action.to(torch.int64).contiguous()
        valid = self.sim.connected.clone()
        self.sim.step(action.reshape(self.batch_size[0]), check=self.validate_actions)
        flags = self.sim.flags
        terminated = (flags[:, F.terminated] != 0) & valid
        truncated = ((flags[:, F.truncated] != 0) & valid) | ~valid
        ended = valid & (terminated | truncated)
        if self.schedule == "epoch":
            slot = torch.where(ended, self.scenario_index, torch.full_like(self.scenario_index, self.n_scenarios))
            slot = slot.clamp(min=0)
            for k in _RESULT_STATE:
                self.results[k].scatter_(0, slot, self.sim.state[:, getattr(S, k)])
            for k in _RESULT_FLAGS:
                self.results[k].scatter_(0, slot, flags[:, getattr(F, k)].long())
        reward = torch.where(valid, self.sim.state[:, S.reward], 0.0).unsqueeze(-1)
        return TensorDict({
            "observation": self.sim.obs.clone(), "reward": reward, "valid": valid,
            "scenario": self.scenario_index.clone(),
            "done": (terminated | truncated).unsqueeze(-1), "terminated": terminated.unsqueeze(-1),
            "truncated": truncated.unsqueeze(-1),
        }, batch_size=self.batch_size, device=self.device)

    def _set_seed(self, seed):
        # the simulator is deterministic; randomness lives in the scenario table and the policy
        return seed


def outcome_arrays(results: dict) -> dict:
    """Epoch results as the column dict ``fe3lite.metrics.set_metrics`` reads."""
    out = dict(results)
    out["terminated"] = np.asarray(out["resolved"]) | np.asarray(out["nmac"])
    return out
