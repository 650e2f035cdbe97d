"""Reinforcement learning on the fe3lite simulator: TorchRL environment, Double DQN, Gymnasium adapter.

fe3lite is imported first so that its ``OMP_WAIT_POLICY=PASSIVE`` default is in the
environment before any module here loads torch (docs/simulator.md, "Launches").
"""

import fe3lite as _fe3lite  # noqa: F401
