"""Gymnasium adapters of the simulator, for Stable-Baselines3, CleanRL and similar libraries.

- ``Fe3liteGymEnv``: a ``gymnasium.Env``, one scenario at a time over ``Simulator(batch_size=1)``.
- ``Fe3liteVectorEnv``: a ``gymnasium.vector.VectorEnv`` of N scenarios in one
  ``Simulator(batch_size=N)``; every ``step`` is one step-kernel launch for all N, plus one
  masked reset-kernel launch when some sub-environments are auto-reset.

Both read the simulator's buffers once per call and return fresh NumPy arrays (float32
observations), so what a caller keeps is never overwritten by a later step.

| item | value |
|---|---|
| observation | ``Box(-1, 1, (config.obs_dim,), float32)``: the Table-2 observation of ``fe3lite.layout.OBS`` (docs/spec.md §4.1) of the most urgent intruder, then ``config.obs_intruders`` blocks of ``layout.OBS_NEIGHBOUR`` (docs/spec.md §7); 10 features for pairwise scenarios; each column scaled by its bound; ``obs_to_si`` undoes the scaling |
| action | ``Discrete(SimConfig.n_actions)`` (91): index k is the heading offset (k - 45) deg from the original route (docs/spec.md §4.2); mirrored for left encounters inside the simulator |
| reward | computed by the step kernel from ``SimConfig.reward`` (docs/rewards.md; default ``energy``: minus the step's whole-flight energy change per 100 J, -50 for an NMAC) |
| terminated | resolved (clear line of sight to the destination) or NMAC |
| truncated | agent time >= ``SimConfig.agent_time_limit_s`` or simulated time >= ``sim_time_limit_s`` |
| initial state | the scenario flown along both routes to the first detection of its conflict (docs/spec.md §3); a scenario whose conflict is never detected (phase ``NO_CONFLICT``) is skipped and the next one of the stream is used (``info["skipped_no_conflict"]`` counts them) |

Scenario streams (deterministic for a seed; an ``rl.schedule.Schedule`` with
``assign="strided"``, the same scheduler as ``rl.env``):

- generated (default): the ``"paper"`` generator with ``params`` (``generator="multi"``: K
  intruders per scenario, ``params["n_intruders"]`` = ``config.n_intruders``). ``Fe3liteGymEnv`` seeded with s
  plays scenario k of ``fe3lite.generate("paper", ..., seed=s)`` in its k-th episode;
  sub-environment i of ``Fe3liteVectorEnv`` seeded with s plays scenario ``k * num_envs + i``
  in its k-th episode. ``reset()`` without a seed continues the stream; the very first
  unseeded reset draws the seed from ``np_random`` (entropy), as Gymnasium does.
- fixed: a ``ScenarioSet`` cycled in order (sub-environment i plays rows i, i + N, i + 2N, ...
  modulo the set size); a seed restarts the cycle. ``Fe3liteGymEnv.reset(options={"index": j})``
  plays row j next (generated streams: scenario j of the current seed).

``Fe3liteVectorEnv`` auto-resets with Gymnasium's ``AutoresetMode.NEXT_STEP`` (its default):
the step on which a sub-environment terminates or truncates returns its final observation,
reward and flags as usual; on the following ``step`` that sub-environment's action is
ignored, it is loaded with its next scenario, and it returns the new first observation with
reward 0, ``terminated = truncated = False`` and the reset infos.
"""

from collections import OrderedDict

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from fe3lite import OBS, OBS_DIM, PaperParams, Phase, ScenarioSet, SimConfig, Simulator, generate
from fe3lite.gym_ids import ENV_ID, MULTI_ENV_ID  # registered with Gymnasium on ``import fe3lite``
from fe3lite.layout import FLAGS, NEIGHBOUR_BOUND_OF, OBS_NEIGHBOUR, OBS_OWN, STATE
from fe3lite.scenarios import GENERATORS, MultiParams

from .schedule import Schedule


