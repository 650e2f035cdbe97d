"""Dense-airspace logs (format ``fe3lite.dense``): read, list, plot and serve many tracks.

``python -m viewer FILE`` hands a dense log here (``is_dense_log``): the page shows every
sampled aircraft at the slider's time as a point coloured by its conflict state (green
clear, orange predicted conflict, red loss of separation), its trail over the last
``trail_s`` seconds coloured the same way, and the traffic metrics. Reads files only;
never imports the simulator.
"""

import json
import threading
from dataclasses import dataclass

import numpy as np

from .log import LogError, check_file

FORMAT = "fe3lite.dense"
STATE_NAMES = ("clear", "conflict", "loss of separation")
STATE_RGB = ((38, 166, 64), (255, 153, 0), (217, 26, 26))


@dataclass
class DenseLog:
    """Sampled traffic as arrays of shape (T, K): T frames, K sampled slots (NaN on the ground)."""

    path: str
    metadata: dict
    t: np.ndarray            # (T,) s
    slots: np.ndarray        # (K,)
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    state: np.ndarray        # (T, K) int: -1 ground, 0 clear, 1 conflict, 2 LoS
    flight: np.ndarray       # (T, K) int
    metrics: list            # one dict per frame
    truncated: bool

    def summary(self) -> str:
        m = self.metrics[-1] if self.metrics else {}
        counts = [(self.state == s).sum() for s in (0, 1, 2)]
        return (f"{self.path}: dense traffic, {len(self.t)} frames, t = {self.t[0]:.0f}..{self.t[-1]:.0f} s, "
                f"{len(self.slots)} of {self.metadata.get('n_aircraft', '?')} aircraft sampled; sampled "
                f"aircraft-frames clear/conflict/LoS {counts[0]}/{counts[1]}/{counts[2]}; conflicts "
                f"{m.get('conflicts')}, losses of separation {m.get('losses_of_separation')}, "
                f"intrusion time {m.get('intrusion_time_s')} s")


def _records(path):
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as f:
        try:
            yield from StreamReader(f, skip_magic=False).records
        except Exception as e:  # noqa: BLE001 - a cut-off file ends in many ways
            yield e


def is_dense_log(path) -> bool:
    """True when the file's run record says ``fe3lite.dense`` (reads only up to that record)."""
    from mcap.records import Metadata

    try:
        path = check_file(path)
    except LogError:
        return False
    for rec in _records(path):
        if isinstance(rec, Exception):
            return False
        if isinstance(rec, Metadata) and rec.name == "fe3lite.run":
            return rec.metadata.get("format") == FORMAT
    return False


def read_dense_log(path) -> DenseLog:
    """Read a dense log; LogError (one line, naming the file) for anything that is not one."""
    from mcap.records import Channel, Footer, Message, Metadata

    path = check_file(path)
    topics, meta, frames, metrics = {}, {}, [], []
    complete, cut = False, None
    for rec in _records(path):
        if isinstance(rec, Exception):
            cut = rec
            break
        if isinstance(rec, Channel):
            topics[rec.id] = rec.topic
        elif isinstance(rec, Metadata) and rec.name == "fe3lite.run":
            meta = dict(rec.metadata)
        elif isinstance(rec, Message):
            topic = topics.get(rec.channel_id)
            if topic in ("/dense/frame", "/dense/metrics"):
                try:
                    msg = json.loads(rec.data)
                except ValueError:
                    continue
                (frames if topic == "/dense/frame" else metrics).append(msg)
        elif isinstance(rec, Footer):
            complete = True
    if meta.get("format") != FORMAT:
        raise LogError(f"{path}: not a dense-airspace log (run format {meta.get('format')!r}, expected {FORMAT!r})")
    if not frames:
        raise LogError(f"{path}: a dense-airspace log with no complete frame"
                       + (f" (the file ends early: {cut})" if cut else ""))
    slots = np.asarray(frames[0]["slot"], dtype=np.int64)
    frames = [fr for fr in frames if len(fr.get("slot", ())) == len(slots)]

    def grid(key, fill=np.nan):
        return np.array([[fill if v is None else v for v in fr.get(key, [None] * len(slots))] for fr in frames],
                        dtype=np.float64)

    return DenseLog(path, meta, np.array([fr["time_s"] for fr in frames], np.float64), slots, grid("x"), grid("y"),
                    grid("z"), grid("state", -1).astype(np.int64), grid("flight", 0).astype(np.int64), metrics,
                    truncated=not complete)


# ------------------------------------------------------------------ scene on arrays ---
def trail_segments(log: DenseLog, k: int, trail_s: float):
    """(M, 2, 3) trail segments of every sampled aircraft over the ``trail_s`` seconds before
    frame k, and the (M, 3) uint8 colour of each (the state at the segment's end). A new flight
    of a slot starts a new trail."""
    lo = int(np.searchsorted(log.t, log.t[k] - trail_s, side="left"))
    if k - lo < 1:
        return np.zeros((0, 2, 3), np.float32), np.zeros((0, 3), np.uint8)
    p = np.stack([log.x[lo:k + 1], log.y[lo:k + 1], log.z[lo:k + 1]], -1) / 1000.0     # km in the scene
    a, b = p[:-1], p[1:]
    ok = (np.isfinite(a).all(-1) & np.isfinite(b).all(-1)
          & (log.flight[lo:k] == log.flight[lo + 1:k + 1]))
    seg = np.stack([a[ok], b[ok]], 1).astype(np.float32)
    st = log.state[lo + 1:k + 1][ok]
    rgb = np.array(STATE_RGB, np.uint8)[np.clip(st, 0, 2)]
    return seg, rgb


