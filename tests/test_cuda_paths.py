"""The CUDA code paths, checked on the CPU: each test stands in for the GPU with a meta device,
a fake driver library or a patched torch.cuda, and guards one way the GPU path would fail
where the CPU tests cannot see it (see each docstring)."""

import contextlib
import ctypes
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical

import fe3lite
from fe3lite import runtime
from fe3lite.hostsync import HostSyncCounter
from fe3lite.ipc import memory as M
from fe3lite.ipc import protocol as P
from fe3lite.layout import F, Phase
from rl.config import preset
from rl.train import Trainer

ROOT = Path(__file__).resolve().parents[1]
CUDA0 = torch.device("cuda", 0)


def _child(code: str, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT), **env})


# ------------------------------------------------------------------ training ---------
def test_egreedy_explores_actions_on_the_training_device():
    """Guards GPU training at its first collected step: TorchRL's epsilon-greedy module refuses
    actions on another device than its epsilon, so the epsilon must live on the training device
    (an epsilon left on the CPU stops every GPU run). The meta device stands in for the GPU."""
    from rl.learner import make_egreedy

    meta = torch.device("meta")
    egreedy = make_egreedy(Categorical(91, device=meta, dtype=torch.int64), eps_init=1.0, eps_end=0.1,
                           annealing_num_steps=100, device=meta)
    td = TensorDict({"action": torch.zeros(8, dtype=torch.int64, device=meta)}, batch_size=[8], device=meta)
    out = egreedy(td)
    assert out["action"].device == meta and egreedy.eps.device == meta


def test_trainer_builds_exploration_on_its_device(tmp_path):
    t = Trainer(preset("tiny", epochs=1), tmp_path / "r", progress=False)
    assert t.egreedy.eps.device == t.device


def test_resume_gives_torch_the_cuda_rng_states_as_cpu_byte_tensors(tmp_path, monkeypatch):
    """Guards --resume of a CUDA run: torch.cuda.set_rng_state_all takes CPU ByteTensors only, so
    the saved CUDA RNG states must not be loaded onto the GPU with the rest of the checkpoint
    (map_location=<the GPU> makes them GPU tensors and the resume crashes). The trainer's device
    is meta, standing in for the GPU; set_rng_state_all is replaced by a check of what torch
    requires."""
    run = Trainer(preset("tiny", epochs=1), tmp_path / "run", progress=False)
    run.run()
    last = tmp_path / "run" / "checkpoints" / "last.pt"
    ck = torch.load(last, weights_only=True)
    saved = [torch.arange(16, dtype=torch.uint8), torch.arange(16, 32, dtype=torch.uint8)]
    ck["rng"]["cuda"] = saved                   # what torch.cuda.get_rng_state_all() returns on two GPUs
    torch.save(ck, last)

    fresh = Trainer(preset("tiny", epochs=1), tmp_path / "fresh", progress=False)
    fresh.device = torch.device("meta")
    given = []

    def set_rng_state_all(states):
        for s in states:
            assert s.device.type == "cpu" and s.dtype == torch.uint8, "set_rng_state_all needs CPU ByteTensors"
        given.extend(states)

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "set_rng_state_all", set_rng_state_all)
    fresh._load(last)
    assert len(given) == 2 and all(torch.equal(a, b) for a, b in zip(given, saved))
    assert fresh.epoch == 1
    # the replay buffer goes to the training device (the learner samples it there)
    assert fresh.replay.storage._storage["observation"].device.type == "meta"


# ------------------------------------------------------------------ runtime ----------
def test_taichi_never_runs_on_the_cpu_under_a_cuda_label():
    """Guards against Taichi running on the CPU under a "cuda" label: ti.init(arch=ti.cuda) falls
    back to the CPU by default when it cannot load the driver; every launch would then copy each
    CUDA tensor to the host and back, and benchmark records would be mislabelled. Here torch is
    told a GPU exists and Taichi finds none: init must stop with a clear error."""
    r = _child("import torch\n"
               "torch.cuda.is_available = lambda: True\n"
               "torch.cuda.current_device = lambda: 0\n"
               "import fe3lite\n"
               "try:\n"
               "    rt = fe3lite.runtime.init('cuda')\n"
               "    print('RUNTIME', rt.backend, getattr(rt, 'taichi_arch', '?'))\n"
               "except RuntimeError as e:\n"
               "    print('ERROR', e)\n", FE3LITE_ARCH="cuda")
    out = r.stdout.strip().splitlines()
    assert r.returncode == 0 and out, r.stderr[-2000:]
    assert out[-1].startswith("ERROR"), out[-1]
    assert "Taichi could not start its CUDA backend" in out[-1] and "libcuda.so" in out[-1]


def test_cpu_runtime_reports_the_arch_taichi_chose():
    rt = runtime.current()
    assert rt.backend == "cpu" and rt.taichi_arch in ("x64", "arm64")


