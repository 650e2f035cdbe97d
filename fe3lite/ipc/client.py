"""The agent side: ``RemoteSim``, a simulator in another process with the in-process interface.

``RemoteSim(batch_size, config)`` starts ``python -m fe3lite.serve`` in a private FIFO
directory and connects to it; ``RemoteSim(batch_size, config, fifo_dir=DIR)`` connects to a
simulator already serving DIR (this package's server, or one written in another language,
docs/protocol.md). Either way ``state``, ``flags``, ``obs`` and ``params`` are torch tensors
that *are* the shared block (POSIX shared memory on CPU, CUDA IPC memory on GPU): a step
writes the action indices into the shared ``action`` buffer, sends STEP and waits for DONE;
no state crosses the pipes.

Everything else reads like ``fe3lite.Simulator`` (same attributes, same errors, same
results for the same seeds), so ``fe3lite.rollout.run`` and the RL environment take either.
If the simulator dies, hangs or breaks the protocol the call raises (``PeerDied``,
``PeerTimeout``, ``ProtocolError``) within the timeout, and this side removes what the dead
side left: segment name, FIFOs, info file, and the directory it created.
"""

import os
import shutil
import subprocess
import sys
import tempfile
import time
import weakref

import torch

from .. import runtime
from ..config import ConfigError, SimConfig, to_dict
from ..scenarios import ScenarioError
from ..sim import Simulator, check_tensor
from ..layout import SCENARIO
from . import channel as C
from . import memory as M
from . import protocol as P

T = P.MsgType
_REMOTE_ERRORS = {c.__name__: c for c in (ValueError, TypeError, KeyError, IndexError, ScenarioError,
                                          ConfigError, P.ProtocolError)}


def _ended_by_simulator(msg) -> P.ProtocolError:
    name, _, text = msg.text().partition(": ")
    return P.ProtocolError(f"the simulator ended the session: {text if name == 'ProtocolError' else msg.text()}")


def _default_device() -> torch.device:
    rt = getattr(runtime, "_runtime", None)       # do not start Taichi here: the agent side needs none
    if rt is not None:
        return rt.device
    arch = os.environ.get("FE3LITE_ARCH", "auto")
    if arch == "cuda" or (arch == "auto" and torch.cuda.is_available()):
        return torch.device("cuda", runtime.TAICHI_CUDA_INDEX)      # where a Python server runs
    return torch.device("cpu")


def _device_text(d: torch.device) -> str:
    return "cpu" if d.type == "cpu" else f"cuda:{d.index}"