# info keys of a step: name -> (buffer, column). Values of the simulator after the step.
STEP_INFO = {
    "resolved": ("flags", "resolved"),              # bool: terminated with a clear line of sight
    "nmac": ("flags", "nmac"),                      # bool: terminated by a near mid-air collision
    "steps": ("flags", "steps"),                    # decision steps taken in this episode
    "time_to_conflict_s": ("state", "time_to_conflict_s"),
    "min_sep_connected_m": ("state", "min_sep_connected_m"),   # closest distance so far while connected
    "extra_energy_j": ("state", "extra_energy_j"),  # dE_t, set on the step that ends the episode, else 0
    "step_energy_j": ("state", "step_energy_j"),
    "step_progress_m": ("state", "step_progress_m"),
    "range_m": ("state", "range_m"),
    "sim_time_s": ("state", "time_s"),
    "agent_time_s": ("state", "agent_time_s"),
    "offset_deg": ("state", "offset_deg"),          # executed heading offset (after mirroring)
}
# info keys of a reset read from the simulator (the stream adds scenario_index, scenario_seed,
# relative_heading_deg, side, crossing_time_offset_s, skipped_no_conflict)
RESET_INFO = {
    "time_to_conflict_s": ("state", "time_to_conflict_s"),   # at connection
    "connect_time_s": ("state", "connect_time_s"),
    "sim_time_s": ("state", "time_s"),
}
_OPTIONS = ("index",)


