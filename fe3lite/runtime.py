"""The one place that initialises Taichi, once per process.

``init(arch="auto")`` picks CUDA when torch sees a GPU, else the CPU. It never asks Taichi
for ``ti.gpu``: on a machine without a GPU its OpenGL probe segfaults.
A second call with the same (or "auto") arch is a no-op; asking for a different arch once
Taichi is up raises, because re-initialising Taichi invalidates every compiled kernel.

CUDA: Taichi starts with its CPU fallback off and the arch it reports is checked, so a run
that asked for CUDA runs its kernels on the GPU or stops with an error; it never runs on the
CPU under a ``cuda`` label. Taichi always opens the first visible GPU, so the simulator's
device is ``cuda:0``; pick another GPU with ``CUDA_VISIBLE_DEVICES``.
"""

import contextlib
import io
import os
from dataclasses import dataclass

import torch

_ARCHES = ("auto", "cpu", "cuda")
TAICHI_CUDA_INDEX = 0   # Taichi's CUDA backend always opens device 0 of the visible devices


@dataclass(frozen=True)
class Runtime:
    backend: str            # "cpu" or "cuda"
    device: torch.device    # where simulator tensors live
    taichi_version: str
    cpu_threads: int
    taichi_arch: str = ""   # the arch Taichi reports it runs on: "x64", "arm64" or "cuda"


_runtime = None


class BackendUnavailable(RuntimeError):
    """The requested backend cannot run here (e.g. arch='cuda' on a machine without a GPU)."""


def init(arch: str = "auto", *, cpu_threads: int | None = None, debug: bool = False) -> Runtime:
    """Initialise Taichi for this process (idempotent) and return the backend in use."""
    global _runtime
    if arch not in _ARCHES:
        raise ValueError(f"arch={arch!r} is invalid: must be one of {_ARCHES}")
    env_arch = os.environ.get("FE3LITE_ARCH")
    if cpu_threads is not None and (not isinstance(cpu_threads, int) or isinstance(cpu_threads, bool)
                                    or not 1 <= cpu_threads <= 1024):
        raise ValueError(f"cpu_threads={cpu_threads!r} is invalid: must be an int in 1..1024 (or None: all cores)")
    if arch == "auto" and env_arch:
        if env_arch not in _ARCHES:
            raise ValueError(f"FE3LITE_ARCH={env_arch!r} is invalid: must be one of {_ARCHES}")
        arch = env_arch
    want = arch
    if want == "auto":
        want = "cuda" if torch.cuda.is_available() else "cpu"
    if want == "cuda" and not torch.cuda.is_available():
        raise BackendUnavailable("arch='cuda' requested but torch sees no CUDA device; use arch='cpu' or 'auto'")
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
            device = _cuda_device()
            try:
                ti.init(arch=ti.cuda, enable_fallback=False, **kwargs)
            except RuntimeError as e:
                raise RuntimeError(_no_taichi_cuda(str(e))) from None
            chosen = _taichi_arch()
            if chosen != "cuda":
                raise RuntimeError(_no_taichi_cuda(f"Taichi started on {chosen!r}"))
        else:
            ti.init(arch=ti.cpu, cpu_max_num_threads=threads, **kwargs)
            device = torch.device("cpu")
            chosen = _taichi_arch()
    _runtime = Runtime(backend=want, device=device, taichi_version=".".join(map(str, ti.__version__)),
                       cpu_threads=threads, taichi_arch=chosen)
    return _runtime


def _cuda_device() -> torch.device:
    """The CUDA device Taichi will use; refuses a torch current device that Taichi would not use."""
    current = torch.cuda.current_device()
    if current != TAICHI_CUDA_INDEX:
        raise RuntimeError(f"torch's current CUDA device is cuda:{current}, but Taichi always runs its kernels "
                           f"on cuda:{TAICHI_CUDA_INDEX} (the first visible GPU); select that GPU with "
                           f"CUDA_VISIBLE_DEVICES={current} instead of torch.cuda.set_device")
    return torch.device("cuda", TAICHI_CUDA_INDEX)


def _taichi_arch() -> str:
    """The arch Taichi runs on after ti.init, e.g. "x64" or "cuda"."""
    from taichi.lang import impl

    return impl.current_cfg().arch.name


def _no_taichi_cuda(detail: str) -> str:
    return ("arch='cuda': torch sees a GPU but Taichi could not start its CUDA backend (" + detail + "). "
            "Taichi loads the driver as 'libcuda.so' (unversioned), which containers often lack: link it to "
            "libcuda.so.1 in a directory on LD_LIBRARY_PATH, or run with arch='cpu'")


def current() -> Runtime:
    """The runtime, initialising it with ``arch="auto"`` if nobody did yet."""
    return _runtime if _runtime is not None else init()


def versions() -> dict:
    """Versions of the stack, for benchmark, run and trajectory-log records."""
    import platform
    from importlib import metadata

    out = {"python": platform.python_version(), "torch": torch.__version__}
    # read installed versions without importing the packages (torchrl takes seconds to import)
    for dist in ("fe3lite", "numpy", "taichi", "mcap", "torchrl", "tensordict"):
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


def launch(kernel, *args, device: torch.device):
    """Run a Taichi kernel on tensors of ``device``, in order with torch's current CUDA stream.

    Taichi launches on the legacy default stream of the GPU's primary context, which it shares
    with torch, so work on torch's default stream is ordered with it. Work on a torch side
    stream (``with torch.cuda.stream(s):``) is not: there the launch first waits for what was
    queued on the side stream, and the side stream's later work waits for the launch (CUDA
    events, no host sync)."""
    if device.type == "cuda":
        stream, default = torch.cuda.current_stream(device), torch.cuda.default_stream(device)
        if stream != default:
            default.wait_stream(stream)
            kernel(*args)
            stream.wait_stream(default)
            return
    kernel(*args)