class _Session:
    """Pipes, block, server process and files of one connection; closed by RemoteSim.close,
    by a failure, or by the finaliser at interpreter exit. Holds no reference to the RemoteSim."""

    def __init__(self, fifo_dir, owned_dir, popen, timeout_s, reply_timeout_s, device):
        self.fifo_dir, self.owned_dir, self.popen = fifo_dir, owned_dir, popen
        self.timeout_s, self.reply_timeout_s, self.device = timeout_s, reply_timeout_s, device
        self.chan = None
        self.block = None
        self.peer = C.Peer("simulator server", popen=popen)
        self.seq = 0
        self.broken = None          # message of the failure that ended the session
        self.closed = False
        self.ready = False          # handshake completed
        self.pending = False        # a request was interrupted (Ctrl-C) before its reply came

    # --------------------------------------------------------------- requests ---
    def check_open(self):
        """Raise if the session is over: no call may touch a block or pipe that is gone."""
        if self.broken:
            raise P.PeerDied("the session with the simulator is over: " + self.broken.split("\n", 1)[0])
        if self.closed:
            raise P.PeerDied("the remote simulator is closed (RemoteSim.close() was called)")

    def request(self, msg_type: int, arg: int = 0, body: bytes = b"", timeout_s: float | None = None):
        self.check_open()
        what = T.NAMES[msg_type]
        try:
            if self.pending:            # the interrupted request's answer is still in the pipe
                self.chan.recv(self.reply_timeout_s, what="an interrupted request")
                self.pending = False
            M.sync(self.device)         # our writes to the block are complete before the peer reads it
            self.seq += 1
            self.chan.send(P.encode(msg_type, self.seq, arg, body), self.timeout_s)
            self.pending = True         # from here on an answer is owed to us
            reply = self.chan.recv(self.reply_timeout_s if timeout_s is None else timeout_s, what=what)
            self.pending = False
            if reply.type == T.ERROR and reply.seq == 0:
                raise _ended_by_simulator(reply)
            if reply.version != P.VERSION:
                raise P.ProtocolError(P.version_refusal(reply.version, "server", "client"))
            if reply.seq != self.seq or reply.type not in (T.DONE, T.ERROR):
                raise P.ProtocolError(f"expected DONE or ERROR for {what} #{self.seq}, got {reply.name} "
                                      f"#{reply.seq}")
        except (P.PeerDied, P.PeerTimeout, P.ProtocolError) as e:
            if isinstance(e, P.PeerDied):
                e = self._farewell() or e
            raise self.fail(e) from None
        if reply.type == T.ERROR:
            name, _, text = reply.text().partition(": ")
            cls = _REMOTE_ERRORS.get(name)
            if cls is None:
                raise P.RemoteError(f"the simulator failed {what}: {reply.text()}")
            raise cls(text)
        return reply

    # --------------------------------------------------------------- endings ---
    def _farewell(self):
        """The simulator's ERROR #0 (why it ended the session) if it is waiting in the pipe;
        read without blocking after the pipe broke. None if there is none."""
        for _ in range(4):
            try:
                msg = self.chan.recv(0.0, what="a last message")
            except P.IPCError:
                return None
            if msg.type == T.ERROR and msg.seq == 0:
                return _ended_by_simulator(msg)
        return None

    def log_tail(self, n: int = 2000) -> str:
        if self.owned_dir and self.fifo_dir:
            try:
                with open(os.path.join(self.fifo_dir, P.LOG), "rb") as f:
                    f.seek(0, os.SEEK_END)
                    f.seek(max(0, f.tell() - n))
                    return f.read().decode("utf-8", errors="replace").strip()
            except OSError:
                pass
        return ""

    def fail(self, err: Exception) -> Exception:
        """End the session after a failure, clean up after the peer, return the error to raise."""
        if self.popen is not None and isinstance(err, (P.PeerTimeout, P.ProtocolError)):
            self.popen.kill()           # a hung or confused server of ours is not left running
        if self.popen is not None:
            try:
                self.popen.wait(self.timeout_s)
            except subprocess.TimeoutExpired:
                pass
        tail = self.log_tail()
        ended = self.peer.exit_text()
        msg = (str(err) + (f"; the server process was {ended}" if ended.startswith("killed") else
                           f"; the server process ended with {ended}" if ended else "")
               + (f"\n--- simulator server log (tail) ---\n{tail}" if tail else ""))
        self.broken = msg
        self._release(peer_gone=not self.peer.alive())
        return type(err)(msg)

    def _release(self, peer_gone: bool):
        if self.chan is not None:
            self.chan.close()
            self.chan = None
        if self.block is not None:
            self.block.close()
            self.block = None
        if peer_gone and self.fifo_dir:         # the survivor removes what the dead side left
            try:
                info = C.read_info(self.fifo_dir)
            except P.IPCError:
                info, peer_gone = None, False   # not a file we understand: leave the directory alone
            if info is not None and C.simulator_alive(self.fifo_dir, int(info["pid"])):
                peer_gone = False               # someone else's live server: leave its files alone
            elif info is not None:
                C.unlink_segment(info.get("shm_name"))
            if peer_gone:
                C.remove_files(self.fifo_dir)
        if self.owned_dir and self.fifo_dir:
            shutil.rmtree(self.fifo_dir, ignore_errors=True)
        self.closed = True

    def close(self):
        if self.closed:
            return
        if self.ready and not self.broken and self.chan is not None:
            try:
                self.request(T.SHUTDOWN, timeout_s=self.timeout_s)
            except Exception:
                pass                    # fail() has already cleaned up
            if self.closed:
                return
        if self.popen is not None:      # our own server exits after its one session
            try:
                self.popen.wait(self.timeout_s)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(self.timeout_s)
        # a server we did not start may go on serving other sessions: its files are its own
        self._release(peer_gone=not self.peer.alive())


