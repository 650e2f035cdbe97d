"""Reward audit: does each named reward rank the safe, cheap manoeuvre first?

    uv run python experiments/reward_audit.py                       # all rewards, paper validation
    uv run python experiments/reward_audit.py --count 8 --policies hold +45 exhaustive --out /tmp/audit

For every named reward (``fe3lite.config.REWARDS``) the same ladder of fixed policies flies
the validation scenarios (``fe3lite.evalsets.paper_validation``): hold the route, constant
course offsets of +-5, +-15 and +-45 deg held until the episode ends, MVP, the exhaustive
search and the optimal single turn (``baselines.optimal``). Each policy's return is the
discounted sum of the simulator's rewards over its episode, with the discount gamma per
second of flight (``gamma ** decision_dt_s`` per decision step, so the optimal resolver's
0.1 s steps are discounted like the agent's 1 s steps), averaged over the scenarios.

A reward is *flagged* when its highest-return policy is not safe and cheap: strict
deconfliction below 100 % on the set, or mean dE_t more than ``--cheap-tolerance`` (10 %)
above the cheapest fully safe policy's. The per-scenario column counts the scenarios on which
the highest-return policy is deconflicted and within the tolerance of that scenario's
cheapest deconflicting policy.

Writes (atomically) ``reward_audit.md`` and ``reward_audit.json`` to ``--out``
(docs/results by default).
"""

import argparse
import json
import math
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import baselines  # noqa: E402
from baselines import evaluate  # noqa: E402
from fe3lite import atomic, evalsets, rollout, runtime  # noqa: E402
from fe3lite.sim import Simulator  # noqa: E402
from fe3lite.config import REWARDS, RewardConfig  # noqa: E402

__all__ = ["audit_reward", "markdown", "thin_margin"]

GAMMAS = {"paper": 0.99, "paper-km": 0.99, "energy": 0.99}   # the gamma each reward is trained with
POLICIES = ("hold", "+5", "-5", "+15", "-15", "+45", "-45", "mvp", "exhaustive", "optimal")


class ConstantOffset:
    """Hold a course offset (deg, route frame: + to the right of the route, away from an
    intruder from the right) from the connection to the end of the episode."""

    def __init__(self, offset_deg: float):
        self.offset_deg = offset_deg
        self.name = f"{offset_deg:+g}"

    def __call__(self, sim):
        k = sim.config.center_action + round(self.offset_deg / sim.config.offset_step_deg)
        return torch.full((sim.batch_size,), k, dtype=torch.int64, device=sim.device)


def make_policy(name: str):
    if name == "hold":
        return baselines.make("none")
    if name in ("mvp", "exhaustive", "optimal"):
        return baselines.make(name)
    try:
        return ConstantOffset(float(name))
    except ValueError:
        raise ValueError(f"policy {name!r} is unknown; available: hold, an offset like +15, mvp, exhaustive, "
                         "optimal") from None


class DiscountedReturn:
    """rollout hook: per row, sum over its connected steps of gamma^(t / 1 s) * reward."""

    def __init__(self, gamma: float):
        self.gamma = gamma
        self.returns = []

    def __call__(self, kind, sim, rows):
        if kind == "reset":
            self._ret = torch.zeros(sim.batch_size, dtype=torch.float64, device=sim.device)
            self._disc = torch.ones_like(self._ret)
            self._alive = sim.connected.clone()
            self._g = self.gamma ** sim.config.decision_dt_s
        elif kind == "step":
            self._ret += torch.where(self._alive, self._disc * sim.reward.double(), 0.0)
            self._disc *= self._g
            self._alive = sim.connected.clone()
        elif kind == "end":
            self.returns.append(self._ret[:rows].cpu().numpy())


