"""A geometric safety shield for any policy: the actions whose course, held, keeps clear of
every intruder over a horizon (docs/spec.md §8).

For every action k and row, the ownship's ground velocity on course offset k (crabbed into
the wind, as the simulator flies it) and every intruder's constant ground velocity give the
straight-line relative motion r + (v_i - v_k) t. Action k is *safe* when, for every intruder
that is still flying and within the NMAC height, the minimum horizontal distance over
t in [0, horizon_s] (default: the simulator's look-ahead) is at least R_nmac (1 + margin). This is the simulator's own conflict
prediction (docs/spec.md §3) asked of every course at once: (B, A, K) closed-form CPAs,
batched torch, no rollout.

``shielded(q, sim, ...)`` picks argmax q over the safe actions; where no action is safe, the
one with the largest predicted minimum distance (the least unsafe). The shield forbids; it
never chooses: with the route safe it leaves the policy free to fly it, and with
``horizon_s`` below the look-ahead the policy may wait before it turns.
"""

import dataclasses
import math
from dataclasses import dataclass

import torch

from fe3lite.config import ConfigError
from fe3lite.layout import S

from .common import EPS_V2, intruder_geometry


@dataclass(frozen=True)
class ShieldConfig:
    horizon_s: float | None = None   # conflicts entering within this time forbid a course (None: the look-ahead)
    margin: float = 0.05             # forbidden when the predicted miss is below R_nmac (1 + margin)

    def __post_init__(self):
        for name, lo, hi in (("horizon_s", 0.0, 3600.0), ("margin", 0.0, 10.0)):
            v = getattr(self, name)
            if v is None and name == "horizon_s":
                continue
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or not lo <= v <= hi:
                raise ConfigError(f"ShieldConfig.{name}={v!r} is invalid: must be a number in [{lo:g}, {hi:g}]")
        if self.horizon_s is not None and self.horizon_s <= 0:
            raise ConfigError(f"ShieldConfig.horizon_s={self.horizon_s!r} is invalid: must be > 0 s (or None: "
                              "the simulator's look-ahead)")

    def horizon(self, sim_config) -> float:
        return sim_config.lookahead_s if self.horizon_s is None else float(self.horizon_s)


def course_velocities(sim, dtype=torch.float64) -> torch.Tensor:
    """(B, A, 2) ground velocity of the ownship holding each action's course, crabbed into the
    wind at its airspeed (the kernels' ``wind_heading``), in the world frame."""
    cfg = sim.config
    st = sim.state.to(dtype)
    u = st[:, [S.route_ux, S.route_uy]]
    n = torch.stack([u[:, 1], -u[:, 0]], dim=1)
    off = torch.deg2rad(torch.arange(cfg.n_actions, dtype=dtype, device=st.device) - cfg.center_action) \
        * cfg.offset_step_deg
    theta = st[:, S.mirror, None] * off                                    # (B, A), + = clockwise
    c = u[:, None] * torch.cos(theta)[..., None] + n[:, None] * torch.sin(theta)[..., None]
    w = st[:, None, [S.wind_x, S.wind_y]]
    va = st[:, S.own_airspeed, None, None]
    cn = torch.stack([c[..., 1], -c[..., 0]], dim=-1)                       # right of each course
    s = (-(w * cn).sum(-1, keepdim=True) / va).clamp(-1.0, 1.0)
    heading = c * torch.sqrt(1.0 - s * s) + cn * s
    return va * heading + w


def predicted_miss(sim, horizon_s: float, dtype=torch.float64) -> torch.Tensor:
    """(B, A) minimum over intruders of the straight-line minimum horizontal distance over
    [0, horizon_s] with the ownship on each action's course (inf: no intruder can be met)."""
    g = intruder_geometry(sim, dtype)
    vk = course_velocities(sim, dtype)                                     # (B, A, 2)
    r = g["r"][:, None]                                                     # (B, 1, K, 2)
    v = g["vi"][:, None] - vk[:, :, None]                                   # (B, A, K, 2)
    vv = (v * v).sum(-1)
    t = torch.where(vv > EPS_V2, -(r * v).sum(-1) / vv.clamp(min=EPS_V2), torch.zeros_like(vv))
    t = t.clamp(0.0, horizon_s)
    m = r + v * t[..., None]
    miss = torch.sqrt((m * m).sum(-1))
    live = ~g["intr_gone"] & ((g["alt"] - g["own_alt"][:, None]).abs() < sim.config.nmac_height_m)
    miss = torch.where(live[:, None], miss, torch.full_like(miss, math.inf))
    return miss.amin(-1)


def safe_actions(sim, config: ShieldConfig = ShieldConfig()) -> tuple:
    """((B, A) bool safe mask, (B, A) predicted miss in m)."""
    miss = predicted_miss(sim, config.horizon(sim.config))
    return miss >= sim.config.nmac_radius_m * (1.0 + config.margin), miss


def pick(q: torch.Tensor, safe: torch.Tensor, miss: torch.Tensor) -> torch.Tensor:
    """argmax of q (B, A) over each row's safe actions; the largest predicted miss where none is
    safe (``safe``, ``miss``: ``safe_actions``)."""
    best = q.masked_fill(~safe, -math.inf).argmax(-1)
    return torch.where(safe.any(-1), best, miss.argmax(-1))


def shielded(q: torch.Tensor, sim, config: ShieldConfig = ShieldConfig()) -> torch.Tensor:
    """``pick`` on the simulator's state now."""
    return pick(q, *safe_actions(sim, config))


def trained_shield(run_config, mode: str = "auto") -> ShieldConfig | None:
    """The shield a checkpoint flies with, from its run config (``TrainConfig.to_dict()``):
    ``mode`` "on" (with the horizon it was trained with, if any), "off" (None), or "auto": on
    only if it was trained with ``TrainConfig.shield``."""
    if mode not in ("auto", "on", "off"):
        raise ValueError(f"shield={mode!r} is invalid: must be 'auto', 'on' or 'off'")
    run_config = run_config if isinstance(run_config, dict) else {}
    if mode == "off" or (mode == "auto" and run_config.get("shield") is not True):
        return None
    return ShieldConfig(horizon_s=run_config.get("shield_horizon_s"))


class NearestSafe:
    """The shield alone as a resolver: every step, the safe course nearest the route (ties: the
    positive offset, away from the intruder in the mirrored frame); where none is safe, the
    least unsafe. What the shield gives without a learned policy."""

    name = "shield"

    def __init__(self, config: ShieldConfig = ShieldConfig()):
        self.config = config

    def describe(self) -> dict:
        return {"resolver": self.name, **dataclasses.asdict(self.config)}

    @torch.no_grad()
    def __call__(self, sim) -> torch.Tensor:
        off = torch.arange(sim.n_actions, dtype=torch.float64, device=sim.device) - sim.config.center_action
        q = (-off.abs() - 1e-3 * (off < 0)).expand(sim.batch_size, -1)
        return shielded(q, sim, self.config)
