"""What every resolver shares: turning a heading offset into an action index, and the
relative geometry of each scenario, computed batched from ``sim.state`` columns.

A resolver is a policy in the sense of ``fe3lite.rollout``: ``resolver(sim)`` returns an
int64 tensor (B,) of action indices on the simulator's device. Action index k commands the
course offset (k - center) * step deg from the original route, in the *route frame*: the
simulator mirrors it (x -> -x) for left encounters (state column ``mirror`` = -1), so a
resolver that reasons in the world frame converts with ``offset_to_action``.
"""

import torch

from fe3lite.layout import F, I, S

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


def _ownship(sim, dtype):
    """(state in dtype, wind (B, 2), ownship part of the geometry)."""
    st = sim.state.to(dtype)
    wind = st[:, [S.wind_x, S.wind_y]]
    po = st[:, [S.own_x, S.own_y]]
    vo = st[:, S.own_airspeed, None] * st[:, [S.own_hx, S.own_hy]] + wind
    vo = torch.where((sim.flags[:, F.own_arrived] != 0)[:, None], torch.zeros_like(vo), vo)
    u = st[:, [S.route_ux, S.route_uy]]
    n = torch.stack([u[:, 1], -u[:, 0]], dim=1)
    return st, wind, {"po": po, "vo": vo, "u": u, "n": n}


def geometry(sim, dtype=torch.float64) -> dict:
    """Per-row relative geometry from the state, in float64: positions (B, 2) of both vehicles,
    ground velocities (wind included, zero once arrived), r = p_intr - p_own, v = v_intr - v_own,
    the route direction u and its right-hand normal n. The intruder is the state's (for a
    multi-intruder simulator: the most urgent one); ``intruder_geometry`` has all of them."""
    st, wind, own = _ownship(sim, dtype)
    pi = st[:, [S.intr_x, S.intr_y]]
    vi = st[:, S.intr_airspeed, None] * st[:, [S.intr_hx, S.intr_hy]] + wind
    intr_gone = sim.flags[:, F.intr_arrived] != 0
    vi = torch.where(intr_gone[:, None], torch.zeros_like(vi), vi)
    return {**own, "pi": pi, "vi": vi, "r": pi - own["po"], "v": vi - own["vo"],
            "dz": st[:, S.intr_alt] - st[:, S.own_alt], "intr_gone": intr_gone}


def intruder_geometry(sim, dtype=torch.float64) -> dict:
    """``geometry`` with an intruder axis: the ownship's po, vo, u, n (B, 2) and own_alt (B,),
    and for every intruder k pi, vi, r, v (B, K, 2), alt, mirror (B, K) and intr_gone (B, K).
    A multi-intruder simulator's intruders come from ``sim.intruders`` (``layout.I`` columns);
    a pairwise simulator's single intruder from its state (K = 1, the same values as ``geometry``)."""
    if not hasattr(sim, "intruders"):
        g = geometry(sim, dtype)
        st = sim.state.to(dtype)
        per = {k: g[k][:, None] for k in ("pi", "vi", "r", "v", "intr_gone")}
        return {**{k: g[k] for k in ("po", "vo", "u", "n")}, **per, "own_alt": st[:, S.own_alt],
                "alt": st[:, S.intr_alt, None], "mirror": st[:, S.mirror, None]}
    st, wind, own = _ownship(sim, dtype)
    it = sim.intruders.to(dtype)
    pi = it[..., [I.x, I.y]]
    vi = it[..., I.airspeed, None] * it[..., [I.hx, I.hy]] + wind[:, None]
    gone = it[..., I.arrived] != 0
    vi = torch.where(gone[..., None], torch.zeros_like(vi), vi)
    return {**own, "pi": pi, "vi": vi, "r": pi - own["po"][:, None], "v": vi - own["vo"][:, None],
            "own_alt": st[:, S.own_alt], "alt": it[..., I.alt], "mirror": it[..., I.mirror], "intr_gone": gone}


def held_action(sim) -> torch.Tensor:
    """The action that keeps the course offset of the previous decision step in the world (the
    zero offset before the first one). The simulator mirrors actions by the most urgent
    intruder's side (state column ``mirror``), which can change from one step to the next when
    there are several intruders; with one intruder this is ``last_action``."""
    steps = torch.round(sim.state[:, S.offset_deg].double() / sim.config.offset_step_deg).to(torch.int64)
    steps = torch.where(sim.flags[:, F.last_action] < 0, torch.zeros_like(steps), steps)
    return world_to_action(sim, steps)


def action_to_world(sim, action: torch.Tensor) -> torch.Tensor:
    """Offset steps in the world sense (+ = right of the route) of action indices (B,) in the
    route frame of the state's mirror now."""
    return sim.state[:, S.mirror].to(torch.int64) * (action - center_action(sim))


def world_to_action(sim, world_steps: torch.Tensor) -> torch.Tensor:
    """Action indices, in the route frame of the state's mirror now, for world offset steps."""
    return sim.state[:, S.mirror].to(torch.int64) * world_steps + center_action(sim)


def signed_offset_deg(u: torch.Tensor, n: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
    """Angle (deg, + = clockwise) from the route direction u to vec; n is u's right normal."""
    return torch.rad2deg(torch.atan2((vec * n).sum(1), (vec * u).sum(1)))
