"""The viser web viewer of a trajectory log: scenario picker, time slider, tracks and plots.

One ``Viewer`` serves one log on ``host:port`` (127.0.0.1 by default: nothing is reachable
from other machines unless asked). Every browser tab gets its own ``Session``: its own
scenario, time, play state and toggles (a second tab does not inherit the first one's).
The page shows the chosen scenario's ownship (blue) and intruder (orange) tracks flown up to
the slider's time, the agent-controlled (connected) part of the ownship track highlighted,
the intruder's protected zone (NMAC radius) as a circle around it, the line joining the
two vehicles at their closest approach, the original and the predicted conflict points,
origins and destinations, a km grid with its scale, a status panel, and time-series plots
(range, heading offset, time to conflict, energy) with the slider's time marked. It opens
at the time the agent connected. The all-scenarios overview colours every ownship track by
its outcome. Every track is one batched line-segment object. A multi-intruder log (K > 1)
shows every intruder: the primary (most urgent) one at the slider's time in orange with its
track drawn thick and its protected zone, the others muted with faded zones, each labelled,
and the status panel lists every intruder's time to conflict and range.

The server serves viser's own web client and the scene over a websocket; it has no file
browsing: the log is read here, never served.
"""

import math
import os
import threading
import time

import numpy as np

from . import scene as sc
from .log import LogError, read_log

SPEEDS = ("1x", "2x", "5x", "10x", "20x", "50x")
GRID_CELL_KM, GRID_SECTION_KM = 0.5, 1.0
# plotted columns: (column, label, unit, scale from the log's unit, colour)
PLOTS = (("range_m", "range", "m", 1.0, "#1f62d9"), ("offset_deg", "heading offset", "deg", 1.0, "#00a0e0"),
         ("time_to_conflict_s", "time to conflict", "s", 1.0, "#d91a1a"),
         ("own_energy_j", "ownship energy", "kJ", 1e-3, "#2a9d3c"))


def _hex(rgb):
    return "#" + "".join(f"{v:02x}" for v in rgb)


def open_server(host: str, port: int):
    """A viser server on ``host:port``; a taken port is refused (viser would move on to the next
    free one), and ``port=0`` picks any free port."""
    import viser

    server = viser.ViserServer(host=host, port=port, verbose=False)
    if port != 0 and server.get_port() != port:
        server.stop()
        raise LogError(f"port {port} on {host} is in use; choose another --port, or --port 0 for any free one")
    return server


def serve_until(viewer, exit_after_s=None):
    """Keep ``viewer`` serving until Ctrl-C (or ``exit_after_s`` seconds), then stop it."""
    t0 = time.monotonic()
    try:
        while exit_after_s is None or time.monotonic() - t0 < exit_after_s:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()


class Viewer:
    """Serves one log; ``sessions`` maps viser client ids to the tabs' ``Session`` objects."""

    def __init__(self, log, *, host: str = "127.0.0.1", port: int = 8080, follow: bool = False,
                 initial_scenario: int | None = None, initial_time: float | None = None):
        if initial_scenario is not None and initial_scenario not in log.scenarios:
            raise LogError(f"{log.path}: scenario {initial_scenario} is not in the log; it has "
                           f"{_ranges(sorted(log.scenarios))}")
        self.log = log
        self.follow = follow
        self.initial_scenario = initial_scenario
        self.initial_time = initial_time
        self.sessions = {}
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self.server = open_server(host, port)
        self.host, self.port = host, self.server.get_port()
        self.server.scene.set_up_direction("+z")
        centre, ext = sc.bounds(self.log.ordered())
        cam = self.server.initial_camera
        cam.look_at = tuple(float(v) for v in centre)
        cam.position = (float(centre[0]), float(centre[1] - 0.25 * ext), float(centre[2] + 1.9 * ext))
        cam.up = (0.0, 0.0, 1.0)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self._threads = [threading.Thread(target=self._play_loop, name="viewer-play", daemon=True)]
        if follow:
            self._threads.append(threading.Thread(target=self._follow_loop, name="viewer-follow", daemon=True))
        for th in self._threads:
            th.start()

    @property
    def url(self):
        return f"http://{self.host}:{self.port}/"

    def _connect(self, client):
        s = Session(self, client)
        with self._lock:
            self.sessions[client.client_id] = s

    def _disconnect(self, client):
        with self._lock:
            self.sessions.pop(client.client_id, None)

    def session(self, timeout: float = 30.0) -> "Session":
        """The most recently opened tab's session (waits for a tab to connect)."""
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                if self.sessions:
                    return list(self.sessions.values())[-1]
            if time.monotonic() >= deadline:
                raise TimeoutError("no browser tab connected to the viewer")
            time.sleep(0.05)

    def _play_loop(self):
        tick = 0.1
        while not self._stop.wait(tick):
            with self._lock:
                sessions = list(self.sessions.values())
            for s in sessions:
                try:
                    s.tick(tick)
                except Exception:  # noqa: BLE001 - a tab that closed mid-update must not stop the others
                    pass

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
            self.log = log
            sessions = list(self.sessions.values())
        for s in sessions:
            s.reload(log)

    def stop(self):
        self._stop.set()
        self.server.stop()


