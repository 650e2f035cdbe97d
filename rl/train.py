"""Double DQN training with the memorandum's epoch protocol (docs/spec.md §4.5, 4.6).

Reads top to bottom: config -> seeding -> scenario sets -> env -> Q-network and exploration ->
collector -> replay buffer -> learner -> for each epoch: collect every training scenario once
with 100 updates per collected time step, validate greedily, log, checkpoint.

Outputs in ``runs/<name>/``: ``config.json`` (the resolved config), ``metrics.csv`` and
``metrics.jsonl`` (one row per epoch, prefixed ``train/``, ``eval/``, ``losses/``, ``time/``),
``tb/`` (TensorBoard events), ``figures/`` (Figs 5-9 equivalents), ``checkpoints/last.pt``
(everything needed to resume, written atomically every epoch), ``checkpoints/epoch_NNN.pt``
(weights only) and ``final.json`` (the last validation metrics).
"""

import copy
import csv
import io
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer

import fe3lite
from fe3lite import metrics, rollout
from fe3lite.config import ConfigError, is_finite_number
from fe3lite.layout import Phase, S
from fe3lite.atomic import json_safe, write_json, write_text

from .config import TrainConfig
from .env import Fe3liteEnv, outcome_arrays
from .learner import FusedLearner, TorchRLLearner, make_actor, make_egreedy
from .policy import (CHECKPOINT_FORMAT, CHECKPOINT_VERSION, CheckpointError, GreedyPolicy, ShieldedPolicy,
                     atomic_torch_save, build_qnet, read_checkpoint, shield_module)

REPLAY_KEYS = ("observation", "action", "scenario", ("next", "observation"), ("next", "reward"),
               ("next", "terminated"), ("next", "truncated"), ("next", "done"))
SET_METRICS = ("deconflicted_pct", "closest_connected_min_m", "closest_connected_mean_m", "tc_at_resolution_min_s",
               "tc_at_resolution_mean_s", "total_energy_kj", "extra_energy_mean_kj", "nmac_count", "truncated_count",
               "never_detected", "decisions_mean")
RESUME_KEYS = ("run_config", "progress", "learner", "egreedy", "replay", "history", "rng")
EVAL_EXTRA = ("deconflicted_strict_pct", "los_after_resolution_count", "min_sep_after_m")


def scenario_sets(cfg: TrainConfig):
    """(training scenarios, validation scenarios); with pool_scenarios, the training set is the pool.
    Both of ``cfg.generator``'s family (multi: ``cfg.sim.n_intruders`` intruders)."""
    from .pools import family_params, training_pool

    n = max(cfg.pool_scenarios, cfg.train_scenarios)
    k = cfg.sim.n_intruders
    train = training_pool(n, cfg.train_seed, cfg.train_mix, cfg.train_side, cfg.generator, cfg.generator_params, k)
    val = fe3lite.generate(cfg.generator, cfg.val_scenarios, seed=cfg.val_seed,
                           params=family_params(cfg.generator, {"side": cfg.val_side}, cfg.generator_params, k))
    return train, val


def epsilon_at(cfg: TrainConfig, transitions: int) -> float:
    """epsilon after ``transitions`` collected transitions: linear eps_init -> eps_end over
    eps_anneal_transitions, then constant (docs/spec.md §4.5). Computed in float64 from the count, so
    it is exact and O(1) (TorchRL's EGreedyModule.step(n) loops n times in float32)."""
    frac = min(transitions / cfg.eps_anneal_transitions, 1.0)
    return cfg.eps_init + (cfg.eps_end - cfg.eps_init) * frac


def net_spec(cfg: TrainConfig, n_actions: int) -> dict:
    return {"obs_dim": cfg.sim.obs_dim, "n_actions": n_actions, "hidden": list(cfg.hidden),
            "activation": cfg.activation, "dueling": cfg.dueling, "obs_ownship": cfg.sim.obs_ownship}


def _device(cfg: TrainConfig) -> torch.device:
    arch = {"auto": "auto", "cpu": "cpu", "cuda": "cuda"}[cfg.device]
    try:
        rt = fe3lite.runtime.init(arch)
    except RuntimeError as e:
        raise ConfigError(f"TrainConfig.device={cfg.device!r}: {e}") from None
    return rt.device


