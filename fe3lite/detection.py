"""Public batched conflict detection (docs/spec.md §3), the same Taichi code the step kernel uses."""

import math

import torch

from . import _kernels as K
from . import runtime
from .config import is_finite_number, is_number
from .sim import check_tensor
from .units import NMAC_HEIGHT_M

OUTPUTS = ("t_cpa", "d_cpa", "t_in", "t_out", "in_conflict")


def detect(own_pos, own_vel, intruder_pos, intruder_vel, *, radius_m, lookahead_s,
           broadcast_range_m=math.inf, vertical_m=NMAC_HEIGHT_M, own_alt=None, intruder_alt=None,
           own_vs=None, intruder_vs=None, check: bool = True) -> dict:
    """State-based detection for B pairs.

    Positions and velocities are float32 tensors of shape (B, 2) in metres and m/s (x east,
    y north); altitudes and vertical speeds optional (B,) tensors (default 0). Returns a dict of
    (B,) tensors: ``t_cpa`` (s), ``d_cpa`` (m), ``t_in``/``t_out`` (s; +inf/-inf when no
    predicted loss of separation), ``in_conflict`` (bool): within broadcast range, predicted
    NMAC (d_cpa < radius_m with vertical overlap), t_out > 0 and t_in <= lookahead_s.

    check: refuse non-finite values (one host round-trip per tensor; a caller inside a step
    loop whose tensors come from the simulator may pass False).
    """
    rt = runtime.current()
    dev = own_pos.device if isinstance(own_pos, torch.Tensor) else rt.device
    if dev.type != rt.device.type:
        raise ValueError(f"own_pos: tensor is on {dev}, the Taichi backend is {rt.backend!r}")
    check_tensor("own_pos", own_pos, dtype=torch.float32, shape=(None, 2), device=dev)
    b = own_pos.shape[0]
    for name, t in (("own_vel", own_vel), ("intruder_pos", intruder_pos), ("intruder_vel", intruder_vel)):
        check_tensor(name, t, dtype=torch.float32, shape=(b, 2), device=dev)
    vert = {}
    for name, t in (("own_alt", own_alt), ("intruder_alt", intruder_alt), ("own_vs", own_vs),
                    ("intruder_vs", intruder_vs)):
        if t is None:
            t = torch.zeros(b, dtype=torch.float32, device=dev)
        check_tensor(name, t, dtype=torch.float32, shape=(b,), device=dev)
        vert[name] = t
    for name, v in (("radius_m", radius_m), ("lookahead_s", lookahead_s), ("vertical_m", vertical_m)):
        if not is_finite_number(v) or v <= 0:
            raise ValueError(f"{name}={v!r} is invalid: must be a finite number > 0")
    if not is_number(broadcast_range_m) or not broadcast_range_m > 0:
        raise ValueError(f"broadcast_range_m={broadcast_range_m!r} is invalid: must be > 0 (inf allowed)")
    for name, t in (("own_pos", own_pos), ("own_vel", own_vel), ("intruder_pos", intruder_pos),
                    ("intruder_vel", intruder_vel), *vert.items()) if check else ():
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name}: contains NaN or inf; every value must be finite")
    out = torch.empty(b, 5, dtype=torch.float32, device=dev)
    if b:
        runtime.launch(K.detect_kernel, own_pos, own_vel, intruder_pos, intruder_vel, vert["own_alt"],
                       vert["intruder_alt"], vert["own_vs"], vert["intruder_vs"], out, float(radius_m),
                       float(vertical_m), float(lookahead_s), float(broadcast_range_m), device=dev)
    res = {k: out[:, i] for i, k in enumerate(OUTPUTS[:4])}
    res["in_conflict"] = out[:, 4] > 0.5
    return res
