"""``python -m viewer FILE``: serve a trajectory log in the browser, or plot/list it.

    python -m viewer runs/<name>/eval.mcap                 # http://127.0.0.1:8080/
    python -m viewer runs/<name>/eval.mcap --port 0        # any free port (printed)
    python -m viewer runs/<name>/eval.mcap --png fig9.png --scenario 0
    python -m viewer runs/<name>/eval.mcap --list
    python -m viewer runs/live/live.mcap --follow          # live mode: tail a file being written

Bad input (missing, empty, truncated or non-MCAP files) ends with a one-line message and
exit status 2, never a traceback.
"""

import argparse
import os
import sys
import tempfile

from .log import LogError, read_log


PROG = "python -m viewer"      # the usage line's program name (``fe3lite view`` sets its own)


def _parser():
    p = argparse.ArgumentParser(prog=PROG, description="fe3lite trajectory-log viewer (viser)")
    p.add_argument("file", help="an MCAP trajectory log, e.g. runs/<name>/eval.mcap")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1: this machine only; 0.0.0.0 exposes it to the network)")
    p.add_argument("--port", type=int, default=8080,
                   help="port (default 8080; refused if taken; 0 picks a free one)")
    p.add_argument("--scenario", type=int, default=None, help="scenario index to show first / to plot")
    p.add_argument("--time", type=float, default=None,
                   help="initial slider time, s (default: when the agent connected)")
    p.add_argument("--follow", action="store_true",
                   help="live mode: wait for the file, re-read it as it grows and show the newest samples")
    p.add_argument("--png", metavar="OUT.png", help="write a static plot of one scenario and exit")
    p.add_argument("--list", action="store_true", help="print the scenarios with their outcomes and exit")
    p.add_argument("--exit-after", type=float, default=None, metavar="S", help=argparse.SUPPRESS)
    return p


def _check_png(path: str):
    """Refuse an output that cannot be written before the log is read."""
    d = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        raise LogError(f"--png {path}: is a directory; give a file name")
    if os.path.lexists(path) and not os.path.isfile(path):
        raise LogError(f"--png {path}: exists and is not a regular file; give a file name")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    formats = sorted(FigureCanvasAgg(Figure()).get_supported_filetypes())
    ext = os.path.splitext(path)[1].lstrip(".").lower()
    if ext not in formats:
        raise LogError(f"--png {path}: the extension {ext or '(none)'!r} is not an image format matplotlib "
                       f"writes; use one of {', '.join(formats)}")
    if not os.path.isdir(d):
        raise LogError(f"--png {path}: folder {d} does not exist")
    try:
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=d)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise LogError(f"--png {path}: cannot write in {d} ({e.strerror or e})") from None


def check_listen(host: str, port: int):
    """Refuse a host or port the server could not listen on, before the server starts (viser
    would wait for its thread forever): the port range, the name, and a test bind."""
    import errno
    import socket

    if not 0 <= port <= 65535:
        raise LogError(f"--port {port} is invalid: must be in 0..65535")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as e:
        raise LogError(f"--host {host!r}: cannot be resolved ({e})") from None
    err = None
    for family, kind, proto, _name, addr in infos:
        with socket.socket(family, kind, proto) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind(addr)
                return
            except OSError as e:
                err = e
    if err.errno == errno.EADDRINUSE:
        raise LogError(f"port {port} on {host} is in use; choose another --port, or --port 0 for any free one")
    raise LogError(f"cannot listen on {host}:{port} ({err.strerror or err})")


def check_time(t):
    import math

    if t is not None and not math.isfinite(t):
        raise LogError(f"--time {t}: must be a finite time in seconds")


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        check_time(args.time)
        if args.png:
            _check_png(args.png)
        from .dense import is_dense_log, main_dense

        if is_dense_log(args.file):
            return main_dense(args)
        if args.png or args.list:
            log = read_log(args.file)
            for w in log.warnings:
                print(f"viewer: warning: {w}", file=sys.stderr)
            if args.list:
                from .scene import scenario_label

                for tr in log.ordered():
                    print(scenario_label(tr))
            if args.png:
                from .plot import plot_scenario

                idx = args.scenario if args.scenario is not None else log.ordered()[0].index
                if idx not in log.scenarios:
                    raise LogError(f"{args.file}: scenario {idx} is not in the log (it has "
                                   f"{', '.join(map(str, sorted(log.scenarios)[:20]))}...)")
                plot_scenario(log.scenarios[idx], args.png)
                print(f"wrote {args.png}")
            return 0
        check_listen(args.host, args.port)
        from .app import serve

        try:
            viewer = serve(args.file, host=args.host, port=args.port, follow=args.follow, scenario=args.scenario,
                           wait_for_file_s=60.0 if args.follow else 0.0, time_s=args.time)
        except OSError as e:
            raise LogError(f"cannot listen on {args.host}:{args.port} ({e.strerror or e})") from None
        for w in viewer.log.warnings:
            print(f"viewer: warning: {w}", file=sys.stderr)
        print(f"viewer: {len(viewer.log.scenarios)} scenarios from {args.file}", flush=True)
        print(f"viewer: serving on {viewer.url}  (Ctrl-C to stop)", flush=True)
        from .app import serve_until

        serve_until(viewer, args.exit_after)
        return 0
    except LogError as e:
        print(f"viewer: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
