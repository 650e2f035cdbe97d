"""The simulator side of the protocol: owns a Taichi ``Simulator`` whose buffers are the shared block.

One server process serves one agent session at a time (``sessions`` of them, default 1)
and then exits:

1. initialise Taichi, make the FIFO directory ready (recovering what a crashed run left,
   refusing a directory a live simulator uses), create both FIFOs, open ``to_sim`` for
   reading, write ``server.info``;
2. wait for HELLO; check protocol version, batch size, device, config and the buffer layout,
   answering REFUSE with what differs, or allocate the shared block, point the simulator's
   tensors at it and answer WELCOME;
3. serve RESET / STEP / FLYOUT / PING until SHUTDOWN, running the kernels in place on the
   shared tensors and answering DONE (or ERROR, with the buffers untouched); a session also
   ends when its client dies; the next one starts at 2 with a fresh block;
4. remove the segment, the FIFOs and the info file on every way out (``finally``, ``atexit``,
   SIGTERM/SIGINT/SIGHUP); a client that dies is noticed within a poll slice.
"""

import atexit
import json
import os
import signal
import sys
import threading
import time
import traceback

import torch

from .. import runtime
from ..config import ConfigError, SimConfig, from_dict
from ..sim import Simulator
from . import channel as C
from . import memory as M
from . import protocol as P

EXIT_OK, EXIT_INTERNAL, EXIT_STARTUP, EXIT_PEER, EXIT_HANDSHAKE = 0, 1, 2, 3, 4


class _Refuse(Exception):
    pass


