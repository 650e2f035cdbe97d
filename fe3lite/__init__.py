"""fe3lite: a fast-time simulator for tactical separation assurance of small UAS.

The simulator package owns the physics, conflict detection, scenarios and the data layout;
it knows nothing of reinforcement learning (``rl/`` adapts it to TorchRL and Gymnasium).

Names are imported on first use (``fe3lite.Simulator`` loads torch and Taichi, the
configuration classes do not), so that command-line help and config handling stay fast.
Importing the package registers the Gymnasium id ``fe3lite/Pairwise-v0`` (``gym_ids``).
"""

import importlib
import os

# Taichi prints a banner on import; fe3lite keeps it quiet unless asked for
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
# torch's OpenMP workers spin for a while after each parallel operation, on the cores the
# simulator's Taichi threads need (on 2 cores a masked reset after one torch op then took
# 1.8x as long); waiting passively hands the cores back. It takes effect only where fe3lite
# is imported before torch; otherwise set it in the environment or use torch.set_num_threads(1).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

_EXPORTS = {
    "ConfigError": "config", "PowerConfig": "config", "RewardConfig": "config", "SimConfig": "config",
    "detect": "detection",
    "FLAGS": "layout", "OBS": "layout", "OBS_DIM": "layout", "SCENARIO": "layout", "STATE": "layout",
    "Phase": "layout",
    "PaperParams": "scenarios", "ScenarioError": "scenarios", "ScenarioSet": "scenarios", "generate": "scenarios",
    "generate_paper": "scenarios",
    "Simulator": "sim",
}
__all__ = sorted([*_EXPORTS, "runtime", "units"])
__version__ = "0.1.0"


def __getattr__(name):
    module = _EXPORTS.get(name)
    if module is not None:
        value = getattr(importlib.import_module(f".{module}", __name__), name)
        globals()[name] = value
        return value
    try:
        return importlib.import_module(f".{name}", __name__)     # a submodule: fe3lite.runtime, fe3lite.ipc, ...
    except ModuleNotFoundError as e:
        if e.name != f"{__name__}.{name}":
            raise
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))


from . import gym_ids as _gym_ids  # noqa: E402

_gym_ids.register_on_import()
