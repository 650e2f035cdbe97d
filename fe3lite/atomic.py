"""Atomic file writes: a result file is either the old one or the complete new one, never half.

Everything is written to a temporary file in the destination's folder, flushed and fsynced,
given the permissions of a normally created file (mkstemp makes 0600), then renamed over the
destination; on any error the temporary file is removed and the destination is untouched.
A destination that exists and is not a regular file (a directory, a device such as
``/dev/null``, a FIFO) is refused with ``NotARegularFile`` before anything is written: renaming
over it would replace it.
"""

import json
import math
import os
import tempfile
from contextlib import contextmanager


class NotARegularFile(ValueError):
    """The destination of an atomic write exists and is not a regular file."""


def check_destination(path):
    """Raise NotARegularFile unless ``path`` is missing or a regular file (a symlink to one counts)."""
    p = os.fspath(path)
    if os.path.lexists(p) and not os.path.isfile(p):
        kind = "a directory" if os.path.isdir(p) else "not a regular file (a device, FIFO, socket or dangling link)"
        raise NotARegularFile(f"{p}: exists and is {kind}; results are written only to regular files")


def _publish(tmp, path):
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


@contextmanager
def atomic_path(path, suffix=""):
    """Yield a temporary path next to ``path``; on success it replaces ``path``.

    For writers that want a file name (``np.savez``, ``fig.savefig``); ``suffix`` keeps the
    extension such writers look at."""
    path = os.fspath(path)
    check_destination(path)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=d)
    os.close(fd)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        _publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


@contextmanager
def atomic_file(path, mode="w"):
    """Yield an open file (``mode`` "w" or "wb") whose content replaces ``path`` on success."""
    if mode not in ("w", "wb"):
        raise ValueError(f"mode={mode!r} is invalid: must be 'w' or 'wb'")
    with atomic_path(path) as tmp:
        with open(tmp, mode) as f:
            yield f
            f.flush()


def json_safe(obj):
    """A copy that strict JSON can hold: NaN and +-inf (a metric over no scenario, say the
    minimum time to conflict when nothing resolved) become None (null); NumPy scalars become
    Python numbers."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float) or (hasattr(obj, "dtype") and getattr(obj, "ndim", 1) == 0):
        v = obj.item() if hasattr(obj, "item") else obj
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v
    return obj


def write_json(path, obj):
    """JSON (compact, strict: NaN/inf written as null, see ``json_safe``) written atomically."""
    text = json.dumps(json_safe(obj), allow_nan=False, separators=(",", ":"))
    with atomic_file(path) as f:
        f.write(text)


def write_text(path, text: str):
    with atomic_file(path) as f:
        f.write(text)