def test_simulator_refuses_a_gpu_taichi_does_not_run_on(monkeypatch):
    """Guards multi-GPU machines: Taichi always runs on the first visible GPU, so a simulator
    whose tensors sit on another GPU (Simulator(device="cuda:1")) must be refused, not built
    with kernels on GPU 0 reading memory on GPU 1."""
    rt = runtime.Runtime(backend="cuda", device=CUDA0, taichi_version="1.7.4", cpu_threads=1)
    monkeypatch.setattr(runtime, "_runtime", rt)
    with pytest.raises(ValueError, match=r"device=cuda:1 is invalid: Taichi runs its kernels on cuda:0"):
        fe3lite.Simulator(4, device="cuda:1")


def test_runtime_refuses_a_torch_gpu_taichi_would_not_use(monkeypatch):
    """Guards multi-GPU machines: with torch's current device cuda:1 (torch.cuda.set_device(1))
    and Taichi on cuda:0, the runtime must refuse before starting Taichi, naming
    CUDA_VISIBLE_DEVICES, rather than record cuda:1 as the simulator's device."""
    import taichi

    def no_init(*a, **k):
        raise AssertionError("Taichi must not be started")

    monkeypatch.setattr(runtime, "_runtime", None)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 1)
    monkeypatch.setattr(taichi, "init", no_init)
    with pytest.raises(RuntimeError, match="cuda:1.*CUDA_VISIBLE_DEVICES=1"):
        runtime.init("cuda")


class _Stream:
    def __init__(self, name, log):
        self.name, self.log = name, log

    def wait_stream(self, other):
        self.log.append(f"{self.name} waits for {other.name}")


def test_launch_orders_a_torch_side_stream_with_taichi(monkeypatch):
    """Guards the order of torch side-stream work and Taichi launches: Taichi launches on the legacy
    default stream, so the launch must wait for the side stream and the stream then for it."""
    log = []
    default, side = _Stream("default", log), _Stream("side", log)
    monkeypatch.setattr(torch.cuda, "default_stream", lambda d=None: default)
    monkeypatch.setattr(torch.cuda, "current_stream", lambda d=None: side)
    runtime.launch(lambda x: log.append(f"kernel {x}"), 7, device=CUDA0)
    assert log == ["default waits for side", "kernel 7", "side waits for default"]
    log.clear()
    monkeypatch.setattr(torch.cuda, "current_stream", lambda d=None: default)
    runtime.launch(lambda x: log.append(f"kernel {x}"), 8, device=CUDA0)
    assert log == ["kernel 8"]


# ------------------------------------------------------------------ CUDA IPC ---------
HANDLE = bytes(range(1, 9)) + bytes(8) + bytes(range(200, 248))       # zeros at bytes 8..15, as real ones have
assert len(HANDLE) == 64


class FakeDriver:
    """Stands in for libcuda: records what reaches each driver call."""

    def __init__(self, log):
        self.log, self.opened = log, []

    def cuMemAlloc_v2(self, pptr, size):
        pptr._obj.value = 0x7F0000000000
        self.log.append(("alloc", size.value))
        return 0

    def cuIpcGetMemHandle(self, phandle, ptr):
        ctypes.memmove(ctypes.addressof(phandle._obj), HANDLE, 64)
        return 0

    def cuIpcOpenMemHandle_v2(self, pptr, handle, flags):
        self.opened.append(ctypes.string_at(ctypes.addressof(handle), ctypes.sizeof(handle)))
        pptr._obj.value = 0x7E0000000000
        return 0

    def cuIpcCloseMemHandle(self, ptr):
        self.log.append(("close", ptr.value))
        return 0

    def cuMemFree_v2(self, ptr):
        self.log.append(("free", ptr.value))
        return 0


@pytest.fixture
def driver(monkeypatch):
    log = []
    drv = FakeDriver(log)
    monkeypatch.setattr(M, "_libcuda", lambda: drv)
    monkeypatch.setattr(M, "_device_scope", lambda device: contextlib.nullcontext())
    monkeypatch.setattr(M, "_view", lambda ptr, device: torch.zeros(ptr.__cuda_array_interface__["shape"],
                                                                    dtype=torch.uint8))
    monkeypatch.setattr(M, "_synchronize", lambda device: log.append(("sync",)))
    return drv


def _welcome(fields):
    return [("server_pid", 1), ("batch_size", 4), ("device", "cuda:0")] + fields


