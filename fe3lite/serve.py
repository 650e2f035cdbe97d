"""``python -m fe3lite.serve --fifo-dir DIR``: the simulator process of the process-separated mode.

It owns the Taichi simulator and serves one agent at a time (``fe3lite.ipc.RemoteSim``, or any program
that speaks docs/protocol.md) through the two FIFOs in DIR, --sessions of them, then exits. Exit status: 0 after
the agent's SHUTDOWN, 2 if it could not start (DIR in use by a live simulator, say), 3 if the
agent died or broke the protocol, 4 if the handshake was refused or no agent came in time.
"""

import argparse
import sys


def main(argv=None, prog="python -m fe3lite.serve") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    ap.add_argument("--fifo-dir", required=True, help="directory for the two FIFOs and server.info "
                    "(created if missing; a stale one left by a crashed run is recovered)")
    ap.add_argument("--arch", choices=("auto", "cpu", "cuda"), default="auto",
                    help="Taichi backend (auto: cuda when torch sees a GPU); default %(default)s")
    ap.add_argument("--accept-timeout-s", type=float, default=None,
                    help="give up if no agent connects within this many seconds (default: wait)")
    ap.add_argument("--parent-pid", type=int, default=None,
                    help="exit if this process ends before an agent connects (used by RemoteSim)")
    ap.add_argument("--remove-dir", action="store_true",
                    help="also remove DIR (and server.log in it) on exit (used by RemoteSim)")
    ap.add_argument("--timeout-s", type=float, default=5.0,
                    help="seconds to wait for a stalled pipe write before giving up; default %(default)s")
    ap.add_argument("--sessions", type=int, default=1,
                    help="agent sessions to serve one after the other before exiting (0: until "
                    "SIGTERM/SIGINT); default %(default)s")
    ap.add_argument("--spin-us", type=float, default=0.0,
                    help="after answering, watch for the next request this many microseconds before "
                    "sleeping (default 0: block at once; spare cores only)")
    ap.add_argument("--cpu-threads", type=int, default=None, help="Taichi CPU threads (default: all cores)")
    args = ap.parse_args(argv)
    if args.spin_us < 0:
        ap.error(f"--spin-us={args.spin_us} is invalid: must be >= 0")
    if args.sessions < 0:
        ap.error(f"--sessions={args.sessions} is invalid: must be >= 0")
    for name in ("accept_timeout_s", "timeout_s"):
        v = getattr(args, name)
        if v is not None and not v > 0:
            ap.error(f"--{name.replace('_', '-')}={v} is invalid: must be > 0")
    if args.cpu_threads is not None and not 1 <= args.cpu_threads <= 1024:
        ap.error(f"--cpu-threads={args.cpu_threads} is invalid: must be in 1..1024 (or leave it out: all cores)")
    import torch

    from . import runtime
    from .ipc.server import serve

    torch.set_num_threads(1)            # the server's torch work is tiny; Taichi uses the cores
    if args.cpu_threads is not None:
        runtime.init(args.arch, cpu_threads=args.cpu_threads)
    return serve(args.fifo_dir, arch=args.arch, accept_timeout_s=args.accept_timeout_s,
                 parent_pid=args.parent_pid, remove_dir=args.remove_dir, timeout_s=args.timeout_s,
                 sessions=args.sessions, spin_s=args.spin_us * 1e-6)


if __name__ == "__main__":
    sys.exit(main())
