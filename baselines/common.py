"""What every resolver shares: turning a heading offset into an action index, and the
relative geometry of each scenario, computed batched from ``sim.state`` columns.

A resolver is a policy in the sense of ``fe3lite.rollout``: ``resolver(sim)`` returns an
int64 tensor (B,) of action indices on the simulator's device. Action index k commands the
course offset (k - center) * step deg from the original route, in the *route frame*: the
simulator mirrors it (x -> -x) for left encounters (state column ``mirror`` = -1), so a
resolver that reasons in the world frame converts with ``offset_to_action``.
"""

import torch

from fe3lite.layout import F, S

EPS_V2 = 1e-6   # |v|^2 (m^2/s^2) below this: no relative motion, same threshold as the kernels
FLYOUT_TOLERANCE_M = 1.0   # a fly-out shorter than the straight distance left by more than this is invalid


def center_action(sim) -> int:
    """Index of the zero offset (fly the route heading)."""
    return sim.config.center_action


def offset_to_action(sim, world_offset_deg: torch.Tensor) -> torch.Tensor:
    """Action indices for course offsets given in the world sense (deg, + = clockwise/right of
    the original route), mirrored into the route frame, rounded to the nearest available
    offset and clamped to +-max_offset_deg."""
    cfg = sim.config
    mirror = sim.state[:, S.mirror].to(world_offset_deg.dtype)
    k = torch.round(mirror * world_offset_deg / cfg.offset_step_deg) + center_action(sim)
    return k.clamp(0, cfg.n_actions - 1).to(torch.int64)


def last_action(sim) -> torch.Tensor:
    """The action of the previous decision step (the zero offset before the first one)."""
    a = sim.flags[:, F.last_action].to(torch.int64)
    return torch.where(a >= 0, a, torch.full_like(a, center_action(sim)))


def geometry(sim, dtype=torch.float64) -> dict:
    """Per-row relative geometry from the state, in float64: positions (B, 2) of both vehicles,
    ground velocities (wind included, zero once arrived), r = p_intr - p_own, v = v_intr - v_own,
    the route direction u and its right-hand normal n."""
    st = sim.state.to(dtype)
    fl = sim.flags
    wind = st[:, [S.wind_x, S.wind_y]]
    po = st[:, [S.own_x, S.own_y]]
    pi = st[:, [S.intr_x, S.intr_y]]
    vo = st[:, S.own_airspeed, None] * st[:, [S.own_hx, S.own_hy]] + wind
    vi = st[:, S.intr_airspeed, None] * st[:, [S.intr_hx, S.intr_hy]] + wind
    vo = torch.where((fl[:, F.own_arrived] != 0)[:, None], torch.zeros_like(vo), vo)
    intr_gone = fl[:, F.intr_arrived] != 0
    vi = torch.where(intr_gone[:, None], torch.zeros_like(vi), vi)
    u = st[:, [S.route_ux, S.route_uy]]
    n = torch.stack([u[:, 1], -u[:, 0]], dim=1)
    return {"po": po, "pi": pi, "vo": vo, "vi": vi, "r": pi - po, "v": vi - vo, "u": u, "n": n,
            "dz": st[:, S.intr_alt] - st[:, S.own_alt], "intr_gone": intr_gone}


def signed_offset_deg(u: torch.Tensor, n: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
    """Angle (deg, + = clockwise) from the route direction u to vec; n is u's right normal."""
    return torch.rad2deg(torch.atan2((vec * n).sum(1), (vec * u).sum(1)))
