"""The two resolvers that need no search: fly the route, and a trained DDQN checkpoint."""

import dataclasses
import os

import torch

from .common import center_action


class NoResolution:
    """Fly the route: the zero offset at every step (shows which scenarios need resolving)."""

    name = "none"

    def describe(self) -> dict:
        return {"resolver": self.name}

    def __call__(self, sim) -> torch.Tensor:
        return torch.full((sim.batch_size,), center_action(sim), dtype=torch.int64, device=sim.device)


class DDQN:
    """Greedy policy of a trained DDQN checkpoint (``rl.policy.load_policy``), on ``sim.obs``;
    with the shield on (``shield="on"``, or ``"auto"`` for a checkpoint trained with
    ``TrainConfig.shield``; ``shield_config`` a ``baselines.shield.ShieldConfig``) the greedy
    choice among the courses the geometric shield leaves (``ddqn:shield=on`` in a spec)."""

    name = "ddqn"

    def __init__(self, checkpoint, device="cpu", shield="auto", shield_config=None):
        from rl.policy import load_policy, read_checkpoint   # the agent is imported only when asked for

        self.checkpoint = os.fspath(checkpoint)
        ck = read_checkpoint(self.checkpoint)
        self.n_actions = ck["net"]["n_actions"]
        self.obs_dim = ck["net"]["obs_dim"]
        run_cfg = ck.get("run_config")
        sim = run_cfg.get("sim") if isinstance(run_cfg, dict) else None
        # the action table it was trained with (None: the checkpoint does not say)
        table = {k: sim[k] for k in ("max_offset_deg", "offset_step_deg") if k in sim} if isinstance(sim, dict) else {}
        self.action_table = table or None
        self.policy = load_policy(self.checkpoint, device=device)
        from .shield import trained_shield
        # None: unshielded; "auto": as the run that trained it; shield_config replaces its settings
        self.shield = trained_shield(run_cfg, shield)
        if self.shield is not None and shield_config is not None:
            self.shield = shield_config

    def describe(self) -> dict:
        out = {"resolver": self.name, "checkpoint": self.checkpoint, "n_actions": self.n_actions}
        if self.shield is not None:
            out["shield"] = dataclasses.asdict(self.shield)
        return out

    def sim_config_for(self, config):
        """``config`` with this checkpoint's action table, ownship block and observed neighbours
        (its other settings kept), so that its action indices mean the offsets it was trained
        with and it sees the observation it was trained on (``SimConfig.obs_ownship``,
        ``obs_intruders``); CheckpointError
        if that is unknown."""
        from rl.policy import CheckpointError, check_fits, obs_intruders_of, obs_ownship_of

        if self.obs_dim is not None and self.obs_dim != config.obs_dim:      # the width tells both fields
            config = config.replace(obs_ownship=obs_ownship_of(self.obs_dim), obs_intruders=obs_intruders_of(self.obs_dim))
        check_fits({"obs_dim": self.obs_dim}, config, self.checkpoint)     # its observation
        if config.n_actions == self.n_actions:
            return config
        if self.action_table:
            mine = config.replace(**self.action_table)
            if mine.n_actions == self.n_actions:
                return mine
        raise CheckpointError(f"{self.checkpoint}: the network has {self.n_actions} actions but the simulator "
                              f"flies {config.n_actions} (max_offset_deg={config.max_offset_deg}, offset_step_deg="
                              f"{config.offset_step_deg}), and the checkpoint's run config gives no action table "
                              f"that fits ({self.action_table})")

    @torch.no_grad()
    def __call__(self, sim) -> torch.Tensor:
        if sim.n_actions != self.n_actions:     # its indices would mean other heading offsets
            raise ValueError(f"{self.checkpoint}: the network has {self.n_actions} actions, the simulator "
                             f"{sim.n_actions}; build the simulator with DDQN.sim_config_for(config)")
        if self.shield is None:
            return self.policy(sim)
        from .shield import shielded
        return shielded(self.policy.q_values(sim), sim, self.shield)
