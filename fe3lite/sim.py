"""The batched simulator: B pairwise scenarios as torch tensors, advanced by Taichi kernels.

Usage::

    import fe3lite
    sim = fe3lite.Simulator(batch_size=64)
    sim.reset(fe3lite.generate("paper", 64, seed=0))    # fly each to its first detection
    while sim.connected.any():
        sim.step(torch.full((64,), 45))                 # offset 0 deg: hold the route
    sim.flyout()                                         # continue to the destination

One ``step`` is one kernel launch that advances every connected scenario by one decision
step (``decision_dt_s``, with ``n_substeps`` substeps inside), and leaves in the buffers the
new observation, the reward and its ingredients, the termination flags and the detection
state. Rows that are not connected are left untouched. Nothing is copied to or from the host.
"""

import math

import numpy as np
import torch

from . import _kernels as K
from . import _multi_kernels as MK
from . import runtime
from .config import ConfigError, SimConfig
from .layout import FLAGS, INTRUDER, STATE, F, Phase, S, buffer_column
from .params import pack
from .scenarios import ScenarioSet, validate_table


def check_tensor(name, t, *, dtype, shape, device):
    """Raise a clear error unless t is a contiguous tensor of dtype/shape on device.

    ``shape`` entries may be None (any size)."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if t.dtype != dtype:
        raise TypeError(f"{name}: dtype is {t.dtype}, expected {dtype}")
    if t.device != device:
        raise ValueError(f"{name}: tensor is on {t.device}, expected {device} (the device of the Taichi backend)")
    if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
        raise ValueError(f"{name}: shape is {tuple(t.shape)}, expected {want}")
    if not t.is_contiguous():
        raise ValueError(f"{name}: tensor is not contiguous; call .contiguous() first")


class Simulator:
    """B pairwise UAS conflict scenarios (ownship + intruder each), see module docstring.

    Buffers (views are safe to keep; they are updated in place):

    - ``state``  float32 (B, len(layout.STATE))
    - ``flags``  int32   (B, len(layout.FLAGS))
    - ``obs``    float32 (B, 10)
    """

    def __new__(cls, batch_size=None, config=None, **kwargs):
        # a configuration with several intruders (or observed neighbours) gets the multi-intruder kernels
        if cls is Simulator and isinstance(config, SimConfig) and config.multi:
            cls = MultiSimulator
        return super().__new__(cls)

    def __init__(self, batch_size: int, config: SimConfig | None = None, *, device=None):
        if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 1:
            raise ValueError(f"batch_size={batch_size!r} is invalid: must be an int >= 1")
        self.config = config if config is not None else SimConfig()
        if not isinstance(self.config, SimConfig):
            raise TypeError(f"config: expected a SimConfig, got {type(self.config).__name__}")
        rt = runtime.current()
        self.device = torch.device(device) if device is not None else rt.device
        if self.device.type != rt.device.type:
            raise ValueError(f"device={self.device} does not match the Taichi backend {rt.backend!r} "
                             f"(tensors must live on {rt.device})")
        if self.device.type == "cuda" and self.device.index is None:
            self.device = rt.device
        if self.device != rt.device:
            raise ValueError(f"device={self.device} is invalid: Taichi runs its kernels on {rt.device} (the first "
                             "visible GPU); choose the GPU with CUDA_VISIBLE_DEVICES")
        self.batch_size = batch_size
        self.params = torch.tensor(pack(self.config), dtype=torch.float32, device=self.device)
        self._check_float32_model()
        self.state = torch.zeros(batch_size, len(STATE), dtype=torch.float32, device=self.device)
        self.flags = torch.zeros(batch_size, len(FLAGS), dtype=torch.int32, device=self.device)
        self.obs = torch.zeros(batch_size, self.config.obs_dim, dtype=torch.float32, device=self.device)
        self._all = torch.ones(batch_size, dtype=torch.bool, device=self.device)
        self.n_actions = self.config.n_actions
        self._full_flyout = math.ceil(self.config.sim_time_limit_s / self.config.decision_dt_s) + 1

    def _check_float32_model(self):
        """Refuse a power model or reward that the float32 kernels cannot compute: the power
        required over the scenarios' airspeeds (1-60 m/s; at the maximum turn rate too where the
        turn load is modelled) must be finite and positive, and the largest reward terms an
        episode can reach must stay below 1e30."""
        cfg = self.config
        speeds = torch.linspace(1.0, 60.0, 60, device=self.device)
        zero = torch.zeros_like(speeds)
        yaw = zero + math.radians(cfg.max_heading_rate_deg_s) * cfg.power.include_turn_load
        power = torch.empty_like(speeds)
        runtime.launch(K.power_kernel, self.params, speeds, zero, yaw, power, device=self.device)
        power = power.cpu().double()
        bad = ~(torch.isfinite(power) & (power > 0))
        if bool(bad.any()):
            v = float(speeds[int(bad.nonzero()[0, 0])])
            raise ConfigError(f"SimConfig.power={cfg.power!r} is invalid: in float32 its power required at {v:g} m/s "
                              f"is {float(power[bad][0])!r}; it must be finite and > 0 over 1-60 m/s (a mass, "
                              "area, density or speed too large or too small for float32)")
        rc = cfg.reward
        energy = float(power.max()) * cfg.sim_time_limit_s / rc.energy_unit_j
        # progress over 1,000 km: beyond any route of a scenario table (|coordinates| <= 100 km)
        terms = {"energy": energy * max(abs(rc.w_energy), abs(rc.w_energy_to_go), abs(rc.w_extra_energy)),
                 "progress": abs(rc.w_progress) * 1e6 / rc.distance_unit_m,
                 "terminal": abs(rc.terminal_base) + abs(rc.w_late) + abs(rc.w_nmac)}
        for name, v in terms.items():
            if not v <= 1e30:
                raise ConfigError(f"SimConfig.reward={rc!r} is invalid: its {name} terms can reach {v:.3g} per "
                                  "episode, beyond what float32 rewards and returns hold (at most 1e30; check "
                                  "energy_unit_j, distance_unit_m and the weights)")

    # ------------------------------------------------------------------ columns ---
    def column(self, name: str) -> torch.Tensor:
        """A (B,) view of a state column (float32) or flag column (int32), by layout name."""
        buffer, k = buffer_column(name)
        return getattr(self, buffer)[:, k]

    @property
    def phase(self):
        return self.flags[:, F.phase]

    @property
    def connected(self):
        return self.flags[:, F.phase] == Phase.CONNECTED

    @property
    def terminated(self):
        return self.flags[:, F.terminated] != 0

    @property
    def truncated(self):
        return self.flags[:, F.truncated] != 0

    @property
    def reward(self):
        return self.state[:, S.reward]

    # ------------------------------------------------------------------ actions ---
    def _mask(self, mask):
        if mask is None:
            return self._all
        check_tensor("mask", mask, dtype=torch.bool, shape=(self.batch_size,), device=self.device)
        return mask

    @property
    def n_intruders(self) -> int:
        return self.config.n_intruders

    def scenario_tensor(self, scenarios) -> torch.Tensor:
        """A (B, 16 + 6 (K - 1)) float32 tensor on the simulator's device from a ScenarioSet, array or tensor."""
        if isinstance(scenarios, ScenarioSet):
            scenarios = scenarios.tensor(self.device)
        elif isinstance(scenarios, np.ndarray):
            validate_table(np.asarray(scenarios, dtype=np.float64), n_intruders=self.n_intruders)
            scenarios = torch.tensor(scenarios, dtype=torch.float32, device=self.device)
        return scenarios

    def reset(self, scenarios, mask=None, *, check: bool = True):
        """Load scenarios into the rows where mask is True (all rows if None) and fly each to the
        first detection of its conflict, where the agent connects (phase CONNECTED). A scenario
        whose conflict is never detected ends in phase NO_CONFLICT and is not connected.

        scenarios: ScenarioSet / array / float32 tensor of shape (B, 16 + 6 (K - 1)), K =
        ``config.n_intruders`` (16 columns for pairwise scenarios); row i feeds sim row i.
        check: validate the tensor (values finite and in range; costs a host round-trip).
        """
        src = self._checked_source(scenarios, mask, check)
        runtime.launch(K.reset_kernel, self.params, self.state, self.flags, self.obs, self._mask(mask), src,
                       device=self.device)
        return self.obs

    def _checked_source(self, scenarios, mask, check):
        src = self.scenario_tensor(scenarios)
        if isinstance(src, torch.Tensor) and src.dim() == 2 and src.shape[1] != self.config.scenario_columns:
            raise ValueError(f"scenarios: rows have {src.shape[1]} columns, expected {self.config.scenario_columns} "
                             f"for SimConfig.n_intruders={self.n_intruders} (16 + 6 per further intruder)")
        check_tensor("scenarios", src, dtype=torch.float32, shape=(self.batch_size, self.config.scenario_columns),
                     device=self.device)
        mask = self._mask(mask)
        if check:
            validate_table(src[mask].detach().cpu().double().numpy(), n_intruders=self.n_intruders)
        return src

    def auto_reset(self, scenarios, *, check: bool = True):
        """``reset(scenarios, ~self.connected)`` with the mask read inside the kernel: every row
        that is not connected (episode ended, fly-out, no conflict, or never loaded) loads its
        row of scenarios and flies to its first detection; connected rows are left untouched.
        The results are bit for bit those of the masked reset; the per-step mask tensor and its
        torch operation are saved, which matters at large batch sizes.

        Read what the ended rows' last step left (reward, flags, final observation) before
        calling this: their reset overwrites it.
        check: validate the rows being loaded (costs a host round-trip).
        """
        src = self._checked_source(scenarios, ~self.connected if check else None, check)
        runtime.launch(K.reset_unconnected_kernel, self.params, self.state, self.flags, self.obs, src,
                       device=self.device)
        return self.obs

    def step(self, action: torch.Tensor, *, check: bool = True):
        """Advance every connected row by one decision step with heading-offset action indices.

        action: int64 tensor (B,), values in 0..n_actions-1 (offset = index - 45 deg by default).
        check: verify the index range first (one host round-trip; training loops whose actions
        come from an argmax over n_actions may pass False). Unchecked, an index outside the range
        is clamped into it (the kernel never reads outside its offset table).
        """
        self._check_action(action, check)
        runtime.launch(K.step_kernel, self.params, self.state, self.flags, self.obs, action, device=self.device)
        return self.obs

    def _check_action(self, action, check):
        check_tensor("action", action, dtype=torch.int64, shape=(self.batch_size,), device=self.device)
        if check:
            bad = (action < 0) | (action >= self.n_actions)
            if bool(bad.any()):
                i = int(bad.nonzero()[0, 0])
                raise ValueError(f"action[{i}] = {int(action[i])} is out of range: must be an index in "
                                 f"0..{self.n_actions - 1} (heading offset index - {self.n_actions // 2} deg)")

    def flyout(self, mask=None, max_steps: int | None = None):
        """Fly ended rows (phase ENDED/FLYOUT) direct to the ownship's destination for up to
        max_steps decision steps (to arrival if None), tracking whole-flight energy and the
        separation after the episode (``min_sep_after_m``, ``los_after``, ``nmac_after``)."""
        max_steps = self._flyout_steps(max_steps)
        runtime.launch(K.flyout_kernel, self.params, self.state, self.flags, self.obs, self._mask(mask), max_steps,
                       device=self.device)

    def _flyout_steps(self, max_steps):
        if max_steps is None:
            max_steps = self._full_flyout
        if not isinstance(max_steps, int) or isinstance(max_steps, bool) or not 1 <= max_steps <= 2 ** 31 - 1:
            raise ValueError(f"max_steps={max_steps!r} is invalid: must be an int in 1..2147483647")
        return max_steps

    # ------------------------------------------------------------------ helpers ---
    def buffers(self) -> dict:
        """Every per-row buffer by name (leading dimension B): what a copy of rows must carry."""
        return {"state": self.state, "flags": self.flags, "obs": self.obs}

    def snapshot(self) -> dict:
        """Host copies of the buffers (for logs and tests; never used inside the step loop)."""
        return {k: v.cpu().clone() for k, v in self.buffers().items()}

    def load_snapshot(self, snap: dict):
        """Restore the buffers from ``snapshot()``'s dict. Every buffer is checked (name, dtype,
        shape, finite values) before any is written, so a snapshot that does not fit leaves the
        simulator as it was."""
        if not isinstance(snap, dict):
            raise TypeError(f"snapshot: expected the dict of snapshot(), got {type(snap).__name__}")
        mine = self.buffers()
        if set(snap) != set(mine):
            raise ValueError(f"snapshot: has buffers {sorted(snap)}, this simulator {sorted(mine)}")
        for k, v in mine.items():
            s = snap[k]
            if not isinstance(s, torch.Tensor) or s.dtype != v.dtype or s.shape != v.shape:
                got = f"{s.dtype} {tuple(s.shape)}" if isinstance(s, torch.Tensor) else type(s).__name__
                raise ValueError(f"snapshot[{k!r}]: expected a {v.dtype} tensor of shape {tuple(v.shape)}, got {got}")
            if s.is_floating_point() and bool(torch.isnan(s).any()):     # inf is a value (t_in_s: none)
                raise ValueError(f"snapshot[{k!r}]: holds NaN")
        for k, v in mine.items():
            v.copy_(snap[k])

    def copy_rows(self, src: "Simulator", rows: torch.Tensor, repeats: int = 1):
        """Fill this simulator's rows with rows ``rows`` of ``src`` (each repeated ``repeats``
        times, consecutively): len(rows) * repeats must be this batch size. ``src`` must have the
        same buffers (layout and observation); this is checked before anything is copied."""
        mine, theirs = self.buffers(), src.buffers()

        def layout(bufs):
            return {k: (tuple(v.shape[1:]), str(v.dtype)) for k, v in bufs.items()}

        if layout(mine) != layout(theirs):
            raise ValueError(f"copy_rows: src has buffers {layout(theirs)}, this simulator {layout(mine)} "
                             "(another observation or number of intruders)")
        if not isinstance(repeats, int) or isinstance(repeats, bool) or repeats < 1:
            raise ValueError(f"repeats={repeats!r} is invalid: must be an int >= 1")
        n = len(rows) * repeats
        if n != self.batch_size:
            raise ValueError(f"copy_rows: len(rows) x repeats = {n}, this simulator's batch size is {self.batch_size}")
        for k, v in mine.items():
            v.copy_(theirs[k][rows].repeat_interleave(repeats, 0))


