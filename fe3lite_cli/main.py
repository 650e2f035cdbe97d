"""``fe3lite COMMAND [ARGS]``: the one entry point; ``fe3lite COMMAND --help`` for each."""

import importlib
import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# command -> (where it lives, one-line help). "module:function" is imported; "experiments/x.py"
# is a script of the source checkout (not in the installed package), loaded from its path.
COMMANDS = {
    "train": ("fe3lite_cli.train:main", "train a Double DQN agent (presets, --set KEY=VALUE for any config field)"),
    "evaluate": ("fe3lite_cli.evaluate:main", "fly a checkpoint greedily over a scenario set; metrics + MCAP log"),
    "compare": ("experiments/compare.py", "every resolver (none, MVP, exhaustive, DDQN) over the same evaluation sets"),
    "sweep": ("experiments/sweep.py", "Ray Tune sensitivity sweeps over training/reward settings"),
    "tracks": ("experiments/log_tracks.py", "write trajectory logs of a policy, or stream one scenario live"),
    "view": ("viewer.__main__:main", "serve a trajectory log (MCAP) in the browser; --png/--list"),
    "serve": ("fe3lite.serve:main", "the simulator process of the process-separated mode (FIFOs + shared memory)"),
    "bench": (None, "benchmarks: fe3lite bench sim|train|gym|cli|ipc|log [ARGS]"),
}
BENCHMARKS = {"sim": "experiments/bench_sim.py", "train": "experiments/bench_train.py",
              "gym": "experiments/bench_gym.py",
              "cli": "experiments/bench_cli.py", "ipc": "experiments/bench_ipc.py", "log": "experiments/bench_log.py"}


def usage() -> str:
    w = max(map(len, COMMANDS))
    lines = ["usage: fe3lite COMMAND [ARGS]   (fe3lite COMMAND --help for its arguments)", "", "commands:"]
    lines += [f"  {name:<{w}}  {doc}" for name, (_, doc) in COMMANDS.items()]
    lines += ["", "Library banners and INFO logs are off; --verbose on train/evaluate keeps them."]
    return "\n".join(lines)


class CommandUnavailable(Exception):
    pass


def load(where: str):
    """The ``main`` function of a command."""
    if where.endswith(".py"):
        path = ROOT / where
        if not path.is_file():
            raise CommandUnavailable(f"{where} is not here: this command runs the script of that name from a "
                                     f"source checkout of the fe3lite repository (looked in {ROOT})")
        if str(ROOT) not in sys.path:
            sys.path.insert(0, str(ROOT))
        spec = importlib.util.spec_from_file_location(f"_fe3lite_cmd_{path.stem}", path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod.main
    module, func = where.split(":")
    return getattr(importlib.import_module(module), func)


def _call(main, argv, prog):
    """Run a command's main with its own program name in usage lines where it accepts one.
    A main that takes no argument reads ``sys.argv`` (set to ``[prog, *argv]`` for the call)."""
    import inspect

    try:
        params = inspect.signature(main).parameters
    except (TypeError, ValueError):
        params = {"argv": None}
    if "prog" in params:
        return main(argv, prog=prog)
    module = sys.modules.get(getattr(main, "__module__", ""))
    if module is not None and isinstance(getattr(module, "PROG", None), str):
        module.PROG = prog          # a module that names its program in PROG (viewer)
    old = sys.argv
    sys.argv = [prog, *argv] if not params else [prog, *old[1:]]    # argparse's default prog (and args)
    try:
        return main(argv) if params else main()
    finally:
        sys.argv = old


def _user_errors() -> tuple:
    """The RL and logging layers' user-error classes that every command reports as one line
    (fe3lite.cli.run), of the modules that were imported (one not imported raised nothing)."""
    found = (getattr(sys.modules.get(m), c, None) for m, c in (("rl.policy", "CheckpointError"),
                                                               ("fe3lite.tracklog", "TrackLogError")))
    return tuple(c for c in found if c is not None)


def run_script(main, prog: str) -> int:
    """What ``python experiments/NAME.py`` runs: ``main`` on ``sys.argv[1:]`` with the one-line
    user errors of every ``fe3lite`` command (``fe3lite.cli.run``)."""
    from fe3lite import cli

    return cli.run(lambda a: _call(main, a, prog), prog, errors=_user_errors, argv=sys.argv[1:])


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage())
        return 0 if argv else 2
    if argv[0] in ("-V", "--version"):
        from importlib.metadata import PackageNotFoundError, version

        try:
            print(f"fe3lite {version('fe3lite')}")
        except PackageNotFoundError:
            print("fe3lite (not installed as a package)")
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"fe3lite: error: unknown command {name!r}; commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    where = COMMANDS[name][0]
    prog = f"fe3lite {name}"
    if name == "bench":
        if not rest or rest[0] in ("-h", "--help") or rest[0] not in BENCHMARKS:
            ok = bool(rest) and rest[0] in ("-h", "--help")
            print(f"usage: fe3lite bench {{{','.join(BENCHMARKS)}}} [ARGS]   (fe3lite bench NAME --help)\n"
                  + "\n".join(f"  {k:<6} {v}" for k, v in BENCHMARKS.items()),
                  file=sys.stdout if ok else sys.stderr)
            return 0 if ok else 2
        where, prog, rest = BENCHMARKS[rest[0]], f"fe3lite bench {rest[0]}", rest[1:]
    try:
        fn = load(where)
    except CommandUnavailable as e:
        print(f"fe3lite {name}: error: {e}", file=sys.stderr)
        return 2
    from fe3lite import cli

    return cli.run(lambda a: _call(fn, a, prog), prog, errors=_user_errors, argv=rest)


if __name__ == "__main__":
    sys.exit(main())
