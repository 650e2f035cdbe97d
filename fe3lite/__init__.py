"""fe3lite: a fast-time simulator for tactical separation assurance of small UAS.

The simulator package owns the physics, conflict detection, scenarios and the data layout;
it knows nothing of reinforcement learning (``rl/`` adapts it to TorchRL and Gymnasium).
"""

from . import runtime, units
from .config import ConfigError, PowerConfig, RewardConfig, SimConfig
from .detect import detect
from .layout import FLAGS, OBS, OBS_DIM, SCENARIO, STATE, Phase
from .scenarios import PaperParams, ScenarioError, ScenarioSet, generate, generate_paper
from .sim import Simulator

__all__ = [
    "ConfigError", "FLAGS", "OBS", "OBS_DIM", "PaperParams", "Phase", "PowerConfig", "RewardConfig", "SCENARIO",
    "STATE", "ScenarioError", "ScenarioSet", "SimConfig", "Simulator", "detect", "generate", "generate_paper",
    "runtime", "units",
]
__version__ = "0.1.0"

from . import gym_ids as _gym_ids  # noqa: E402

_gym_ids.register()
