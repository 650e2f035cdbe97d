"""Gymnasium ids of the fe3lite environments, registered when ``fe3lite`` is imported.

``import fe3lite`` (or anything that imports it, such as ``rl.gym_env``) is enough for
``gymnasium.make("fe3lite/Pairwise-v0")`` (the memorandum's pairwise encounters) and
``gymnasium.make("fe3lite/MultiIntruder-v0")`` (the same adapter on the ``multi`` family:
``MULTI_N_INTRUDERS`` intruders per scenario, the ``MULTI_OBS_INTRUDERS`` nearest besides the
most urgent one in the observation; other values through ``config=SimConfig(n_intruders=K,
obs_intruders=k)``). The entry points are strings: Gymnasium imports the
adapter (``rl/gym_env.py``) only when an environment is made, so the simulator package still
never imports the agent side. Gymnasium itself is not imported by ``import fe3lite`` (it costs
about half a second, which command-line help should not pay): if it is not loaded yet, the id
is registered the moment it is. Nothing is registered when Gymnasium is not installed.
"""

import importlib.abc
import importlib.util
import sys

ENV_ID = "fe3lite/Pairwise-v0"
MULTI_ENV_ID = "fe3lite/MultiIntruder-v0"
MULTI_N_INTRUDERS = 4
MULTI_OBS_INTRUDERS = 2
ENTRY_POINT = "rl.gym_env:Fe3liteGymEnv"
VECTOR_ENTRY_POINT = "rl.gym_env:Fe3liteVectorEnv"


def register() -> bool:
    """Register ``ENV_ID`` and ``MULTI_ENV_ID`` now (idempotent); False when Gymnasium is not installed."""
    try:
        import gymnasium
    except ImportError:
        return False
    from .config import SimConfig

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(ENV_ID, entry_point=ENTRY_POINT, vector_entry_point=VECTOR_ENTRY_POINT,
                           nondeterministic=False)
    if MULTI_ENV_ID not in gymnasium.registry:
        config = SimConfig(n_intruders=MULTI_N_INTRUDERS, obs_intruders=MULTI_OBS_INTRUDERS)
        gymnasium.register(MULTI_ENV_ID, entry_point=ENTRY_POINT, vector_entry_point=VECTOR_ENTRY_POINT,
                           nondeterministic=False, kwargs={"generator": "multi", "config": config})
    return True


class _RegisterWhenImported(importlib.abc.MetaPathFinder):
    """Finds nothing itself; when ``gymnasium`` is first imported, registers the id right after
    the package has loaded. A bare ``importlib.util.find_spec("gymnasium")`` (libraries probe for
    it that way) loads nothing, so the finder stays in place until the package really loads."""

    def __init__(self):
        self._looking = False

    def find_spec(self, name, path=None, target=None):
        if name != "gymnasium" or self._looking:
            return None
        self._looking = True
        try:
            spec = importlib.util.find_spec(name)
        finally:
            self._looking = False
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        load = spec.loader.exec_module

        def exec_module(module):
            load(module)
            if self in sys.meta_path:
                sys.meta_path.remove(self)
            register()

        spec.loader.exec_module = exec_module
        return spec


def register_on_import():
    """Register now if Gymnasium is loaded, else as soon as it is."""
    if "gymnasium" in sys.modules:
        register()
    elif not any(isinstance(f, _RegisterWhenImported) for f in sys.meta_path):
        sys.meta_path.insert(0, _RegisterWhenImported())
