"""The live preview in-process, read with urllib and raw sockets: the loop runs on fakes (known
boxes, known ranges), the preview serves what the loop sent; a viewer that never reads does not
hold up the loop or the other viewers, and misses frames instead."""

from __future__ import annotations

import json
import re
import socket
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

from edge.annotate import class_colour
from edge.app import BinaryEncoder
from edge.camera_model import MountPose
from edge.errors import ConfigError
from edge.pipeline import Pipeline
from edge.preview.address import parse_listen
from edge.preview.server import BOUNDARY, PreviewServer, strict_json
from edge.types import Frame
from tests.edge.preview_client import jpeg_image, no_nan, read_parts
from tests.fakes import FixedRanger, RecordingLink, ScriptedDetector, dets, wait_for

cv2 = pytest.importorskip("cv2")

H, W = 240, 320
BOX = [40.0, 60.0, 140.0, 180.0]  # class "box" (id 2)
XYZ = (0.3, -0.4, 1.2)  # its ranger's answer: range sqrt(0.09 + 0.16 + 1.44) = 1.3 m


class PacedSource:
    """Frames cycled from ``images``, ``n`` of them (None: until closed), each read taking
    ``period_s`` of sleep (a camera's pace)."""

    synchronous, stats = False, None

    def __init__(self, images, n=None, period_s=0.005) -> None:
        self.images, self.n, self.period_s = list(images), n, period_s
        self.seq = 0
        self.ended = False
        self.name = "paced://"
        self._stop = threading.Event()

    def read(self, timeout_s):
        if self.n is not None and self.seq >= self.n:
            self.ended = True
            return None
        if self._stop.wait(self.period_s):
            return None
        self.seq += 1
        return Frame(self.images[self.seq % len(self.images)], time.monotonic_ns(), self.seq, source=self.name)


def _gradient():
    x = np.linspace(40, 200, W, dtype=np.float32)
    return np.repeat(np.broadcast_to(x, (H, W))[:, :, None], 3, axis=2).astype(np.uint8)


def _pipeline(source):
    detector = ScriptedDetector(then=dets([BOX], [2], conf=0.8))
    rangers = {"box": FixedRanger({BOX[0]: XYZ})}
    return Pipeline(source, detector, lambda shape: rangers, MountPose(), BinaryEncoder(8), RecordingLink(),
                    heartbeat_hz=5.0, overlap=False)


class Running:
    """The pipeline's loop in a thread, with the preview on a free port."""

    def __init__(self, source, max_frames=None, **preview) -> None:
        self.pipeline = _pipeline(source)
        self.preview = PreviewServer(self.pipeline, "127.0.0.1:0", **preview)
        self.base = self.preview.url
        self.stop = threading.Event()
        self.processed = None
        self.thread = threading.Thread(target=self._run, args=(max_frames,), daemon=True)

    def _run(self, max_frames):
        self.processed = self.pipeline.run(self.stop, max_frames=max_frames)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(5.0)
        self.preview.close()


def _get(url, timeout=10.0):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.status, r.headers, r.read()


def test_parse_listen():
    assert parse_listen("8080") == ("127.0.0.1", 8080)
    assert parse_listen(":8080") == ("127.0.0.1", 8080)
    assert parse_listen("0.0.0.0:80") == ("0.0.0.0", 80)
    assert parse_listen("[::1]:9000") == ("::1", 9000)
    assert parse_listen("robot.local:0") == ("robot.local", 0)
    for bad, says in [("", "empty"), ("host:", "port"), ("h:70000", "0..65535"), ("::1:80", "brackets"),
                      ("[::1]", "IPv6 address is written"), ("a b:80", "space")]:
        with pytest.raises(ValueError, match=says):
            parse_listen(bad)


def test_strict_json():
    assert strict_json({"a": float("nan"), "b": [1.5, float("inf")], "c": (2, "x")}) == {"a": None, "b": [1.5, None], "c": [2, "x"]}


def test_listen_errors_name_the_setting():
    p = _pipeline(PacedSource([_gradient()], n=1))
    with pytest.raises(ConfigError, match=r"^preview.listen: 'x:y': the port"):
        PreviewServer(p, "x:y")
    busy = socket.create_server(("127.0.0.1", 0))
    try:
        port = busy.getsockname()[1]
        with pytest.raises(ConfigError, match=f"preview.listen: cannot listen on 127.0.0.1:{port}"):
            PreviewServer(p, f"127.0.0.1:{port}")
    finally:
        busy.close()
    assert p.sinks == []


