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
    debug: bool = False     # Taichi's debug mode (bounds checks): launches take Taichi's own path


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
                       cpu_threads=threads, taichi_arch=chosen, debug=debug)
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
    events, no host sync).

    On the CPU backend a kernel is launched through a reused launch context (``_BoundLaunch``):
    the same kernel on the same arguments, about 40 us per call instead of about 210 us
    (``experiments/bench_sim.py`` times both)."""
    if device.type == "cuda":
        stream, default = torch.cuda.current_stream(device), torch.cuda.default_stream(device)
        if stream != default:
            default.wait_stream(stream)
            kernel(*args)
            stream.wait_stream(default)
            return
        kernel(*args)
        return
    _launch_cpu(kernel, args)


# ------------------------------------------------------------ CPU launches ----------
# Taichi's Python launch path costs about 210 us per call on a 2-core x86 VM, whatever the
# batch: it rebuilds the argument buffer from scratch (type checks, template lookup, one
# context per call). The simulator launches the same kernels on the same buffers every step,
# so the context is built once per kernel and argument signature (what selects Taichi's
# compiled instantiation: tensor dtypes and ndims, scalar types, template values) and only the
# arguments that changed (a tensor's address or shape, a scalar's value) are written into it
# again. The first call of each signature goes through Taichi's own path, which checks the
# arguments and compiles.
_BOUND: dict = {}       # (kernel, signature) -> _BoundLaunch
_TEMPLATES: dict = {}   # kernel -> positions of its ti.template() arguments, or None: not bindable


def _template_positions(kernel):
    try:
        from taichi.types import template

        return frozenset(i for i, a in enumerate(kernel._primal.arguments) if isinstance(a.annotation, template))
    except (AttributeError, ImportError):   # a Taichi without these internals: its own path only
        return None


def _launch_cpu(kernel, args):
    templates = _TEMPLATES.get(kernel, False)
    if templates is False:
        templates = _TEMPLATES[kernel] = _template_positions(kernel)
    if templates is None or (_runtime is not None and _runtime.debug):
        kernel(*args)
        return
    signature = tuple(a if i in templates else
                      (a.dtype, a.dim(), a.device.type, a.is_contiguous()) if isinstance(a, torch.Tensor) else type(a)
                      for i, a in enumerate(args))
    key = (kernel, signature)
    bound = _BOUND.get(key)
    if bound is None:
        kernel(*args)           # Taichi's own path: checks, compiles and runs this signature once
        try:
            _BOUND[key] = _BoundLaunch(kernel, args, templates)
        except (AttributeError, TypeError, KeyError):   # internals that differ: Taichi's own path from now on
            _TEMPLATES[kernel] = None
        return
    bound(args)


class _BoundLaunch:
    """One compiled instantiation of a kernel with a launch context that is kept between calls.

    Holds only what Taichi's ``Kernel.launch_kernel`` computes from the arguments: the compiled
    kernel data and, per argument, the setter that writes it into the context (external arrays
    by address, byte size and shape, like Taichi's own path for contiguous host tensors).
    Template arguments are compiled in and take no context slot."""

    def __init__(self, kernel, args, templates):
        import threading

        from taichi.lang import impl
        from taichi.lang.util import cook_dtype
        from taichi.types import primitive_types
        from taichi.types.utils import is_signed

        primal = kernel._primal
        t_kernel = primal.compiled_kernels[primal.ensure_compiled(*args)]
        self._prog = impl.get_runtime().prog
        self._compiled = self._prog.compile_kernel(self._prog.config(), self._prog.get_device_caps(), t_kernel)
        self._ctx = t_kernel.make_launch_context()
        self._lock = threading.Lock()
        self._tensors, self._scalars = [], []
        slot = 0
        for i, (arg, a) in enumerate(zip(primal.arguments, args)):
            if i in templates:
                continue
            ann = arg.annotation
            if isinstance(a, torch.Tensor):
                self._tensors.append((i, slot))
            elif id(ann) in primitive_types.real_type_ids:
                self._scalars.append((i, slot, self._ctx.set_arg_float, float))
            elif id(ann) in primitive_types.integer_type_ids:
                signed = is_signed(cook_dtype(ann))
                self._scalars.append((i, slot, self._ctx.set_arg_int if signed else self._ctx.set_arg_uint, int))
            else:
                raise TypeError(f"argument {arg.name} of {primal.func.__name__}: {ann} is not bound")
            slot += 1
        # context slot -> (address, shape) written into it. Every call compares these with the
        # tensors it is given and rewrites what differs, so a launch only ever uses addresses of
        # tensors its caller holds; the context keeps no tensor alive.
        self._set = {}

    def __call__(self, args):
        with self._lock:
            ctx = self._ctx
            for i, slot in self._tensors:
                a = args[i]
                where = (a.data_ptr(), a.shape)
                if self._set.get(slot) != where:
                    ctx.set_arg_external_array_with_shape((slot,), where[0], a.element_size() * a.nelement(),
                                                          tuple(a.shape), 0)
                    self._set[slot] = where
            for i, slot, setter, cast in self._scalars:
                setter((slot,), cast(args[i]))
            self._prog.launch_kernel(self._compiled, ctx)
