"""Resolver comparison: every resolver on every evaluation set, same scenarios, same metrics.

    uv run python experiments/compare.py                     # none, mvp, exhaustive, optimal; all sets
    uv run python experiments/compare.py --ddqn runs/quick-seed0/checkpoints/last.pt \\
        runs/quick-seed1/checkpoints/last.pt runs/quick-seed2/checkpoints/last.pt   # + DDQN, 3 seeds
    uv run python experiments/compare.py --sets paper_validation --count 8 --out /tmp/cmp  # smoke
    uv run python experiments/compare.py --sets test_10k multi_k2 multi_k4 multi_k8 --count 1000 \\
        --ddqn models/default.pt --out runs/compare_multi          # K = 1, 2, 4, 8 intruders

Sets are ``fe3lite.evalsets``: by default the pairwise ones; ``--sets test_10k multi_k2 multi_k4
multi_k8`` compares at K = 1, 2, 4 and 8 intruders per scenario (a pairwise-trained checkpoint
flies them seeing the most urgent intruder's 10 features). ``--count`` overrides every set's
size (the first N scenarios of the same seed). Resolvers are ``baselines.make`` specs, e.g. ``mvp`` or
``mvp:quantise=nearest,head_on_turn=bluesky``; each ``--ddqn`` checkpoint is one training
seed, reported as mean and spread (sample std) over the seeds. The exhaustive search runs
first on each set, as the reference of the energy ratio; the optimal resolver (the best single
turn, ``baselines.optimal``) is the reference of the second ratio.

Writes to ``--out`` (atomically): ``compare.json`` (all metrics, per-seed values, settings,
machine, versions, wall times), ``compare.md`` (one table per set), ``summary.md`` (one table
over all sets: success, NMAC and energy of every resolver, K the intruders per scenario),
``success_energy.png`` (success and dE_t per resolver and set), ``energy_vs_heading.png`` (success and dE_t against
the relative heading), ``outcomes_<set>.npz`` (per-scenario outcomes of every run).
"""

import argparse
import dataclasses
import json
import math
import os
import sys
import time
import warnings

import numpy as np
import torch

import baselines
from baselines import evaluate
from fe3lite import atomic, cli, evalsets, rollout, runtime
from fe3lite.config import ConfigError

DEFAULT_RESOLVERS = ("none", "mvp", "exhaustive", "optimal", "shield")

