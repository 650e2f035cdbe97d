"""Moving protocol messages through the two FIFOs, watching the peer, owning the files.

- ``Channel``: a read FIFO and a write FIFO, both non-blocking. ``send`` never blocks
  (a full pipe is waited on with ``poll`` and a deadline); ``recv`` waits with ``poll`` in
  short slices, so that a peer that dies is noticed within one slice even when its pipe end
  stays open (a forked child holding the descriptor), and a live peer that does not answer
  is given up after the caller's deadline.
- ``Peer``: who is on the other side (pid, and the ``Popen`` when we spawned it), and whether
  it still runs (a zombie does not).
- Shared-memory segments (POSIX ``shm_open``) and the FIFO directory: creation, stale
  detection and removal. Every remover ignores files that are already gone, so both sides
  may clean up, in any order, on any exit path.
"""

import errno
import mmap
import os
import secrets
import select
import stat
import time

from . import protocol as P

try:                                     # the stdlib's binding of shm_open/shm_unlink
    import _posixshmem
except ImportError:                      # pragma: no cover - non-POSIX platforms
    _posixshmem = None

POLL_SLICE_S = 0.05                      # peer liveness is checked at least this often while waiting


# ------------------------------------------------------------------- processes -------
def pid_alive(pid: int) -> bool:
    """True if a process with this pid exists and is not a zombie."""
    if pid is None or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            data = f.read()
        return data[data.rindex(b")") + 2:data.rindex(b")") + 3] != b"Z"
    except (OSError, ValueError):
        return True


class Peer:
    """The process on the other end of the pipes."""

    def __init__(self, role: str, pid: int | None = None, popen=None):
        self.role = role            # "server" or "client", for messages
        self.pid = pid if pid is not None else (popen.pid if popen is not None else None)
        self.popen = popen

    def alive(self) -> bool:
        if self.popen is not None and self.popen.poll() is not None:
            return False
        return self.pid is None or pid_alive(self.pid)

    def describe(self) -> str:
        return f"{self.role} pid {self.pid}"

    def exit_text(self) -> str:
        """How a process we spawned ended ('' if unknown or still running)."""
        rc = None if self.popen is None else self.popen.returncode
        if rc is None:
            return ""
        return f"killed by signal {-rc}" if rc < 0 else f"exit status {rc}"


# --------------------------------------------------------------------- channel -------
def open_read(path: str) -> int:
    """Open a FIFO's read end without blocking (always succeeds while the FIFO exists)."""
    return os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)


