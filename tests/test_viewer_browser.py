"""A real browser on the viewer: headless Chromium renders the page and follows the slider.

Driven with the Chrome DevTools protocol over its websocket. Skips when no Chromium is
installed (.ci/run installs Debian's ``chromium``). Screenshots are saved under
``artifacts/`` (gitignored) as test artifacts.
"""

import base64
import io
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request

import numpy as np
import pytest

from tracklog_helpers import short_log

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ARTIFACTS = os.path.join(ROOT, "artifacts")
CHROMIUM = next((p for p in (shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome")) if p), None)
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="needs chromium (apt-get install chromium)")
CANVAS_W = 900          # the viser control panel sits at the right of a 1280-wide window


class CDP:
    """Minimal Chrome DevTools protocol client over a synchronous websocket."""

    def __init__(self, ws_url, timeout=30.0):
        from websockets.sync.client import connect

        self.ws = connect(ws_url, max_size=None, open_timeout=timeout)
        self.next_id = 0

    def call(self, method, timeout=30.0, **params):
        self.next_id += 1
        mid = self.next_id
        self.ws.send(json.dumps({"id": mid, "method": method, "params": params}))
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"CDP {method} got no answer in {timeout} s")
            msg = json.loads(self.ws.recv(timeout=left))
            if msg.get("id") == mid:
                if "error" in msg:
                    raise RuntimeError(f"CDP {method}: {msg['error']}")
                return msg.get("result", {})

    def evaluate(self, expression):
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return r.get("result", {}).get("value")

    def screenshot(self, attempts=10):
        from PIL import Image

        for k in range(attempts):
            try:
                data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
                break
            except RuntimeError as e:          # the page is between documents: try again shortly
                if "Not attached" not in str(e) or k == attempts - 1:
                    raise
                time.sleep(0.5)
        return data, np.asarray(Image.open(io.BytesIO(data)).convert("RGB")).astype(np.int16)

    def close(self):
        self.ws.close()


def _start_chromium(user_dir, url="about:blank"):
    args = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
            "--use-gl=swiftshader", "--enable-unsafe-swiftshader", "--disable-quic", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync",
            "--disable-extensions", "--mute-audio", "--hide-scrollbars", "--window-size=1280,800",
            f"--user-data-dir={user_dir}", "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0",
            url]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    port_file = os.path.join(user_dir, "DevToolsActivePort")
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if os.path.exists(port_file):
            lines = open(port_file).read().split()
            if len(lines) >= 2:
                return proc, int(lines[0])
        if proc.poll() is not None:
            raise RuntimeError(f"chromium exited with status {proc.returncode} before opening DevTools")
        time.sleep(0.1)
    proc.kill()
    raise TimeoutError("chromium did not open its DevTools port in 30 s")


def _page_ws(port, url_prefix=""):
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
            pages = [t for t in json.load(r) if t.get("type") == "page" and t.get("url", "").startswith(url_prefix)]
        if pages:
            return pages[0]["webSocketDebuggerUrl"]
        time.sleep(0.2)
    raise TimeoutError("chromium has no page target")


def _orange(img):
    """Intruder-orange pixels of the 3-D canvas area (anti-aliased lines blend, so a hue box, not a colour)."""
    r, g, b = (img[:, :CANVAS_W, k] for k in range(3))
    return int(((r > 200) & (g > 110) & (g < 200) & (b < 90)).sum())


def _blue(img):
    """Ownship-blue pixels (either shade: track or connected segment) of the 3-D canvas area."""
    r, g, b = (img[:, :CANVAS_W, k] for k in range(3))
    return int(((b > 180) & (r < 140) & (b - r > 80)).sum())


def _wait_for(cdp, cond, what, timeout=45.0):
    deadline = time.monotonic() + timeout
    png, img = None, None
    while time.monotonic() < deadline:
        png, img = cdp.screenshot()
        if cond(img):
            return png, img
        time.sleep(0.5)
    if png is not None:
        with open(os.path.join(ARTIFACTS, "viewer_browser_timeout.png"), "wb") as f:
            f.write(png)
    raise AssertionError(f"the page did not show {what} within {timeout} s (screenshot in artifacts/)")


