"""The preview page of a running `edge run` (a subprocess: the simulator's warehouse, the bundled
model, the preview on a free port) in a real headless browser, Debian's chromium: its screenshot
shows the streamed frame with every ranged target's box in its class's colour where
/status.json says the box is, and label bands with text in them; checked by pixels. The scene
is one frame replayed (``period`` shorter than a frame, noise off), so every frame has the same
boxes and the screenshot's frame is the one /status.json describes. /status.json and
/stream.mjpg of the same process are read with urllib too.

.ci/run installs chromium when it is missing; the test is skipped only where it is not installed.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import yaml

from edge.annotate import class_colour
from tests.edge.preview_client import jpeg_image, no_nan, read_parts

cv2 = pytest.importorskip("cv2")

REPO = Path(__file__).resolve().parents[2]
SOURCE = "sim://warehouse?period=0.05&cache=1&noise=0&fps=5"  # one frame, replayed
FRAME_HW = (480, 640)
PAGE_BG = ((17, 17, 17), (34, 34, 34))  # the page's backgrounds (#111, #222), BGR


def _chromium():
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    pytest.skip("chromium is not installed (apt-get install -y chromium; .ci/run installs it when missing)")


class EdgeRun:
    """`edge run` with the preview on a free port, its URL read from its log."""

    def __init__(self, tmp: Path) -> None:
        cfg = yaml.safe_load((REPO / "config" / "default.yaml").read_text())
        cfg["source"]["url"] = SOURCE
        cfg["camera"]["intrinsics"] = str(REPO / "config" / "sim_camera.yaml")
        cfg["preview"]["listen"] = "127.0.0.1:0"
        path = tmp / "robot.yaml"
        path.write_text(yaml.safe_dump(cfg))
        env = dict(os.environ, PYTHONPATH=str(REPO))
        self.proc = subprocess.Popen([sys.executable, "-m", "edge", "run", "--config", str(path)], cwd=REPO, env=env,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.url = None
        self.log: list[str] = []
        self._found = threading.Event()
        threading.Thread(target=self._read_log, daemon=True).start()

    def _read_log(self) -> None:
        for line in self.proc.stderr:
            self.log.append(line)
            m = re.search(r"preview on (http://\S+/)", line)
            if m:
                self.url = m.group(1)
                self._found.set()
        self._found.set()

    def status(self) -> dict:
        with urllib.request.urlopen(self.url + "status.json", timeout=10) as r:
            return json.loads(r.read(), parse_constant=no_nan)

    def wait_ready(self, timeout_s: float = 180.0) -> dict:
        self._found.wait(timeout_s)
        assert self.url, "no preview URL in the log:\n" + "".join(self.log)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, "edge run ended:\n" + "".join(self.log)
            s = self.status()
            frame = s.get("last_frame")
            if frame and "loop" in s["stages"] and any(t["range_m"] for t in frame["targets"]):  # two frames sent
                return s
            time.sleep(0.5)
        raise AssertionError("no ranged frame within the time:\n" + "".join(self.log))

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.proc.stderr.close()


@pytest.fixture(scope="module")
def edge_run(tmp_path_factory):
    run = EdgeRun(tmp_path_factory.mktemp("preview"))
    try:
        run.wait_ready()
        yield run
    finally:
        run.stop()


def test_status_and_stream_of_a_running_edge_run(edge_run):
    s = edge_run.status()
    assert s["status"]["camera"] and s["status"]["detector"] and s["status"]["calibrated"]
    targets = s["last_frame"]["targets"]
    assert s["last_frame"]["source"] == SOURCE and targets
    for t in targets:
        assert t["class"] in ("tomato", "label", "box") and len(t["box_xyxy"]) == 4
        assert (t["range_m"] is None) == (t["status"] != "ok")
    assert {"run", "range", "loop"} <= set(s["stages"])
    with urllib.request.urlopen(edge_run.url + "stream.mjpg", timeout=30) as r:
        assert r.headers["Content-Type"].startswith("multipart/x-mixed-replace; boundary=")
        for headers, body in read_parts(r, 2):
            assert headers["content-type"] == "image/jpeg"
            assert jpeg_image(body).shape == FRAME_HW + (3,)


def _video_rect(shot: np.ndarray) -> tuple[int, float]:
    """Top row of the streamed image in the screenshot and its scale (screen px per frame px):
    the image's rows are those with almost no pixel of the page's background colours."""
    bg = np.zeros(shot.shape[:2], bool)
    for c in PAGE_BG:
        bg |= (shot == c).all(axis=2)
    rows = np.flatnonzero(bg.mean(axis=1) < 0.2)
    assert rows.size, "no image in the screenshot"
    top = int(rows[0])
    bottom = top
    while bottom + 1 < shot.shape[0] and bg[bottom + 1].mean() < 0.2:
        bottom += 1
    return top, (bottom - top + 1) / FRAME_HW[0]


def _near(shot, x, y, colour, r=2, tol=45):
    """Whether a pixel within ``r`` of (x, y) has ``colour`` (BGR), within ``tol`` per channel."""
    x, y = int(round(x)), int(round(y))
    patch = shot[max(0, y - r): y + r + 1, max(0, x - r): x + r + 1].astype(int)
    return bool((np.abs(patch - np.array(colour)).max(axis=2) <= tol).any())


def test_browser_shows_the_frame_with_boxes_and_range_text(edge_run, tmp_path):
    chromium = _chromium()
    shot_path = tmp_path / "preview.png"
    cmd = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars",
           f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot_path}", "--window-size=800,1100",
           "--virtual-time-budget=5000", edge_run.url]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert shot_path.exists(), f"chromium wrote no screenshot (rc {done.returncode}):\n{done.stderr[-2000:]}"
    targets = edge_run.status()["last_frame"]["targets"]  # the same boxes on every frame
    shot = cv2.imread(str(shot_path), cv2.IMREAD_COLOR)
    top, scale = _video_rect(shot)
    assert scale == pytest.approx(800 / FRAME_HW[1], rel=0.02)  # the page shows the frame across the window

    def at(x, y):  # frame pixel -> screenshot pixel
        return (x + 0.5) * scale - 0.5, top + (y + 0.5) * scale - 0.5

    ranged = [t for t in targets if t["range_m"] is not None]
    assert ranged
    edges_seen = bands_with_text = 0
    for t in ranged:
        x1, y1, x2, y2 = (min(max(v, 0.0), lim - 1.0) for v, lim in zip(t["box_xyxy"], (640, 480, 640, 480)))
        colour = class_colour(t["class_id"])
        # the left, right and bottom edges in the class's colour, each at one of three points
        # at least (other targets' label bands may cover a part of an edge)
        fractions = (0.25, 0.5, 0.75)
        edges_seen += any(_near(shot, *at(x1, y1 + f * (y2 - y1)), colour) for f in fractions)
        edges_seen += any(_near(shot, *at(x2, y1 + f * (y2 - y1)), colour) for f in fractions)
        edges_seen += any(_near(shot, *at(x1 + f * (x2 - x1), y2), colour) for f in fractions)
        bx, by = at(x1, y1)
        band = shot[max(0, int(by - 14 * scale)): int(by), int(bx): int(bx + 40 * scale)].astype(int)
        if band.size:
            fill = (np.abs(band - np.array(colour)).max(axis=2) <= 45).mean()
            ink = (band.max(axis=2) < 90).mean()  # dark text on the light band
            bands_with_text += fill > 0.2 and ink > 0.03
    # Boxes and labels overlap in a busy frame: most edges show, and many labels
    assert edges_seen >= 0.8 * 3 * len(ranged), (edges_seen, len(ranged))
    assert bands_with_text >= max(1, len(ranged) // 3), (bands_with_text, len(ranged))
    # the header, above the image, has its text (fps, camera, link) on the header's colour
    header = shot[:top]
    assert header.size and (header.max(axis=2) > 150).mean() > 0.005