# (metric key, column header, format) of the Markdown tables
COLUMNS = (
    ("deconflicted_pct", "deconflicted %", "{:.1f}"),
    ("nmac_count", "NMAC", "{:.0f}"),
    ("los_after_count", "LoS after", "{:.0f}"),
    ("truncated_count", "trunc.", "{:.0f}"),
    ("closest_min_m", "closest min (m)", "{:.1f}"),
    ("closest_mean_m", "closest mean (m)", "{:.1f}"),
    ("tc_before_resolution_min_s", "t_c before res. min (s)", "{:.1f}"),
    ("tc_before_resolution_mean_s", "t_c before res. mean (s)", "{:.1f}"),
    ("late_resolution_count", "late (t_c < 60 s)", "{:.0f}"),
    ("delta_e_mean_kj", "ΔE_t mean (kJ)", "{:.3f}"),
    ("delta_e_p95_kj", "ΔE_t p95 (kJ)", "{:.3f}"),
    ("delta_e_ratio_to_exhaustive", "ΔE_t / exhaustive", "{:.3f}"),
    ("delta_e_ratio_to_optimal", "ΔE_t / optimal", "{:.3f}"),
    ("path_extension_mean_m", "path ext. (m)", "{:.1f}"),
    ("decisions_mean", "decisions", "{:.1f}"),
    ("wall_s", "wall (s)", "{:.1f}"),
)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sets", nargs="+", default=list(evalsets.NAMES), metavar="SET",
                   help=f"evaluation sets (default: the pairwise ones, {', '.join(evalsets.NAMES)}; "
                        f"multi-intruder: {', '.join(evalsets.MULTI_NAMES)})")
    p.add_argument("--baselines-from", default=None, metavar="DIR",
                   help="reuse the resolvers of an earlier compare.py output (its compare.json and outcomes_*.npz, "
                        "same sets and counts): their rows are copied and they are the energy references; "
                        "without --resolvers, the default resolvers it holds are not run again (those given "
                        "with --resolvers are)")
    p.add_argument("--resolvers", nargs="*", default=None, metavar="SPEC",
                   help=f"resolver specs (default: {' '.join(DEFAULT_RESOLVERS)}), e.g. mvp:margin=1.1")
    p.add_argument("--ddqn", nargs="+", default=[], metavar="PATH", help="DDQN checkpoints, one per training seed")
    p.add_argument("--ddqn-spec", default="ddqn", metavar="SPEC",
                   help="how the checkpoints fly (default ddqn; e.g. ddqn:shield=on for the geometric shield)")
    p.add_argument("--count", type=int, default=None, help="override every set's size (first N scenarios)")
    p.add_argument("--batch-size", type=int, default=10_000, help="simulator rows per rollout chunk")
    p.add_argument("--out", default="runs/compare", help="output directory (default runs/compare)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    args = p.parse_args(argv)
    args.resolvers_given = args.resolvers is not None
    if args.resolvers is None:
        args.resolvers = list(DEFAULT_RESOLVERS)
    for s in args.sets:
        if s not in evalsets.SETS:
            p.error(f"--sets: {s!r} is unknown; available: {', '.join(evalsets.SETS)}")
    for spec in args.resolvers:
        try:
            name, _ = baselines.parse_spec(spec)
            if name != "ddqn":
                baselines.make(spec)            # settings checked now, not after the first set ran
        except ValueError as e:                 # ConfigError included
            p.error(f"--resolvers: {e}")
        if name == "ddqn":
            p.error("--resolvers: give DDQN checkpoints with --ddqn PATH [PATH ...]")
    if len(set(args.resolvers)) != len(args.resolvers):
        p.error(f"--resolvers: each spec at most once, got {args.resolvers}")
    for path in args.ddqn:
        if not os.path.isfile(path):
            p.error(f"--ddqn: {path}: no such checkpoint file")
    try:
        name, settings = baselines.parse_spec(args.ddqn_spec)
        if name != "ddqn":
            p.error(f"--ddqn-spec: {args.ddqn_spec!r} is not a ddqn spec (ddqn[:shield=on,...])")
        baselines.ddqn_settings(settings)
    except ValueError as e:
        p.error(f"--ddqn-spec: {e}")
    if args.count is not None and args.count < 1:
        p.error(f"--count={args.count} is invalid: must be >= 1")
    if args.batch_size < 1:
        p.error(f"--batch-size={args.batch_size} is invalid: must be >= 1")
    if args.threads < 1:
        p.error(f"--threads={args.threads} is invalid: must be >= 1")
    if args.baselines_from is not None:
        try:
            _read_baselines_file(args.baselines_from)
        except ValueError as e:
            p.error(str(e))
    try:
        cli.output_dir(args.out, "--out")
    except cli.OutputError as e:
        p.error(str(e))
    return args


def _log(msg):
    print(msg, file=sys.stderr, flush=True)


def _clean(x):
    """JSON-able copy: NaN/inf -> None, NumPy scalars -> Python."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def _fmt(v, fmt):
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)


def _cell(label, m, key, fmt):
    """A table cell: the value, or for DDQN 'mean ± std' over the seeds (the mean alone for one)."""
    if label != "ddqn":
        return _fmt(m[key], fmt)
    cell = _fmt(m[key]["mean"], fmt)
    if cell != "–" and len(m[key]["values"]) > 1:
        cell += " ± " + _fmt(m[key]["std"], fmt)
    return cell


def _label(label, block):
    """A table row's resolver name; the DDQN row says over how many seeds."""
    seeds = len(block["ddqn_seeds"])
    return label if label != "ddqn" else f"ddqn ({seeds} seed{'s' * (seeds != 1)})"


def markdown(results: dict) -> str:
    """One table per set; DDQN cells are 'mean ± std' over the seeds."""
    lines = ["# Resolver comparison", ""]
    for set_name, block in results["sets"].items():
        d = block["evalset"]
        lines += [f"## {set_name}: {d['description']} ({d['count']} scenarios, seed {d['seed']}, "
                  f"{_k(d)} intruder{'s' if _k(d) > 1 else ''}, look-ahead {d['lookahead_s']:g} s)", ""]
        lines.append("| resolver | " + " | ".join(h for _, h, _ in COLUMNS) + " |")
        lines.append("|---|" + "---|" * len(COLUMNS))
        for label, m in block["summary"].items():
            cells = [_cell(label, m, key, fmt) for key, _, fmt in COLUMNS]
            lines.append(f"| {_label(label, block)} | " + " | ".join(cells) + " |")
        lines += ["", f"Wall time of the set, all resolvers: {block['wall_s']:.1f} s.", ""]
    lines.append(f"Total wall time: {results['wall_s']:.1f} s on {results['machine']['cpu']} "
                 f"({results['machine']['cores']} cores, backend {results['backend']}).")
    return "\n".join(lines) + "\n"


def _k(evalset_description):
    return evalset_description.get("n_intruders", 1)


# (metric key, column header, format) of the one-table summary over all sets
SUMMARY_COLUMNS = tuple(c for c in COLUMNS if c[0] in ("deconflicted_pct", "nmac_count", "delta_e_mean_kj",
                                                        "delta_e_ratio_to_exhaustive", "delta_e_ratio_to_optimal"))


def summary_markdown(results: dict) -> str:
    """One table over all sets (K = intruders per scenario): success, NMAC count and energy of
    every resolver; DDQN cells are 'mean ± std' over the seeds."""
    lines = ["| set | K | scenarios | resolver | " + " | ".join(h for _, h, _ in SUMMARY_COLUMNS) + " |",
             "|---|---|---|---|" + "---|" * len(SUMMARY_COLUMNS)]
    for set_name, block in results["sets"].items():
        d = block["evalset"]
        for label, m in block["summary"].items():
            cells = [_cell(label, m, key, fmt) for key, _, fmt in SUMMARY_COLUMNS]
            lines.append(f"| {set_name} | {_k(d)} | {d['count']} | {_label(label, block)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _write_text_atomic(path, text):
    atomic.write_text(path, text)


def _save_npz_atomic(path, arrays):
    with atomic.atomic_path(path, suffix=".npz") as tmp:
        np.savez_compressed(tmp, **arrays)


def _savefig_atomic(fig, path):
    with atomic.atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=120, bbox_inches="tight")


def _safe_key(label):
    return "".join(ch if ch.isalnum() else "_" for ch in label)


def plots(results, runs_by_set, out_dir):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    set_names = list(results["sets"])
    labels = list(next(iter(results["sets"].values()))["summary"])
    colors = {label: f"C{i}" for i, label in enumerate(labels)}          # the same colour in every figure
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    width = 0.8 / max(len(labels), 1)
    x = np.arange(len(set_names))
    for j, label in enumerate(labels):
        for ax, key in zip(axes, ("deconflicted_pct", "delta_e_mean_kj")):
            vals, errs = [], []
            for s in set_names:
                m = results["sets"][s]["summary"][label]
                if label == "ddqn":
                    vals.append(m[key]["mean"])
                    errs.append(m[key]["std"])
                else:
                    vals.append(m[key])
                    errs.append(0.0)
            vals = np.array([np.nan if v is None else v for v in vals], dtype=float)
            errs = np.array([0.0 if (e is None or not np.isfinite(e)) else e for e in errs], dtype=float)
            ax.bar(x + (j - (len(labels) - 1) / 2) * width, vals, width, yerr=errs if label == "ddqn" else None,
                   label=label, capsize=3, color=colors[label])
    for ax, title in zip(axes, ("deconflicted (%)", "mean ΔE_t of deconflicted scenarios (kJ)")):
        ax.set_xticks(x)
        ax.set_xticklabels(set_names, rotation=20, ha="right")
        ax.set_title(title)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylim(0, 110)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=len(labels), fontsize=8,
               bbox_to_anchor=(0.5, -0.1))
    _savefig_atomic(fig, os.path.join(out_dir, "success_energy.png"))
    plt.close(fig)

    # dE_t and success against the relative heading, on the largest set
    big = max(set_names, key=lambda s: (results["sets"][s]["evalset"]["count"], s == "test_10k"))
    runs = runs_by_set[big]
    edges = np.arange(20.0, 161.0, 10.0)
    centers = (edges[:-1] + edges[1:]) / 2
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    groups = {label: [] for label in labels}
    for label, r in runs.items():
        groups["ddqn" if label.startswith("ddqn[") else label].append(r)
    for label, rs in groups.items():
        succ, energy = [], []
        for r in rs:
            b = np.clip(np.digitize(r.relative_heading_deg, edges) - 1, 0, len(centers) - 1)
            ok, de = r.deconflicted, r.delta_e_j / 1000.0
            conflict = r.conflict
            s_row, e_row = [], []
            for k in range(len(centers)):
                m = (b == k) & conflict
                s_row.append(100.0 * ok[m].mean() if m.any() else np.nan)
                e_row.append(de[m & ok].mean() if (m & ok).any() else np.nan)
            succ.append(s_row)
            energy.append(e_row)
        with warnings.catch_warnings():          # an empty bin (no success) is NaN, not a warning
            warnings.simplefilter("ignore", RuntimeWarning)
            axes[0].plot(centers, np.nanmean(np.array(succ), 0), marker="o", label=label, color=colors[label])
            axes[1].plot(centers, np.nanmean(np.array(energy), 0), marker="o", label=label, color=colors[label])
    ddqn_note = ", DDQN: mean over seeds" if "ddqn" in groups else ""
    fig.suptitle(f"{big}, in 10 deg bins of relative heading{ddqn_note}")
    axes[0].set_title("deconflicted (%)")
    axes[1].set_title("mean ΔE_t of deconflicted scenarios (kJ)")
    for ax in axes:
        ax.set_xlabel("relative heading (deg)")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    _savefig_atomic(fig, os.path.join(out_dir, "energy_vs_heading.png"))
    plt.close(fig)