def points_at(log: DenseLog, k: int):
    """(P, 3) positions (km) and (P, 3) colours of the airborne sampled aircraft at frame k."""
    air = log.state[k] >= 0
    p = np.stack([log.x[k, air], log.y[k, air], log.z[k, air]], -1) / 1000.0
    return p.astype(np.float32), np.array(STATE_RGB, np.uint8)[log.state[k, air]]


def metrics_markdown(log: DenseLog, k: int) -> str:
    m = log.metrics[min(k, len(log.metrics) - 1)] if log.metrics else {}
    counts = [(log.state[k] == s).sum() for s in (0, 1, 2)]
    rows = [("time", f"{log.t[k]:.0f} s"), ("sampled airborne", f"{int((log.state[k] >= 0).sum())}"),
            ("clear / conflict / LoS", f"{counts[0]} / {counts[1]} / {counts[2]}"),
            ("conflicts (all traffic)", m.get("conflicts")), ("losses of separation", m.get("losses_of_separation")),
            ("intrusion time", f"{m.get('intrusion_time_s')} s"), ("flights completed", m.get("flights_completed"))]
    return "\n".join(f"**{a}**: {b}  " for a, b in rows)


def plot_dense(log: DenseLog, path, *, dpi: int = 130):
    """A static picture: every sampled track, coloured by conflict state."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    seg, rgb = trail_segments(log, len(log.t) - 1, float(log.t[-1] - log.t[0]) + 1.0)
    fig, ax = plt.subplots(figsize=(7, 7))
    ax.add_collection(LineCollection(seg[:, :, :2], colors=rgb / 255.0, linewidths=0.8))
    ax.autoscale()
    ax.set_aspect("equal")
    ax.set_xlabel("east, km")
    ax.set_ylabel("north, km")
    for s, name in enumerate(STATE_NAMES):
        ax.plot([], [], color=np.array(STATE_RGB[s]) / 255.0, label=name)
    ax.legend(loc="upper right")
    ax.set_title(f"{len(log.slots)} sampled aircraft, {log.t[0]:.0f}..{log.t[-1]:.0f} s")
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    plt.close(fig)


# ------------------------------------------------------------------ the server -------
class DenseViewer:
    """A viser page over one dense log: time slider, points and trails coloured by state."""

    def __init__(self, log: DenseLog, *, host="127.0.0.1", port=8080, trail_s=120.0, time_s=None):
        self.log = log
        self.trail_s = float(trail_s)
        self._lock = threading.RLock()
        from .app import open_server

        self.server = open_server(host, port)
        self.host, self.port = host, self.server.get_port()
        s = self.server.scene
        s.set_up_direction("+z")
        one = np.zeros((1, 2, 3), np.float32)
        self.h_trails = s.add_line_segments("/trails", one, (128, 128, 128), thickness=1.5, thickness_units="screen")
        self.h_points = s.add_point_cloud("/aircraft", np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8),
                                          point_size=0.15)
        g = self.server.gui
        self.g_time = g.add_slider("time (s)", min=float(log.t[0]), max=float(log.t[-1]),
                                   step=float(np.min(np.diff(log.t))) if len(log.t) > 1 else 1.0,
                                   initial_value=float(log.t[-1] if time_s is None
                                                       else min(max(time_s, log.t[0]), log.t[-1])))
        self.g_info = g.add_markdown("")
        self.g_time.on_update(lambda _e: self.draw(self.g_time.value))
        self.draw(self.g_time.value)

    @property
    def url(self):
        return f"http://{self.host}:{self.port}/"

    def draw(self, t_now):
        with self._lock:
            k = int(np.clip(np.searchsorted(self.log.t, t_now, side="right") - 1, 0, len(self.log.t) - 1))
            seg, rgb = trail_segments(self.log, k, self.trail_s)
            pts, prgb = points_at(self.log, k)
            with self.server.atomic():
                if len(seg):
                    self.h_trails.points = seg
                    self.h_trails.colors = np.repeat(rgb[:, None, :], 2, axis=1)
                self.h_trails.visible = bool(len(seg))
                if len(pts):
                    self.h_points.points = pts
                    self.h_points.colors = prgb
                self.h_points.visible = bool(len(pts))
                self.g_info.content = metrics_markdown(self.log, k)
            self.frame = k

    def stop(self):
        self.server.stop()


def serve_dense(path, *, host="127.0.0.1", port=8080, time_s=None) -> DenseViewer:
    return DenseViewer(read_dense_log(path), host=host, port=port, time_s=time_s)


def main_dense(args) -> int:
    """``python -m viewer`` on a dense log: --list, --png, or serve (the same options)."""
    import sys

    log = read_dense_log(args.file)
    if log.truncated:
        print("viewer: warning: the file has no MCAP footer (still being written, or the run was killed); "
              "showing what it contains", file=sys.stderr)
    if args.list or args.png:
        if args.list:
            print(log.summary())
        if args.png:
            plot_dense(log, args.png)
            print(f"wrote {args.png}")
        return 0
    from .__main__ import check_listen

    check_listen(args.host, args.port)
    try:
        viewer = DenseViewer(log, host=args.host, port=args.port, time_s=args.time)
    except OSError as e:
        raise LogError(f"cannot listen on {args.host}:{args.port} ({e.strerror or e})") from None
    print(f"viewer: {log.summary()}", flush=True)
    print(f"viewer: serving on {viewer.url}  (Ctrl-C to stop)", flush=True)
    from .app import serve_until

    serve_until(viewer, args.exit_after)
    return 0
