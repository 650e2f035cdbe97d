"""Host round-trips per collected training step, by call site.

Runs one training epoch's collection (``Trainer.collect_epoch``: collector step, replay write,
learner updates) under ``fe3lite.hostsync.HostSyncCounter``, which counts at the ATen level
every operation that would make the host wait for a GPU (value reads, boolean-mask indexing,
``nonzero``, device-to-host copies). It counts on the CPU too, so the number a GPU run pays per
step is known without a GPU; what each one costs there is for ``experiments/gpu_check.sh``.

    uv run python experiments/host_syncs.py                    # the tiny preset
    uv run python experiments/host_syncs.py --preset quick --set envs=256

Prints a table (per collected step, by site; a site in a library is shown with the line of
this repository that called it) and one JSON line.
"""

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import fe3lite  # noqa: E402
from fe3lite.hostsync import HostSyncCounter  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--arch", default="cpu", choices=("auto", "cpu", "cuda"))
    args = ap.parse_args(argv)
    from rl.config import apply_overrides, preset
    from rl.train import Trainer

    rt = fe3lite.runtime.init(args.arch)
    cfg = apply_overrides(preset(args.preset, device=rt.backend), args.overrides)
    with tempfile.TemporaryDirectory() as d:
        trainer = Trainer(cfg, Path(d) / "run", progress=False)
        trainer.collect_epoch()                 # warm-up: the replay fills, the learner starts
        with HostSyncCounter() as c:
            steps, _, _ = trainer.collect_epoch()
    own = lambda site: site.startswith(("rl/", "fe3lite/"))  # noqa: E731
    rows = sorted(c.by_site.items(), key=lambda kv: -kv[1])
    print(f"host round-trips per collected step: preset {args.preset}, envs {cfg.envs}, {steps} steps, "
          f"{rt.backend} backend")
    print(f"| {'per step':>8} | {'op':<20} | {'where':<96} |")
    print(f"|{'-' * 10}|{'-' * 22}|{'-' * 98}|")
    for (op, site), n in rows:
        print(f"| {n / steps:>8.2f} | {op:<20} | {site:<96} |")
    ours = sum(n for (_, site), n in rows if own(site))
    print(f"total {c.total / steps:.2f} per step: this repository's code {ours / steps:.2f}, "
          f"libraries (TorchRL, TensorDict) {(c.total - ours) / steps:.2f}")
    print(json.dumps({"bench": "host_syncs", "machine": fe3lite.runtime.machine(), "backend": rt.backend,
                      "versions": fe3lite.runtime.versions(), "preset": args.preset, "envs": cfg.envs,
                      "steps": steps, "per_step_total": c.total / steps, "per_step_ours": ours / steps,
                      "by_site": {f"{op} @ {site}": n / steps for (op, site), n in rows}}))


if __name__ == "__main__":
    from fe3lite_cli.main import run_script

    sys.exit(run_script(main, "host_syncs.py"))
