"""What the command-line entry points share: a user error ends in one line and exit status 2.

``run(main, prog)`` calls ``main()`` and turns the errors that mean "bad input" (a config,
scenario file, checkpoint, output location or simulator connection that cannot be used) into
``<prog>: error: <message>`` on stderr and exit status 2, never a traceback; anything else is
a bug and keeps its traceback. ``output_dir`` / ``output_file`` check where results will go
before any work starts, and ``check_run_name`` keeps a run inside its parent folder.
"""

import os
import sys
import tempfile
from pathlib import Path

from .config import ConfigError
from .scenarios import ScenarioError

EXIT_USER_ERROR = 2


class OutputError(ValueError):
    """An output location that cannot be written; the message names the flag and the path."""


def output_dir(path, flag: str = "--out") -> Path:
    """Create ``path`` if missing and check that files can be written in it."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{flag} {p}: exists and is not a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=p)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise OutputError(f"{flag} {p}: cannot write there ({e.strerror or e})") from None
    return p


def output_file(path, flag: str = "--out") -> Path:
    """Check that ``path`` can be written as a file (its folder is created if missing)."""
    p = Path(path)
    if p.is_dir():
        raise OutputError(f"{flag} {p}: is a directory; give a file name")
    output_dir(p.parent if str(p.parent) else Path("."), flag=f"{flag} {p}: folder")
    return p


def user_errors(*extra) -> tuple:
    """The exception classes that mean bad input (plus ``extra``, e.g. rl's CheckpointError)."""
    from .ipc.protocol import IPCError

    return (ConfigError, ScenarioError, OutputError, FileExistsError, IPCError, *extra)


def run(main, prog: str, errors: tuple = (), argv=None) -> int:
    """``main(argv)``'s exit status (0 when it returns a non-int); a user error is printed as
    one line and gives EXIT_USER_ERROR."""
    try:
        status = main(argv)
    except user_errors(*errors) as e:
        msg = str(e).strip() or type(e).__name__
        print(f"{prog}: error: {msg}", file=sys.stderr)
        return EXIT_USER_ERROR
    return status if isinstance(status, int) else 0
