"""Process helpers shared by the IPC tests."""

import os


def dead_pid() -> int:
    """The pid of a process that has exited and been reaped (so no live process owns it)."""
    pid = os.fork()
    if pid == 0:
        os._exit(0)
    os.waitpid(pid, 0)
    return pid
