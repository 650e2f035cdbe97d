"""The viser web viewer of a trajectory log: scenario picker, time slider, tracks.

One ``Viewer`` serves one log on ``host:port`` (127.0.0.1 by default: nothing is reachable
from other machines unless asked). The page shows the chosen scenario's ownship (blue) and
intruder (orange) tracks flown up to the slider's time, the agent-controlled (connected)
part of the ownship track highlighted, the NMAC circle around the ownship, the original
conflict point and the predicted one, origins and destinations, and a text panel with the
heading offset and time to conflict. Every track is one batched line-segment object.

The server serves viser's own web client and the scene over a websocket; it has no file
browsing: the log is read here, never served.
"""

import os
import threading
import time

import numpy as np

from . import scene as sc
from .log import LogError, read_log

SPEEDS = ("1x", "2x", "5x", "10x", "20x", "50x")


def open_server(host: str, port: int):
    """A viser server on ``host:port``; a taken port is refused (viser would move on to the next
    free one), and ``port=0`` picks any free port."""
    import viser

    server = viser.ViserServer(host=host, port=port, verbose=False)
    if port != 0 and server.get_port() != port:
        server.stop()
        raise LogError(f"port {port} on {host} is in use; choose another --port, or --port 0 for any free one")
    return server


class Viewer:
    def __init__(self, log, *, host: str = "127.0.0.1", port: int = 8080, follow: bool = False,
                 initial_scenario: int | None = None):
        self.log = log
        self.follow = follow
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self.playing = False
        self.server = open_server(host, port)
        self.host, self.port = host, self.server.get_port()
        self.server.scene.set_up_direction("+z")
        self._build_scene()
        self._build_gui(initial_scenario)
        self._fit_camera()
        self.select(self.current.index)
        self._threads = [threading.Thread(target=self._play_loop, name="viewer-play", daemon=True)]
        if follow:
            self._threads.append(threading.Thread(target=self._follow_loop, name="viewer-follow", daemon=True))
        for th in self._threads:
            th.start()

    @property
    def url(self):
        return f"http://{self.host}:{self.port}/"

    # -------------------------------------------------------------- construction ---
    def _build_scene(self):
        s = self.server.scene
        one = np.zeros((1, 2, 3), np.float32)
        self.h_grid = s.add_grid("/grid", width=12.0, height=12.0, cell_size=0.5, section_size=1.0,
                                 cell_color=(225, 225, 225), section_color=(190, 190, 190), shadow_opacity=0.0)
        self.h_overview = s.add_line_segments("/overview", one, (128, 128, 128), thickness=1.5,
                                              thickness_units="screen", visible=False)
        self.h_routes = s.add_line_segments("/routes", one, sc.ROUTE_RGB, thickness=1.5, thickness_units="screen")
        self.h_own = s.add_line_segments("/ownship/track", one, sc.OWN_RGB, thickness=4.0, thickness_units="screen")
        self.h_own_conn = s.add_line_segments("/ownship/connected", one, sc.OWN_CONNECTED_RGB, thickness=8.0,
                                              thickness_units="screen")
        self.h_intr = s.add_line_segments("/intruder/track", one, sc.INTR_RGB, thickness=4.0, thickness_units="screen")
        self.h_nmac = s.add_line_segments("/ownship/nmac_circle", one, sc.NMAC_RGB, thickness=2.0,
                                          thickness_units="screen")
        self.h_conflict = s.add_line_segments("/conflict_point", one, sc.CONFLICT_RGB, thickness=3.0,
                                              thickness_units="screen")
        self.h_pred = s.add_line_segments("/predicted_conflict", one, sc.CONFLICT_RGB, thickness=2.0,
                                          thickness_units="screen")
        self.h_arrows = s.add_line_segments("/heading_arrows", np.zeros((6, 2, 3), np.float32),
                                            np.zeros((6, 2, 3), np.uint8), thickness=3.0, thickness_units="screen")
        self.h_ends = s.add_point_cloud("/origins_destinations", np.zeros((4, 3), np.float32),
                                        np.zeros((4, 3), np.uint8), point_size=0.18, point_shape="square")
        self.h_vehicles = s.add_point_cloud("/vehicles", np.zeros((2, 3), np.float32),
                                            np.array([sc.OWN_RGB, sc.INTR_RGB], np.uint8), point_size=0.14,
                                            point_shape="circle")
        # origins/destinations labelled below-right of their marker, the moving vehicles above-left
        self.h_labels = {name: s.add_label(f"/labels/{name}", text, font_size_mode="screen", anchor=anchor)
                         for name, text, anchor in (("own_o", "O own", "top-left"), ("own_d", "D own", "top-left"),
                                                    ("intr_o", "O intruder", "top-left"),
                                                    ("intr_d", "D intruder", "top-left"),
                                                    ("cp", "conflict point", "top-left"),
                                                    ("own", "ownship", "bottom-right"),
                                                    ("intr", "intruder", "bottom-right"))}

    def _build_gui(self, initial_scenario):
        g = self.server.gui
        self.g_title = g.add_markdown(self._title_markdown())
        self._labels = self._scenario_labels()
        first = self.log.ordered()[0]
        if initial_scenario is not None:
            if initial_scenario not in self.log.scenarios:
                raise LogError(f"{self.log.path}: scenario {initial_scenario} is not in the log; it has "
                               f"{_ranges(sorted(self.log.scenarios))}")
            first = self.log.scenarios[initial_scenario]
        self.current = first
        self.g_scenario = g.add_dropdown("Scenario", list(self._labels), initial_value=self._label_of(first))
        t_end = self._t_end(first)
        self.g_time = g.add_slider("Time [s]", min=0.0, max=t_end, step=1.0, initial_value=t_end)
        self.g_play = g.add_checkbox("Play", initial_value=False)
        self.g_speed = g.add_dropdown("Speed", SPEEDS, initial_value="10x")
        self.g_overview = g.add_checkbox("All scenarios (overview)", initial_value=False)
        self.g_status = g.add_markdown("")
        self.g_legend = g.add_markdown(
            "<span style='color:#1f61d9'>&#9632;</span> ownship &nbsp; "
            "<span style='color:#00bfff'>&#9632;</span> connected (agent) &nbsp; "
            "<span style='color:#ff8c0d'>&#9632;</span> intruder &nbsp; "
            "<span style='color:#d91a1a'>&#9675;</span> NMAC circle / conflict point")

        @self.g_scenario.on_update
        def _(_event):
            idx = self._labels.get(self.g_scenario.value)
            if idx is not None and idx in self.log.scenarios:
                self.select(idx)

        @self.g_time.on_update
        def _(_event):
            self.draw(float(self.g_time.value))

        @self.g_play.on_update
        def _(_event):
            self.playing = bool(self.g_play.value)
            if self.playing and self.g_time.value >= self.g_time.max:
                self.g_time.value = 0.0

        @self.g_overview.on_update
        def _(_event):
            self._draw_overview()

    def _title_markdown(self):
        log = self.log
        counts = {}
        for tr in log.ordered():
            counts[tr.outcome_name] = counts.get(tr.outcome_name, 0) + 1
        summary = ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
        md = f"**{os.path.basename(log.path)}**: {len(log.scenarios)} scenarios ({summary})"
        for w in log.warnings:
            md += f"  \n\u26a0 {w}"
        return md

    def _scenario_labels(self):
        return {sc.scenario_label(tr): tr.index for tr in self.log.ordered()}

    def _label_of(self, track):
        for label, idx in self._labels.items():
            if idx == track.index:
                return label
        return sc.scenario_label(track)

    @staticmethod
    def _t_end(track):
        t = track.t
        return float(max(np.ceil(t[-1]) if len(t) else 1.0, 1.0))

    def _fit_camera(self):
        centre, ext = sc.bounds(self.log.ordered())
        cam = self.server.initial_camera
        cam.look_at = tuple(float(v) for v in centre)
        cam.position = (float(centre[0]), float(centre[1] - 0.25 * ext), float(centre[2] + 1.9 * ext))
        cam.up = (0.0, 0.0, 1.0)
        self.h_grid.width = self.h_grid.height = float(2 * np.ceil(ext + 1))
        self.h_grid.position = (float(centre[0]), float(centre[1]), 0.0)

    # -------------------------------------------------------------- drawing ---
    def select(self, index):
        with self._lock:
            tr = self.log.scenarios[index]
            self.current = tr
            info = tr.info
            t_end = self._t_end(tr)
            with self.server.atomic():
                self._set(self.h_routes, sc.route_segments(info), sc.ROUTE_RGB)
                ends = sc.to_scene(np.array([info["own_start"], info["own_dest"], info["intr_start"],
                                             info["intr_dest"]], dtype=np.float64))
                self.h_ends.points = ends
                self.h_ends.colors = np.array([sc.OWN_RGB, sc.OWN_RGB, sc.INTR_RGB, sc.INTR_RGB], np.uint8)
                cp = sc.to_scene(np.array(info["conflict_point"], dtype=np.float64))
                self._set(self.h_conflict, sc.cross_segments(cp, 0.12), sc.CONFLICT_RGB)
                lift = np.array([0.08, -0.08, 0.0], np.float32)
                for name, p in (("own_o", ends[0]), ("own_d", ends[1]), ("intr_o", ends[2]), ("intr_d", ends[3]),
                                ("cp", cp)):
                    self.h_labels[name].position = tuple(float(v) for v in p + lift)
                self.g_time.max = t_end
                if self.g_time.value > t_end:
                    self.g_time.value = t_end
            self.draw(float(self.g_time.value))

    def draw(self, t_now):
        with self._lock:
            tr = self.current
            if len(tr) == 0:
                return
            own, intr = sc.to_scene(tr.own), sc.to_scene(tr.intr)
            seg, conn = sc.split_track(tr.t, own, tr.connected, t_now)
            iseg, _ = sc.split_track(tr.t, intr, np.zeros(len(tr), bool), t_now)
            po, pi = sc.position_at(tr.t, own, t_now), sc.position_at(tr.t, intr, t_now)
            k = sc.index_at(tr.t, t_now)
            r_nmac = tr.info.get("nmac_radius_m", 152.4) * sc.M_TO_SCENE
            arrows = np.concatenate([sc.arrow_segments(po, tr.columns["own_heading_deg"][k], 0.45),
                                     sc.arrow_segments(pi, tr.columns["intr_heading_deg"][k], 0.45)])
            arrow_rgb = np.concatenate([sc.colors_for(3, sc.OWN_RGB), sc.colors_for(3, sc.INTR_RGB)])
            pred = sc.predicted_conflict(tr, k)
            with self.server.atomic():
                self._set(self.h_own, seg, sc.OWN_RGB)
                self._set(self.h_own_conn, conn, sc.OWN_CONNECTED_RGB)
                self._set(self.h_intr, iseg, sc.INTR_RGB)
                self._set(self.h_nmac, sc.circle_segments(po, r_nmac), sc.NMAC_RGB)
                self._set(self.h_pred, None if pred is None else sc.cross_segments(pred, 0.07), sc.CONFLICT_RGB)
                self.h_arrows.points = arrows
                self.h_arrows.colors = sc.srgb_to_linear(arrow_rgb)
                self.h_vehicles.points = np.stack([po, pi]).astype(np.float32)
                lift = np.array([-0.08, 0.08, 0.0], np.float32)
                self.h_labels["own"].position = tuple(float(v) for v in po + lift)
                self.h_labels["intr"].position = tuple(float(v) for v in pi + lift)
                self.g_status.content = sc.status_markdown(tr, t_now)

    def _draw_overview(self):
        with self._lock, self.server.atomic():
            if self.g_overview.value:
                seg, col = sc.overview_segments(self.log.ordered())
                if len(seg):
                    self.h_overview.points = seg
                    self.h_overview.colors = sc.srgb_to_linear(col)
                self.h_overview.visible = bool(len(seg))
            else:
                self.h_overview.visible = False

    @staticmethod
    def _set(handle, segments, rgb):
        """Point a line-segments handle at new segments (hidden when there are none)."""
        if segments is None or len(segments) == 0:
            handle.visible = False
            return
        handle.points = np.asarray(segments, np.float32)
        handle.colors = sc.srgb_to_linear(sc.colors_for(len(segments), rgb))
        handle.visible = True

    # -------------------------------------------------------------- background ---
    def _play_loop(self):
        tick = 0.1
        while not self._stop.wait(tick):
            if not self.playing:
                continue
            speed = float(self.g_speed.value.rstrip("x"))
            t = float(self.g_time.value)
            if t >= self.g_time.max:
                if not self.follow:
                    self.g_play.value = False
                    self.playing = False
                continue
            self.g_time.value = float(min(t + tick * speed, self.g_time.max))

    def _follow_loop(self):
        """Live mode: re-read the file when it grows and keep showing its newest samples."""
        last = None
        while not self._stop.wait(1.0):
            try:
                st = os.stat(self.log.path)
            except OSError:
                continue
            sig = (st.st_size, st.st_mtime_ns)
            if sig == last:
                continue
            last = sig
            try:
                log = read_log(self.log.path)
            except LogError:
                continue       # the writer has not flushed a complete chunk yet
            self.reload(log)

    def reload(self, log):
        with self._lock:
            at_end = self.g_time.value >= self.g_time.max - 1e-6
            self.log = log
            self._labels = self._scenario_labels()
            self.g_title.content = self._title_markdown()
            self.g_scenario.options = list(self._labels)
            idx = self.current.index if self.current.index in log.scenarios else log.ordered()[-1].index
            self.g_scenario.value = self._label_of(log.scenarios[idx])
            self.select(idx)
            if at_end or self.follow:
                self.g_time.value = self.g_time.max

    def stop(self):
        self._stop.set()
        self.server.stop()


def _ranges(ids):
    if not ids:
        return "no scenarios"
    return f"{len(ids)} scenarios, {ids[0]}..{ids[-1]}"


def serve(path, *, host="127.0.0.1", port=8080, follow=False, scenario=None, wait_for_file_s=0.0,
          time_s=None) -> Viewer:
    """Read ``path`` and start a viewer on it (returns once the server listens)."""
    deadline = time.monotonic() + wait_for_file_s
    while True:
        try:
            log = read_log(path)
            break
        except LogError:
            if time.monotonic() >= deadline:
                raise
            time.sleep(0.5)
    viewer = Viewer(log, host=host, port=port, follow=follow, initial_scenario=scenario)
    if time_s is not None:
        viewer.g_time.value = float(min(max(time_s, 0.0), viewer.g_time.max))
    return viewer