class Trainer:
    """Holds every piece of one run; ``run()`` trains to the configured number of epochs."""

    def __init__(self, cfg: TrainConfig, out_dir, *, resume: bool = False, progress: bool = True):
        self.cfg, self.out = cfg, Path(out_dir)
        self.progress = progress
        self.device = _device(cfg)
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        torch.manual_seed(cfg.seed)
        self.pool, self.val_set = scenario_sets(cfg)
        self.pool_table = None
        self.train_set = self.pool
        if len(self.pool) > cfg.train_scenarios:       # each epoch flies the next train_scenarios of the pool
            self.pool_table = self.pool.tensor(self.device)
            self.train_set = self.pool.select(np.arange(cfg.train_scenarios))
        from fe3lite.ipc import make_simulator

        sim = make_simulator(cfg.envs, cfg.sim, device=self.device, remote=cfg.remote)
        self.env = Fe3liteEnv(sim, self.train_set, schedule="epoch", validate_actions=False)
        self.n_actions = sim.n_actions
        self.qnet = build_qnet(cfg.sim.obs_dim, self.n_actions, cfg.hidden, cfg.activation,
                               cfg.dueling).to(self.device)
        self.actor = make_actor(self.qnet, self.env.action_spec_unbatched)
        self.egreedy = make_egreedy(self.env.action_spec_unbatched, eps_init=cfg.eps_init, eps_end=cfg.eps_end,
                                    annealing_num_steps=cfg.eps_anneal_transitions, device=self.device)
        stages = [self.actor, self.egreedy] + ([shield_module(sim, self.shield_config())] if cfg.shield else [])
        self.collector = Collector(self.env, TensorDictSequential(*stages),
                                   frames_per_batch=cfg.envs, total_frames=-1, auto_register_policy_transforms=False)
        self.replay = ReplayBuffer(storage=LazyTensorStorage(cfg.replay_size, device=self.device),
                                   batch_size=cfg.batch_size)
        kw = dict(lr=cfg.lr, gamma=cfg.gamma, soft_update_zeta=cfg.soft_update_zeta, batch_size=cfg.batch_size)
        self.nstep = None
        if cfg.n_step > 1:                   # n-step transitions (rl/nstep.py) go to the replay
            from .nstep import NStepReturns
            self.nstep = NStepReturns(cfg.n_step, cfg.gamma)
        if cfg.learner == "fused":
            self.learner = FusedLearner(self.qnet, self.replay, n_step=cfg.n_step, **kw)
        else:
            self.learner = TorchRLLearner(self.actor, self.replay, **kw)
        self.demo_info = {}
        if cfg.demo_scenarios:
            from .pools import exhaustive_demos

            t0 = time.perf_counter()
            demos = exhaustive_demos(self.pool.select(np.arange(cfg.demo_scenarios)), cfg.sim, self.device)
            self.learner.set_demos(demos, fraction=cfg.demo_fraction, margin=cfg.demo_margin,
                                   weight=cfg.demo_weight)
            self.demo_info = {"transitions": int(demos["obs"].shape[0]), "wall_s": time.perf_counter() - t0}
        self.val_sim = make_simulator(cfg.val_scenarios, cfg.sim, device=self.device, remote=cfg.remote)
        self.history = []
        self.best = None
        self.epoch = 0
        self.transitions = 0
        self.updates = 0
        if resume:
            self._load(self.out / "checkpoints" / "last.pt")
        else:
            if (self.out / "checkpoints" / "last.pt").exists():
                raise FileExistsError(f"{self.out} already holds a run; use --resume to continue it or pick "
                                      "another --name")
            self.out.mkdir(parents=True, exist_ok=True)
            write_json(self.out / "config.json", cfg.to_dict())
        from torch.utils.tensorboard import SummaryWriter
        self.tb = SummaryWriter(str(self.out / "tb"), purge_step=self.epoch + 1 if resume else None)
        # the same scalars against environment steps (collected transitions): run "tb/by_env_step"
        self.tb_steps = SummaryWriter(str(self.out / "tb" / "by_env_step"))

    # ------------------------------------------------------------------ one epoch -
    def collect_epoch(self):
        cfg, env = self.cfg, self.env
        if self.pool_table is not None:
            start = (self.epoch * cfg.train_scenarios) % len(self.pool)
            idx = torch.arange(start, start + cfg.train_scenarios, device=self.device) % len(self.pool)
            env.table.copy_(self.pool_table[idx])
        order = None
        if cfg.shuffle:
            order = torch.randperm(env.n_scenarios, device=self.device)
        env.start_epoch(order)
        self.collector.reset()
        snaps = []
        p_snap = cfg.dagger_states / (cfg.train_scenarios * 170.0)    # ~170 decisions per episode
        steps = 0
        t_env = t_learn = 0.0
        self.epoch_return = torch.zeros(env.n_scenarios, device=self.device)   # undiscounted, per episode
        t0 = time.perf_counter()
        for data in self.collector:
            t1 = time.perf_counter()
            data = data.reshape(-1)
            valid = data["next", "valid"]
            # the step's one host read: the number of real transitions and whether the epoch is over
            n, finished = divmod(int(valid.sum() * 2 + env.epoch_done()), 2)
            if n:
                # keep what the update reads (and the scenario index); drop the actor's Q-value outputs.
                # Rows picked by index (n known): a boolean-mask index would sync once per key
                rows = torch.nonzero_static(valid, size=n).squeeze(1)
                batch = data.select(*REPLAY_KEYS)[rows]
                self.epoch_return.index_add_(0, batch["scenario"].reshape(-1).clamp(min=0),
                                             batch["next", "reward"].reshape(-1).to(self.epoch_return.dtype))
                if self.nstep is None:
                    self.replay.extend(batch)
                self.transitions += n
                self.egreedy.eps.fill_(epsilon_at(cfg, self.transitions))
            if self.nstep is not None:      # every step, idle rows included, keeps each row's window in order
                ready = self.nstep.push(data, REPLAY_KEYS)
                if ready is not None:
                    self.replay.extend(ready)
            if len(self.replay) >= cfg.warmup_transitions and cfg.updates_per_step:
                self.learner.update(cfg.updates_per_step)
                self.updates += cfg.updates_per_step
            self.learner.soft_update()
            if cfg.dagger_states:           # states to label with the expert after the epoch
                pick = env.sim.connected & (torch.rand(env.sim.batch_size, device=self.device) < p_snap)
                snaps.append((env.sim.state[pick].clone(), env.sim.flags[pick].clone(), env.sim.obs[pick].clone()))
            steps += 1
            t2 = time.perf_counter()
            t_env += t1 - t0
            t_learn += t2 - t1
            if finished:
                break
            t0 = time.perf_counter()
        if snaps:
            self._label(snaps)
        return steps, t_env, t_learn

    def _label(self, snaps):
        """DAgger: the exhaustive search's best constant offset from each snapshot state."""
        from baselines.exhaustive import Exhaustive

        t0 = time.perf_counter()
        state, flags, obs = (torch.cat(x)[:self.cfg.dagger_states] for x in zip(*snaps))
        n = state.shape[0]
        if n:
            sim = fe3lite.Simulator(n, self.cfg.sim, device=self.device)
            sim.state.copy_(state)
            sim.flags.copy_(flags)
            sim.obs.copy_(obs)
            action = Exhaustive().search(sim, torch.arange(n, device=self.device)).action
            self.learner.add_labels(obs, action, fraction=self.cfg.label_fraction)
        self.demo_info["labels"] = self.demo_info.get("labels", 0) + n
        self.demo_info["label_s"] = self.demo_info.get("label_s", 0.0) + time.perf_counter() - t0

    def greedy(self):
        """The policy validation flies: greedy, through the shield with ``cfg.shield``."""
        return ShieldedPolicy(self.qnet, shield=self.shield_config()) if self.cfg.shield else GreedyPolicy(self.qnet)

    def shield_config(self):
        from baselines.shield import ShieldConfig

        return ShieldConfig(horizon_s=self.cfg.shield_horizon_s)

    def validate(self, policy=None, on_event=None):
        policy = policy or self.greedy()
        return rollout.run(self.val_sim, self.val_set, policy, flyout=self.cfg.validate_with_flyout,
                           on_event=on_event)

    def run(self, on_epoch=None):
        """Train to ``cfg.epochs``; ``on_epoch(trainer, row)`` is called after each epoch's metrics
        and checkpoint are written (a sweep reports from it)."""
        cfg = self.cfg
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.epochs, initial=self.epoch, desc=cfg.run_name, disable=not self.progress,
                   dynamic_ncols=True)
        if cfg.pretrain_updates and self.epoch == 0 and self.updates == 0:
            t0 = time.perf_counter()
            self.learner.pretrain(cfg.pretrain_updates)
            self.updates += cfg.pretrain_updates
            self.demo_info["pretrain_s"] = time.perf_counter() - t0
        while self.epoch < cfg.epochs:
            t0 = time.perf_counter()
            steps, t_env, t_learn = self.collect_epoch()
            train_m = metrics.set_metrics(outcome_arrays(self.env.epoch_results()))
            t1 = time.perf_counter()
            val_m = metrics.set_metrics(self.validate())
            t2 = time.perf_counter()
            self.epoch += 1
            row = {"epoch": self.epoch}
            row.update({f"train/{k}": train_m[k] for k in SET_METRICS})
            row.update({f"eval/{k}": val_m[k] for k in SET_METRICS + EVAL_EXTRA if k in val_m})
            row.update({f"losses/{k}": v for k, v in self.learner.take_stats().items()})
            connected = torch.as_tensor(outcome_arrays(self.env.epoch_results())["phase"] != Phase.NO_CONFLICT)
            row["train/episodic_return_mean"] = float(self.epoch_return.cpu()[connected].mean()) if connected.any() \
                else float("nan")
            row.update({
                "train/epsilon": float(self.egreedy.eps), "train/transitions": self.transitions,
                "train/updates": self.updates, "train/time_steps": steps,
                "time/epoch_s": t2 - t0, "time/collect_s": t_env, "time/learn_s": t_learn, "time/validate_s": t2 - t1,
                "time/sps": (train_m["decisions_mean"] * train_m["connected"]) / max(t1 - t0, 1e-9),
                "time/updates_per_s": (steps * cfg.updates_per_step) / max(t_learn, 1e-9),
            })
            self.history.append(row)
            self._keep_best(val_m)
            for k, v in row.items():
                if k != "epoch" and isinstance(v, (int, float)) and math.isfinite(v):
                    self.tb.add_scalar(k, v, self.epoch)
                    self.tb_steps.add_scalar(k, v, self.transitions)
            self.tb.flush()
            self.tb_steps.flush()
            self._write_metrics()
            self._save()
            bar.update(1)
            bar.set_postfix(val=f"{val_m['deconflicted_pct']:.0f}%", train=f"{train_m['deconflicted_pct']:.0f}%",
                            eps=f"{float(self.egreedy.eps):.2f}")
            if on_epoch is not None:
                on_epoch(self, row)
        bar.close()
        final = self.finish()
        self._hparams(final)
        self.tb.close()
        self.tb_steps.close()
        return final

    def _hparams(self, final):
        """TensorBoard's HPARAMS tab: the run's scalar config fields next to its final metrics."""
        flat = {}
        for k, v in self.cfg.to_dict().items():
            if isinstance(v, dict):
                for k2, v2 in v.items():
                    if isinstance(v2, dict):
                        flat.update({f"sim.{k2}.{k3}": v3 for k3, v3 in v2.items()})
                    else:
                        flat[f"sim.{k2}"] = v2
            else:
                flat[k] = v
        hp = {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in flat.items()}
        res = {f"final/{k}": float(v) for k, v in final.items()
               if is_finite_number(v)}
        self.tb.add_hparams(hp, res, run_name="hparams")

    def finish(self):
        """Final validation (with fly-out), figures and final.json."""
        from . import plots

        logger = None
        if self.cfg.log_tracks:
            from fe3lite import tracklog

            logger = tracklog.TrackLogger(
                self.out / "val_tracks.mcap", scenarios=self.val_set,
                metadata={"run": self.cfg.run_name, "epoch": self.epoch, "seed": self.cfg.seed,
                          "config": self.cfg.to_dict(), "versions": fe3lite.runtime.versions()})
        try:
            val = self.validate(on_event=logger)
        finally:
            if logger is not None:
                logger.close()
        final = metrics.set_metrics(val)
        final["epochs"] = self.epoch
        if self.demo_info:
            final["demonstrations"] = self.demo_info
        # epochs (DAgger labelling included) + demonstrations + pretraining
        final["train_wall_s"] = (sum(r["time/epoch_s"] for r in self.history) + self.demo_info.get("wall_s", 0.0)
                                 + self.demo_info.get("pretrain_s", 0.0))
        if self.best is not None:
            final["best_epoch"] = self.best["epoch"]
            final["best"] = {k: v for k, v in self.history[self.best["epoch"] - 1].items() if k.startswith("eval/")}
        write_json(self.out / "final.json", final)     # NaN/inf as null (json_safe)
        tracks = first_scenario_tracks(self.val_set, self.cfg, self.greedy(), self.device)
        np.savez(self.out / "tracks_val0.npz", **tracks)
        plots.training_figures(self.history, self.out / "figures", self.cfg.sim.nmac_radius_m)
        plots.track_figure(tracks, self.out / "figures" / "fig9_tracks.png",
                           title=f"validation scenario 0, epoch {self.epoch}")
        return final

    # ------------------------------------------------------------------ files ----
    def _keep_best(self, val_m):
        """checkpoints/best.pt: the epoch with the best validation (strict success, then least dE_t)."""
        key = (val_m.get("deconflicted_strict_pct", val_m["deconflicted_pct"]), -val_m["extra_energy_mean_kj"])
        if self.best is None or key > self.best["key"]:
            self.best = {"key": key, "epoch": self.epoch}

    def _write_metrics(self):
        keys = list(self.history[0].keys())
        for r in self.history:
            keys += [k for k in r if k not in keys]
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=keys)
        w.writeheader()
        w.writerows(self.history)
        write_text(self.out / "metrics.csv", buf.getvalue())
        write_text(self.out / "metrics.jsonl", "".join(json.dumps(json_safe(r)) + "\n" for r in self.history))

    def _save(self):
        ck = {
            "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
            "net": net_spec(self.cfg, self.n_actions), "qnet": self.qnet.state_dict(),
            "run_config": self.cfg.to_dict(), "progress": {"epoch": self.epoch, "transitions": self.transitions,
                                                           "updates": self.updates},
        }
        atomic_torch_save(ck, self.out / "checkpoints" / f"epoch_{self.epoch:03d}.pt")
        if self.best is not None and self.best["epoch"] == self.epoch:    # this epoch is the new best
            atomic_torch_save({**ck, "progress": {**ck["progress"], "best": True}},
                              self.out / "checkpoints" / "best.pt")
        if self.nstep is not None:
            ck["nstep"] = self.nstep.state_dict()
        ck.update({
            "best": self.best,
            "learner": self.learner.state_dict(), "egreedy": self.egreedy.state_dict(),
            "replay": self.replay.state_dict(), "history": self.history,
            "rng": {"torch": torch.get_rng_state(),
                    "cuda": torch.cuda.get_rng_state_all() if self.device.type == "cuda" else []},
        })
        atomic_torch_save(ck, self.out / "checkpoints" / "last.pt")

    def _load(self, path):
        # read on the CPU: the RNG states must stay CPU ByteTensors; the rest is moved where it is used
        ck = read_checkpoint(path, map_location="cpu")
        missing = [k for k in RESUME_KEYS if k not in ck]
        if missing:
            raise CheckpointError(f"{path}: cannot resume from it: it lacks {missing} (only last.pt, written "
                                  "every epoch, holds the learner, replay and RNG state)")
        saved = TrainConfig.from_dict(ck["run_config"])
        if saved.to_dict() != {**self.cfg.to_dict(), "epochs": saved.epochs}:
            diff = sorted(k for k, v in self.cfg.to_dict().items() if ck["run_config"].get(k) != v and k != "epochs")
            raise ConfigError(f"--resume: the config differs from the run's saved config in {diff}")
        self.qnet.load_state_dict(ck["qnet"])
        self.learner.load_state_dict(ck["learner"])
        self.egreedy.load_state_dict(ck["egreedy"])
        self.replay.load_state_dict(_to_device(ck["replay"], self.device))
        if self.nstep is not None:
            self.nstep.load_state_dict(_to_device(ck["nstep"], self.device))
        if isinstance(self.learner, FusedLearner):
            self.learner._views = None
        self.history = list(ck["history"])
        self.best = ck.get("best")
        if self.best is not None:
            self.best = {"key": tuple(self.best["key"]), "epoch": self.best["epoch"]}
        p = ck["progress"]
        self.epoch, self.transitions, self.updates = p["epoch"], p["transitions"], p["updates"]
        torch.set_rng_state(ck["rng"]["torch"].cpu())
        if ck["rng"]["cuda"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all([s.cpu() for s in ck["rng"]["cuda"]])


def _to_device(obj, device):
    """obj (nested dicts, lists and tuples of tensors) with every tensor on device."""
    if isinstance(obj, torch.Tensor):
        return obj.to(device)
    if isinstance(obj, dict):
        out = copy.copy(obj)            # keeps a state dict's _metadata (TensorDict's batch size)
        for k, v in obj.items():
            out[k] = _to_device(v, device)
        return out
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_device(v, device) for v in obj)
    return obj


def first_scenario_tracks(val_set, cfg, policy, device) -> dict:
    """Tracks of validation scenario 0 under the policy (for the Fig 9 equivalent): the samples
    the MCAP track logger writes (``fe3lite.tracklog.TrackRecorder``), approach included."""
    from fe3lite import tracklog

    sim = fe3lite.Simulator(1, cfg.sim, device=device)
    first = val_set.select([0])
    with tracklog.TrackLogger(None, scenarios=first) as log:
        rollout.run(sim, first, policy, flyout=True, on_event=log)
    return log.recorder.tracks(0)


def train(cfg: TrainConfig, out_dir=None, *, resume=False, progress=True, on_epoch=None) -> dict:
    out_dir = Path(out_dir) if out_dir is not None else Path("runs") / cfg.run_name
    return Trainer(cfg, out_dir, resume=resume, progress=progress).run(on_epoch=on_epoch)
