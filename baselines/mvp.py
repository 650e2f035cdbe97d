"""Modified Voltage Potential (MVP) resolver, heading-only, ownship-only, batched.

Derived from the published description (Eby 1994; Hoekstra, van Gent & Ruigrok 2002) as
BlueSky implements it (``bluesky/traffic/asas/mvp.py``), reduced to one resolving vehicle:

1. State-based detection (``fe3lite.detect``, the simulator's own) with the resolver's own
   look-ahead: conflict when the intruder is within broadcast range, the pair overlaps
   vertically, the predicted miss distance d_cpa < R (R = the NMAC radius, the protected
   zone), t_out > 0 and t_in <= look-ahead.
2. The miss vector at CPA, m = r + v t_cpa (r = p_intr - p_own, v = v_intr - v_own), is
   pushed out of the enlarged zone R_m = R * margin within t_cpa: the ownship's velocity
   changes by dv = -(R_m / c - |m|) / |t_cpa| * m / |m|, where c = cos(asin(R_m / |r|) -
   asin(|m| / |r|)) corrects for the tangent geometry when the intruder is outside R_m
   (BlueSky's "erratum"; c = 1 and R_m / c -> R_m when it is inside). The intruder does not
   cooperate, so the ownship takes the full displacement (BlueSky splits nothing
   horizontally either: each aircraft of a pair solves it fully).
3. Head-on / zero miss distance (|m| <= ``head_on_threshold_m``, 10 m in BlueSky): the
   direction of m is undefined, so m is replaced by the perpendicular of r (which, at
   d_cpa = 0, is perpendicular to v as well) of length 10 m. Which perpendicular is a
   convention (``head_on_turn``): "right" makes the ownship turn right in the route frame,
   i.e. towards the side the (mirrored) intruder comes from, passing behind it, which is the
   give-way manoeuvre of the rules of the air and mirror-symmetric; "left" the opposite;
   "bluesky" BlueSky's fixed choice m = (r_y, -r_x) (the ownship moves to the left of the
   line of sight, whichever side the intruder is on; not mirror-symmetric).
4. Heading-only: the commanded course is the direction of v_own + dv at unchanged speed,
   expressed as an offset from the original route, mirrored into the route frame,
   quantised to the nearest action (1 deg) and clamped to +-45 deg.
5. Several intruders (a multi-intruder simulator, ``sim.intruders``): steps 1-3 for every
   intruder the resolver detects a conflict with, and the ownship's velocity change is the
   SUM of their dv, as BlueSky sums the resolution vectors over all conflict pairs of an
   aircraft; step 4 then turns v_own + sum(dv) into a course. One intruder: exactly the
   pairwise resolver.
6. No conflict detected (e.g. after the turn has pushed d_cpa past R): hold the current
   offset (in the world: the simulator mirrors actions by the most urgent intruder's side,
   which can change between steps when there are several), as BlueSky holds the resolution
   track until the conflict is over. The simulator
   ends the episode as soon as the line of sight to the destination is clear.
"""

from dataclasses import dataclass

import torch

from fe3lite.config import ConfigError, is_finite_number
from fe3lite.detection import detect
from fe3lite.layout import S

from .common import EPS_V2, center_action, held_action, intruder_geometry, offset_to_action, signed_offset_deg

HEAD_ON_TURNS = ("right", "left", "bluesky")
QUANTISERS = ("outward", "nearest")


@dataclass(frozen=True)
class MVPConfig:
    """MVP settings. margin: the resolution zone is the NMAC radius times this (BlueSky's
    ``asas_marh``, 1.05 in its settings file); lookahead_s: the resolver's detection
    look-ahead (s; None: the simulator's ``lookahead_s``); head_on_threshold_m: miss distance
    (m) below which the head-on rule sets the direction; head_on_turn: see module docstring."""

    margin: float = 1.05
    lookahead_s: float | None = None
    head_on_threshold_m: float = 10.0
    head_on_turn: str = "right"
    quantise: str = "outward"

    def __post_init__(self):
        def finite_pos(name, v):
            if not (is_finite_number(v) and v > 0):
                raise ConfigError(f"MVPConfig.{name}={v!r} is invalid: must be a finite number > 0")

        finite_pos("margin", self.margin)
        finite_pos("head_on_threshold_m", self.head_on_threshold_m)
        if self.margin < 1.0:
            raise ConfigError(f"MVPConfig.margin={self.margin!r} is invalid: must be >= 1 "
                              "(a factor on the NMAC radius)")
        if self.lookahead_s is not None:
            finite_pos("lookahead_s", self.lookahead_s)
        if self.quantise not in QUANTISERS:
            raise ConfigError(f"MVPConfig.quantise={self.quantise!r} is invalid: must be one of {QUANTISERS}")
        if self.head_on_turn not in HEAD_ON_TURNS:
            raise ConfigError(f"MVPConfig.head_on_turn={self.head_on_turn!r} is invalid: "
                              f"must be one of {HEAD_ON_TURNS}")


