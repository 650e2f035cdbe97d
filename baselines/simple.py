"""The two resolvers that need no search: fly the route, and a trained DDQN checkpoint."""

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
    """Greedy policy of a trained DDQN checkpoint (``rl.policy.load_policy``), on ``sim.obs``."""

    name = "ddqn"

    def __init__(self, checkpoint, device="cpu"):
        from rl.policy import load_policy   # the agent is imported only when asked for

        self.checkpoint = os.fspath(checkpoint)
        self.policy = load_policy(self.checkpoint, device=device)

    def describe(self) -> dict:
        return {"resolver": self.name, "checkpoint": self.checkpoint}

    @torch.no_grad()
    def __call__(self, sim) -> torch.Tensor:
        return self.policy(sim)
