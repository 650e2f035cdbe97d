"""Process-separated mode (memorandum 2.1, docs/spec.md §5): simulator and agent in two processes.

The state buffers live in memory both processes map (POSIX shared memory on CPU, CUDA IPC
on GPU); two named FIFOs carry the handshake and the turn-taking. The wire format is in
``protocol.py`` and docs/protocol.md; ``server.py`` is the simulator side (``python -m
fe3lite.serve``), ``client.py`` the agent side (``RemoteSim``, the in-process interface).
"""

from .client import RemoteSim
from .protocol import (VERSION, HandshakeRefused, IPCError, PeerDied, PeerTimeout, ProtocolError,
                       RemoteError)


def make_simulator(batch_size: int, config=None, *, device=None, remote: bool = False, fifo_dir=None, **kwargs):
    """The one switch between the two modes: an in-process ``Simulator`` (default) or a
    ``RemoteSim`` (``remote=True``: a private server process; or ``fifo_dir=DIR``: the
    simulator serving DIR). Extra keyword arguments go to ``RemoteSim``."""
    if remote or fifo_dir is not None:
        return RemoteSim(batch_size, config, device=device, fifo_dir=fifo_dir, **kwargs)
    if kwargs:
        raise TypeError(f"in-process simulator: unexpected argument(s) {sorted(kwargs)} "
                        "(they apply to remote=True only)")
    from ..sim import Simulator

    return Simulator(batch_size, config, device=device)


__all__ = ["HandshakeRefused", "IPCError", "PeerDied", "PeerTimeout", "ProtocolError", "RemoteError",
           "RemoteSim", "VERSION", "make_simulator"]
