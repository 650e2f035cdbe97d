"""Library log noise off by default: Taichi's banner and TorchRL's INFO lines.

Call ``libraries()`` before torch, TorchRL or Taichi are imported; ``--verbose`` on the
commands skips it. Environment variables the user set win."""

import logging
import os


def libraries(verbose: bool = False):
    if verbose:
        os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "1")
        return
    os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
    os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    logging.getLogger("torchrl").setLevel(os.environ["RL_LOGGING_LEVEL"])