def obs_bounds(config: SimConfig | None = None, obs_dim: int | None = None):
    """(low, high) float64 arrays of every observation column of ``config`` (default
    ``SimConfig()``): the ``layout.OBS`` columns with ``config.obs_bounds`` applied, the
    ``layout.OBS_OWN`` block with ``config.obs_ownship``, then one ``layout.OBS_NEIGHBOUR``
    block per observed neighbour; ``obs_dim`` (default ``config.obs_dim``) sets the number of blocks."""
    config = config or SimConfig()
    obs_dim = config.obs_dim if obs_dim is None else obs_dim
    own = config.observation_bounds()
    by_name = dict(zip(OBS.names, own))
    block = [(0.0, 1.0) if not name else by_name[name] for name in NEIGHBOUR_BOUND_OF]
    ship = [(c.low, c.high) for c in OBS_OWN.columns] if config.obs_ownship else []
    bounds = own + ship + block * ((obs_dim - OBS_DIM - len(ship)) // len(OBS_NEIGHBOUR))
    return np.array([b[0] for b in bounds], dtype=np.float64), np.array([b[1] for b in bounds], dtype=np.float64)


def obs_to_si(obs, config: SimConfig | None = None) -> np.ndarray:
    """Undo the [-1, 1] scaling of observations (..., 10 [+ 2] + 8 k): SI values in the units of
    ``fe3lite.layout.OBS``, ``layout.OBS_OWN`` and ``layout.OBS_NEIGHBOUR`` (s, m, m/s, deg), with
    the bounds of ``config`` (default ``SimConfig()``; given, the width must be ``config.obs_dim``).
    Clipped values stay at their bound."""
    obs = np.asarray(obs, dtype=np.float64)
    d = obs.shape[-1] if obs.ndim else 0
    nb = len(OBS_NEIGHBOUR)
    first = OBS_DIM + (len(OBS_OWN) if config is not None and config.obs_ownship else 0)
    want = (f"{config.obs_dim} (SimConfig.obs_ownship={config.obs_ownship}, obs_intruders={config.obs_intruders})"
            if config else f"{OBS_DIM} + {nb} k")
    if d < first or (d - first) % nb or (config is not None and d != config.obs_dim):
        raise ValueError(f"obs: shape is {obs.shape}, expected (..., {want})")
    lo, hi = obs_bounds(config, d)
    return lo + (obs + 1.0) * 0.5 * (hi - lo)


def register():
    """Register ``ENV_ID`` and ``MULTI_ENV_ID`` with Gymnasium (idempotent; ``import fe3lite``
    already does it), so that ``gymnasium.make(ENV_ID, ...)`` builds ``Fe3liteGymEnv`` and
    ``gymnasium.make_vec(ENV_ID, num_envs=N, vectorization_mode="vector_entry_point", ...)``
    builds ``Fe3liteVectorEnv``."""
    from fe3lite import gym_ids

    gym_ids.register()
    return ENV_ID


def _observation_space(config: SimConfig):
    return spaces.Box(low=-1.0, high=1.0, shape=(config.obs_dim,), dtype=np.float32)


def _is_int(x):
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def _check_seed(seed):
    if seed is None:
        return
    if not _is_int(seed):
        raise TypeError(f"seed={seed!r} is invalid: must be None or an int in [0, 2**63), got {type(seed).__name__}")
    if not 0 <= seed < 2 ** 63:
        raise ValueError(f"seed={seed!r} is invalid: must be None or an int in [0, 2**63)")


def _params_dict(generator, params):
    """Generator params as a dict (a PaperParams / MultiParams instance, a dict or None)."""
    if generator not in GENERATORS:
        raise ValueError(f"generator={generator!r} is unknown; available: {sorted(GENERATORS)}")
    if isinstance(params, (PaperParams, MultiParams)):
        params = params.to_dict()
    if params is not None and not isinstance(params, dict):
        raise TypeError(f"params: expected a dict of {generator!r} generator fields, a "
                        f"{GENERATORS[generator][1].__name__} or None, got {type(params).__name__}")
    return dict(params or {})


def _resolve_config(scenarios, config, params, generator) -> SimConfig:
    """The SimConfig to build: ``config``, or ``SimConfig()`` with the scenarios' number of
    intruders (a fixed set's, or ``params["n_intruders"]`` of the multi generator)."""
    if config is not None:
        if not isinstance(config, SimConfig):
            raise TypeError(f"config: expected a fe3lite.SimConfig or None, got {type(config).__name__}")
        return config
    if isinstance(scenarios, ScenarioSet):
        return SimConfig(n_intruders=scenarios.n_intruders)
    if scenarios is None and generator == "multi":
        return SimConfig(n_intruders=MultiParams.from_dict(_params_dict(generator, params)).n_intruders)
    return SimConfig()


class _ScenarioSource:
    """Scenario rows by (seed, index): a fixed ScenarioSet (index modulo its size, seed ignored)
    or a generator (``generate(generator, ..., seed, params)`` row ``index``, made in blocks).
    Every row has the simulator's ``config.n_intruders`` intruders."""

    BLOCK = 1024
    CACHE_BLOCKS = 32

    def __init__(self, scenarios, generator, params, device, config):
        self.device = device
        self.columns = config.scenario_columns
        k = config.n_intruders
        if scenarios is not None:
            if not isinstance(scenarios, ScenarioSet):
                raise TypeError(f"scenarios: expected a fe3lite.ScenarioSet or None (generate on the fly), "
                                f"got {type(scenarios).__name__}")
            if params is not None:
                raise ValueError("params: only used to generate scenarios; pass params=None with a fixed "
                                 "ScenarioSet (its parameters are in scenarios.params)")
            if scenarios.n_intruders != k:
                raise ValueError(f"scenarios: the ScenarioSet has {scenarios.n_intruders} intruder(s) per scenario, "
                                 f"config.n_intruders={k}: build the config with SimConfig(n_intruders="
                                 f"{scenarios.n_intruders}, ...) or pass config=None")
            self.fixed = scenarios
            self.size = len(scenarios)
            self.table = scenarios.tensor(device)
            self.labels = scenarios.labels
            self.generator, self.params = scenarios.generator, scenarios.params
        else:
            params = _params_dict(generator, params)
            if generator == "multi":
                params.setdefault("n_intruders", k)
                if params["n_intruders"] != k:
                    raise ValueError(f"params.n_intruders={params['n_intruders']!r} does not match config.n_intruders"
                                     f"={k}: build the config with SimConfig(n_intruders={params['n_intruders']!r}, "
                                     f"...), or leave params.n_intruders out")
            elif k != 1:
                raise ValueError(f"generator={generator!r} makes pairwise scenarios, config.n_intruders={k}: use "
                                 f"generator='multi' (params.n_intruders={k}) or a ScenarioSet of {k} intruders")
            self.fixed = None
            self.size = None
            self.generator, self.params = generator, params
            generate(generator, 1, 0, self.params)        # refuse bad params now, naming the field
            self._cache = OrderedDict()

    def _block(self, seed, block):
        key = (seed, block)
        hit = self._cache.get(key)
        if hit is None:
            s = generate(self.generator, self.BLOCK, seed, self.params, first_index=block * self.BLOCK)
            hit = (s.tensor(self.device), s.labels)
            self._cache[key] = hit
            if len(self._cache) > self.CACHE_BLOCKS:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        return hit

    def rows(self, seeds, indices):
        """(table (k, columns) float32 on the device, labels {name: (k,) float64}, scenario index (k,))."""
        if self.fixed is not None:
            idx = indices % self.size
            sel = torch.from_numpy(idx).to(self.device)
            return self.table[sel], {k: v[idx] for k, v in self.labels.items()}, idx
        table = torch.empty(len(indices), self.columns, dtype=torch.float32, device=self.device)
        labels = {k: np.empty(len(indices)) for k in ("relative_heading_deg", "side", "crossing_time_offset_s")}
        keys, which = np.unique(np.stack([seeds, indices // self.BLOCK], axis=1), axis=0, return_inverse=True)
        for u, (seed, block) in enumerate(keys.tolist()):
            rows = np.flatnonzero(which.reshape(-1) == u)
            offset = indices[rows] % self.BLOCK
            t, lab = self._block(seed, block)
            table[torch.from_numpy(rows).to(self.device)] = t[torch.from_numpy(offset).to(self.device)]
            for k in labels:
                labels[k][rows] = lab[k][offset]
        return table, labels, indices.copy()


class _Core:
    """What both adapters share: the simulator, the scenario streams of its rows, loading rows
    (skipping scenarios without a detected conflict) and reading the buffers into infos."""

    def _build(self, n, scenarios, config, params, generator, max_no_conflict_skips):
        if not _is_int(max_no_conflict_skips) or max_no_conflict_skips < 1:
            raise ValueError(f"max_no_conflict_skips={max_no_conflict_skips!r} is invalid: must be an int >= 1")
        config = _resolve_config(scenarios, config, params, generator)
        self.sim = Simulator(batch_size=n, config=config)
        self.config = self.sim.config
        self.source = _ScenarioSource(scenarios, generator, params, self.sim.device, self.config)
        self.max_no_conflict_skips = int(max_no_conflict_skips)
        self._n = n
        # sub-environment i of n plays stream indices i, i + n, i + 2n, ... of the stream's seed
        self.scheduler = Schedule(n, assign="strided", size=self.source.size)
        self._src = torch.zeros(n, self.config.scenario_columns, dtype=torch.float32, device=self.sim.device)
        self._action = torch.zeros(n, dtype=torch.int64, device=self.sim.device)
        self._scenario_index = np.zeros(n, dtype=np.int64)
        self._center = self.config.center_action

    def _skip_limit(self):
        cycle = self.scheduler.cycle_length()
        return self.max_no_conflict_skips if cycle is None else min(self.max_no_conflict_skips, cycle)

    def _load(self, rows):
        """Load each row in ``rows`` (bool (n,)) with the next scenario of its stream that has a
        detected conflict; return the stream part of the reset infos for all n rows."""
        n = self._n
        skipped = np.zeros(n, dtype=np.int64)
        seeds = np.zeros(n, dtype=np.int64)
        labels = {k: np.zeros(n) for k in ("relative_heading_deg", "side", "crossing_time_offset_s")}
        pending = rows.copy()
        limit = self._skip_limit()
        while True:
            idx = self.scheduler.take(torch.from_numpy(pending))[0].numpy()[pending]
            table, lab, scen = self.source.rows(np.full(len(idx), self.scheduler.seed, dtype=np.int64), idx)
            mask = torch.from_numpy(pending).to(self.sim.device)
            self._src[mask] = table
            self.sim.reset(self._src, mask, check=False)   # rows of validated ScenarioSets
            self._scenario_index[pending] = scen
            seeds[pending] = self.scheduler.seed if self.source.fixed is None else self.source.fixed.seed
            for k in labels:
                labels[k][pending] = lab[k]
            no_conflict = pending & (self.sim.phase.cpu().numpy() == Phase.NO_CONFLICT)
            if not no_conflict.any():
                break
            skipped[no_conflict] += 1
            if (skipped >= limit).any():
                i = int(np.argmax(skipped >= limit))
                where = (f"every scenario of the fixed set that sub-environment {i} cycles through"
                         if self.source.fixed is not None and limit < self.max_no_conflict_skips else
                         f"{limit} consecutive scenarios of sub-environment {i}'s stream "
                         f"(last: index {self._scenario_index[i]})")
                raise RuntimeError(
                    f"{where} had no detected conflict (phase NO_CONFLICT): check the scenario params "
                    f"(e.g. altitude_offset_m, crossing_time_offset_s) or SimConfig.lookahead_s / "
                    f"broadcast_range_m; max_no_conflict_skips={self.max_no_conflict_skips}")
            pending = no_conflict
        return {"scenario_index": self._scenario_index.copy(), "scenario_seed": seeds,
                "relative_heading_deg": labels["relative_heading_deg"],
                "side": labels["side"].astype(np.int64),
                "crossing_time_offset_s": labels["crossing_time_offset_s"], "skipped_no_conflict": skipped}

    def _read(self):
        """Host copies of the buffers: obs (n, config.obs_dim) float32, state, flags."""
        return (self.sim.obs.cpu().numpy().copy(), self.sim.state.cpu().numpy().copy(),
                self.sim.flags.cpu().numpy().copy())

    @staticmethod
    def _columns(table, state, flags):
        out = {}
        for key, (buf, col) in table.items():
            if buf == "state":
                out[key] = state[:, STATE.index(col)].astype(np.float64)
            else:
                v = flags[:, FLAGS.index(col)]
                out[key] = v != 0 if col in ("resolved", "nmac") else v.astype(np.int64)
        return out

    def _action_error(self, what, value):
        n = self.config.n_actions
        step = self.config.offset_step_deg
        return (f"{what}={value!r} is invalid: must be an integer action index in 0..{n - 1} "
                f"(heading offset = (index - {self._center}) x {step} deg)")


class Fe3liteGymEnv(_Core, gymnasium.Env):
    """One conflict scenario at a time (see the module docstring for spaces, reward,
    termination and scenario streams).

    scenarios: a fixed ``ScenarioSet`` to cycle through, or None to generate scenarios with
    ``generator`` ("paper" or "multi") and ``params`` (dict of the generator's fields, or a
    PaperParams / MultiParams; "multi" takes ``n_intruders`` from ``config`` when params leave it out).
    config: the ``SimConfig`` (reward weights in ``config.reward``; ``n_intruders``, and
    ``obs_intruders``, the neighbours in the observation). None: ``SimConfig()`` with the number of
    intruders of the scenarios (the fixed set's, or ``params["n_intruders"]`` of "multi").
    max_no_conflict_skips: consecutive scenarios without a detected conflict tolerated before
    ``reset`` raises.

    reset info: scenario_index, scenario_seed, relative_heading_deg, side (1 from the right,
    -1 from the left), crossing_time_offset_s, time_to_conflict_s, connect_time_s, sim_time_s,
    skipped_no_conflict. step info: scenario_index and the keys of ``STEP_INFO``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, scenarios: ScenarioSet | None = None, *, config: SimConfig | None = None,
                 params: dict | PaperParams | MultiParams | None = None, generator: str = "paper",
                 max_no_conflict_skips: int = 1000, render_mode: str | None = None):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r} is invalid: allowed None or 'rgb_array' (a matplotlib "
                             "frame of the encounter); for whole runs write MCAP logs and open them with viewer/")
        self.render_mode = render_mode
        self._build(1, scenarios, config, params, generator, max_no_conflict_skips)
        self._renderer = None
        if render_mode == "rgb_array":
            from .gym_render import EncounterRenderer

            self._renderer = EncounterRenderer(self.config.nmac_radius_m, self.config.lookahead_s)
        self.observation_space = _observation_space(self.config)
        self.action_space = spaces.Discrete(self.config.n_actions)
        self._episode_over = True
        self._has_reset = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        _check_seed(seed)
        super().reset(seed=seed)
        index = None
        if options is not None:
            if not isinstance(options, dict):
                raise TypeError(f"options: expected a dict or None, got {type(options).__name__}")
            unknown = sorted(set(options) - set(_OPTIONS))
            if unknown:
                raise ValueError(f"options has unknown key(s) {unknown}; allowed: {list(_OPTIONS)}")
            if "index" in options:
                index = options["index"]
                hi = self.source.size if self.source.fixed is not None else 2 ** 40
                if not (_is_int(index) and 0 <= index < hi):
                    raise ValueError(f"options['index']={index!r} is invalid: must be an int in 0..{hi - 1}"
                                     + (" (a row of the fixed ScenarioSet)" if self.source.fixed is not None else ""))
        if seed is not None:
            self.scheduler.restart(int(seed))
        elif not self.scheduler.started:
            self.scheduler.restart(int(self.np_random.integers(0, 2 ** 63 - 1)) if self.source.fixed is None else 0)
        if index is not None:
            self.scheduler.set_next(0, int(index))
        stream = self._load(np.ones(1, dtype=bool))
        obs, state, flags = self._read()
        info = {k: v[0].item() for k, v in stream.items()}
        info.update({k: v[0].item() for k, v in self._columns(RESET_INFO, state, flags).items()})
        self._episode_over = False
        self._has_reset = True
        if self._renderer is not None:
            self._renderer.reset(state[0], **self._render_intruders())
        return obs[0], info

    def _check_action(self, action) -> int:
        if isinstance(action, np.ndarray):
            if action.shape != ():
                raise ValueError(self._action_error("action", action) + f", got an array of shape {action.shape}")
            action = action[()]
        if not _is_int(action):
            raise TypeError(self._action_error("action", action) + f", got {type(action).__name__}")
        if not 0 <= action < self.config.n_actions:
            raise ValueError(self._action_error("action", int(action)))
        return int(action)

    def step(self, action):
        if not self._has_reset:
            raise RuntimeError("Fe3liteGymEnv.step() called before reset(): call reset() first")
        if self._episode_over:
            raise RuntimeError("Fe3liteGymEnv.step() called after the episode ended (terminated or truncated): "
                               "call reset() to start the next scenario")
        self._action[0] = self._check_action(action)
        self.sim.step(self._action, check=False)
        obs, state, flags = self._read()
        terminated = bool(flags[0, FLAGS.index("terminated")])
        truncated = bool(flags[0, FLAGS.index("truncated")])
        reward = float(state[0, STATE.index("reward")])
        info = {"scenario_index": int(self._scenario_index[0])}
        info.update({k: v[0].item() for k, v in self._columns(STEP_INFO, state, flags).items()})
        self._episode_over = terminated or truncated
        if self._renderer is not None:
            outcome = ("NMAC" if info["nmac"] else "resolved" if info["resolved"] else
                       "truncated" if truncated else "")
            self._renderer.record(state[0], outcome, **self._render_intruders())
        return obs[0], reward, terminated, truncated, info

    def _render_intruders(self) -> dict:
        """The renderer's intruder arguments: every intruder and the primary with the
        multi-intruder simulator, none with the pairwise one (its state carries the intruder)."""
        if not hasattr(self.sim, "intruders"):
            return {}
        return {"intruders": self.sim.intruders[0].cpu().numpy(), "primary": int(self.sim.primary[0])}

    def render(self):
        """``rgb_array`` mode: an (H, W, 3) uint8 frame of the encounter (see ``rl/gym_render.py``);
        None without a render mode."""
        if self._renderer is None:
            return None
        if not self._has_reset:
            raise RuntimeError("Fe3liteGymEnv.render() called before reset(): call reset() first")
        return self._renderer.frame()

    def close(self):
        self._episode_over = True
        if self._renderer is not None:
            self._renderer.close()


class Fe3liteVectorEnv(_Core, VectorEnv):
    """``num_envs`` scenarios stepped together in one Simulator, NEXT_STEP auto-reset (see the
    module docstring). Arguments as ``Fe3liteGymEnv``.

    Infos follow Gymnasium's vector convention: ``info[key]`` is an array (num_envs,) and
    ``info["_" + key]`` a bool mask of the sub-environments it is valid for. A step gives the
    ``STEP_INFO`` keys for the sub-environments that stepped and the reset keys for those
    auto-reset in it; ``scenario_index``, ``time_to_conflict_s`` and ``sim_time_s`` are valid for all.
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int, scenarios: ScenarioSet | None = None, *, config: SimConfig | None = None,
                 params: dict | PaperParams | MultiParams | None = None, generator: str = "paper",
                 max_no_conflict_skips: int = 1000, render_mode: str | None = None):
        if not _is_int(num_envs) or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r} is invalid: must be an int >= 1")
        if render_mode is not None:
            raise ValueError(f"render_mode={render_mode!r} is invalid: this env does not render (allowed: None)")
        self.render_mode = None
        self.num_envs = int(num_envs)
        self._build(self.num_envs, scenarios, config, params, generator, max_no_conflict_skips)
        self.single_observation_space = _observation_space(self.config)
        self.single_action_space = spaces.Discrete(self.config.n_actions)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._has_reset = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start new episodes in every sub-environment. seed: an int drives all sub-environments
        (sub-environment i's k-th episode is stream index k * num_envs + i); None continues the
        streams. options: none are supported (None or {})."""
        if seed is not None and not _is_int(seed):
            raise TypeError(f"seed={seed!r} is invalid: must be None or one int (sub-environment i's k-th episode "
                            f"is scenario k * num_envs + i of that seed); per-sub-environment seed lists are not "
                            f"supported")
        _check_seed(seed)
        if options:
            raise ValueError(f"options has unknown key(s) {sorted(options)}; Fe3liteVectorEnv.reset takes none")
        super().reset(seed=seed)
        if seed is not None:
            self.scheduler.restart(int(seed))
        elif not self.scheduler.started:
            self.scheduler.restart(int(self.np_random.integers(0, 2 ** 63 - 1)) if self.source.fixed is None else 0)
        stream = self._load(np.ones(self.num_envs, dtype=bool))
        obs, state, flags = self._read()
        infos = dict(stream)
        infos.update(self._columns(RESET_INFO, state, flags))
        every = np.ones(self.num_envs, dtype=bool)
        for k in list(infos):
            infos["_" + k] = every.copy()
        self._autoreset[:] = False
        self._has_reset = True
        return obs, infos

    def _check_actions(self, actions) -> np.ndarray:
        a = np.asarray(actions)
        if a.shape != (self.num_envs,):
            raise ValueError(f"actions: shape is {a.shape}, expected ({self.num_envs},): one action index per "
                             f"sub-environment")
        if not np.issubdtype(a.dtype, np.integer):
            raise TypeError(f"actions: dtype is {a.dtype}, expected an integer dtype (action indices "
                            f"0..{self.config.n_actions - 1})")
        bad = (a < 0) | (a >= self.config.n_actions)
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(self._action_error(f"actions[{i}]", int(a[i])))
        return a

    def step(self, actions):
        if not self._has_reset:
            raise RuntimeError("Fe3liteVectorEnv.step() called before reset(): call reset() first")
        a = self._check_actions(actions)
        resetting = self._autoreset.copy()
        stepping = ~resetting
        self._action.copy_(torch.from_numpy(a.astype(np.int64)))
        # rows to auto-reset are in phase ENDED, so the step kernel leaves them untouched
        self.sim.step(self._action, check=False)
        stream = self._load(resetting) if resetting.any() else None
        obs, state, flags = self._read()
        reward = np.where(stepping, state[:, STATE.index("reward")].astype(np.float64), 0.0)
        terminated = stepping & (flags[:, FLAGS.index("terminated")] != 0)
        truncated = stepping & (flags[:, FLAGS.index("truncated")] != 0)

        infos = {"scenario_index": self._scenario_index.copy(), "_scenario_index": np.ones(self.num_envs, bool)}
        step_cols = self._columns(STEP_INFO, state, flags)
        reset_cols = self._columns(RESET_INFO, state, flags)
        for k, v in step_cols.items():
            infos[k] = np.where(stepping, v, np.zeros_like(v))
            infos["_" + k] = stepping.copy()
        if stream is not None:
            for k, v in list(stream.items()) + list(reset_cols.items()):
                if k == "scenario_index":
                    continue
                if k in infos:       # a key of both (time_to_conflict_s, sim_time_s): valid everywhere
                    infos[k] = np.where(resetting, v, infos[k])
                    infos["_" + k] = infos["_" + k] | resetting
                else:
                    infos[k] = np.where(resetting, v, np.zeros_like(v))
                    infos["_" + k] = resetting.copy()
        self._autoreset = terminated | truncated
        return obs, reward, terminated, truncated, infos

    def close_extras(self, **kwargs):
        self._has_reset = False