class Server:
    """Serve agent sessions on ``fifo_dir``, one at a time (see module docstring)."""

    def __init__(self, fifo_dir: str, *, arch: str = "auto", accept_timeout_s: float | None = None,
                 parent_pid: int | None = None, remove_dir: bool = False, timeout_s: float = 5.0,
                 sessions: int = 1, spin_s: float = 0.0, log=None):
        self.fifo_dir = os.path.abspath(fifo_dir)
        self.arch = arch
        self.accept_timeout_s = accept_timeout_s
        self.parent_pid = parent_pid
        self.remove_dir = remove_dir
        self.timeout_s = timeout_s
        self._log = log or (lambda s: print(f"fe3lite.serve[{os.getpid()}]: {s}", file=sys.stderr, flush=True))
        self.chan = None
        self.block = None
        self.sim = self.views = self.mask = None
        self._listening = False
        self._cleaned = False
        self._client_gone = False       # the agent died: nobody will read server.log any more
        self._parent_gone = False
        self._rfd = None
        self.sessions = sessions
        self.spin_s = spin_s

    # ------------------------------------------------------------------ lifecycle ---
    def run(self) -> int:
        """Serve ``sessions`` sessions (0: until a signal); returns the process exit status,
        that of the last session."""
        atexit.register(self.cleanup)
        old = {}
        if threading.current_thread() is threading.main_thread():
            old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}
        try:
            try:
                rt = runtime.init(self.arch)
                self.device = rt.device
                self._listen()
            except (P.IPCError, OSError, runtime.BackendUnavailable) as e:
                self._log(f"cannot start: {e}")
                return EXIT_STARTUP
            served, status = 0, EXIT_OK
            while self.sessions == 0 or served < self.sessions:
                served += 1
                status = self._session()
                if self._parent_gone:
                    break
            return status
        except SystemExit as e:
            return e.code if isinstance(e.code, int) else EXIT_INTERNAL
        except Exception:
            self._log("internal error:\n" + traceback.format_exc())
            return EXIT_INTERNAL
        finally:
            self.cleanup()
            for sig, h in old.items():
                signal.signal(sig, h)

    def _session(self) -> int:
        """One agent session: handshake, requests until SHUTDOWN; its exit status."""
        try:
            try:
                self._accept()
            except _Refuse as e:
                self._log(f"handshake refused: {e}")
                return EXIT_HANDSHAKE
            except P.PeerTimeout as e:
                self._log(f"handshake failed: {e}")
                return EXIT_HANDSHAKE
            except (P.PeerDied, P.ProtocolError) as e:
                self._client_gone = isinstance(e, P.PeerDied)
                self._log(f"handshake failed: {e}")
                return EXIT_PEER
            try:
                self._serve()
            except _Refuse as e:
                self._log(f"the client refused the handshake: {e}")
                return EXIT_HANDSHAKE
            except (P.PeerDied, P.PeerTimeout) as e:
                self._client_gone = isinstance(e, P.PeerDied)
                self._log(f"{e}; ending the session")
                return EXIT_PEER
            except P.ProtocolError as e:
                self._log(f"protocol error: {e}; ending the session")
                self._farewell(f"ProtocolError: protocol error on {P.TO_SIM}: {e}")
                return EXIT_PEER
            return EXIT_OK
        finally:
            self._end_session()

    def _end_session(self):
        """Release the session's block and pipes; the directory stays ready for the next one."""
        if self.chan is not None:
            self.chan.close()
            self.chan = None
            self._rfd = None
        # drop every view first, so that the mapping can really be unmapped
        self.sim = self.views = self.mask = None
        if self.block is not None:
            self.block.close()
            self.block = None
        for k in ("shm_name", "client_pid"):
            self._info.pop(k, None)

    def _farewell(self, text: str):
        """Tell the agent why the session ends (ERROR #0, docs/protocol.md §3), so that it reports
        the cause rather than a closed pipe; best effort, the agent may be gone."""
        try:
            self.chan.send(P.encode(P.MsgType.ERROR, 0, 0, text.encode()[:4096]), self.timeout_s)
        except (P.IPCError, OSError):
            pass

    def _on_signal(self, signum, frame):
        self._log(f"received {signal.Signals(signum).name}; cleaning up and exiting")
        raise SystemExit(128 + signum)

    def cleanup(self):
        """Remove everything this server created (idempotent; safe from atexit and signals)."""
        if self._cleaned:
            return
        self._cleaned = True
        if self.chan is not None:
            self.chan.close()
        if self._rfd is not None:
            try:
                os.close(self._rfd)
            except OSError:
                pass
        if self.block is not None:
            self.block.close()
        if self._listening:
            # the log of a server spawned by RemoteSim stays for the client to report, unless
            # the client is gone; then this survivor removes the directory too
            gone = self.remove_dir and self._client_gone
            C.remove_files(self.fifo_dir, keep_log=not gone)
            if gone:
                C.remove_dir_if_empty(self.fifo_dir)

    # ------------------------------------------------------------------ start-up ---
    def _listen(self):
        os.makedirs(self.fifo_dir, mode=0o700, exist_ok=True)
        removed = C.recover_dir(self.fifo_dir)
        if removed:
            self._log(f"recovered stale FIFO directory {self.fifo_dir}: removed " + ", ".join(removed))
        self._listening = True
        os.mkfifo(os.path.join(self.fifo_dir, P.TO_SIM), 0o600)
        os.mkfifo(os.path.join(self.fifo_dir, P.TO_AGENT), 0o600)
        self._info = {"pid": os.getpid(), "protocol": P.VERSION, "device": self._device_text()}

    def _device_text(self) -> str:
        return "cpu" if self.device.type == "cpu" else f"cuda:{self.device.index}"

    def _accept(self):
        """Wait for HELLO; answer WELCOME or REFUSE."""
        parent = C.Peer("parent process", pid=self.parent_pid)
        if self._rfd is None:           # a fresh read end: no hang-up left over from the last writer
            self._rfd = C.open_read(os.path.join(self.fifo_dir, P.TO_SIM))
        # only now, with a reader on to_sim, do clients see this server as free
        C.write_info(self.fifo_dir, self._info)
        deadline = None if self.accept_timeout_s is None else time.monotonic() + self.accept_timeout_s
        while True:
            chan = C.Channel(self._rfd, None, parent)
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                hello = chan.recv(left, what="HELLO")
                break
            except P.PeerDied:
                if not parent.alive():
                    self._client_gone = self._parent_gone = True
                    raise P.PeerTimeout(f"the {parent.describe()} that started this server ended "
                                        "before a client connected") from None
                # a writer came and went without a HELLO (a liveness probe, a dead client):
                # reopen so that poll stops reporting the hang-up, and keep listening
                os.close(self._rfd)
                self._rfd = C.open_read(os.path.join(self.fifo_dir, P.TO_SIM))
            except P.PeerTimeout:
                raise P.PeerTimeout(f"no client connected within {self.accept_timeout_s:g} s") from None
        fields = None
        reason = None
        if hello.version != P.VERSION:
            reason = P.version_refusal(hello.version, "client", "server")
        elif hello.type != P.MsgType.HELLO:
            reason = f"expected HELLO as the first message, got {hello.name}"
        else:
            try:
                fields = P.parse_fields(hello.body)
                client_pid = P.single_int(fields, "client_pid", "HELLO", low=1)
            except P.ProtocolError as e:
                reason = str(e)
        client = C.Peer("client", pid=client_pid if reason is None else None)
        wfd = C.open_write(os.path.join(self.fifo_dir, P.TO_AGENT), time.monotonic() + self.timeout_s, client)
        self.chan = C.Channel(self._rfd, wfd, client, spin_s=self.spin_s)
        if reason is None:
            try:
                welcome = self._setup(fields)
            except _Refuse as e:
                reason = str(e)
            except Exception as e:      # a bug or a resource failure: tell the client, then fail
                reason = f"the simulator failed to set up the session: {type(e).__name__}: {e}"
                self._log(traceback.format_exc())
        if reason is not None:
            self.chan.send(P.encode(P.MsgType.REFUSE, hello.seq, body=reason.encode()), self.timeout_s)
            raise _Refuse(reason)
        self.chan.send(P.encode(P.MsgType.WELCOME, hello.seq, body=P.encode_fields(welcome)), self.timeout_s)
        self._log(f"serving client pid {client_pid}: batch_size {self.sim.batch_size} on {self._device_text()}")

    def _setup(self, fields) -> list:
        """Check HELLO's fields, build the simulator on the shared block; WELCOME's fields."""
        try:
            batch_size = P.single_int(fields, "batch_size", "HELLO", low=1)
            device = P.single(fields, "device", "HELLO")
            config_text = P.single(fields, "config", "HELLO")
        except P.ProtocolError as e:
            raise _Refuse(str(e)) from None
        mine = self._device_text()
        if device.split(":")[0] != mine.split(":")[0] or (":" in device and device != mine):
            raise _Refuse(f"device: the client wants {device}, this server runs on {mine} "
                          "(start it with --arch matching the client)")
        try:
            config = from_dict(SimConfig, json.loads(config_text))
        except (ValueError, TypeError, ConfigError) as e:
            raise _Refuse(f"config: {e}") from None
        if config.multi:
            raise _Refuse(f"config: SimConfig.n_intruders={config.n_intruders}, obs_intruders={config.obs_intruders}: "
                          "the process-separated mode serves pairwise scenarios only (n_intruders=1, obs_intruders=0)")
        if config.obs_ownship:
            raise _Refuse("config: SimConfig.obs_ownship=True: the process-separated mode serves the Table-2 "
                          "observation only (obs_ownship=False)")
        table = P.buffer_table(batch_size)
        theirs = P.parse_layout(fields, "HELLO")
        ours = P.parse_layout(P.layout_fields(table), "server")
        diffs = P.layout_differences(theirs, ours)
        if diffs:
            raise _Refuse("layout mismatch (client vs server): " + "; ".join(diffs[:12])
                          + (f"; and {len(diffs) - 12} more" if len(diffs) > 12 else ""))
        size = P.total_bytes(table)
        sim = Simulator(batch_size, config, device=self.device)
        if self.device.type == "cuda":
            self.block, mem_fields = M.create_cuda(size, self.device)
        else:
            self.block, mem_fields = M.create_cpu(size)
            self._info["shm_name"] = self.block.shm_name
        v = M.views(self.block.raw, table)
        v["params"].copy_(sim.params)
        # the simulator's kernels now run in place on the shared block
        sim.params, sim.state, sim.flags, sim.obs = v["params"], v["state"], v["flags"], v["obs"]
        # the peer's mask bytes are read as "nonzero = take part" into a real bool tensor: a byte
        # other than 0/1 viewed as bool (or as Taichi's u1) is undefined behaviour
        self.views, self.mask = v, torch.zeros(batch_size, dtype=torch.bool, device=self.device)
        self.sim = sim
        M.sync(self.device)
        self._info["client_pid"] = self.chan.peer.pid
        C.write_info(self.fifo_dir, self._info)
        return ([("server_pid", os.getpid()), ("batch_size", batch_size), ("device", mine),
                 ("n_actions", sim.n_actions), ("total_bytes", size)] + mem_fields)

    # ------------------------------------------------------------------ session ---
    def _read_mask(self) -> torch.Tensor:
        """The mask buffer as bool: any nonzero byte counts as 1 (one elementwise op, no host sync)."""
        return torch.ne(self.views["mask"], 0, out=self.mask)

    def _serve(self):
        T = P.MsgType
        first = True
        while True:
            msg = self.chan.recv(None)
            if first:       # the client has mapped the block: its name is no longer needed
                self.block.unlink()
                self._info.pop("shm_name", None)
                C.write_info(self.fifo_dir, self._info)
                first = False
            if msg.version != P.VERSION:
                raise P.ProtocolError(P.version_refusal(msg.version, "client", "server"))
            if msg.type == T.REFUSE:
                raise _Refuse(msg.text())
            error = None
            try:
                if msg.type == T.STEP:
                    self.sim.step(self.views["action"], check=bool(msg.arg & P.FLAG_VALIDATE))
                elif msg.type == T.RESET:
                    self.sim.reset(self.views["scenarios"], self._read_mask(), check=bool(msg.arg & P.FLAG_VALIDATE))
                elif msg.type == T.FLYOUT:
                    self.sim.flyout(self._read_mask(), max_steps=msg.arg or None)
                elif msg.type in (T.PING, T.SHUTDOWN):
                    pass
                else:
                    error = f"ProtocolError: unexpected {msg.name} during the session"
                # one device sync: Taichi launches into the GPU's primary context, which torch
                # uses too, so torch's sync also waits for Taichi's (asynchronous) kernels
                M.sync(self.device)
            except Exception as e:      # reported to the agent; the session goes on
                error = f"{type(e).__name__}: {e}"
            if error is not None:
                self.chan.send(P.encode(T.ERROR, msg.seq, msg.type, error.encode()), self.timeout_s)
            else:
                self.chan.send(P.encode(T.DONE, msg.seq, msg.type), self.timeout_s)
            if msg.type == T.SHUTDOWN:
                self._log("shutdown requested by the client")
                return


def serve(fifo_dir: str, **kwargs) -> int:
    """Run a server on fifo_dir until its session ends; returns the exit status."""
    return Server(fifo_dir, **kwargs).run()
