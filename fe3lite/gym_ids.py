"""Gymnasium ids of the fe3lite environments, registered when ``fe3lite`` is imported.

``import fe3lite`` (or anything that imports it, such as ``rl.gym_env``) is enough for
``gymnasium.make("fe3lite/Pairwise-v0")``. The entry points are strings: Gymnasium imports the
adapter (``rl/gym_env.py``) only when an environment is made, so the simulator package still
never imports the agent side. Nothing is registered when Gymnasium is not installed.
"""

ENV_ID = "fe3lite/Pairwise-v0"
ENTRY_POINT = "rl.gym_env:Fe3liteGymEnv"
VECTOR_ENTRY_POINT = "rl.gym_env:Fe3liteVectorEnv"


def register() -> bool:
    """Register ``ENV_ID`` (idempotent); False when Gymnasium is not installed."""
    try:
        import gymnasium
    except ImportError:
        return False
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(ENV_ID, entry_point=ENTRY_POINT, vector_entry_point=VECTOR_ENTRY_POINT,
                           nondeterministic=False)
    return True