class MVP:
    """resolver(sim) -> action indices (B,); stateless, reads ``sim.state``/``sim.flags`` (and
    ``sim.intruders`` of a multi-intruder simulator) only."""

    name = "mvp"

    def __init__(self, config: MVPConfig | None = None):
        self.config = config if config is not None else MVPConfig()
        if not isinstance(self.config, MVPConfig):
            raise TypeError(f"config: expected an MVPConfig, got {type(self.config).__name__}")

    def describe(self) -> dict:
        return {"resolver": self.name, "margin": self.config.margin, "lookahead_s": self.config.lookahead_s,
                "head_on_threshold_m": self.config.head_on_threshold_m, "head_on_turn": self.config.head_on_turn}

    def desired_offset_deg(self, sim):
        """(world course offset in deg for every row, conflict mask): the MVP course where the
        resolver detects a conflict with any intruder (NaN elsewhere), before quantisation and
        clamping: the ownship velocity plus the sum of the resolution vectors of its conflicts."""
        g = intruder_geometry(sim)
        dv, conflict = self.resolution_dv(sim, g)
        if dv.shape[1] == 1:            # one intruder: its vector as it is (a sum would turn -0.0 into +0.0)
            total = dv[:, 0]
        else:
            total = torch.where(conflict[..., None], dv, torch.zeros_like(dv)).sum(1)
        any_conflict = conflict.any(1)
        offset = signed_offset_deg(g["u"], g["n"], g["vo"] + total)
        offset = torch.where(any_conflict, offset, torch.full_like(offset, float("nan")))
        return offset, any_conflict

    def resolution_dv(self, sim, g=None):
        """(dv (B, K, 2) float64 m/s, conflict (B, K)): the ownship velocity change that resolves
        each (row, intruder) pair on its own (steps 1-3 of the module docstring), and whether
        the resolver detects that pair's conflict. Intruders are ``sim.intruders`` when the
        simulator has several (K = 1 for a pairwise simulator); g: ``intruder_geometry(sim)``."""
        cfg, scfg = self.config, sim.config
        g = intruder_geometry(sim) if g is None else g
        r, v, vo = g["r"], g["v"], g["vo"][:, None]
        b, k = r.shape[:2]
        radius = scfg.nmac_radius_m
        lookahead = cfg.lookahead_s if cfg.lookahead_s is not None else scfg.lookahead_s
        vv = (v * v).sum(-1)

        def f32(x):                 # (B, K, ...) -> (B K, ...) float32, detect's pairs
            return x.expand(b, k, *x.shape[2:]).reshape(b * k, *x.shape[2:]).to(torch.float32).contiguous()

        det = detect(f32(g["po"][:, None]), f32(vo), f32(g["pi"]), f32(g["vi"]), radius_m=radius,
                     lookahead_s=lookahead, broadcast_range_m=scfg.broadcast_range_m, vertical_m=scfg.nmac_height_m,
                     own_alt=f32(g["own_alt"][:, None]), intruder_alt=f32(g["alt"]), check=False)
        t_cpa = det["t_cpa"].view(b, k).to(r.dtype)
        m = r + v * t_cpa[..., None]
        d_cpa = m.norm(dim=-1)
        dist = r.norm(dim=-1)
        conflict = det["in_conflict"].view(b, k) & (vv > EPS_V2) & ~g["intr_gone"]

        # head-on / zero miss distance: the perpendicular of r, on the side the convention picks
        safe_dist = dist.clamp_min(1e-9)
        perp = torch.stack([r[..., 1], -r[..., 0]], dim=-1) / safe_dist[..., None]       # r rotated clockwise
        if cfg.head_on_turn == "bluesky":
            m_dir_ho = perp
        else:
            right_of_vo = torch.stack([vo[..., 1], -vo[..., 0]], dim=-1)
            want = 1.0 if cfg.head_on_turn == "right" else -1.0
            # the ownship moves along -m: choose m so that -m points to the wanted side (the intruder's frame)
            side = (perp * right_of_vo).sum(-1) * g["mirror"] * want
            m_dir_ho = torch.where((side >= 0)[..., None], -perp, perp)
        head_on = d_cpa <= cfg.head_on_threshold_m
        d_abs = torch.where(head_on, torch.full_like(d_cpa, cfg.head_on_threshold_m), d_cpa)
        m_dir = torch.where(head_on[..., None], m_dir_ho, m / d_cpa.clamp_min(1e-9)[..., None])

        r_m = radius * cfg.margin
        outside = (r_m < dist) & (d_abs < dist)
        ratio_zone = (r_m / safe_dist).clamp(max=1.0)
        ratio_miss = (d_abs / safe_dist).clamp(max=1.0)
        erratum = torch.cos(torch.asin(ratio_zone) - torch.asin(ratio_miss))
        push = torch.where(outside, r_m / erratum - d_abs, r_m - d_abs)
        dv = -(push / t_cpa.abs().clamp_min(1e-3))[..., None] * m_dir
        return dv, conflict

    @torch.no_grad()
    def __call__(self, sim) -> torch.Tensor:
        offset, conflict = self.desired_offset_deg(sim)
        offset = torch.nan_to_num(offset, nan=0.0)
        held = held_action(sim)
        if self.config.quantise == "nearest":
            act = offset_to_action(sim, offset)
        else:   # round in the direction of the requested change, so a request is never rounded away
            step = sim.config.offset_step_deg
            mirror = sim.state[:, S.mirror].to(offset.dtype)
            want = mirror * offset / step                       # route frame, in steps
            now = (held - center_action(sim)).to(offset.dtype)
            k = torch.where(want > now, torch.ceil(want - 1e-6), torch.floor(want + 1e-6)) + center_action(sim)
            act = k.clamp(0, sim.config.n_actions - 1).to(torch.int64)
        return torch.where(conflict, act, held)