def test_chromium_renders_the_viewer_and_follows_the_slider(tmp_path_factory):
    from viewer.app import Viewer
    from viewer.log import read_log

    os.makedirs(ARTIFACTS, exist_ok=True)
    log = read_log(short_log(tmp_path_factory)[0])
    viewer = Viewer(log, port=0, initial_scenario=1)
    user_dir = tempfile.mkdtemp(prefix="chromium-")
    proc, cdp = None, None
    try:
        proc, dev_port = _start_chromium(user_dir, viewer.url)      # opens the viewer page directly
        cdp = CDP(_page_ws(dev_port, viewer.url))
        cdp.call("Page.enable")
        # the canvas renders: ownship blue and intruder orange tracks appear in the 3-D view
        png, full = _wait_for(cdp, lambda im: _blue(im) > 800 and _orange(im) > 800, "the blue and orange tracks")
        session = viewer.session()
        cdp.evaluate("document.querySelectorAll('.mantine-Notification-closeButton').forEach(b => b.click())")
        time.sleep(1.0)
        png, full = cdp.screenshot()
        # the 3-D canvas and the four uPlot time-series plots
        assert cdp.evaluate("document.querySelectorAll('canvas').length") >= 5
        text = cdp.evaluate("document.body.innerText") or ""
        for want in ("range [m]", "heading offset [deg]", "time to conflict [s]", "ownship energy [kJ]",
                     "0.5 km cells", "closest", "protected zone"):
            assert want in text, want
        # it opens when the agent connected
        tr = session.current
        assert session.g_time.value == np.floor(tr.t[tr.connected][0])
        # the whole flight (set from the server), then back to the start from the browser
        at_connection = _blue(full)
        session.g_time.value = session.g_time.max
        png, full = _wait_for(cdp, lambda im: _blue(im) > 1.5 * at_connection, "the whole flight")
        time.sleep(1.0)
        png, full = cdp.screenshot()
        with open(os.path.join(ARTIFACTS, "viewer_browser_end.png"), "wb") as f:
            f.write(png)
        with open(os.path.join(ARTIFACTS, "viewer_browser.png"), "wb") as f:
            f.write(png)
        area = full[:, :CANVAS_W]
        assert len(np.unique(area.reshape(-1, 3), axis=0)) > 50 and area.std() > 5      # not blank
        assert "Connected" in (cdp.evaluate("document.body.innerText") or "")
        # move the slider in the browser: focus its thumb and press Home (time 0)
        assert cdp.evaluate("(() => { const s = document.querySelector('[role=slider]');"
                            " if (!s) return false; s.focus(); return true; })()")
        for kind in ("rawKeyDown", "keyUp"):
            cdp.call("Input.dispatchKeyEvent", type=kind, key="Home", code="Home", windowsVirtualKeyCode=36,
                     nativeVirtualKeyCode=36)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and session.g_time.value != 0.0:
            time.sleep(0.1)
        assert session.g_time.value == 0.0, "the slider move did not reach the server"
        own_full, intr_full = _blue(full), _orange(full)
        _wait_for(cdp, lambda im: _blue(im) < 0.6 * own_full and _orange(im) < 0.9 * intr_full,
                  "the tracks shrink to the start")
        time.sleep(1.0)          # line geometry is rebuilt a frame after the update arrives
        png0, start = cdp.screenshot()
        with open(os.path.join(ARTIFACTS, "viewer_browser_t0.png"), "wb") as f:
            f.write(png0)
        changed = (np.abs(start[:, :CANVAS_W] - full[:, :CANVAS_W]).sum(axis=2) > 60).mean()
        assert changed > 0.002                       # the drawing changed, not just the text panel
        assert "t = 0.0 s" in (cdp.evaluate("document.body.innerText") or "")
    finally:
        if cdp is not None:
            cdp.close()
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        viewer.stop()
        shutil.rmtree(user_dir, ignore_errors=True)


def _muted_orange(img):
    """The other (non-primary) intruders' muted orange (scene.OTHER_INTR_RGB) in the 3-D canvas area."""
    r, g, b = (img[:, :CANVAS_W, k].astype(int) for k in range(3))
    return int(((np.abs(r - 214) < 25) & (np.abs(g - 171) < 25) & (np.abs(b - 122) < 25)).sum())


def test_chromium_renders_every_intruder_of_a_multi_intruder_log(tmp_path_factory):
    from tracklog_helpers import MULTI_K, multi_log
    from viewer.app import Viewer
    from viewer.log import read_log

    os.makedirs(ARTIFACTS, exist_ok=True)
    log = read_log(multi_log(tmp_path_factory)[0])
    viewer = Viewer(log, port=0, initial_scenario=1)
    user_dir = tempfile.mkdtemp(prefix="chromium-")
    proc, cdp = None, None
    try:
        proc, dev_port = _start_chromium(user_dir, viewer.url)
        cdp = CDP(_page_ws(dev_port, viewer.url))
        cdp.call("Page.enable")
        session = viewer.session()
        session.g_time.value = session.g_time.max / 2
        # the ownship, the primary intruder (orange) and the other intruders (muted orange) are drawn
        _wait_for(cdp, lambda im: _blue(im) > 800 and _orange(im) > 300 and _muted_orange(im) > 300,
                  "the ownship, the primary and the other intruders")
        cdp.evaluate("document.querySelectorAll('.mantine-Notification-closeButton').forEach(b => b.click())")
        time.sleep(1.0)
        png, _ = cdp.screenshot()
        with open(os.path.join(ARTIFACTS, "viewer_browser_multi.png"), "wb") as f:
            f.write(png)
        text = cdp.evaluate("document.body.innerText") or ""
        p = int(session.current.primary[np.searchsorted(session.current.t, session.g_time.value, side="right") - 1])
        for want in (f"{MULTI_K} intruders", f"primary intruder {p}", "other intruders", "their protected zones"):
            assert want in text, want
    finally:
        if cdp is not None:
            cdp.close()
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        viewer.stop()
        shutil.rmtree(user_dir, ignore_errors=True)