def test_page_status_frame_and_stream():
    with Running(PacedSource([_gradient()]), max_fps=30) as run:
        assert wait_for(lambda: run.preview.hub.frames_handed >= 3 and run.preview.hub.snapshot, 10.0)
        status, headers, page = _get(run.base)
        assert status == 200 and headers["Content-Type"].startswith("text/html")
        text = page.decode()
        assert 'src="stream.mjpg"' in text and "status.json" in text
        assert "http://" not in text and "https://" not in text  # no external assets

        status, headers, body = _get(run.base + "status.json")
        assert headers["Content-Type"] == "application/json"
        s = json.loads(body, parse_constant=no_nan)
        assert s["status"] == {"camera": True, "detector": True, "link": True, "calibrated": True}
        assert s["status_bits"] == 0x0F
        assert 1 <= s["frames"] <= run.pipeline.stats.frames
        assert {"detect", "range", "encode", "send"} <= set(s["stages"])
        assert s["link"]["connected"] is True and s["link"]["sent"] >= 1
        (t,) = s["last_frame"]["targets"]
        assert t["class"] == "box" and t["class_id"] == 2 and t["box_xyxy"] == BOX
        assert t["range_m"] == pytest.approx(1.3, abs=1e-4) and t["sigma_m"] == 0.01
        assert t["method"] == "known_size" and t["status"] == "ok" and t["xyz_cam_m"] == list(XYZ)
        assert s["preview"]["max_fps"] == 30.0 and s["preview"]["jpeg_quality"] == 80

        _, headers, body = _get(run.base + "frame.jpg")
        assert headers["Content-Type"] == "image/jpeg"
        img = jpeg_image(body)
        assert img.shape == (H, W, 3)
        c = np.array(class_colour(2), int)
        assert np.abs(img[120, 40].astype(int) - c).max() < 40  # the box's left edge, mid-height
        assert np.abs(img[180, 90].astype(int) - c).max() < 40  # its bottom edge

        with urllib.request.urlopen(run.base + "stream.mjpg", timeout=10) as r:
            assert r.headers["Content-Type"] == f"multipart/x-mixed-replace; boundary={BOUNDARY}"
            for headers, body in read_parts(r, 3):
                assert headers["content-type"] == "image/jpeg"
                assert jpeg_image(body).shape == (H, W, 3)

        with pytest.raises(urllib.error.HTTPError) as e:
            _get(run.base + "nothing")
        assert e.value.code == 404
        e.value.close()
        assert wait_for(lambda: run.preview.hub.viewers == 0, 5.0)


def test_many_viewers_at_once():
    with Running(PacedSource([_gradient()]), max_fps=30) as run:
        got = {}

        def view(i):
            with urllib.request.urlopen(run.base + "stream.mjpg", timeout=10) as r:
                got[i] = [jpeg_image(b).shape for _, b in read_parts(r, 4)]

        threads = [threading.Thread(target=view, args=(i,)) for i in range(5)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30.0)
        assert got == {i: [(H, W, 3)] * 4 for i in range(5)}
        assert wait_for(lambda: run.preview.hub.viewers == 0, 5.0)


def test_no_viewer_no_encoding():
    with Running(PacedSource([_gradient()]), max_fps=30) as run:
        assert wait_for(lambda: run.preview.hub.frames_handed >= 20, 10.0)
        _get(run.base + "status.json")
        assert run.preview.hub.jpegs_encoded == 0  # frames handed over, none drawn or encoded


def test_stalled_viewer_does_not_stop_the_loop():
    """A viewer that connects and never reads (a tiny receive buffer): the loop sends all its
    frames, another viewer keeps getting new JPEGs, and the stalled one is sent far fewer
    JPEGs than were made (frames dropped for it, never queued)."""
    rng = np.random.default_rng(0)
    noise = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(3)]  # ~300 kB JPEGs
    n_frames = 300
    with Running(PacedSource(noise, n=n_frames, period_s=0.004), max_frames=n_frames, max_fps=60) as run:
        stalled = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stalled.connect((run.preview.host, run.preview.port))
        stalled.sendall(b"GET /stream.mjpg HTTP/1.0\r\n\r\n")
        reader_parts = []

        def read_on():
            with urllib.request.urlopen(run.base + "stream.mjpg", timeout=10) as r:
                while run.thread.is_alive() or len(reader_parts) < 3:
                    reader_parts.extend(b for _, b in read_parts(r, 1))

        reader = threading.Thread(target=read_on, daemon=True)
        reader.start()
        run.thread.join(60.0)
        assert not run.thread.is_alive() and run.processed == n_frames  # every frame sent
        reader.join(15.0)
        encoded = run.preview.hub.jpegs_encoded
        assert len(reader_parts) >= 3 and all(jpeg_image(b).shape == (480, 640, 3) for b in reader_parts[-3:])
        stalled.settimeout(2.0)
        data = bytearray()
        try:
            while chunk := stalled.recv(1 << 20):
                data += chunk
        except (socket.timeout, ConnectionError):
            pass
        stalled.close()
        delivered = data.count(f"--{BOUNDARY}\r\n".encode())
        assert encoded >= 10
        assert delivered < encoded  # the stalled viewer missed frames; nobody waited for it


