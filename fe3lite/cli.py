"""What the command-line entry points share: a user error ends in one line and exit status 2.

``run(main, prog)`` calls ``main()`` and turns the errors that mean "bad input" (a config,
scenario file, checkpoint, output location or simulator connection that cannot be used) into
``<prog>: error: <message>`` on stderr and exit status 2, never a traceback; anything else is
a bug and keeps its traceback (an OSError or a ValueError no check caught is printed as one
line too, with its class; ``FE3LITE_TRACEBACK=1`` shows its traceback). ``output_dir`` /
``output_file`` check where results will go before any work starts, and ``check_run_name``
keeps a run inside its parent folder.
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
    """Check that ``path`` can be written as a file (its folder is created if missing): it is
    missing or a regular file, never a directory or a device such as /dev/null."""
    p = Path(path)
    if p.is_dir():
        raise OutputError(f"{flag} {p}: is a directory; give a file name")
    if os.path.lexists(p) and not p.is_file():
        raise OutputError(f"{flag} {p}: exists and is not a regular file (a device, FIFO, socket or dangling "
                          "link); give a file name")
    output_dir(p.parent if str(p.parent) else Path("."), flag=f"{flag} {p}: folder")
    return p


def distinct_outputs(log, out, hint: str = "give them different names"):
    """Refuse a ``--log`` path that is the ``--out`` file (one would overwrite the other)."""
    if log is not None and out is not None and Path(log).resolve() == Path(out).resolve():
        raise OutputError(f"--log {log}: is the --out file; {hint}")


def int_list(ap, text: str, flag: str, lo: int = 1) -> list:
    """A comma-separated list of ints >= lo (``--sizes 4096,65536``), or ``ap.error`` naming the flag."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        values = []
    if not values or min(values) < lo:
        ap.error(f"{flag} {text!r} is invalid: must be a comma-separated list of ints >= {lo}")
    return values


def at_least(ap, **flags):
    """``ap.error`` for the first ``name=(value, lo)`` whose value is below lo; the flag is
    ``--name`` with dashes."""
    for name, (value, lo) in flags.items():
        if value < lo:
            ap.error(f"--{name.replace('_', '-')}={value} is invalid: must be >= {lo}")


def user_errors(*extra) -> tuple:
    """The exception classes that mean bad input (plus ``extra``, e.g. rl's CheckpointError)."""
    from .atomic import NotARegularFile
    from .ipc.protocol import IPCError
    from .runtime import BackendUnavailable

    return (ConfigError, ScenarioError, OutputError, NotARegularFile, FileExistsError, IPCError, BackendUnavailable,
            *extra)


def run(main, prog: str, errors=(), argv=None) -> int:
    """``main(argv)``'s exit status (0 when it returns a non-int); a user error is printed as
    one line and gives EXIT_USER_ERROR. ``errors``: more user-error classes, or a function
    returning them (called only once an error happened, so that its imports cost nothing).

    An ``OSError`` (a path that cannot be read or written) or a ``ValueError`` that no check
    caught earlier is printed the same way, with its class, since on the command line it comes
    from an argument; ``FE3LITE_TRACEBACK=1`` lets it through with its traceback instead."""
    try:
        status = main(argv)
    except Exception as e:  # noqa: BLE001 - sorted below; anything else is re-raised
        if isinstance(e, user_errors(*(errors() if callable(errors) else errors))):
            msg = str(e).strip() or type(e).__name__
            print(f"{prog}: error: {msg}", file=sys.stderr)
            return EXIT_USER_ERROR
        if not isinstance(e, (OSError, ValueError)) or os.environ.get("FE3LITE_TRACEBACK", "") not in ("", "0"):
            raise
        msg = " ".join(str(e).split()) or "(no message)"
        print(f"{prog}: error: {type(e).__name__}: {msg} (FE3LITE_TRACEBACK=1 shows where it came from)",
              file=sys.stderr)
        return EXIT_USER_ERROR
    return status if isinstance(status, int) else 0