def open_write(path: str, deadline: float, peer: Peer | None = None) -> int:
    """Open a FIFO's write end without blocking, retrying until a reader has it open."""
    while True:
        try:
            return os.open(path, os.O_WRONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        except OSError as e:
            if e.errno != errno.ENXIO:          # ENXIO: no reader yet
                raise
        if peer is not None and not peer.alive():
            raise P.PeerDied(f"the {peer.describe()} ended before opening {path} for reading")
        if time.monotonic() >= deadline:
            raise P.PeerTimeout(f"nobody opened {path} for reading in time (is the simulator running?)")
        time.sleep(0.005)


class Channel:
    """One endpoint of the protocol: reads ``rfd``, writes ``wfd``, watches ``peer``.

    spin_s: before sleeping in ``poll``, a reader checks the pipe without blocking for up to
    this long. An answer that comes within the window is taken without the process going
    idle, which matters on virtual machines, where waking an idle vCPU costs tens of
    microseconds and slows the next Taichi launch (measured: ~2x for a 100 us launch).
    """

    def __init__(self, rfd: int, wfd: int | None, peer: Peer, spin_s: float = 0.0):
        self.rfd, self.wfd, self.peer = rfd, wfd, peer
        self.spin_s = spin_s
        self._poll = select.poll()
        self._poll.register(rfd, select.POLLIN)
        self.bytes_sent = 0
        self.bytes_received = 0

    def close(self):
        for fd in (self.rfd, self.wfd):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.rfd = self.wfd = None

    def _dead(self, what: str) -> P.PeerDied:
        return P.PeerDied(f"the {self.peer.describe()} is gone ({what})")

    def send(self, data: bytes, timeout_s: float):
        view, deadline = memoryview(data), None
        while view:
            try:
                n = os.write(self.wfd, view)
                view = view[n:]
                self.bytes_sent += n
                continue
            except BlockingIOError:
                pass
            except BrokenPipeError:
                raise self._dead("its read pipe is closed") from None
            deadline = deadline or time.monotonic() + timeout_s
            if not self.peer.alive():
                raise self._dead("process ended")
            if time.monotonic() >= deadline:
                raise P.PeerTimeout(f"the {self.peer.describe()} has not read its pipe for {timeout_s:g} s")
            p = select.poll()
            p.register(self.wfd, select.POLLOUT)
            p.poll(POLL_SLICE_S * 1000)

    def _read_exact(self, n: int, deadline: float | None, timeout_s: float | None, what: str) -> bytes:
        chunks, have = [], 0
        spin_until = time.perf_counter() + self.spin_s if self.spin_s > 0 else 0.0
        while have < n:
            events = self._poll.poll(0)
            while not events and time.perf_counter() < spin_until:
                events = self._poll.poll(0)
            if not events:
                events = self._poll.poll(POLL_SLICE_S * 1000)
            if events:
                try:
                    chunk = os.read(self.rfd, n - have)
                except BlockingIOError:
                    continue
                if not chunk:
                    raise self._dead("its write pipe closed" + (" mid-message" if have else ""))
                chunks.append(chunk)
                have += len(chunk)
                continue
            if not self.peer.alive():
                raise self._dead("process ended")
            if deadline is not None and time.monotonic() >= deadline:
                raise P.PeerTimeout(f"no answer from the {self.peer.describe()} to {what} within "
                                    f"{timeout_s:g} s (it is still running)")
        self.bytes_received += n
        return b"".join(chunks)

    def recv(self, timeout_s: float | None, what: str = "the request") -> P.Message:
        """The next message; waits while the peer lives, at most timeout_s (None: no limit)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        raw = self._read_exact(P.HEADER_SIZE, deadline, timeout_s, what)
        version, msg_type, seq, arg, body_len = P.decode_header(raw)
        body = self._read_exact(body_len, deadline, timeout_s, what) if body_len else b""
        return P.Message(msg_type, seq, arg, body, version)


# -------------------------------------------------------------- shared memory -------
def new_segment_name() -> str:
    return f"{P.SHM_PREFIX}{os.getpid()}-{secrets.token_hex(4)}"


def create_segment(name: str, size: int) -> mmap.mmap:
    """Create (exclusively), size and map a POSIX shared-memory segment, zero-filled."""
    fd = _posixshmem.shm_open(name, os.O_CREAT | os.O_EXCL | os.O_RDWR, mode=0o600)
    try:
        os.ftruncate(fd, size)
        return mmap.mmap(fd, size)
    except BaseException:
        unlink_segment(name)
        raise
    finally:
        os.close(fd)


def open_segment(name: str, size: int) -> mmap.mmap:
    """Map an existing segment; refuses one smaller than ``size``."""
    try:
        fd = _posixshmem.shm_open(name, os.O_RDWR, mode=0o600)
    except FileNotFoundError:
        raise P.ProtocolError(f"shared-memory segment {name!r} named in WELCOME does not exist") from None
    try:
        have = os.fstat(fd).st_size
        if have < size:
            raise P.ProtocolError(f"shared-memory segment {name!r} has {have} bytes, WELCOME says {size}")
        return mmap.mmap(fd, size)
    finally:
        os.close(fd)


def unlink_segment(name: str | None) -> bool:
    """Remove a segment's name (mappings stay valid until unmapped). True if it existed."""
    if not name:
        return False
    try:
        _posixshmem.shm_unlink(name)
        return True
    except FileNotFoundError:
        return False


def close_mapping(mm):
    """Let go of a mapping. It is unmapped when the last tensor viewing it goes: a
    ``torch.frombuffer`` view holds a reference to the mmap object but no buffer export, so
    ``mm.close()`` would unmap under a live view and a later read of it would segfault."""
    del mm


# ------------------------------------------------------------- FIFO directory -------
def read_info(fifo_dir: str) -> dict | None:
    """The directory's ``server.info`` (None if there is none); IPCError if it is not one."""
    path = os.path.join(fifo_dir, P.INFO)
    try:
        with open(path, "rb") as f:
            data = f.read(1 << 16)
    except FileNotFoundError:
        return None
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise P.IPCError(f"{path} is malformed: not ASCII text; remove it if no simulator uses "
                         "this directory") from None
    return P.read_info(text, where=path)


def holds_file(pid: int, path: str) -> bool | None:
    """Whether process ``pid`` has ``path`` open (from /proc/<pid>/fd); None if that cannot be
    read (no /proc, another user's process)."""
    target = os.path.realpath(path)
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except FileNotFoundError:
        return False if os.path.isdir("/proc/self/fd") else None
    except OSError:
        return None
    for fd in fds:
        try:
            if os.readlink(f"/proc/{pid}/fd/{fd}") == target:
                return True
        except OSError:
            continue
    return False


def simulator_alive(fifo_dir: str, pid: int, settle_s: float = 0.0) -> bool:
    """True if ``pid`` is a running simulator serving ``fifo_dir``: alive, not a zombie, and
    holding the directory's ``to_sim.fifo`` open (a simulator does from before it writes
    ``server.info``), so that a pid reused by an unrelated process is not taken for one.
    settle_s: keep looking this long before saying no (a simulator between two sessions
    reopens the FIFO)."""
    deadline = time.monotonic() + settle_s
    while True:
        if not pid_alive(pid):
            return False
        if holds_file(pid, os.path.join(fifo_dir, P.TO_SIM)) is not False:
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)


