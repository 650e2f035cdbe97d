"""The shared block both processes map, and the torch views of its buffers.

CPU: one POSIX shared-memory segment (``shm_open`` + ``mmap``), viewed by ``torch.frombuffer``
on both sides, so ``sim.state`` in the agent and the tensor the server's Taichi kernels write
are the same bytes. GPU: one device allocation made by the simulator (``cuMemAlloc``) and
exported as a ``cudaIpcMemHandle_t``; the agent opens it with the driver's
``cuIpcOpenMemHandle`` (any simulator, e.g. C++, can export one the same way) and both sides
view it as a torch tensor. No byte of state is ever copied between the processes.
"""

import contextlib
import ctypes
import ctypes.util

import torch

from . import channel as C
from . import protocol as P

TORCH_DTYPES = {"float32": torch.float32, "int32": torch.int32, "int64": torch.int64, "uint8": torch.uint8}


def views(raw: torch.Tensor, table) -> dict:
    """{buffer name: tensor view of ``raw`` (a uint8 tensor over the whole block)}."""
    out = {}
    for b in table:
        out[b.name] = raw[b.offset:b.offset + b.nbytes].view(TORCH_DTYPES[b.dtype]).view(b.shape)
    return out


class Block:
    """A mapped shared block. ``raw`` is a uint8 tensor over all of it."""

    def __init__(self, raw: torch.Tensor, *, mapping=None, shm_name=None, keepalive=()):
        self.raw = raw
        self.mapping = mapping          # the mmap (CPU)
        self.shm_name = shm_name        # POSIX name while it exists (CPU)
        self._keepalive = keepalive

    def unlink(self) -> bool:
        """Remove the segment's name; both mappings stay valid. Idempotent."""
        name, self.shm_name = self.shm_name, None
        return C.unlink_segment(name)

    def close(self):
        self.unlink()
        self.raw = None
        self._keepalive = ()
        mm, self.mapping = self.mapping, None
        C.close_mapping(mm)


# ------------------------------------------------------------------------- CPU -------
def create_cpu(size: int) -> tuple:
    """(Block, WELCOME fields) for a new zero-filled POSIX segment of ``size`` bytes."""
    name = C.new_segment_name()
    mm = C.create_segment(name, size)
    raw = torch.frombuffer(mm, dtype=torch.uint8, count=size)
    return Block(raw, mapping=mm, shm_name=name), [("memory", "posix_shm"), ("shm_name", name)]


def open_cpu(fields, size: int) -> Block:
    name = P.single(fields, "shm_name", "WELCOME")
    if not name.startswith("/") or "/" in name[1:]:
        raise P.ProtocolError(f"WELCOME: shm_name={name!r} is invalid: must be '/name' with no other '/'")
    mm = C.open_segment(name, size)
    raw = torch.frombuffer(mm, dtype=torch.uint8, count=size)
    return Block(raw, mapping=mm, shm_name=name)


# ------------------------------------------------------------------------ CUDA -------
CUDA_IPC_HANDLE_BYTES = 64      # sizeof(cudaIpcMemHandle_t) == sizeof(CUipcMemHandle)
_LAZY_ENABLE_PEER_ACCESS = 1    # CU_IPC_MEM_LAZY_ENABLE_PEER_ACCESS


class _IpcHandle(ctypes.Structure):
    _fields_ = [("reserved", ctypes.c_char * CUDA_IPC_HANDLE_BYTES)]


def _libcuda():
    name = ctypes.util.find_library("cuda") or "libcuda.so.1"
    return ctypes.CDLL(name)


def _check(rc: int, call: str, error=RuntimeError):
    if rc != 0:
        raise error(f"{call} failed with CUresult {rc}")


@contextlib.contextmanager
def _device_scope(device: torch.device):
    """torch's primary context of ``device``, current on this thread: the driver calls run in it
    (Taichi's CUDA backend uses the same primary context)."""
    with torch.cuda.device(device):
        torch.zeros(1, device=device)       # torch's first use of the device creates the context
        yield


def _view(pointer, device) -> torch.Tensor:
    """A uint8 torch tensor over the memory of a ``_DevicePointer`` (no copy)."""
    return torch.as_tensor(pointer, device=device)


def _synchronize(device):
    torch.cuda.synchronize(device)