class RemoteSim:
    """A batched simulator served by another process over the FIFO + shared-memory protocol.

    Same interface as ``fe3lite.Simulator`` (batch_size, config, device, n_actions, params,
    state, flags, obs, reset, auto_reset, step, flyout, column, phase/connected/terminated/truncated/reward,
    snapshot/load_snapshot) plus ``ping``, ``close`` and the shared input buffers
    ``action_buffer`` (int64 (B,)), ``scenario_buffer`` (float32 (B, 16)), ``mask_buffer``
    (bool (B,)): a caller that writes its actions straight into ``action_buffer`` saves a copy.

    fifo_dir: None starts a private server (``python -m fe3lite.serve``) in a new temporary
    directory, removed on close; a path connects to the simulator serving that directory.
    timeout_s: limit for the handshake and for noticing a dead or stalled peer (default 5 s; a
    peer that dies is in practice noticed within 50 ms). reply_timeout_s: the longest a live
    simulator may take over one request (a long fly-out included) before it counts as hung.
    start_timeout_s: how long a spawned server may take to start (imports, Taichi init).
    spin_s: watch the pipe this long without sleeping before blocking in poll (default 0: block
    at once, as the memorandum's reads do; a few tens of microseconds can shave the wake-up of
    an idle core off short requests on a machine with a core to spare).
    """

    def __init__(self, batch_size: int, config: SimConfig | None = None, *, device=None, fifo_dir=None,
                 timeout_s: float = 5.0, reply_timeout_s: float = 600.0, start_timeout_s: float = 120.0,
                 spin_s: float = 0.0, server_args=(), python: str | None = None):
        if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 1:
            raise ValueError(f"batch_size={batch_size!r} is invalid: must be an int >= 1")
        self.config = config if config is not None else SimConfig()
        if not isinstance(self.config, SimConfig):
            raise TypeError(f"config: expected a SimConfig, got {type(self.config).__name__}")
        if self.config.multi:
            raise ValueError(f"config: SimConfig.n_intruders={self.config.n_intruders}, obs_intruders="
                             f"{self.config.obs_intruders}: the process-separated mode serves pairwise scenarios only "
                             "(n_intruders=1, obs_intruders=0); use the in-process simulator")
        if self.config.obs_ownship:
            raise ValueError("config: SimConfig.obs_ownship=True: the process-separated mode serves the Table-2 "
                             "observation only (obs_ownship=False); use the in-process simulator")
        for name, v in (("timeout_s", timeout_s), ("reply_timeout_s", reply_timeout_s),
                        ("start_timeout_s", start_timeout_s)):
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not 0 < v < 1e7:
                raise ValueError(f"{name}={v!r} is invalid: must be a finite number of seconds in (0, 1e7)")
        if not isinstance(spin_s, (int, float)) or isinstance(spin_s, bool) or not 0 <= spin_s <= 1:
            raise ValueError(f"spin_s={spin_s!r} is invalid: must be a number in [0, 1] (seconds)")
        self.device = torch.device(device) if device is not None else _default_device()
        if self.device.type not in ("cpu", "cuda"):
            raise ValueError(f"device={self.device} is invalid: must be 'cpu' or a 'cuda' device")
        if self.device.type == "cuda" and self.device.index is None:
            self.device = torch.device("cuda", runtime.TAICHI_CUDA_INDEX)
        self.batch_size = batch_size
        self.n_actions = self.config.n_actions
        self.timeout_s = timeout_s
        self.spin_s = spin_s
        popen, owned = None, fifo_dir is None
        if owned:
            fifo_dir = tempfile.mkdtemp(prefix="fe3lite-ipc-")
            popen = self._spawn(fifo_dir, server_args, python or sys.executable, start_timeout_s)
        self.fifo_dir = os.path.abspath(fifo_dir)
        self._views = {}
        s = self._session = _Session(self.fifo_dir, owned, popen, timeout_s, reply_timeout_s, self.device)
        self._finalizer = weakref.finalize(self, s.close)
        try:
            self._connect(start_timeout_s if owned else timeout_s)
        except BaseException as e:
            if isinstance(e, (P.PeerDied, P.PeerTimeout)) and not s.closed:
                raise s.fail(e) from None
            s.close()
            raise

    # ----------------------------------------------------------------- start-up ---
    @staticmethod
    def _spawn(fifo_dir, server_args, python, start_timeout_s):
        import fe3lite

        env = dict(os.environ)
        root = os.path.dirname(os.path.dirname(os.path.abspath(fe3lite.__file__)))
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        rt = getattr(runtime, "_runtime", None)
        arch = rt.backend if rt is not None else os.environ.get("FE3LITE_ARCH", "auto")
        cmd = [python, "-m", "fe3lite.serve", "--fifo-dir", fifo_dir, "--arch", arch,
               "--parent-pid", str(os.getpid()), "--remove-dir", "--accept-timeout-s", str(start_timeout_s),
               *map(str, server_args)]
        with open(os.path.join(fifo_dir, P.LOG), "wb") as log:
            return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=log, env=env)

    def _wait_info(self, wait_s):
        """Wait for the simulator's info file; (info, pid). While the simulator is still busy
        with another live client, wait for it to become free, up to the same deadline."""
        s = self._session
        deadline = time.monotonic() + wait_s
        while True:
            info = C.read_info(self.fifo_dir)
            busy = stale = None
            if info is not None:
                pid = int(info["pid"])
                other = int(info.get("client_pid", "0") or 0)
                if not C.simulator_alive(self.fifo_dir, pid):
                    stale = pid             # left by a crash; a starting server will replace it
                elif other and C.pid_alive(other):
                    busy = other
                elif s.popen is None or pid == s.popen.pid:
                    return info, pid
            if s.popen is not None and s.popen.poll() is not None:
                raise P.PeerDied(f"the simulator server ({s.peer.describe()}) ended during start-up")
            if time.monotonic() >= deadline:
                if stale:
                    raise P.IPCError(f"stale FIFO directory {self.fifo_dir}: the simulator (pid {stale}) "
                                     f"recorded in {P.INFO} is not running (or is not a simulator "
                                     f"holding {P.TO_SIM}); starting a server on it "
                                     f"(python -m fe3lite.serve --fifo-dir {self.fifo_dir}) recovers it")
                if busy:
                    raise P.IPCError(f"the simulator on {self.fifo_dir} (pid {pid}) is serving client pid "
                                     f"{busy}; one simulator serves one agent at a time")
                if s.popen is not None:
                    raise P.PeerTimeout(f"the simulator server did not start within {wait_s:g} s")
                raise P.IPCError(f"no simulator is serving {self.fifo_dir}: {P.INFO} did not appear within "
                                 f"{wait_s:g} s (start one with: python -m fe3lite.serve --fifo-dir "
                                 f"{self.fifo_dir})")
            time.sleep(0.005)

    def _connect(self, wait_s):
        s = self._session
        info, pid = self._wait_info(wait_s)
        s.peer.pid = pid
        deadline = time.monotonic() + self.timeout_s
        wfd = C.open_write(os.path.join(self.fifo_dir, P.TO_SIM), deadline, s.peer)
        try:
            rfd = C.open_read(os.path.join(self.fifo_dir, P.TO_AGENT))
        except BaseException:
            os.close(wfd)
            raise
        s.chan = C.Channel(rfd, wfd, s.peer, spin_s=self.spin_s)
        hello = P.hello_fields(client_pid=os.getpid(), batch_size=self.batch_size,
                               device=_device_text(self.device), config=to_dict(self.config))
        s.seq = 1
        s.chan.send(P.encode(T.HELLO, s.seq, body=P.encode_fields(hello)), self.timeout_s)
        reply = s.chan.recv(self.timeout_s, what="HELLO")
        if reply.type == T.REFUSE:      # REFUSE reads the same in every protocol version
            raise P.HandshakeRefused(f"the simulator refused the handshake: {reply.text()}")
        if reply.version != P.VERSION:
            self._refuse(P.version_refusal(reply.version, "server", "client"))
        if reply.type != T.WELCOME or reply.seq != s.seq:
            raise P.ProtocolError(f"expected WELCOME #{s.seq}, got {reply.name} #{reply.seq}")
        fields = P.parse_fields(reply.body)
        table = P.buffer_table(self.batch_size)
        size = P.total_bytes(table)
        expect = {"batch_size": self.batch_size, "device": _device_text(self.device),
                  "n_actions": self.n_actions, "total_bytes": size}
        for key, want in expect.items():
            got = P.single(fields, key, "WELCOME")
            if key == "device" and self.device.type == "cpu" and got == "cpu":
                continue
            if got != str(want):
                self._refuse(f"{key}: the client expects {want}, the simulator answered {got}")
        s.peer.pid = P.single_int(fields, "server_pid", "WELCOME", low=1)
        memory = P.single(fields, "memory", "WELCOME")
        if memory == "posix_shm" and self.device.type == "cpu":
            s.block = M.open_cpu(fields, size)
            s.block.unlink()       # both sides have it mapped: the name is no longer needed
        elif memory == "cuda_ipc" and self.device.type == "cuda":
            s.block = M.open_cuda(fields, size, self.device)
        else:
            self._refuse(f"memory: {memory!r} cannot be opened by a client on {self.device} "
                         "(allowed: posix_shm on cpu, cuda_ipc on cuda)")
        v = M.views(s.block.raw, table)
        self._views = {**v, "mask": v["mask"].view(torch.bool)}
        self.server_pid = s.peer.pid
        s.ready = True

    def _refuse(self, reason: str):
        s = self._session
        try:
            s.chan.send(P.encode(T.REFUSE, s.seq, body=reason.encode()), self.timeout_s)
        except P.IPCError:
            pass
        raise P.HandshakeRefused(f"handshake refused by the client: {reason}")

    # ------------------------------------------------------------------ interface ---
    def _buffer(name, doc):         # a property factory, used in the class body only
        def get(self):
            self._session.check_open()      # a closed or failed session hands out no buffer
            return self._views[name]
        return property(get, doc=doc)

    params = _buffer("params", "float32 (N_PARAMS,): the simulator's parameter vector (shared)")
    state = _buffer("state", "float32 (B, len(STATE)): per-scenario state (shared)")
    flags = _buffer("flags", "int32 (B, len(FLAGS)): per-scenario flags (shared)")
    obs = _buffer("obs", "float32 (B, OBS_DIM): observation (shared)")
    action_buffer = _buffer("action", "int64 (B,): action indices read by STEP (shared)")
    scenario_buffer = _buffer("scenarios", "float32 (B, 16): scenario rows read by RESET (shared)")
    mask_buffer = _buffer("mask", "bool (B,): row mask read by RESET and FLYOUT (shared)")
    del _buffer

    column = Simulator.column
    phase = Simulator.phase
    connected = Simulator.connected
    terminated = Simulator.terminated
    truncated = Simulator.truncated
    reward = Simulator.reward
    scenario_tensor = Simulator.scenario_tensor
    n_intruders = Simulator.n_intruders
    buffers = Simulator.buffers
    copy_rows = Simulator.copy_rows
    snapshot = Simulator.snapshot
    load_snapshot = Simulator.load_snapshot

    def _set_mask(self, mask):
        if mask is None:
            self.mask_buffer.fill_(True)
        else:
            check_tensor("mask", mask, dtype=torch.bool, shape=(self.batch_size,), device=self.device)
            self.mask_buffer.copy_(mask)

    def reset(self, scenarios, mask=None, *, check: bool = True):
        """As ``Simulator.reset``: the rows go into the shared ``scenarios`` buffer, the simulator
        process loads them (validating them first when check is True)."""
        src = self.scenario_tensor(scenarios)
        check_tensor("scenarios", src, dtype=torch.float32, shape=(self.batch_size, len(SCENARIO)),
                     device=self.device)
        self._set_mask(mask)
        if src.data_ptr() != self.scenario_buffer.data_ptr():
            self.scenario_buffer.copy_(src)
        self._session.request(T.RESET, P.FLAG_VALIDATE if check else 0)
        return self.obs

    def auto_reset(self, scenarios, *, check: bool = True):
        """As ``Simulator.auto_reset``, sent as the masked reset ``reset(scenarios, ~connected)``
        (the protocol's RESET carries a mask), with the same results."""
        return self.reset(scenarios, ~self.connected, check=check)

    def step(self, action: torch.Tensor, *, check: bool = True):
        """As ``Simulator.step``: the indices go into the shared ``action`` buffer (no copy if
        ``action`` is ``action_buffer``), STEP is sent, and DONE means the buffers are updated."""
        check_tensor("action", action, dtype=torch.int64, shape=(self.batch_size,), device=self.device)
        if action.data_ptr() != self.action_buffer.data_ptr():
            self.action_buffer.copy_(action)
        self._session.request(T.STEP, P.FLAG_VALIDATE if check else 0)
        return self.obs

    def flyout(self, mask=None, max_steps: int | None = None):
        """As ``Simulator.flyout``."""
        if max_steps is not None and (not isinstance(max_steps, int) or isinstance(max_steps, bool)
                                      or not 1 <= max_steps <= 2 ** 31 - 1):
            raise ValueError(f"max_steps={max_steps!r} is invalid: must be an int in 1..2147483647")
        self._set_mask(mask)
        self._session.request(T.FLYOUT, max_steps or 0)

    def ping(self):
        """One empty round trip (PING -> DONE): the protocol's own latency."""
        self._session.request(T.PING)

    # ------------------------------------------------------------------ lifetime ---
    @property
    def closed(self) -> bool:
        return self._session.closed

    @property
    def pipe_bytes(self) -> tuple:
        """(bytes sent, bytes received) on the pipes so far: messages only, never state."""
        c = self._session.chan
        return (c.bytes_sent, c.bytes_received) if c is not None else (0, 0)

    def close(self):
        """Shut the simulator down (SHUTDOWN -> DONE) and release the block, pipes and files.
        Every later call, and reading ``state``/``flags``/``obs``/``params``, raises
        ``PeerDied``; tensor views taken earlier stay readable (CPU) until dropped."""
        self._finalizer()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self):
        state = "closed" if self.closed else f"server pid {self.server_pid}"
        return f"RemoteSim(batch_size={self.batch_size}, device={self.device}, {state}, fifo_dir={self.fifo_dir!r})"
