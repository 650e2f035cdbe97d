"""The shared block both processes map, and the torch views of its buffers.

CPU: one POSIX shared-memory segment (``shm_open`` + ``mmap``), viewed by ``torch.frombuffer``
on both sides, so ``sim.state`` in the agent and the tensor the server's Taichi kernels write
are the same bytes. GPU: one device allocation made by the simulator with torch and exported
as a CUDA IPC handle; the agent opens it either through torch's own IPC reconstruction
(``UntypedStorage._new_shared_cuda``, when the simulator is this Python server) or with the
driver's ``cuIpcOpenMemHandle`` on the raw ``cudaIpcMemHandle_t`` (any simulator, e.g. C++).
No byte of state is ever copied between the processes.
"""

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
def create_cuda(size: int, device: torch.device) -> tuple:
    """(Block, WELCOME fields) for a new zero-filled device allocation exported for IPC."""
    raw = torch.zeros(size, dtype=torch.uint8, device=device)
    storage = raw.untyped_storage()
    (dev, handle, storage_bytes, storage_offset, ref_handle, ref_offset, event_handle,
     event_sync) = storage._share_cuda_()
    fields = [
        ("memory", "cuda_ipc"), ("cuda_device", int(dev)),
        # what any CUDA program needs: cudaIpcOpenMemHandle(handle), then add the offset
        ("cuda_ipc_handle", bytes(handle).hex()), ("cuda_offset", int(storage_offset)),
        # torch's extras (ref counting and the producer's event), used by a torch agent
        ("torch_storage_bytes", int(storage_bytes)),
        ("torch_ref_counter", bytes(ref_handle).hex() if ref_handle else "-"),
        ("torch_ref_counter_offset", int(ref_offset)),
        ("torch_event_handle", bytes(event_handle).hex() if event_handle else "-"),
        ("torch_event_sync_required", int(bool(event_sync))),
    ]
    return Block(raw, keepalive=(storage,)), fields


def _hex(fields, key):
    v = P.single(fields, key, "WELCOME")
    if v == "-":
        return None
    try:
        return bytes.fromhex(v)
    except ValueError:
        raise P.ProtocolError(f"WELCOME: field {key} is not hexadecimal") from None


def open_cuda(fields, size: int, device: torch.device, how: str = "auto") -> Block:
    """Open the simulator's device block. how: "torch" (needs the torch_* fields), "raw"
    (driver API on cuda_ipc_handle + cuda_offset) or "auto" (torch when the fields are there)."""
    if how not in ("auto", "torch", "raw"):
        raise ValueError(f"cuda_open={how!r} is invalid: must be 'auto', 'torch' or 'raw'")
    dev_index = P.single_int(fields, "cuda_device", "WELCOME")
    if device.index is not None and device.index != dev_index:
        raise P.HandshakeRefused(f"cuda_device: the simulator's block is on cuda:{dev_index}, "
                                 f"this client runs on {device}")
    device = torch.device("cuda", dev_index)
    has_torch = any(k == "torch_ref_counter" for k, _ in fields)
    if how == "torch" or (how == "auto" and has_torch):
        return _open_cuda_torch(fields, size, device)
    return _open_cuda_raw(fields, size, device)


def _open_cuda_torch(fields, size, device):
    torch.cuda._lazy_init()
    storage = torch.UntypedStorage._new_shared_cuda(
        device.index, _hex(fields, "cuda_ipc_handle"), P.single_int(fields, "torch_storage_bytes", "WELCOME"),
        P.single_int(fields, "cuda_offset", "WELCOME"), _hex(fields, "torch_ref_counter"),
        P.single_int(fields, "torch_ref_counter_offset", "WELCOME"), _hex(fields, "torch_event_handle"),
        bool(P.single_int(fields, "torch_event_sync_required", "WELCOME")))
    if storage.nbytes() < size:
        raise P.ProtocolError(f"CUDA IPC block has {storage.nbytes()} bytes, WELCOME says total_bytes {size}")
    raw = torch.empty(0, dtype=torch.uint8, device=device).set_(storage, 0, (size,), (1,))
    return Block(raw, keepalive=(storage,))


class _CudaArray:
    """An IPC-opened device pointer dressed for ``torch.as_tensor`` (__cuda_array_interface__,
    no copy). torch keeps this object alive as long as a view exists; the handle is closed
    when the last view goes, so a view kept after ``close()`` never dangles."""

    def __init__(self, cuda, base: int, offset: int, size: int):
        self._cuda, self._base = cuda, base
        self.__cuda_array_interface__ = {"shape": (size,), "typestr": "|u1", "data": (base + offset, False),
                                         "version": 3, "strides": None, "stream": None}

    def __del__(self):
        try:
            self._cuda.cuIpcCloseMemHandle(ctypes.c_uint64(self._base))
        except Exception:
            pass


def _libcuda():
    name = ctypes.util.find_library("cuda") or "libcuda.so.1"
    return ctypes.CDLL(name)


def _open_cuda_raw(fields, size, device):
    handle = _hex(fields, "cuda_ipc_handle")
    if handle is None or len(handle) != 64:
        raise P.ProtocolError("WELCOME: cuda_ipc_handle must be the 64 bytes of a cudaIpcMemHandle_t, in hex")
    offset = P.single_int(fields, "cuda_offset", "WELCOME")
    with torch.cuda.device(device):
        torch.zeros(1, device=device)           # make torch's primary context current on this thread
        cuda = _libcuda()
        open_fn = getattr(cuda, "cuIpcOpenMemHandle_v2", None) or cuda.cuIpcOpenMemHandle

        class IpcHandle(ctypes.Structure):
            _fields_ = [("reserved", ctypes.c_char * 64)]

        ptr = ctypes.c_uint64(0)
        rc = open_fn(ctypes.byref(ptr), IpcHandle(handle), ctypes.c_uint(1))  # LAZY_ENABLE_PEER_ACCESS
        if rc != 0:
            raise P.ProtocolError(f"cuIpcOpenMemHandle failed with CUresult {rc}")
        raw = torch.as_tensor(_CudaArray(cuda, ptr.value, offset, size), device=device)
    return Block(raw)


def sync(device: torch.device):
    """Make this process's device writes visible to the peer before a message is sent."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
