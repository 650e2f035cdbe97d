"""Benchmark the learner and the collector.

    uv run python experiments/bench_train.py [--updates 300] [--repeats 7] [--envs 4096]

Measures, in one run on the active backend:
- the Double DQN update (10 -> 64x3 -> 91 MLP, batch 256, sampled from a 300k replay buffer
  on the training device): plain TorchRL (DQNLoss + Adam + rb.sample) vs the fused learner;
- env frames/s through a TorchRL Collector over the fe3lite env with a random policy.

Prints a table and one JSON line (machine, backend, versions, medians, ratio). The machine is
shared and noisy: medians of several repeats are quoted.
"""

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--updates", type=int, default=300, help="updates per timed repeat")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--envs", type=int, default=4096, help="parallel scenarios for the collector")
    ap.add_argument("--collector-steps", type=int, default=20, help="batched env steps per collector repeat")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda", "auto"))
    args = ap.parse_args(argv)
    from fe3lite import cli

    cli.at_least(ap, updates=(args.updates, 1), repeats=(args.repeats, 1), envs=(args.envs, 1),
                 collector_steps=(args.collector_steps, 1), threads=(args.threads, 1))

    import torch
    from tensordict import TensorDict
    from torchrl.collectors import Collector
    from torchrl.data import Categorical, LazyTensorStorage, ReplayBuffer

    import fe3lite
    from rl.env import Fe3liteEnv
    from rl.learner import FusedLearner, TorchRLLearner, make_actor
    from rl.policy import build_qnet

    torch.set_num_threads(args.threads)
    rt = fe3lite.runtime.init(args.device)
    dev = rt.device
    n = 300_000
    g = torch.Generator().manual_seed(0)
    term = torch.rand(n, 1, generator=g) < 0.02
    data = TensorDict({
        "observation": torch.rand(n, 10, generator=g) * 2 - 1, "action": torch.randint(0, 91, (n,), generator=g),
        "next": TensorDict({"observation": torch.rand(n, 10, generator=g) * 2 - 1,
                            "reward": torch.randn(n, 1, generator=g) * 0.01, "terminated": term, "done": term,
                            "truncated": torch.zeros(n, 1, dtype=torch.bool)}, [n]),
    }, [n]).to(dev)
    rb = ReplayBuffer(storage=LazyTensorStorage(n, device=dev), batch_size=256)
    rb.extend(data)
    kw = dict(lr=1e-5, gamma=0.99, soft_update_zeta=0.99, batch_size=256)
    learners = {
        "torchrl": TorchRLLearner(make_actor(build_qnet().to(dev), Categorical(91, device=dev)), rb, **kw),
        "fused": FusedLearner(build_qnet().to(dev), rb, **kw),
    }
    times = {k: [] for k in learners}
    for lr_ in learners.values():
        lr_.update(20)   # warm-up
    for _ in range(args.repeats):   # interleaved, so both see the same machine load
        for name, lr_ in learners.items():
            if dev.type == "cuda":
                torch.cuda.synchronize()
            t = time.perf_counter()
            lr_.update(args.updates)
            lr_.soft_update()
            lr_.take_stats()            # one sync per repeat, as in training (per epoch)
            if dev.type == "cuda":
                torch.cuda.synchronize()
            times[name].append((time.perf_counter() - t) / args.updates)
    med = {k: statistics.median(v) for k, v in times.items()}

    sim = fe3lite.Simulator(args.envs, device=dev)
    env = Fe3liteEnv(sim, fe3lite.generate("paper", 10_000, seed=11, params={"side": "both"}), schedule="cycle",
                     validate_actions=False)
    coll = Collector(env, None, frames_per_batch=args.envs * args.collector_steps, total_frames=-1,
                     auto_register_policy_transforms=False)
    it = iter(coll)
    next(it)
    fps = []
    for _ in range(max(3, args.repeats // 2)):
        t = time.perf_counter()
        batch = next(it)
        fps.append(batch.numel() / (time.perf_counter() - t))
    fps_med = statistics.median(fps)

    print(f"{'what':<34}{'median':>14}")
    print(f"{'TorchRL update (ms)':<34}{med['torchrl'] * 1e3:>14.3f}")
    print(f"{'fused update (ms)':<34}{med['fused'] * 1e3:>14.3f}")
    print(f"{'speed-up fused / TorchRL':<34}{med['torchrl'] / med['fused']:>14.2f}")
    print(f"{'collector frames/s, B=' + str(args.envs):<34}{fps_med:>14.0f}")
    print(json.dumps({
        "bench": "train", "machine": fe3lite.runtime.machine(), "backend": rt.backend, "taichi_arch": rt.taichi_arch,
        "versions": fe3lite.runtime.versions(), "torch_threads": args.threads,
        "update_ms": {k: v * 1e3 for k, v in med.items()}, "updates_per_s": {k: 1 / v for k, v in med.items()},
        "speedup_fused_vs_torchrl": med["torchrl"] / med["fused"],
        "collector_frames_per_s": fps_med, "collector_envs": args.envs, "repeats": args.repeats,
    }))


if __name__ == "__main__":
    from fe3lite_cli.main import run_script

    sys.exit(run_script(main, "bench_train.py"))