class Session:
    """One browser tab: its own scene objects, controls, scenario and time."""

    def __init__(self, viewer: Viewer, client):
        self.viewer, self.client = viewer, client
        self.log = viewer.log
        self.follow = viewer.follow
        self.playing = False
        self._lock = threading.RLock()
        self._atomic = client.atomic
        self._build_scene()
        first = self.log.scenarios.get(viewer.initial_scenario) if viewer.initial_scenario is not None else None
        self._build_gui(first or self.log.ordered()[0])
        self._fit_grid()
        self.select(self.current.index, time_s=viewer.initial_time)

    # -------------------------------------------------------------- construction ---
    def _build_scene(self):
        s = self.client.scene
        one = np.zeros((1, 2, 3), np.float32)
        self.h_grid = s.add_grid("/grid", width=12.0, height=12.0, cell_size=GRID_CELL_KM,
                                 section_size=GRID_SECTION_KM, cell_color=(225, 225, 225),
                                 section_color=(190, 190, 190), shadow_opacity=0.0)
        self.h_overview = s.add_line_segments("/overview", one, (128, 128, 128), thickness=2.0,
                                              thickness_units="screen", visible=False)
        self.h_routes = s.add_line_segments("/routes", one, sc.ROUTE_RGB, thickness=1.5, thickness_units="screen")
        self.h_own = s.add_line_segments("/ownship/track", one, sc.OWN_RGB, thickness=4.0, thickness_units="screen")
        self.h_own_conn = s.add_line_segments("/ownship/connected", one, sc.OWN_CONNECTED_RGB, thickness=8.0,
                                              thickness_units="screen")
        self.h_intr = s.add_line_segments("/intruder/track", one, sc.INTR_RGB, thickness=4.0, thickness_units="screen")
        self.h_zone = s.add_line_segments("/intruder/protected_zone", one, sc.NMAC_RGB, thickness=2.0,
                                          thickness_units="screen")
        self.h_closest = s.add_line_segments("/closest_approach", one, sc.CONFLICT_RGB, thickness=2.5,
                                             thickness_units="screen", visible=False)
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
                                                    ("intr", "intruder", "bottom-right"),
                                                    ("closest", "", "top-left"))}
        # multi-intruder logs only: every intruder's track, the other intruders' protected zones, labels
        self.h_intrs = s.add_line_segments("/intruders/tracks", one, sc.OTHER_INTR_RGB, thickness=2.5,
                                           thickness_units="screen", visible=False)
        self.h_zones = s.add_line_segments("/intruders/protected_zones", one, sc.OTHER_ZONE_RGB, thickness=1.5,
                                           thickness_units="screen", visible=False)
        self.h_ilabels = []
        self._k = 1             # intruders the K-sized objects (routes, ends, vehicles, arrows) are built for
        self.h_scale = []
        self._colors = {}

    def _size_for(self, k):
        """Rebuild the objects whose size is the number of intruders (the web client takes a size
        only at creation): routes, origins/destinations, vehicles, heading arrows, labels."""
        s = self.client.scene
        for h in (self.h_routes, self.h_ends, self.h_vehicles, self.h_arrows, *self.h_ilabels):
            h.remove()
        self.h_routes = s.add_line_segments("/routes", np.zeros((1 + k, 2, 3), np.float32), sc.ROUTE_RGB,
                                            thickness=1.5, thickness_units="screen")
        self.h_arrows = s.add_line_segments("/heading_arrows", np.zeros((3 * (1 + k), 2, 3), np.float32),
                                            np.zeros((3 * (1 + k), 2, 3), np.uint8), thickness=3.0,
                                            thickness_units="screen")
        self.h_ends = s.add_point_cloud("/origins_destinations", np.zeros((2 + 2 * k, 3), np.float32),
                                        np.zeros((2 + 2 * k, 3), np.uint8), point_size=0.18, point_shape="square")
        self.h_vehicles = s.add_point_cloud("/vehicles", np.zeros((1 + k, 3), np.float32),
                                            np.array([sc.OWN_RGB] + [sc.INTR_RGB] * k, np.uint8), point_size=0.14,
                                            point_shape="circle")
        self.h_ilabels = [s.add_label(f"/labels/intruder{j}", f"intruder {j}", font_size_mode="screen",
                                      anchor="bottom-right") for j in range(k)] if k > 1 else []
        self.h_labels["intr"].visible = k == 1          # with K > 1 every intruder has its own label
        self._k = k

    def _build_gui(self, first):
        g = self.client.gui
        self.g_title = g.add_markdown(self._title_markdown())
        self._labels = self._scenario_labels()
        self.current = first
        self.g_scenario = g.add_dropdown("Scenario", list(self._labels), initial_value=self._label_of(first))
        t_end = _t_end(first)
        self.g_time = g.add_slider("Time [s]", min=0.0, max=t_end, step=1.0, initial_value=0.0)
        self.g_play = g.add_checkbox("Play", initial_value=False)
        self.g_speed = g.add_dropdown("Speed", SPEEDS, initial_value="10x")
        self.g_overview = g.add_checkbox("All scenarios (overview)", initial_value=False)
        self.g_status = g.add_markdown("")
        outcome_key = " &nbsp; ".join(f"<span style='color:{_hex(rgb)}'>&#9632;</span> {name}"
                                      for name, rgb in sc.OUTCOME_RGB.items())
        self.g_legend = g.add_markdown(
            "<span style='color:#1f61d9'>&#9632;</span> ownship &nbsp; "
            "<span style='color:#00bfff'>&#9632;</span> connected (agent) &nbsp; "
            "<span style='color:#ff8c0d'>&#9632;</span> intruder &nbsp; "
            "<span style='color:#d91a1a'>&#9675;</span> intruder's protected zone (NMAC radius) &nbsp; "
            "<span style='color:#d91a1a'>&#8212;</span> closest approach &nbsp; "
            "<span style='color:#d91a1a'>&#215;</span> conflict point  \n"
            + (f"<span style='color:{_hex(sc.OTHER_INTR_RGB)}'>&#9632;</span> other intruders &nbsp; "
               f"<span style='color:{_hex(sc.OTHER_ZONE_RGB)}'>&#9675;</span> their protected zones &nbsp; "
               f"<span style='color:{_hex(sc.GONE_RGB)}'>&#9679;</span> arrived (left); orange, thick: the primary "
               "(most urgent) intruder  \n" if any(tr.n_intruders > 1 for tr in self.log.ordered()) else "")
            + f"grid: {GRID_CELL_KM:g} km cells, {GRID_SECTION_KM:g} km lines; x east, y north, km  \n"
            f"overview, by outcome: {outcome_key}")
        with g.add_folder("Plots against time", expand_by_default=True):
            self.g_plots = {col: g.add_uplot(self._plot_data(first, col, scale, 0.0),
                                             series=({"label": "t [s]"},
                                                     {"label": f"{label} [{unit}]", "stroke": color, "width": 2},
                                                     {"label": "now", "stroke": "#000000", "width": 0,
                                                      "points": {"show": True, "size": 9, "fill": "#000000"}}),
                                             scales={"x": {"time": False}}, title=f"{label} [{unit}]",
                                             aspect=2.2, legend={"show": False})
                            for col, label, unit, scale, color in PLOTS}

        @self.g_scenario.on_update
        def _(_event):
            idx = self._labels.get(self.g_scenario.value)
            if idx is not None and idx in self.log.scenarios and idx != self.current.index:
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

    @staticmethod
    def _plot_data(track, col, scale, t_now):
        t = np.asarray(track.t, np.float64)
        y = np.asarray(track.columns[col], np.float64) * scale
        if col == "time_to_conflict_s":      # "no conflict predicted" is the look-ahead itself: leave a gap
            y = np.where(y >= track.info.get("lookahead_s", 180.0) - 1e-6, np.nan, y)
        now = np.full(len(t), np.nan)
        if len(t):
            k = sc.index_at(t, t_now)
            now[k] = y[k]
        if len(t) < 2:                        # uPlot needs two points
            t, y, now = np.r_[t, t + 1.0][:2], np.r_[y, y][:2], np.r_[now, now][:2]
        return (t, y, now)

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

    def _fit_grid(self):
        """Size the grid to the tracks, and label its km lines along the bottom and left edges."""
        centre, ext = sc.bounds(self.log.ordered())
        half = float(np.ceil(ext + 1))
        self.h_grid.width = self.h_grid.height = 2 * half
        cx, cy = (float(np.round(c / GRID_SECTION_KM) * GRID_SECTION_KM) for c in centre[:2])
        self.h_grid.position = (cx, cy, 0.0)
        for h in self.h_scale:
            h.remove()
        s, self.h_scale = self.client.scene, []
        n = int(half // GRID_SECTION_KM)
        for i in range(-n, n + 1, max(1, n // 4)):
            v = i * GRID_SECTION_KM
            self.h_scale.append(s.add_label(f"/grid_scale/x{i}", f"{cx + v:g} km", font_size_mode="screen",
                                            position=(cx + v, cy - half, 0.0), anchor="top-center"))
            self.h_scale.append(s.add_label(f"/grid_scale/y{i}", f"{cy + v:g} km", font_size_mode="screen",
                                            position=(cx - half, cy + v, 0.0), anchor="center-right"))
        self.h_scale.append(s.add_label("/grid_scale/axes", "east (x) \u2192   north (y) \u2191   grid cells "
                                        f"{GRID_CELL_KM:g} km", font_size_mode="screen",
                                        position=(cx, cy - half - 0.6, 0.0), anchor="top-center"))

    # -------------------------------------------------------------- drawing ---
    def select(self, index, time_s=None):
        """Show scenario ``index`` at time_s (default: when the agent connected)."""
        with self._lock:
            tr = self.log.scenarios[index]
            self.current = tr
            info = tr.info
            t_end = _t_end(tr)
            if time_s is None:
                time_s = _connect_time(tr)
            k = tr.n_intruders
            with self._atomic():
                if k != self._k:
                    self._size_for(k)
                self._set(self.h_routes, sc.route_segments(info), sc.ROUTE_RGB)
                ends = sc.to_scene(np.array([info["own_start"], info["own_dest"],
                                             *(p for route in tr.intruder_routes for p in route)], dtype=np.float64))
                self.h_ends.points = ends
                self.h_ends.colors = np.array([sc.OWN_RGB, sc.OWN_RGB] + [sc.INTR_RGB] * (2 * k), np.uint8)
                cp = sc.to_scene(np.array(info["conflict_point"], dtype=np.float64))
                self._set(self.h_conflict, sc.cross_segments(cp, 0.12), sc.CONFLICT_RGB)
                lift = np.array([0.08, -0.08, 0.0], np.float32)
                for name, p in (("own_o", ends[0]), ("own_d", ends[1]), ("intr_o", ends[2]), ("intr_d", ends[3]),
                                ("cp", cp)):
                    self.h_labels[name].position = tuple(float(v) for v in p + lift)
                self._closest_approach(tr)
                cap = len(tr) + 1                         # n - 1 whole segments + the partial one, + 1 spare
                self.h_own = self._replace(self.h_own, "/ownship/track", cap, sc.OWN_RGB, 4.0)
                self.h_own_conn = self._replace(self.h_own_conn, "/ownship/connected", cap, sc.OWN_CONNECTED_RGB,
                                                8.0)
                self.h_intr = self._replace(self.h_intr, "/intruder/track", cap, sc.INTR_RGB, 4.0)
                self._cap = cap
                self._ixyz = sc.to_scene(tr.intruder_xyz)
                if k > 1:
                    self.h_intrs = self._replace(self.h_intrs, "/intruders/tracks", k * cap, sc.OTHER_INTR_RGB, 2.5)
                    self.h_zones = self._replace(self.h_zones, "/intruders/protected_zones", k * 64,
                                                 sc.OTHER_ZONE_RGB, 1.5)
                else:
                    self.h_intrs.visible = self.h_zones.visible = False
                self.g_time.max = t_end
                self.g_time.value = float(min(max(time_s, 0.0), t_end))
                if self._label_of(tr) != self.g_scenario.value:
                    self.g_scenario.value = self._label_of(tr)
            self.draw(float(self.g_time.value))

    def _closest_approach(self, tr):
        label = self.h_labels["closest"]
        ca = sc.closest_approach(tr)
        if ca is None:
            self.h_closest.visible, label.visible = False, False
            return
        k, j, d = ca
        a, b = sc.to_scene(tr.own[k]), sc.to_scene(tr.intruder_xyz[k, j])
        self._set(self.h_closest, np.stack([a, b])[None].astype(np.float32), sc.CONFLICT_RGB)
        label.text = f"closest {d:.0f} m at t = {tr.t[k]:.0f} s" + (f" (intruder {j})" if tr.n_intruders > 1 else "")
        label.position = tuple(float(v) for v in b + np.array([0.1, -0.15, 0.0]))    # by the intruder's end
        label.visible = True

    def draw(self, t_now):
        with self._lock:
            tr = self.current
            if len(tr) == 0:
                return
            if tr.n_intruders > 1:
                self._draw_multi(tr, t_now)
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
            with self._atomic():
                self._move(self.h_own, seg)
                self._move(self.h_own_conn, conn)
                self._move(self.h_intr, iseg)
                self._set(self.h_zone, sc.circle_segments(pi, r_nmac), sc.NMAC_RGB)
                self._set(self.h_pred, None if pred is None else sc.cross_segments(pred, 0.07), sc.CONFLICT_RGB)
                self.h_arrows.points = arrows
                self.h_arrows.colors = sc.srgb_to_linear(arrow_rgb)
                self.h_vehicles.points = np.stack([po, pi]).astype(np.float32)
                lift = np.array([-0.08, 0.08, 0.0], np.float32)
                self.h_labels["own"].position = tuple(float(v) for v in po + lift)
                self.h_labels["intr"].position = tuple(float(v) for v in pi + lift)
                self.g_status.content = sc.status_markdown(tr, t_now)
                for col, _label, _unit, scale, _color in PLOTS:
                    self.g_plots[col].data = self._plot_data(tr, col, scale, t_now)

    def _draw_multi(self, tr, t_now):
        """draw() for a multi-intruder log: every intruder, the primary highlighted."""
        own = sc.to_scene(tr.own)
        seg, conn = sc.split_track(tr.t, own, tr.connected, t_now)
        po = sc.position_at(tr.t, own, t_now)
        k = sc.index_at(tr.t, t_now)
        pos, head, gone, p = sc.intruder_states(tr, t_now)
        iseg, _ = sc.split_track(tr.t, self._ixyz[:, p], np.zeros(len(tr), bool), t_now)
        every, _ = sc.intruder_track_segments(tr, t_now, self._cap)
        r_nmac = tr.info.get("nmac_radius_m", 152.4) * sc.M_TO_SCENE
        zones = np.concatenate([np.broadcast_to(pos[j], (64, 2, 3)) if (j == p or gone[j])
                                else sc.circle_segments(pos[j], r_nmac) for j in range(len(pos))])
        rgb = [sc.GONE_RGB if gone[j] else sc.INTR_RGB if j == p else sc.OTHER_INTR_RGB for j in range(len(pos))]
        arrows = np.concatenate([sc.arrow_segments(po, tr.columns["own_heading_deg"][k], 0.45)]
                                + [np.broadcast_to(pos[j], (3, 2, 3)) if gone[j]
                                   else sc.arrow_segments(pos[j], head[j], 0.45) for j in range(len(pos))])
        arrow_rgb = np.concatenate([sc.colors_for(3, sc.OWN_RGB)] + [sc.colors_for(3, c) for c in rgb])
        pred = sc.predicted_conflict(tr, k)
        with self._atomic():
            self._move(self.h_own, seg)
            self._move(self.h_own_conn, conn)
            self._move(self.h_intr, iseg)
            self.h_intrs.points = every
            self.h_intrs.colors = self._colors["/intruders/tracks"].copy()
            self.h_intrs.visible = True
            self.h_zones.points = zones.astype(np.float32)
            self.h_zones.colors = self._colors["/intruders/protected_zones"].copy()
            self.h_zones.visible = True
            self._set(self.h_zone, None if gone[p] else sc.circle_segments(pos[p], r_nmac), sc.NMAC_RGB)
            self._set(self.h_pred, None if pred is None else sc.cross_segments(pred, 0.07), sc.CONFLICT_RGB)
            self.h_arrows.points = arrows.astype(np.float32)
            self.h_arrows.colors = sc.srgb_to_linear(arrow_rgb)
            self.h_vehicles.points = np.concatenate([po[None], pos]).astype(np.float32)
            self.h_vehicles.colors = np.array([sc.OWN_RGB] + rgb, np.uint8)
            lift = np.array([-0.08, 0.08, 0.0], np.float32)
            self.h_labels["own"].position = tuple(float(v) for v in po + lift)
            for j, h in enumerate(self.h_ilabels):
                h.text = f"intruder {j}" + (" (primary)" if j == p else " (arrived)" if gone[j] else "")
                h.position = tuple(float(v) for v in pos[j] + lift)
            self.g_status.content = sc.status_markdown(tr, t_now)
            for col, _label, _unit, scale, _color in PLOTS:
                self.g_plots[col].data = self._plot_data(tr, col, scale, t_now)

    def _draw_overview(self):
        with self._lock, self._atomic():
            if self.g_overview.value:
                seg, col = sc.overview_segments(self.log.ordered())
                if len(seg):
                    self.h_overview.remove()
                    self.h_overview = self.client.scene.add_line_segments(
                        "/overview", seg.astype(np.float32), sc.srgb_to_linear(col), thickness=2.0,
                        thickness_units="screen")
                self.h_overview.visible = bool(len(seg))
            else:
                self.h_overview.visible = False

    def _replace(self, handle, name, capacity, rgb, thickness):
        """A new line-segments object of ``capacity`` segments in one colour. The web client
        takes a new size of points and colours together only at creation; afterwards the
        tracks keep their size and ``_move`` only changes where the points are."""
        handle.remove()
        colors = sc.srgb_to_linear(sc.colors_for(capacity, rgb))
        new = self.client.scene.add_line_segments(name, np.zeros((capacity, 2, 3), np.float32), colors,
                                                  thickness=thickness, thickness_units="screen")
        self._colors[name] = colors
        return new

    def _move(self, handle, segments):
        """Show ``segments`` on a fixed-size track object: the unused rest collapses onto the last
        point (zero length, invisible)."""
        if segments is None or len(segments) == 0:
            handle.visible = False
            return
        segs = np.asarray(segments, np.float32)[:self._cap]
        pad = np.broadcast_to(segs[-1, 1], (self._cap - len(segs), 2, 3))
        handle.points = np.concatenate([segs, pad]).astype(np.float32)
        handle.colors = self._colors[handle.name].copy()
        handle.visible = True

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
    def tick(self, dt):
        """Advance the slider while playing (called by the viewer's play loop)."""
        if not self.playing:
            return
        speed = float(self.g_speed.value.rstrip("x"))
        t = float(self.g_time.value)
        if t >= self.g_time.max:
            if not self.follow:
                self.g_play.value = False
                self.playing = False
            return
        self.g_time.value = float(min(t + dt * speed, self.g_time.max))

    def reload(self, log):
        with self._lock:
            at_end = self.g_time.value >= self.g_time.max - 1e-6
            self.log = log
            self._labels = self._scenario_labels()
            self.g_title.content = self._title_markdown()
            self.g_scenario.options = list(self._labels)
            idx = self.current.index if self.current.index in log.scenarios else log.ordered()[-1].index
            self.select(idx, time_s=math.inf if (at_end or self.follow) else float(self.g_time.value))


def _t_end(track):
    t = track.t
    return float(max(np.ceil(t[-1]) if len(t) else 1.0, 1.0))


def _connect_time(track):
    """When the agent connected (the first CONNECTED sample), else 0."""
    conn = np.flatnonzero(track.connected)
    return float(np.floor(track.t[conn[0]])) if len(conn) else 0.0


def _ranges(ids):
    if not ids:
        return "no scenarios"
    return f"{len(ids)} scenarios, {ids[0]}..{ids[-1]}"


def serve(path, *, host="127.0.0.1", port=8080, follow=False, scenario=None, wait_for_file_s=0.0,
          time_s=None) -> Viewer:
    """Read ``path`` and start a viewer on it (returns once the server listens). time_s: the
    time every new tab opens at (default: when the scenario's agent connected)."""
    deadline = time.monotonic() + wait_for_file_s
    while True:
        try:
            log = read_log(path)
            break
        except LogError:
            if time.monotonic() >= deadline:
                raise
            time.sleep(0.5)
    return Viewer(log, host=host, port=port, follow=follow, initial_scenario=scenario, initial_time=time_s)