def _read_baselines_file(directory) -> dict:
    """compare.json of an earlier comparison's --out folder; ValueError naming what is wrong."""
    path = os.path.join(directory, "compare.json")
    if not os.path.isdir(directory):
        raise ValueError(f"--baselines-from {directory}: not a directory (give an earlier compare.py --out folder)")
    try:
        with open(path) as f:
            old = json.load(f)
    except FileNotFoundError:
        raise ValueError(f"--baselines-from {directory}: no compare.json there (give an earlier compare.py "
                         "--out folder)") from None
    except (OSError, ValueError) as e:
        raise ValueError(f"--baselines-from {path}: not a readable compare.json ({type(e).__name__}: {e})") from None
    if (not isinstance(old, dict) or not isinstance(old.get("sets"), dict)
            or not isinstance(old.get("resolvers"), (dict, list))):
        raise ValueError(f"--baselines-from {path}: not a compare.py result (it needs 'sets' and 'resolvers')")
    return old


def _load_baselines(directory, set_name, es):
    """(summary rows, {spec: Run}) of an earlier comparison on the same set. The Runs carry the
    per-scenario outcomes (enough to be energy references); their end-of-episode path is not
    saved, so they count every fly-out as valid (the exhaustive and optimal searches never pick
    an invalid one)."""
    old = _read_baselines_file(directory)
    if set_name not in old["sets"]:
        raise ConfigError(f"--baselines-from {directory}: set {set_name!r} is not in its "
                         f"compare.json (it holds {sorted(old['sets'])})")
    block = old["sets"][set_name]
    ev = block.get("evalset", {}) if isinstance(block, dict) else {}
    if (ev.get("count"), ev.get("seed")) != (len(es), es.scenarios.seed):
        raise ConfigError(f"--baselines-from {directory}: set {set_name!r} differs: it has "
                         f"count {ev.get('count')}, seed {ev.get('seed')}; this run {len(es)}, {es.scenarios.seed}")
    npz = os.path.join(directory, f"outcomes_{set_name}.npz")
    if not os.path.isfile(npz):
        raise ConfigError(f"--baselines-from {directory}: {os.path.basename(npz)} is missing "
                         "(the per-scenario outcomes a reused row needs)")
    arrays = np.load(npz)
    sc = es.scenarios
    length = np.hypot(sc.column("own_xd") - sc.column("own_x0"), sc.column("own_yd") - sc.column("own_y0"))
    rows, runs = {}, {}
    for spec, row in block["summary"].items():
        if spec == "ddqn":
            continue
        key = _safe_key(spec)
        cols = {k.split("__", 1)[1]: arrays[k] for k in arrays.files if k.startswith(key + "__")}
        nan = np.full(len(es), np.nan)
        runs[spec] = evaluate.Run(spec, set_name, rollout.Outcomes(cols, True), row["wall_s"],
                                  sc.labels["relative_heading_deg"].copy(), length, nan, nan, nan)
        rows[spec] = {k: (math.nan if v is None else v) for k, v in row.items()}
    return rows, runs, old["resolvers"]


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    rt = runtime.init()
    # every checkpoint is read (and refused if it cannot act) before any work starts
    ddqn = [baselines.make(args.ddqn_spec, checkpoint=path, device=rt.device) for path in args.ddqn]
    for res in ddqn:                    # ... and refused if it cannot fly one of the sets
        for set_name in args.sets:
            res.sim_config_for(evalsets.get(set_name, 1).sim_config)
    specs = sorted(args.resolvers, key=lambda s: baselines.parse_spec(s)[0] != "exhaustive")  # reference first
    t_all = time.perf_counter()
    results = {"format": "fe3lite.compare", "version": 1, "backend": rt.backend, "machine": runtime.machine(),
               "versions": runtime.versions(), "command": sys.argv if argv is None else ["compare.py", *argv],
               "resolvers": {}, "sets": {}}
    runs_by_set = {}
    for set_name in args.sets:
        es = evalsets.get(set_name, args.count)
        t_set = time.perf_counter()
        runs = {}
        # each checkpoint flies with the action table it was trained with (CheckpointError if unknown)
        es_ddqn = [dataclasses.replace(es, sim_config=res.sim_config_for(es.sim_config)) for res in ddqn]
        old_rows, loaded = {}, {}
        if args.baselines_from:
            old_rows, loaded, described = _load_baselines(args.baselines_from, set_name, es)
            if args.resolvers_given:      # given resolvers run again; by default the reused ones do not
                loaded = {k: v for k, v in loaded.items() if k not in specs}
            old_rows = {k: v for k, v in old_rows.items() if k in loaded}
            runs.update(loaded)
            results["resolvers"].update({k: described[k] for k in loaded if k in described})
        fresh = [s for s in specs if s not in loaded]
        for spec in fresh:
            res = baselines.make(spec)
            results["resolvers"][spec] = res.describe()
            runs[spec] = evaluate.run(res, es, batch_size=args.batch_size, device=rt.device)
            _log(f"{set_name:17s} {spec:28s} {runs[spec].wall_s:7.1f} s")
        for i, (res, es_i) in enumerate(zip(ddqn, es_ddqn)):
            results["resolvers"][f"ddqn[{i}]"] = {**res.describe(), "n_actions": es_i.sim_config.n_actions,
                                                  "max_offset_deg": es_i.sim_config.max_offset_deg,
                                                  "offset_step_deg": es_i.sim_config.offset_step_deg}
            runs[f"ddqn[{i}]"] = evaluate.run(res, es_i, batch_size=args.batch_size, device=rt.device)
            _log(f"{set_name:17s} {'ddqn[' + str(i) + ']':28s} {runs[f'ddqn[{i}]'].wall_s:7.1f} s")
        wall_set = time.perf_counter() - t_set
        every = [*old_rows, *fresh]
        ref = next((runs[s] for s in every if baselines.parse_spec(s)[0] == "exhaustive"), None)
        opt = next((runs[s] for s in every if baselines.parse_spec(s)[0] == "optimal"), None)
        summary = {spec: evaluate.summarize(runs[spec], ref, opt) for spec in fresh}
        for spec, row in old_rows.items():      # an earlier resolver against an optimal run made now
            if opt is not None and not math.isfinite(row["delta_e_ratio_to_optimal"]):
                row["delta_e_ratio_to_optimal"] = evaluate.summarize(runs[spec], ref, opt)["delta_e_ratio_to_optimal"]
        ordered = {**old_rows, **{s: summary[s] for s in args.resolvers if s in summary}}   # rows in the order asked for
        per_seed = [evaluate.summarize(runs[f"ddqn[{i}]"], ref, opt) for i in range(len(args.ddqn))]
        if per_seed:
            ordered["ddqn"] = evaluate.aggregate(per_seed)
        results["sets"][set_name] = {"evalset": es.describe(), "summary": ordered, "ddqn_seeds": list(args.ddqn),
                                     "ddqn_per_seed": per_seed, "wall_s": wall_set}
        runs_by_set[set_name] = runs
        arrays = {}
        for label, r in runs.items():
            for col, v in r.outcomes.columns.items():
                arrays[f"{_safe_key(label)}__{col}"] = v
        arrays["relative_heading_deg"] = es.scenarios.labels["relative_heading_deg"]
        arrays["side"] = es.scenarios.labels["side"]
        _save_npz_atomic(os.path.join(args.out, f"outcomes_{set_name}.npz"), arrays)
        _log(f"{set_name:17s} {'(all resolvers)':28s} {wall_set:7.1f} s")
    results["wall_s"] = time.perf_counter() - t_all
    if "paper_validation" in results["sets"]:
        s = results["sets"]["paper_validation"]["summary"]
        results["checks"] = {}
        if "none" in s:
            results["checks"]["none_deconflicts_0pct_of_paper_set"] = s["none"]["deconflicted_pct"] == 0.0
        if "exhaustive" in s:
            results["checks"]["exhaustive_deconflicts_100pct_of_paper_set"] = (
                s["exhaustive"]["deconflicted_pct"] == 100.0)
    md = markdown(_clean(results))
    _write_text_atomic(os.path.join(args.out, "compare.json"), json.dumps(_clean(results), indent=1, allow_nan=False))
    _write_text_atomic(os.path.join(args.out, "compare.md"), md)
    _write_text_atomic(os.path.join(args.out, "summary.md"), summary_markdown(_clean(results)))
    if not args.no_plots:
        plots(_clean(results), runs_by_set, args.out)
    print(md)
    _log(f"wrote {args.out}/compare.json, compare.md" + ("" if args.no_plots else ", success_energy.png, "
                                                           "energy_vs_heading.png"))
    return results


if __name__ == "__main__":
    from fe3lite_cli.main import run_script

    sys.exit(run_script(main, "compare.py"))
