"""Count the tensor operations that make the host wait for the device (host round-trips).

On a GPU each of them blocks Python until the queued kernels have run: reading a tensor's value
(``.item()``, ``bool(t)``, ``int(t)``), an index or selection whose result size depends on the
data (a boolean-mask index, ``nonzero``, ``masked_select``), and a copy from the device to the
host. ``HostSyncCounter`` sees them at the ATen level, so it counts them on the CPU too, where
they cost nothing: the test suite and ``experiments/host_syncs.py`` use it to keep the training
loop's round-trips per step known and few without a GPU::

    with HostSyncCounter() as c:
        ...
    c.total, c.by_site   # {(aten op, "file:line" or "library file:line <- file:line here"): n}
"""

import collections
import os
import sys

import torch
from torch.utils._python_dispatch import TorchDispatchMode

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_VALUE_OPS = {"_local_scalar_dense", "is_nonzero", "equal", "allclose"}
_DATA_DEPENDENT = {"nonzero", "masked_select", "unique", "_unique2", "unique_consecutive", "repeat_interleave"}


def _is_sync(func, args, kwargs) -> bool:
    name = func._schema.name.split("::")[-1]
    if name in _VALUE_OPS or name in _DATA_DEPENDENT:
        return True
    if name in ("index", "index_put", "index_put_", "_index_put_impl_"):
        indices = args[1] if len(args) > 1 else kwargs.get("indices", ())
        return any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in indices)
    if name in ("_to_copy", "copy_"):
        src = args[1] if name == "copy_" else args[0]
        dst_device = kwargs.get("device") if name == "_to_copy" else args[0].device
        return (isinstance(src, torch.Tensor) and src.device.type not in ("cpu", "meta")
                and dst_device is not None and torch.device(dst_device).type == "cpu")
    return False


def _where(f) -> str:
    path = f.f_code.co_filename
    if path.startswith(_ROOT) and "site-packages" not in path:
        path = os.path.relpath(path, _ROOT)
    else:
        path = path.split("site-packages" + os.sep)[-1]
    return f"{path}:{f.f_lineno}"


def _site() -> str:
    """Where the operation was asked for: the innermost frame outside torch, and, when that is
    a library (torchrl, tensordict), the innermost frame of this repository that called it."""
    f = sys._getframe(2)
    inner = None
    while f is not None:
        path = f.f_code.co_filename
        if inner is None and f"{os.sep}torch{os.sep}" not in path and not path.endswith("contextlib.py"):
            inner = f
        if inner is not None and path.startswith(_ROOT) and "site-packages" not in path:
            return _where(f) if f is inner else f"{_where(inner)} <- {_where(f)}"
        f = f.f_back
    return _where(inner) if inner is not None else "?"


class HostSyncCounter(TorchDispatchMode):
    """A dispatch mode that counts host-synchronising operations by (op, call site)."""

    def __init__(self):
        super().__init__()
        self.by_site = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if _is_sync(func, args, kwargs):
            self.by_site[(func._schema.name.split("::")[-1], _site())] += 1
        return func(*args, **kwargs)

    @property
    def total(self) -> int:
        return sum(self.by_site.values())