class MultiSimulator(Simulator):
    """B scenarios of one ownship and K = ``config.n_intruders`` intruders each (docs/spec.md §7).

    ``fe3lite.Simulator(B, config)`` builds one when ``config.n_intruders > 1`` or
    ``config.obs_intruders > 0``; built directly it runs the multi-intruder kernels for any K
    (with K = 1 every buffer is bit-identical to the pairwise ``Simulator``'s).

    Buffers, besides ``state``, ``flags`` and ``obs`` (B, ``config.obs_dim``):

    - ``intruders`` float32 (B, K, len(layout.INTRUDER)): every intruder's state and detection
    - ``primary``   int32   (B,): the most urgent intruder, whose columns ``state`` carries in
      its ``intr_*`` and detection columns (the pairwise view) and whose 10 features lead ``obs``
    """

    def __init__(self, batch_size: int, config: SimConfig | None = None, *, device=None):
        super().__init__(batch_size, config, device=device)
        k = self.config.n_intruders
        self.intruders = torch.zeros(batch_size, k, len(INTRUDER), dtype=torch.float32, device=self.device)
        self.primary = torch.zeros(batch_size, dtype=torch.int32, device=self.device)

    def intruder_column(self, name: str) -> torch.Tensor:
        """A (B, K) view of an intruder column (``layout.INTRUDER``), by name."""
        return self.intruders[:, :, INTRUDER.index(name)]

    def buffers(self) -> dict:
        return {**super().buffers(), "intruders": self.intruders, "primary": self.primary}

    def reset(self, scenarios, mask=None, *, check: bool = True):
        src = self._checked_source(scenarios, mask, check)
        runtime.launch(MK.reset_multi_kernel, self.params, self.state, self.flags, self.obs, self.intruders,
                       self.primary, self._mask(mask), src, device=self.device)
        return self.obs

    def auto_reset(self, scenarios, *, check: bool = True):
        """``reset(scenarios, ~self.connected)`` (the mask as a tensor: the multi-intruder reset
        kernel takes one)."""
        return self.reset(scenarios, ~self.connected, check=check)

    def step(self, action: torch.Tensor, *, check: bool = True):
        self._check_action(action, check)
        runtime.launch(MK.step_multi_kernel, self.params, self.state, self.flags, self.obs, self.intruders,
                       self.primary, action, device=self.device)
        return self.obs

    def flyout(self, mask=None, max_steps: int | None = None):
        max_steps = self._flyout_steps(max_steps)
        runtime.launch(MK.flyout_multi_kernel, self.params, self.state, self.flags, self.obs, self.intruders,
                       self.primary, self._mask(mask), max_steps, device=self.device)