def write_info(fifo_dir: str, info: dict):
    """Write ``server.info`` atomically (a reader sees the old or the new file, never half)."""
    tmp = os.path.join(fifo_dir, P.INFO_TMP)
    with open(tmp, "w") as f:
        f.write(P.format_info(info))
    os.replace(tmp, os.path.join(fifo_dir, P.INFO))


def _has_reader(path: str) -> bool:
    try:
        fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK)
    except OSError as e:
        if e.errno == errno.ENXIO:
            return False
        raise
    os.close(fd)
    return True


def recover_dir(fifo_dir: str) -> list:
    """Make ``fifo_dir`` ready for a new server: refuse it while a live server uses it, else
    remove what a crashed run left (FIFOs, info file, its recorded segment). Returns a list of
    what was removed (empty for a clean directory)."""
    removed = []
    info = read_info(fifo_dir)
    if info is not None:
        pid = int(info["pid"])
        if pid != os.getpid() and simulator_alive(fifo_dir, pid, settle_s=0.2):
            raise P.IPCError(f"FIFO directory {fifo_dir} is in use by a running simulator (pid {pid}); "
                             "stop it or choose another --fifo-dir")
        if unlink_segment(info.get("shm_name")):
            removed.append(f"shared-memory segment {info['shm_name']}")
        removed.append(f"{P.INFO} of pid {pid}, which is not a simulator serving it")
    for name in (P.TO_SIM, P.TO_AGENT):
        path = os.path.join(fifo_dir, name)
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            continue
        if not stat.S_ISFIFO(st.st_mode):
            raise P.IPCError(f"{path} exists and is not a FIFO; remove it or choose another --fifo-dir")
        if name == P.TO_SIM and _has_reader(path):
            raise P.IPCError(f"FIFO directory {fifo_dir} is in use: a process has {path} open for reading")
        removed.append(f"FIFO {name}")
    remove_files(fifo_dir, keep_log=True)
    return removed


def remove_files(fifo_dir: str | None, *, keep_log: bool = False):
    """Remove the protocol's files from fifo_dir (ignoring those already gone)."""
    if not fifo_dir:
        return
    for name in P.KNOWN_FILES:
        if keep_log and name == P.LOG:
            continue
        try:
            os.unlink(os.path.join(fifo_dir, name))
        except FileNotFoundError:
            pass
        except OSError:
            pass


def remove_dir_if_empty(fifo_dir: str | None):
    if fifo_dir:
        try:
            os.rmdir(fifo_dir)
        except OSError:
            pass