def test_preview_config_keys_checked_with_their_path(tmp_path):
    from edge.config import parse_config

    assert parse_config({}, base_dir=tmp_path).preview.listen is None  # off by default
    p = parse_config({"preview": {"listen": "8080", "max_fps": 5, "jpeg_quality": 60}}, base_dir=tmp_path).preview
    assert (p.listen, p.max_fps, p.jpeg_quality) == ("8080", 5.0, 60)
    for bad, says in [({"listen": "host:port"}, "preview.listen: 'host:port': the port must be a number"),
                      ({"listen": 8080}, "preview.listen: "), ({"max_fps": 0}, "preview.max_fps: "),
                      ({"max_fps": 61}, "preview.max_fps: "), ({"jpeg_quality": 101}, "preview.jpeg_quality: "),
                      ({"jpeg_quality": 80.5}, "preview.jpeg_quality: "), ({"fps": 5}, "preview.fps: unknown key")]:
        with pytest.raises(ConfigError, match="^robot.yaml: " + re.escape(says)):
            parse_config({"preview": bad}, source="robot.yaml", base_dir=tmp_path)


def test_edge_run_preview_flag_checked_before_anything_runs(capsys):
    from edge import cli

    with pytest.raises(SystemExit) as e:
        cli.main(["run", "--preview", "robot:http"])
    assert e.value.code == 2
    assert "--preview: 'robot:http': the port must be a number" in capsys.readouterr().err


def test_sinks_get_every_sent_frame_and_a_failing_sink_stops_nothing():
    p = _pipeline(PacedSource([_gradient()], n=12, period_s=0.0))
    seen = []

    def broken(frame, result):
        raise OSError("disk full")

    p.sinks += [broken, lambda frame, result: seen.append((frame.seq, result.frame_seq, len(result.targets)))]
    assert p.run(threading.Event()) == 12
    assert seen == [(i, i, 1) for i in range(1, 13)]  # after the failing one, every frame, its own result
    assert p.stats.faults == {"sink_exception": 12}
    assert sum(1 for s in p.link.packets if s.kind == "targets") == 12  # the MCU got every frame


def test_service_serves_the_preview_while_it_runs(tmp_path):
    from edge.service import Service
    from tests.edge.service_harness import RecordingNotifier, ServiceThread, Stages, write_config

    stages = Stages()
    service = Service(write_config(tmp_path / "robot.yaml"), notifier=RecordingNotifier(stages.events),
                      watchdog_s=None, builder=stages, preview="127.0.0.1:0")
    with ServiceThread(service):
        preview = service.preview
        assert preview is not None and preview.hub.sink in service.pipeline.sinks
        assert wait_for(lambda: preview.hub.frames_handed >= 2, 10.0)
        _, _, body = _get(preview.url + "status.json")
        (t,) = json.loads(body, parse_constant=no_nan)["last_frame"]["targets"]
        assert t["class"] == "box" and t["box_xyxy"] == [10.0, 10.0, 30.0, 30.0] and t["status"] == "no_ranging_configured"
    assert service.preview is None  # closed with the service: the port is free again
    with socket.create_server((preview.host, preview.port)):
        pass


def test_after_the_last_frame_a_new_viewer_gets_it_fresh_never_an_old_jpeg():
    with Running(PacedSource([_gradient()], n=5, period_s=0.0), max_frames=5, max_fps=30) as run:
        run.thread.join(10.0)
        assert run.processed == 5 and run.preview.hub.jpegs_encoded == 0  # nobody watched
        for n in (1, 2):  # each request has the last frame drawn and encoded for it
            _, headers, body = _get(run.base + "frame.jpg")
            assert jpeg_image(body).shape == (H, W, 3) and run.preview.hub.jpegs_encoded == n
        with urllib.request.urlopen(run.base + "stream.mjpg", timeout=10) as r:
            ((_, body),) = read_parts(r, 1)
        assert jpeg_image(body).shape == (H, W, 3) and run.preview.hub.jpegs_encoded == 3
        s = json.loads(_get(run.base + "status.json")[2], parse_constant=no_nan)
        assert s["last_frame"]["frame_seq"] == 5 and s["preview"]["jpegs_encoded"] == 3
