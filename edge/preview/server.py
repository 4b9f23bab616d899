"""The preview's HTTP server: the standard library's ThreadingHTTPServer in a daemon thread, one
thread per connection, serving

- ``/``: the page (``edge/data/preview.html``: no external assets, the robot has no internet);
- ``/stream.mjpg``: ``multipart/x-mixed-replace`` JPEGs of the annotated frames (browsers, VLC);
- ``/frame.jpg``: one annotated JPEG, the next one made;
- ``/status.json``: the loop's state, counters, stage timings and the last frame's targets.

A viewer that stops reading is dropped after :data:`SEND_TIMEOUT_S` of a blocked write; until
then only its own thread waits. At most :data:`MAX_STREAMS` streams at once (503 beyond).
"""

from __future__ import annotations

import json
import logging
import math
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib.resources import files
from typing import Any, Optional

from edge.errors import ConfigError
from edge.preview.address import parse_listen
from edge.preview.hub import PreviewHub

log = logging.getLogger(__name__)

BOUNDARY = "edgerange-frame"
SEND_TIMEOUT_S = 10.0  # a write blocked this long drops the viewer
MAX_STREAMS = 16
FRAME_WAIT_S = 2.0  # /frame.jpg waits this long for the next JPEG


def strict_json(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    return value


def page_html() -> bytes:
    """The preview page, as packaged."""
    return (files("edge") / "data" / "preview.html").read_bytes()


class _Handler(BaseHTTPRequestHandler):
    server: "_Server"
    timeout = SEND_TIMEOUT_S  # socket timeout of every read and write of this connection
    protocol_version = "HTTP/1.0"  # one request per connection: a stream ends its connection

    def log_message(self, format: str, *args) -> None:  # noqa: A002 - the base class's name
        log.debug("preview %s: " + format, self.client_address[0], *args)

    def do_GET(self) -> None:  # noqa: N802 - the base class's name
        path = self.path.split("?", 1)[0]
        route = {"/": self._page, "/index.html": self._page, "/status.json": self._status,
                 "/stream.mjpg": self._stream, "/frame.jpg": self._frame}.get(path)
        if route is None:
            self.send_error(HTTPStatus.NOT_FOUND, "not here: try /, /stream.mjpg, /frame.jpg or /status.json")
            return
        try:
            route()
        except (ConnectionError, TimeoutError, OSError) as exc:  # the viewer went away or stalled
            log.debug("preview viewer %s dropped: %r", self.client_address[0], exc)

    def _send(self, body: bytes, content_type: str) -> None:
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _page(self) -> None:
        self._send(self.server.page, "text/html; charset=utf-8")

    def _status(self) -> None:
        body = json.dumps(strict_json(self.server.hub.status()), allow_nan=False, separators=(",", ":"))
        self._send(body.encode(), "application/json")

    def _frame(self) -> None:
        hub = self.server.hub
        seq = hub.jpeg_seq
        hub.add_viewer()  # the encoder draws the newest frame for it at once
        try:
            jpeg, _ = hub.next_jpeg(seq, FRAME_WAIT_S)
        finally:
            hub.remove_viewer()
        if jpeg is None:
            self.send_error(HTTPStatus.SERVICE_UNAVAILABLE, "no frame yet")
            return
        self._send(jpeg, "image/jpeg")

    def _stream(self) -> None:
        hub = self.server.hub
        if not self.server.take_stream():
            self.send_error(HTTPStatus.SERVICE_UNAVAILABLE, f"{MAX_STREAMS} streams already open")
            return
        seq = hub.jpeg_seq  # from the next JPEG on (made at once for a new viewer): never an old one
        hub.add_viewer()
        try:
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            while not hub.closed:
                jpeg, seq = hub.next_jpeg(seq, 1.0)
                if jpeg is None:
                    continue
                self.wfile.write(f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(jpeg)}\r\n\r\n"
                                 .encode() + jpeg + b"\r\n")
                self.wfile.flush()
        finally:
            hub.remove_viewer()
            self.server.give_stream()


class _Server(ThreadingHTTPServer):
    daemon_threads = True  # a viewer never keeps the process alive
    allow_reuse_address = True

    def __init__(self, address: tuple[str, int], hub: PreviewHub) -> None:
        if ":" in address[0]:
            import socket

            self.address_family = socket.AF_INET6
        self.hub = hub
        self.page = page_html()
        self._streams = 0
        self._lock = threading.Lock()
        super().__init__(address, _Handler)

    def take_stream(self) -> bool:
        with self._lock:
            if self._streams >= MAX_STREAMS:
                return False
            self._streams += 1
            return True

    def give_stream(self) -> None:
        with self._lock:
            self._streams -= 1


class PreviewServer:
    """The running preview: a :class:`PreviewHub` fed by the pipeline's sinks and the HTTP
    server in its thread. :meth:`close` stops both and takes the sink off the pipeline."""

    def __init__(self, pipeline, listen: str, *, max_fps: float = 10.0, jpeg_quality: int = 80,
                 where: str = "preview.listen") -> None:
        try:
            host, port = parse_listen(listen)
        except ValueError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        self.pipeline = pipeline
        self.hub = PreviewHub(pipeline, max_fps=max_fps, jpeg_quality=jpeg_quality)
        try:
            self._server = _Server((host, port), self.hub)
        except OSError as exc:
            raise ConfigError(f"{where}: cannot listen on {listen}: {exc.strerror or exc}") from None
        self.host, self.port = self._server.server_address[:2]
        self.hub.start()
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="edge-preview-http", daemon=True)
        self._thread.start()
        pipeline.sinks.append(self.hub.sink)
        log.info("preview on %s", self.url)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def close(self) -> None:
        if self.hub.sink in self.pipeline.sinks:
            self.pipeline.sinks.remove(self.hub.sink)
        self.hub.close()
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=1.0)


def start_preview(config, pipeline, listen: Optional[str] = None) -> Optional[PreviewServer]:
    """The preview of ``config.preview`` (``listen`` overrides its address: ``edge run
    --preview``); None when neither names an address."""
    settings = config.preview
    address = listen if listen is not None else settings.listen
    if address is None:
        return None
    where = "--preview" if listen is not None else f"{config.source_path}: preview.listen"
    return PreviewServer(pipeline, address, max_fps=settings.max_fps, jpeg_quality=settings.jpeg_quality, where=where)
