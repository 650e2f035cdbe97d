"""Cost of a Gymnasium step: ``Fe3liteGymEnv`` and ``Fe3liteVectorEnv(N)``, against the bare simulator.

Each step takes random actions; the single env resets when its episode ends (outside the timed
call). The in-run baseline is the bare ``Simulator`` doing the same work at the same batch size
(a step and an auto-reset of ended rows), so the ratio is what the Gymnasium adapter adds: host
copies of the buffers, the infos, the scenario blocks.

    uv run python experiments/bench_gym.py [--steps 2000] [--vector 8,1500]

Prints a table and one JSON line (machine, backend, versions, medians).
"""

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import fe3lite  # noqa: E402, I001  (first: it sets OMP_WAIT_POLICY before torch's OpenMP runtime loads)
import numpy as np  # noqa: E402
import torch  # noqa: E402


def _median_ms(step, n, warmup=20):
    times = []
    for k in range(n + warmup):
        t0 = time.perf_counter()
        step()
        if k >= warmup:
            times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def bench_env(n_envs, steps, seed):
    from rl.gym_env import Fe3liteGymEnv, Fe3liteVectorEnv

    rng = np.random.default_rng(seed)
    if n_envs is None:
        env = Fe3liteGymEnv()
        env.reset(seed=seed)

        def step():
            _obs, _r, term, trunc, _info = env.step(int(rng.integers(0, env.action_space.n)))
            if term or trunc:
                env.reset()
    else:
        env = Fe3liteVectorEnv(n_envs)
        env.reset(seed=seed)
        n_actions = env.single_action_space.n

        def step():
            env.step(rng.integers(0, n_actions, n_envs))
    ms = _median_ms(step, steps)
    env.close()
    return ms


def bench_sim(batch, steps, seed):
    sim = fe3lite.Simulator(batch)
    src = fe3lite.generate("paper", batch, seed=seed).tensor(sim.device)
    sim.reset(src)
    g = torch.Generator(device=sim.device).manual_seed(seed)
    actions = [torch.randint(0, sim.n_actions, (batch,), generator=g, device=sim.device) for _ in range(16)]
    k = iter(range(10 ** 12))

    def step():
        sim.step(actions[next(k) % 16], check=False)
        sim.auto_reset(src, check=False)
    return _median_ms(step, steps)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=2000, help="timed steps of the single env (vector envs: a quarter)")
    ap.add_argument("--vector", default="8,1500", help="comma-separated sizes of Fe3liteVectorEnv")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    from fe3lite import cli

    cli.at_least(ap, steps=(args.steps, 1), seed=(args.seed, 0))
    sizes = cli.int_list(ap, args.vector, "--vector")
    rt = fe3lite.runtime.init("cpu")
    torch.set_num_threads(1)
    rows = []
    for n in [None, *sizes]:
        steps = args.steps if n is None else max(1, args.steps // 4)
        b = 1 if n is None else n
        env_ms, sim_ms = bench_env(n, steps, args.seed), bench_sim(b, steps, args.seed)
        rows.append({"env": "Fe3liteGymEnv" if n is None else f"Fe3liteVectorEnv({n})", "batch": b, "steps": steps,
                     "ms_per_step_median": env_ms, "sim_ms_per_step_median": sim_ms,
                     "ratio_env_over_sim": env_ms / sim_ms})
    print(f"Gymnasium adapter, {rt.backend} backend ({rt.cpu_threads} CPU threads), random actions; "
          "'bare simulator' is Simulator.step + auto_reset at the same batch size")
    print(f"| {'env':<22} | {'ms per step, median':>19} | {'bare simulator, ms':>18} | {'x bare':>6} |")
    print(f"|{'-' * 24}|{'-' * 21}|{'-' * 20}|{'-' * 8}|")
    for r in rows:
        print(f"| {r['env']:<22} | {r['ms_per_step_median']:>19.3f} | {r['sim_ms_per_step_median']:>18.3f} | "
              f"{r['ratio_env_over_sim']:>6.1f} |")
    print(json.dumps({"bench": "gym_steps", "machine": fe3lite.runtime.machine(), "backend": rt.backend,
                      "cpu_threads": rt.cpu_threads, "versions": fe3lite.runtime.versions(),
                      "settings": {"steps": args.steps, "seed": args.seed, "torch_threads": torch.get_num_threads()},
                      "results": rows}))


if __name__ == "__main__":
    from fe3lite_cli.main import run_script

    sys.exit(run_script(main, "bench_gym.py"))