def audit_reward(reward_name, policies, count, gamma, cheap_tolerance, device=None) -> dict:
    """Fly every policy on the validation set with the named reward; rank them by return."""
    cfg = evalsets.paper_validation(count).sim_config.replace(reward=RewardConfig.named(reward_name))
    es = evalsets.paper_validation(count, cfg)
    rows, per = {}, {}
    for name in policies:
        r = evaluate.run(make_policy(name), es, device=device)
        # the same episodes again without the fly-out, for the returns (a hooked fly-out runs step by step)
        policy = make_policy(name)
        cfg_p = policy.sim_config(es.sim_config) if hasattr(policy, "sim_config") else es.sim_config
        hook = DiscountedReturn(gamma)
        with torch.no_grad():
            rollout.run(Simulator(len(es), cfg_p, device=device), es.scenarios, policy, flyout=False, on_event=hook)
        ret = np.concatenate(hook.returns)
        c = r.conflict
        rows[name] = {"return_mean": float(ret[c].mean()), "deconflicted_pct": 100.0 * float(r.deconflicted[c].mean()),
                      "nmac": int((r.outcomes["nmac"][c] != 0).sum()),
                      "delta_e_mean_j": float(r.delta_e_j[c & r.deconflicted].mean()) if (c & r.deconflicted).any()
                      else math.nan,
                      "delta_e_max_j": float(r.delta_e_j[c & r.deconflicted].max()) if (c & r.deconflicted).any()
                      else math.nan, "wall_s": r.wall_s}
        per[name] = (ret, r.deconflicted & c, r.delta_e_j)
    safe = [n for n, m in rows.items() if m["deconflicted_pct"] == 100.0]
    unsafe = [n for n in rows if n not in safe]
    best_unsafe = max((rows[n]["return_mean"] for n in unsafe), default=math.nan)
    best_safe = max((rows[n]["return_mean"] for n in safe), default=math.nan)
    cheapest = min((rows[n]["delta_e_mean_j"] for n in safe), default=math.nan)
    best = max(rows, key=lambda n: rows[n]["return_mean"])
    ok = best in safe and rows[best]["delta_e_mean_j"] <= cheapest * (1 + cheap_tolerance)
    # per scenario: is the highest-return policy deconflicted and near that scenario's cheapest?
    names = list(per)
    ret = np.stack([per[n][0] for n in names])
    dec = np.stack([per[n][1] for n in names])
    de = np.stack([np.where(per[n][1], per[n][2], np.inf) for n in names])
    top = ret.argmax(0)
    cols = np.arange(ret.shape[1])
    floor = de.min(0)
    good = dec[top, cols] & (de[top, cols] <= floor * (1 + cheap_tolerance) + 1e-9)
    has = np.isfinite(floor)
    return {"reward": reward_name, "weights": RewardConfig.named(reward_name).__dict__, "gamma": gamma,
            "policies": rows, "best": best, "safe": safe, "cheapest_safe_delta_e_j": cheapest, "flagged": not ok,
            "per_scenario_good_pct": 100.0 * float(good[has].mean()) if has.any() else math.nan,
            "margin_safe_over_unsafe": best_safe - best_unsafe,
            "scenarios": int(has.sum())}


THIN_MARGIN = 0.05      # an unsafe policy within this share of the best return: the reward barely separates them


def thin_margin(a) -> bool:
    """The best safe policy out-returns every unsafe one by less than THIN_MARGIN of its return."""
    best = max(m["return_mean"] for m in a["policies"].values())
    return math.isfinite(a["margin_safe_over_unsafe"]) and a["margin_safe_over_unsafe"] < THIN_MARGIN * abs(best)


