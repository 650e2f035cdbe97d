"""Tests run on the Taichi CPU backend (GPU tests are marked and skip without CUDA)."""

import os

import pytest
import torch

os.environ.setdefault("FE3LITE_ARCH", "cpu")

import fe3lite  # noqa: E402

fe3lite.runtime.init("cpu")
torch.set_num_threads(1)


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs CUDA")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)