class _DevicePointer:
    """Device memory dressed for ``torch.as_tensor`` (``__cuda_array_interface__``, no copy).
    torch keeps this object alive as long as a tensor view of it exists; ``release`` (close
    the IPC mapping or free the allocation) runs after a device sync when the last view goes,
    so that no kernel still queued on the memory outlives it and no view dangles."""

    def __init__(self, cuda, base: int, offset: int, size: int, device, release: str):
        self._cuda, self._base, self._device, self._release = cuda, base, device, release
        self.__cuda_array_interface__ = {"shape": (size,), "typestr": "|u1", "data": (base + offset, False),
                                         "version": 3, "strides": None, "stream": None}

    def __del__(self):
        try:
            with _device_scope(self._device):
                _synchronize(self._device)      # nothing queued on the memory may outlive it
                getattr(self._cuda, self._release)(ctypes.c_uint64(self._base))
        except Exception:       # interpreter shutdown: the process and its context are going away
            pass


def create_cuda(size: int, device: torch.device) -> tuple:
    """(Block, WELCOME fields) for a new zero-filled device allocation exported for IPC.

    The block is allocated with the driver's ``cuMemAlloc`` rather than torch's caching
    allocator, so that its handle is a plain ``cudaIpcMemHandle_t`` for the whole allocation
    (offset 0) whatever ``PYTORCH_CUDA_ALLOC_CONF`` says, and so that its lifetime is the
    session's: it is freed when the server drops the session's views, with no reference count
    for the agent to release."""
    cuda = _libcuda()
    ptr = ctypes.c_uint64(0)
    handle = _IpcHandle()
    with _device_scope(device):
        _check(cuda.cuMemAlloc_v2(ctypes.byref(ptr), ctypes.c_size_t(size)), "cuMemAlloc")
        mem = _DevicePointer(cuda, ptr.value, 0, size, device, "cuMemFree_v2")
        _check(cuda.cuIpcGetMemHandle(ctypes.byref(handle), ctypes.c_uint64(ptr.value)), "cuIpcGetMemHandle")
        raw = _view(mem, device)
        raw.zero_()
    fields = [("memory", "cuda_ipc"), ("cuda_device", int(device.index or 0)),
              # all 64 bytes (a c_char array field would stop at the first zero byte)
              ("cuda_ipc_handle", ctypes.string_at(ctypes.addressof(handle), CUDA_IPC_HANDLE_BYTES).hex()),
              ("cuda_offset", 0)]
    return Block(raw), fields


def _hex(fields, key):
    v = P.single(fields, key, "WELCOME")
    try:
        return bytes.fromhex(v)
    except ValueError:
        raise P.ProtocolError(f"WELCOME: field {key} is not hexadecimal") from None


def open_cuda(fields, size: int, device: torch.device) -> Block:
    """Open the simulator's device block with the driver's ``cuIpcOpenMemHandle`` on
    ``cuda_ipc_handle``, at ``cuda_offset`` (any simulator: this Python server, C, C++)."""
    dev_index = P.single_int(fields, "cuda_device", "WELCOME")
    if device.index is not None and device.index != dev_index:
        raise P.HandshakeRefused(f"cuda_device: the simulator's block is on cuda:{dev_index}, "
                                 f"this client runs on {device}")
    device = torch.device("cuda", dev_index)
    handle = _hex(fields, "cuda_ipc_handle")
    if len(handle) != CUDA_IPC_HANDLE_BYTES:
        raise P.ProtocolError(f"WELCOME: cuda_ipc_handle has {len(handle)} bytes; it must be the "
                              f"{CUDA_IPC_HANDLE_BYTES} bytes of a cudaIpcMemHandle_t, in hex")
    offset = P.single_int(fields, "cuda_offset", "WELCOME", low=0)
    cuda = _libcuda()
    open_fn = getattr(cuda, "cuIpcOpenMemHandle_v2", None) or cuda.cuIpcOpenMemHandle
    ptr = ctypes.c_uint64(0)
    with _device_scope(device):
        # from_buffer_copy copies all 64 bytes; _IpcHandle(handle) would stop at the first zero byte
        rc = open_fn(ctypes.byref(ptr), _IpcHandle.from_buffer_copy(handle), ctypes.c_uint(_LAZY_ENABLE_PEER_ACCESS))
        _check(rc, "cuIpcOpenMemHandle", P.ProtocolError)
        mapping = _DevicePointer(cuda, ptr.value, offset, size, device, "cuIpcCloseMemHandle")
        return Block(_view(mapping, device))


def sync(device: torch.device):
    """Make this process's device writes visible to the peer before a message is sent."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