def markdown(results, meta) -> str:
    lines = ["# Reward audit", "",
             f"Validation set: `paper_validation` ({meta['count']} scenarios). Return: discounted sum of the "
             "simulator's rewards over the episode (gamma per second of flight), mean over the scenarios. "
             f"A reward is **flagged** when its best fixed policy is not safe (100 % strict deconfliction) and "
             f"cheap (mean ΔE_t within {100 * meta['cheap_tolerance']:.0f} % of the cheapest safe policy), "
             f"and flagged for a thin margin when an unsafe policy returns within {100 * THIN_MARGIN:.0f} % of the "
             "best safe one. "
             "Definitions and derivations: [docs/rewards.md](../rewards.md).", ""]
    for a in results:
        verdict = "**FLAGGED**: its best fixed policy is not the safe, cheap one" if a["flagged"] else "ok"
        if not a["flagged"] and thin_margin(a):
            verdict = ("**FLAGGED (thin margin)**: an unsafe policy returns within "
                       f"{100 * THIN_MARGIN:.0f} % of the best")
        lines += [f"## `{a['reward']}` (gamma {a['gamma']}) — {verdict}", "",
                  f"Best fixed policy: `{a['best']}`. Scenarios on which the highest-return policy deconflicts "
                  f"within {100 * meta['cheap_tolerance']:.0f} % of that scenario's cheapest: "
                  f"{a['per_scenario_good_pct']:.0f} % of {a['scenarios']}. Return margin of the best safe policy "
                  f"over the best unsafe one: {a['margin_safe_over_unsafe']:.4f}.", "",
                  "| policy | return | deconflicted % | NMAC | ΔE_t mean (J) | ΔE_t max (J) |", "|---|---|---|---|---|---|"]
        order = sorted(a["policies"], key=lambda n: -a["policies"][n]["return_mean"])
        for n in order:
            m = a["policies"][n]
            de = "–" if not math.isfinite(m["delta_e_mean_j"]) else f"{m['delta_e_mean_j']:.1f}"
            dx = "–" if not math.isfinite(m["delta_e_max_j"]) else f"{m['delta_e_max_j']:.1f}"
            lines.append(f"| {n} | {m['return_mean']:.4f} | {m['deconflicted_pct']:.0f} | {m['nmac']} | {de} | {dx} |")
        lines.append("")
    lines.append(f"Command: `{meta['command']}`; {meta['wall_s']:.0f} s on {meta['machine']['cpu']} "
                 f"({meta['machine']['cores']} cores, backend {meta['backend']}).")
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rewards", nargs="+", default=list(REWARDS), help=f"named rewards (default: {list(REWARDS)})")
    p.add_argument("--policies", nargs="+", default=list(POLICIES), help=f"fixed policies (default: {POLICIES})")
    p.add_argument("--count", type=int, default=100, help="validation scenarios (default 100)")
    p.add_argument("--gamma", type=float, default=None, help="one discount for every reward (default: each "
                   "reward's training gamma, " + ", ".join(f"{k} {v}" for k, v in GAMMAS.items()) + ")")
    p.add_argument("--cheap-tolerance", type=float, default=0.10, help="relative dE_t tolerance (default 0.10)")
    p.add_argument("--out", default="docs/results", help="output directory (default docs/results)")
    args = p.parse_args(argv)
    for r in args.rewards:
        if r not in REWARDS:
            p.error(f"--rewards: {r!r} is unknown; available: {', '.join(REWARDS)}")
    for n in args.policies:
        try:
            make_policy(n)
        except ValueError as e:
            p.error(f"--policies: {e}")
    if args.gamma is not None and not 0 < args.gamma <= 1:
        p.error(f"--gamma={args.gamma} is invalid: must be in (0, 1]")
    if args.count < 1:
        p.error(f"--count={args.count} is invalid: must be >= 1")
    torch.set_num_threads(1)
    rt = runtime.init()
    t0 = time.perf_counter()
    results = []
    for r in args.rewards:
        gamma = args.gamma if args.gamma is not None else GAMMAS.get(r, 0.99)
        a = audit_reward(r, args.policies, args.count, gamma, args.cheap_tolerance, device=rt.device)
        results.append(a)
        print(f"{r:9s} best={a['best']:11s} flagged={a['flagged']}", file=sys.stderr, flush=True)
    meta = {"count": args.count, "cheap_tolerance": args.cheap_tolerance, "wall_s": time.perf_counter() - t0,
            "machine": runtime.machine(), "backend": rt.backend, "versions": runtime.versions(),
            "command": "experiments/reward_audit.py " + " ".join(sys.argv[1:] if argv is None else argv)}
    md = markdown(results, meta)
    os.makedirs(args.out, exist_ok=True)
    atomic.write_text(os.path.join(args.out, "reward_audit.md"), md)
    clean = json.loads(json.dumps({"meta": meta, "rewards": results}, default=float).replace("NaN", "null"))
    atomic.write_json(os.path.join(args.out, "reward_audit.json"), clean)
    print(md)
    return results


if __name__ == "__main__":
    from fe3lite_cli.main import run_script

    sys.exit(run_script(main, "reward_audit.py"))
