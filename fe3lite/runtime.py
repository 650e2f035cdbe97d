"""The one place that initialises Taichi, once per process.

``init(arch="auto")`` picks CUDA when torch sees a GPU, else the CPU. It never asks Taichi
for ``ti.gpu``: on a machine without a GPU its OpenGL probe segfaults (shared/notes/STACK.md).
A second call with the same (or "auto") arch is a no-op; asking for a different arch once
Taichi is up raises, because re-initialising Taichi invalidates every compiled kernel.
"""

import contextlib
import io
import os
from dataclasses import dataclass

import torch

_ARCHES = ("auto", "cpu", "cuda")


@dataclass(frozen=True)
class Runtime:
    backend: str            # "cpu" or "cuda"
    device: torch.device    # where simulator tensors live
    taichi_version: str
    cpu_threads: int


_runtime = None


def init(arch: str = "auto", *, cpu_threads: int | None = None, debug: bool = False) -> Runtime:
    """Initialise Taichi for this process (idempotent) and return the backend in use."""
    global _runtime
    if arch not in _ARCHES:
        raise ValueError(f"arch={arch!r} is invalid: must be one of {_ARCHES}")
    env_arch = os.environ.get("FE3LITE_ARCH")
    if arch == "auto" and env_arch:
        if env_arch not in _ARCHES:
            raise ValueError(f"FE3LITE_ARCH={env_arch!r} is invalid: must be one of {_ARCHES}")
        arch = env_arch
    want = arch
    if want == "auto":
        want = "cuda" if torch.cuda.is_available() else "cpu"
    if want == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("arch='cuda' requested but torch sees no CUDA device; use arch='cpu' or 'auto'")
    if _runtime is not None:
        if want != _runtime.backend:
            raise RuntimeError(f"Taichi is already running on {_runtime.backend!r} in this process; "
                               f"it cannot switch to {want!r} (start a new process)")
        return _runtime
    import taichi as ti

    threads = cpu_threads or os.cpu_count() or 1
    # fast_math off: results must not depend on how LLVM vectorises a given batch size
    kwargs = dict(default_fp=ti.f32, default_ip=ti.i32, fast_math=False, debug=debug,
                  log_level=ti.WARN, offline_cache=True)
    quiet = os.environ.get("ENABLE_TAICHI_HEADER_PRINT", "0").lower() in ("false", "0", "f")
    with contextlib.redirect_stdout(io.StringIO()) if quiet else contextlib.nullcontext():
        # ti.init prints "[Taichi] Starting on arch=..." unconditionally; quiet with the banner
        if want == "cuda":
            ti.init(arch=ti.cuda, **kwargs)
            device = torch.device("cuda", torch.cuda.current_device())
        else:
            ti.init(arch=ti.cpu, cpu_max_num_threads=threads, **kwargs)
            device = torch.device("cpu")
    _runtime = Runtime(backend=want, device=device, taichi_version=".".join(map(str, ti.__version__)),
                       cpu_threads=threads)
    return _runtime


def current() -> Runtime:
    """The runtime, initialising it with ``arch="auto"`` if nobody did yet."""
    return _runtime if _runtime is not None else init()


def versions() -> dict:
    """Versions of the stack, for benchmark and run records."""
    import platform
    from importlib import metadata

    out = {"python": platform.python_version(), "torch": torch.__version__}
    # read installed versions without importing the packages (torchrl takes seconds to import)
    for dist in ("numpy", "taichi", "torchrl", "tensordict"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


def machine() -> dict:
    """A short description of this machine, for benchmark records."""
    import platform

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    out = {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform()}
    if torch.cuda.is_available():
        out["gpu"] = torch.cuda.get_device_name()
    return out