def test_welcome_carries_the_64_bytes_of_a_cuda_ipc_handle(driver):
    """Guards the CUDA IPC handle format (docs/protocol.md §4.2, §5): WELCOME carries exactly the
    64 bytes cuIpcGetMemHandle wrote for the cuMemAlloc'd block, and the agent hands those to
    cuIpcOpenMemHandle. torch's _share_cuda_() handle is 66 bytes (a version byte, b'c', then
    the 64-byte cudaIpcMemHandle_t; with expandable_segments no IPC handle at all): published,
    it makes the agent's open fail and a C peer read the wrong bytes, so it is refused."""
    block, fields = M.create_cuda(8192, CUDA0)
    f = dict(fields)
    assert f["memory"] == "cuda_ipc" and f["cuda_offset"] == 0 and f["cuda_device"] == 0
    assert bytes.fromhex(f["cuda_ipc_handle"]) == HANDLE and len(f["cuda_ipc_handle"]) == 128
    assert not any(k.startswith("torch_") for k in f)
    assert block.raw.numel() == 8192 and driver.log[0] == ("alloc", 8192)
    opened = M.open_cuda(_welcome(fields), 8192, CUDA0)
    assert driver.opened == [HANDLE] and opened.raw.numel() == 8192
    torch_style = bytes([2]) + b"c" + HANDLE
    with pytest.raises(P.ProtocolError, match="cuda_ipc_handle has 66 bytes; it must be the 64 bytes"):
        M.open_cuda(_welcome([("cuda_device", 0), ("cuda_ipc_handle", torch_style.hex()), ("cuda_offset", 0)]),
                    8192, CUDA0)


def test_raw_open_passes_every_byte_of_the_handle(driver):
    """Guards the handle bytes the driver gets: ctypes fills a c_char*64 field only up to the
    first zero byte (with a zero at byte 8 the driver would get 8 bytes of the handle and 56
    zeros), and real handles contain zeros."""
    truncated = M._IpcHandle(HANDLE)         # the way the handle used to be built
    assert ctypes.string_at(ctypes.addressof(truncated), 64) == HANDLE[:8] + bytes(56)
    M.open_cuda(_welcome([("cuda_device", 0), ("cuda_ipc_handle", HANDLE.hex()), ("cuda_offset", 256)]), 4096, CUDA0)
    assert driver.opened == [HANDLE]


def test_device_memory_is_released_after_a_device_sync(driver):
    """Guards the release of IPC device memory: the mapping is closed only after a device sync,
    so no kernel still queued on it runs on released memory."""
    p = M._DevicePointer(driver, 0x7E0000000000, 256, 4096, CUDA0, "cuIpcCloseMemHandle")
    assert p.__cuda_array_interface__["data"] == (0x7E0000000000 + 256, False)
    del p
    assert driver.log == [("sync",), ("close", 0x7E0000000000)]


def test_server_reads_any_nonzero_mask_byte_as_true():
    """Guards the mask a foreign peer writes: the server must read any nonzero byte as 1; viewing
    bytes such as 2 or 255 as bool (or as Taichi's u1) is undefined behaviour."""
    from fe3lite.ipc import RemoteSim

    b = 6
    scen = fe3lite.generate("paper", b, seed=5)
    want = fe3lite.Simulator(b)
    want.reset(scen, torch.tensor([True, True, False, True, True, False]))
    with RemoteSim(b) as sim:
        sim.scenario_buffer.copy_(scen.tensor(sim.device))
        sim.mask_buffer.view(torch.uint8).copy_(torch.tensor([2, 255, 0, 1, 128, 0], dtype=torch.uint8))
        sim._session.request(P.MsgType.RESET, 0)
        assert torch.equal(sim.flags, want.flags)
        assert (sim.flags[[2, 5], F.phase] == Phase.EMPTY).all()
        assert torch.equal(sim.state.view(torch.int32), want.state.view(torch.int32))


# ------------------------------------------------------------------ host round-trips --
def test_host_sync_counter_sees_value_reads_and_mask_indexing():
    x = torch.arange(6.0)
    with HostSyncCounter() as c:
        _ = x[x > 2]                # a boolean-mask index
        _ = bool(x.sum() > 0)       # a value read
        _ = x[torch.tensor([0, 2])]  # an integer index: no sync
        _ = x * 2
    assert c.total == 2, c.by_site


def test_a_collected_training_step_reads_the_device_once(tmp_path):
    """Each host read stalls a GPU run until the queued kernels finish. The training loop's own
    code reads the device once per collected step (the transition count and the end of the
    epoch, together); TorchRL's collector and replay buffer add theirs (measured by
    experiments/host_syncs.py)."""
    t = Trainer(preset("tiny", epochs=1), tmp_path / "r", progress=False)
    with HostSyncCounter() as c:
        steps, _, _ = t.collect_epoch()
    ours = {k: n for k, n in c.by_site.items() if k[1].startswith(("rl/", "fe3lite/"))}
    assert steps > 10
    assert sum(ours.values()) == steps, ours
    assert all(site.startswith("rl/train.py") for _, site in ours), ours
    # a boolean-mask index of the collected TensorDict made one sync per key, inside TensorDict
    assert not any("tensordict/" in site for _, site in c.by_site), c.by_site


def test_gpu_check_without_a_gpu_says_so_and_exits_0():
    if torch.cuda.is_available():
        pytest.skip("a GPU is present: experiments/gpu_check.sh runs the real checks")
    r = subprocess.run(["bash", str(ROOT / "experiments" / "gpu_check.sh")], capture_output=True, text=True,
                       timeout=120, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "no GPU" in r.stdout
    record = json.loads(r.stdout.strip().splitlines()[-1])
    assert record["bench"] == "gpu_check" and record["gpu"] is None and record["ok"] is None
